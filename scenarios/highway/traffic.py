"""highway-env's traffic (IDM car-following, MOBIL lane changes) ported to torch, batched over episodes.

One straight road of ``n_lanes`` parallel lanes, as ``RoadNetwork.straight_road_network`` builds it:
lane ``l`` is a ``StraightLane`` from ``(0, l * lane_width)`` to ``(length, l * lane_width)``, all
vehicles drive towards +x. Coordinates are highway-env's world frame: ``x`` along the road, ``y``
grows with the lane index (lane 0 is drawn on top).

:func:`step` is ``road.act(); road.step(dt)`` of a road of ``highway_env.vehicle.behavior.IDMVehicle``:

* act, per vehicle and in list order: MOBIL (``change_lane_policy`` / ``mobil``) every
  ``lane_change_delay`` seconds of the vehicle's ``timer``; a vehicle already changing lane aborts
  when a vehicle ahead changes into the same lane within its desired gap (this reads the targets
  that earlier vehicles chose in the same act round, which is reproduced); the steering of
  ``ControlledVehicle.steering_control`` towards the target lane; the IDM acceleration
  (``acceleration`` / ``desired_gap``) behind the vehicle ahead in its lane, and in its target lane
  while changing; neighbours are found as ``road.neighbour_vehicles`` does (every vehicle within
  half a lane width + 1 m of a lane's centre line is on it);
* step: ``Vehicle.step``'s kinematic bicycle model, the lane index of the closest lane, and the
  rectangle collision test of ``road.step`` (a crashed vehicle brakes to a stop, steering straight).

highway-env's vehicles all share the class constants (:class:`IDMParams`); the port gives every
vehicle hidden *traits* (target speed, politeness, lane-change gain threshold, the braking it may
impose, the IDM exponent) and an ``aggressive`` flag: an aggressive vehicle also makes, at random
times (a Poisson process of rate :attr:`AggressiveMerge.rate`), a MOBIL check that accepts a short
gap (:class:`AggressiveMerge`). With the traits at highway-env's defaults and no aggressive vehicle
the port follows highway-env (tests/scenarios/test_highway_traffic.py); a trait that differs from
the default follows an ``IDMVehicle`` whose instance attribute (``POLITENESS``, ``DELTA``, ...) is
set to it, so that, as in highway-env, the deciding vehicle's exponent is used for every
acceleration it evaluates.

The same :func:`step` is used by the simulation and by :func:`sample_futures` (the oracle); only
the noise source of the aggressive timing differs. Everything is float64, as highway-env computes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from ..noise import GeneratorNoise, Noise

# Noise streams (scenarios.noise.Noise): the aggressive timing (per step); spawn's placement and traits.
_STREAM_AGGRESSIVE, _STREAM_SPAWN, _STREAM_TRAITS, _STREAM_ANNOUNCE = 0, 1, 2, 3


@dataclass(frozen=True)
class HighwayRoad:
    """The straight road: ``RoadNetwork.straight_road_network(lanes=n_lanes)``'s defaults."""

    n_lanes: int = 4
    lane_width: float = 4.0  # [m] StraightLane.DEFAULT_WIDTH
    length: float = 10000.0  # [m] of every lane, from x = 0
    speed_limit: float = 30.0  # [m/s] the lanes' limit: target speeds above it are clipped to it
    dt: float = 0.1  # [s] one step of road.act(); road.step(dt)

    def __post_init__(self) -> None:
        if self.n_lanes < 3:
            raise ValueError(f"a highway has at least 3 lanes, got {self.n_lanes}")


@dataclass(frozen=True)
class IDMParams:
    """highway-env's class constants of IDMVehicle / ControlledVehicle / Vehicle (highway-env 1.12)."""

    acc_max: float = 6.0  # [m/s^2] ACC_MAX, the clip of the command
    comfort_acc_max: float = 3.0  # [m/s^2] COMFORT_ACC_MAX
    comfort_acc_min: float = -5.0  # [m/s^2] COMFORT_ACC_MIN
    distance_wanted: float = 10.0  # [m] DISTANCE_WANTED = 5 m + LENGTH
    time_wanted: float = 1.5  # [s] TIME_WANTED
    lane_change_delay: float = 1.0  # [s] LANE_CHANGE_DELAY, period of the MOBIL check
    tau_heading: float = 0.2  # [s] TAU_HEADING
    tau_lateral: float = 0.6  # [s] TAU_LATERAL
    max_steering: float = math.pi / 3  # [rad] MAX_STEERING_ANGLE
    length: float = 5.0  # [m] Vehicle.LENGTH
    width: float = 2.0  # [m] Vehicle.WIDTH
    max_speed: float = 40.0  # [m/s] Vehicle.MAX_SPEED
    min_speed: float = -40.0  # [m/s] Vehicle.MIN_SPEED
    min_change_speed: float = 1.0  # [m/s] no lane change below this speed
    on_lane_margin: float = 1.0  # [m] neighbour_vehicles' on_lane margin


@dataclass(frozen=True)
class Traits:
    """One vehicle's hidden behaviour; the defaults are IDMVehicle's class constants."""

    target_speed: float = 25.0  # [m/s] (highway-env: the constructor's speed)
    politeness: float = 0.0  # [-] POLITENESS
    min_acc_gain: float = 0.2  # [m/s^2] LANE_CHANGE_MIN_ACC_GAIN
    max_braking_imposed: float = 2.0  # [m/s^2] LANE_CHANGE_MAX_BRAKING_IMPOSED
    delta: float = 4.0  # [-] DELTA, the IDM exponent


@dataclass(frozen=True)
class TraitRanges:
    """Per-episode trait sampling: each trait uniform in its [lo, hi] (equal bounds: fixed)."""

    target_speed: tuple[float, float] = (20.0, 30.0)  # [m/s]
    politeness: tuple[float, float] = (0.0, 0.0)  # [-]
    min_acc_gain: tuple[float, float] = (0.2, 0.2)  # [m/s^2]
    max_braking_imposed: tuple[float, float] = (2.0, 2.0)  # [m/s^2]
    delta: tuple[float, float] = (4.0, 4.0)  # [-]
    aggressive_share: float = 0.0  # [-] probability that a vehicle is aggressive
    # [m/s] added to the target speed of a vehicle spawned in lane l (entry l; empty: none): faster
    # lanes on the left, as on a real highway (a vehicle keeps its target when it changes lane)
    lane_speed_offset: tuple[float, ...] = ()


@dataclass(frozen=True)
class AggressiveMerge:
    """An aggressive vehicle's extra lane-change checks: at random times, accepting a short gap.

    Besides its regular MOBIL check every ``lane_change_delay`` seconds, an aggressive vehicle that
    is not changing lane makes a check at the events of a Poisson process of rate ``rate``, with
    these thresholds in place of its traits: it changes lane if the new follower need brake no more
    than ``max_braking_imposed`` and MOBIL's gain (its own, plus its politeness times its followers')
    is at least ``min_acc_gain`` (negative: it merges even into a slower lane). Its timer is left alone.
    """

    rate: float = 0.0  # [1/s]
    max_braking_imposed: float = 6.0  # [m/s^2]
    min_acc_gain: float = -1.0  # [m/s^2]
    # Announced merges (not highway-env's: its lane changes start at once). With probability
    # ``announce_share`` a merge the check accepts is first announced: for ``announce_time`` seconds
    # the vehicle holds ``announce_offset`` metres off its lane's centre towards the new lane (a
    # driver edging to the line); then it merges if the check still accepts (else it returns to
    # its lane's centre). The pending merge is hidden state (the oracle knows it).
    # [m] when set, the aggressive check's safety criterion is a bumper-to-bumper gap of at least this to
    # the new follower and leader instead of max_braking_imposed (a driver who takes any gap that fits)
    min_front_gap: float | None = None
    # [m] when set, an announced merge commits at the end of its announcement if a bumper-to-bumper
    # gap of at least this fits to the new follower and leader, whatever the braking it imposes or
    # its gain (a driver who has decided); None: the announcement's own check again. A follower who
    # saw it coming has opened the gap; one who did not finds the merger in front of its bumper.
    commit_gap: float | None = None
    # True: an aggressive merge (and its commit) is accepted only into a gap whose new follower is a
    # vehicle driven from outside (``step(controlled=...)``: the ego): cut-ins in front of the ego,
    # the rest of the traffic changing lanes by MOBIL alone (no jams of merges among themselves)
    ahead_of_controlled_only: bool = False
    announce_share: float = 0.0  # [-]
    announce_time: float = 1.5  # [s]
    announce_offset: float = 1.0  # [m]


@dataclass(frozen=True)
class SpawnConfig:
    """Initial placement as ``Vehicle.create_random`` does it: on lane centres, heading along the road,
    each vehicle ``offset * U(0.9, 1.1)`` ahead of the previous one (``offset = spacing * (12 m + speed)
    * exp(-5/40 * n_lanes)``, the first at ``3 * offset``), in a uniformly drawn lane."""

    speed: tuple[float, float] = (21.0, 24.0)  # [m/s] initial speed, uniform (create_random: 0.7-0.8 x limit)
    spacing: float = 1.0  # [-] create_random's spacing ratio


@dataclass(frozen=True)
class TrafficConfig:
    """The traffic of one episode."""

    n_vehicles: int = 20
    idm: IDMParams = IDMParams()
    traits: TraitRanges = TraitRanges()
    aggressive: AggressiveMerge = AggressiveMerge()
    spawn: SpawnConfig = SpawnConfig()


@dataclass
class TrafficState:
    """State of ``E`` episodes x ``V`` vehicles. All tensors are ``[E, V]``; float ones are float64.

    Vehicle order matters as highway-env's ``road.vehicles`` order does (see :func:`step`).
    A vehicle placed beyond the road (``x < -5`` m or ``x >= length + 5`` m) is on no lane: others
    ignore it as a neighbour (it still collides).
    """

    x: Tensor  # m, along the road
    y: Tensor  # m, lateral (lane l's centre at l * lane_width)
    heading: Tensor  # rad
    speed: Tensor  # m/s
    lane: Tensor  # int64: the closest lane (highway-env's lane_index)
    target_lane: Tensor  # int64: the lane it steers to (target_lane_index)
    timer: Tensor  # s since its last MOBIL check
    crashed: Tensor  # bool
    impact: Tensor  # [E, V, 2] m: the collision displacement applied at the next step
    has_impact: Tensor  # bool: impact pending (highway-env: impact is not None)
    # Hidden traits (:class:`Traits`), fixed for an episode.
    target_speed: Tensor  # m/s
    politeness: Tensor  # -
    min_acc_gain: Tensor  # m/s^2
    max_braking_imposed: Tensor  # m/s^2
    delta: Tensor  # -
    aggressive: Tensor  # bool
    # An announced merge (AggressiveMerge.announce_share): the lane it will merge into (-1: none) and
    # the seconds since it was announced.
    merge_lane: Tensor  # int64
    merge_timer: Tensor  # s

    def repeat(self, k: int) -> "TrafficState":
        """[E, V] -> [E*K, V], each episode repeated K times consecutively."""
        return TrafficState(**{n: t.repeat_interleave(k, dim=0) for n, t in self.__dict__.items()})

    def select(self, idx: Tensor | slice) -> "TrafficState":
        """Sub-batch along the episode axis."""
        return TrafficState(**{n: t[idx] for n, t in self.__dict__.items()})

    def clone(self) -> "TrafficState":
        return TrafficState(**{n: t.clone() for n, t in self.__dict__.items()})

    @property
    def position(self) -> Tensor:
        """[E, V, 2] m."""
        return torch.stack([self.x, self.y], dim=-1)


def _wrap_to_pi(a: Tensor) -> Tensor:
    """highway-env's ``((a + pi) % (2 pi)) - pi`` (torch's remainder is numpy's, up to the sign of a zero)."""
    return torch.remainder(a + math.pi, 2 * math.pi) - math.pi


def _not_zero(a: Tensor, eps: float = 1e-2) -> Tensor:
    """``utils.not_zero``: ``a`` away from 0 by at least ``eps``, keeping its sign (0 -> +eps)."""
    return torch.where(a.abs() > eps, a, torch.where(a >= 0, eps, -eps))


def closest_lane(x: Tensor, y: Tensor, heading: Tensor, road: HighwayRoad) -> Tensor:
    """``network.get_closest_lane_index(position, heading)``: [E, V] -> [E, V] int64.

    Computes ``distance_with_heading`` of every lane as highway-env does (the heading and
    longitudinal terms are the same for every lane but are added in its order) and takes the
    first minimum.
    """
    centres = torch.arange(road.n_lanes, dtype=y.dtype) * road.lane_width
    lat = (y[..., None] - centres).abs()
    out_of_range = (x - road.length).clamp_min(0.0) + (0.0 - x).clamp_min(0.0)
    dist = (lat + out_of_range[..., None]) + _wrap_to_pi(heading).abs()[..., None]
    return dist.argmin(dim=-1)


def make_state(x: Tensor, lane: Tensor, speed: Tensor, road: HighwayRoad, *, y: Tensor | None = None,
               heading: Tensor | None = None, target_lane: Tensor | None = None, timer: Tensor | None = None,
               traits: Traits = Traits(), target_speed: Tensor | None = None, politeness: Tensor | None = None,
               min_acc_gain: Tensor | None = None, max_braking_imposed: Tensor | None = None,
               delta: Tensor | None = None, aggressive: Tensor | None = None,
               idm: IDMParams = IDMParams()) -> TrafficState:
    """A state from ``[E, V]`` arrays, as ``IDMVehicle(road, (x, y), heading, speed, target_lane, target_speed,
    timer=timer)`` would start.

    ``lane`` only places ``y`` when it is not given (the lane index is the closest lane, as in highway-env).
    ``y`` defaults to the lane's centre, heading to 0, the target lane to the closest lane, the timer
    to highway-env's default ``((x + y) * pi) % lane_change_delay``; traits not given take ``traits``.
    """
    f64 = torch.float64
    x = x.to(f64)
    y = (lane.to(f64) * road.lane_width) if y is None else y.to(f64)
    heading = torch.zeros_like(x) if heading is None else heading.to(f64)
    lane_now = closest_lane(x, y, heading, road)
    e, v = x.shape

    def trait(t: Tensor | None, default: float) -> Tensor:
        return torch.full((e, v), default, dtype=f64) if t is None else t.to(f64)

    if timer is None:
        timer = torch.remainder((x + y) * math.pi, idm.lane_change_delay)
    return TrafficState(
        x=x, y=y, heading=heading, speed=speed.to(f64), lane=lane_now,
        target_lane=lane_now.clone() if target_lane is None else target_lane.to(torch.int64),
        timer=timer.to(f64), crashed=torch.zeros(e, v, dtype=torch.bool), impact=torch.zeros(e, v, 2, dtype=f64),
        has_impact=torch.zeros(e, v, dtype=torch.bool),
        target_speed=trait(target_speed, traits.target_speed), politeness=trait(politeness, traits.politeness),
        min_acc_gain=trait(min_acc_gain, traits.min_acc_gain),
        max_braking_imposed=trait(max_braking_imposed, traits.max_braking_imposed), delta=trait(delta, traits.delta),
        aggressive=torch.zeros(e, v, dtype=torch.bool) if aggressive is None else aggressive.to(torch.bool),
        merge_lane=torch.full((e, v), -1, dtype=torch.int64), merge_timer=torch.zeros(e, v, dtype=f64))


def spawn(road: HighwayRoad, cfg: TrafficConfig, noise: Noise) -> TrafficState:
    """Vehicles placed as ``Vehicle.create_random`` places them, traits drawn from ``cfg.traits``. ``[E, V]``."""
    v, s = cfg.n_vehicles, cfg.spawn
    u = noise.uniform(_STREAM_SPAWN, (v, 3)).to(torch.float64)
    lane = (u[..., 0] * road.n_lanes).long().clamp(max=road.n_lanes - 1)
    speed = s.speed[0] + u[..., 1] * (s.speed[1] - s.speed[0])
    offset = s.spacing * (12.0 + speed) * math.exp(-5.0 / 40.0 * road.n_lanes)
    gaps = offset * (0.9 + 0.2 * u[..., 2])
    x = 3.0 * offset[:, :1] + torch.cumsum(gaps, dim=1)
    w = noise.uniform(_STREAM_TRAITS, (v, 6)).to(torch.float64)
    r = cfg.traits

    def draw(bounds: tuple[float, float], col: int) -> Tensor:
        return bounds[0] + w[..., col] * (bounds[1] - bounds[0])

    target_speed = draw(r.target_speed, 0)
    if r.lane_speed_offset:
        if len(r.lane_speed_offset) != road.n_lanes:
            raise ValueError(f"TraitRanges.lane_speed_offset needs one entry per lane ({road.n_lanes}), "
                             f"got {len(r.lane_speed_offset)}")
        target_speed = target_speed + torch.tensor(r.lane_speed_offset, dtype=torch.float64)[lane]
    return make_state(x, lane, speed, road, target_speed=target_speed, politeness=draw(r.politeness, 1),
                      min_acc_gain=draw(r.min_acc_gain, 2), max_braking_imposed=draw(r.max_braking_imposed, 3),
                      delta=draw(r.delta, 4), aggressive=w[..., 5] < r.aggressive_share, idm=cfg.idm)


class _Flat:
    """The state's kinematics flattened to ``[E * (V + 1)]``, with a phantom vehicle at index V of every
    episode so that "no vehicle" (index V) can be gathered like any other."""

    def __init__(self, s: TrafficState) -> None:
        e, n = s.x.shape

        def flat(t: Tensor) -> Tensor:
            return torch.cat([t, torch.zeros_like(t[:, :1])], dim=1).reshape(-1)

        self.n, self.base = n, torch.arange(e) * (n + 1)
        self.x, self.speed, self.target_speed = flat(s.x), flat(s.speed), flat(s.target_speed)
        heading = flat(s.heading)
        self.cos, self.sin = torch.cos(heading), torch.sin(heading)

    def at(self, episode: Tensor, vehicle: Tensor) -> Tensor:
        """Flat index of ``vehicle`` (any shape, V: none) in ``episode`` (broadcastable to it)."""
        return self.base[episode] + vehicle

    @staticmethod
    def take(t: Tensor, idx: Tensor) -> Tensor:
        """``t`` (flat) at ``idx`` (any shape); index_select, which torch does not thread, unlike ``t[idx]``."""
        return t.index_select(0, idx.reshape(-1)).view(idx.shape)


def _acceleration(p: IDMParams, road: HighwayRoad, k: _Flat, episode: Tensor, ego: Tensor, front: Tensor,
                  delta: Tensor) -> Tensor:
    """``IDMVehicle.acceleration(ego_vehicle=ego, front_vehicle=front)`` of a deciding vehicle with exponent ``delta``.

    ego, front: vehicle indices (V: none) of one shape, in ``episode`` (broadcastable); delta: broadcastable.
    Returns m/s^2 in that shape (0 without an ego vehicle, the free-road term without a front vehicle).
    """
    ie, jf = k.at(episode, ego), k.at(episode, front)
    v_e, ce, se = k.take(k.speed, ie), k.take(k.cos, ie), k.take(k.sin, ie)
    target = k.take(k.target_speed, ie).clamp(0.0, road.speed_limit)
    acc = p.comfort_acc_max * (1 - torch.pow(v_e.clamp_min(0.0) / _not_zero(target).abs(), delta))
    v_f = k.take(k.speed, jf)
    dv = (v_e * ce - v_f * k.take(k.cos, jf)) * ce + (v_e * se - v_f * k.take(k.sin, jf)) * se
    d = k.take(k.x, jf) - k.take(k.x, ie)
    acc = torch.where(front < k.n, acc - p.comfort_acc_max * torch.pow(_desired_gap(p, v_e, dv) / _not_zero(d), 2),
                      acc)
    return torch.where(ego < k.n, acc, torch.zeros_like(acc))


def _desired_gap(p: IDMParams, v_e: Tensor, dv: Tensor) -> Tensor:
    """``IDMVehicle.desired_gap``: ego speed and the speed difference projected on its heading -> m."""
    ab = -p.comfort_acc_max * p.comfort_acc_min
    return p.distance_wanted + v_e * p.time_wanted + v_e * dv / (2 * math.sqrt(ab))


def _neighbours(s: TrafficState, road: HighwayRoad, p: IDMParams) -> tuple[Tensor, Tensor]:
    """``road.neighbour_vehicles(vehicle, lane)`` of every vehicle on every lane.

    Returns (front, rear), each ``[E, V, L]`` int64 vehicle indices (V: none). A vehicle is on a lane
    when within ``lane_width / 2 + margin`` of its centre line (and along the road); the front one is
    the nearest other vehicle at or ahead of the vehicle's x (ties: the later in order, the last one
    highway-env's loop keeps), the rear one the nearest strictly behind (ties: the earlier).

    Vehicles are sorted by (x ascending, index descending); in that order the front vehicle is the
    first on-lane one from the start of the vehicle's group of equal x (itself skipped), the rear
    one the last on-lane one before that group: O(E V L) with cumulative min / max.
    """
    e, n = s.x.shape
    centres = torch.arange(road.n_lanes, dtype=s.y.dtype) * road.lane_width
    along = (s.x >= -5.0) & (s.x < road.length + 5.0)
    on = ((s.y[..., None] - centres).abs() <= road.lane_width / 2 + p.on_lane_margin) & along[..., None]  # [E, V, L]
    xs, pos_rev = torch.sort(s.x.flip(1), dim=1, stable=True)  # stable on reversed order: ties by index descending
    order = (n - 1) - pos_rev  # [E, P]: vehicle at sorted position P
    rank = torch.empty_like(order).scatter_(1, order, torch.arange(n).expand(e, n))  # [E, V]: its position
    on_sorted = on.gather(1, order[..., None].expand(e, n, road.n_lanes))  # [E, P, L]
    q = torch.arange(n)[None, :, None]
    first_on_after = torch.where(on_sorted, q, n).flip(1).cummin(1).values.flip(1)  # [E, P, L]
    first_on_after = torch.cat([first_on_after, torch.full((e, 1, road.n_lanes), n)], dim=1)  # P = n: none
    last_on_before = torch.where(on_sorted, q, -1).cummax(1).values  # [E, P, L], inclusive
    new_group = torch.cat([torch.ones(e, 1, dtype=torch.bool), xs[:, 1:] != xs[:, :-1]], dim=1)
    group_start = torch.where(new_group, torch.arange(n), 0).cummax(1).values  # [E, P]
    start = group_start.gather(1, rank)[..., None].expand(e, n, road.n_lanes)  # [E, V, L]
    me = rank[..., None].expand(e, n, road.n_lanes)
    front_pos = first_on_after.gather(1, start)
    front_pos = torch.where(front_pos == me, first_on_after.gather(1, me + 1), front_pos)
    before = (start - 1).clamp_min(0)
    rear_pos = torch.where(start > 0, last_on_before.gather(1, before), -1)
    order_pad = torch.cat([order, torch.full((e, 1), n)], dim=1)  # position n (or -1 -> n): none
    front = order_pad.gather(1, front_pos.reshape(e, -1)).reshape(e, n, -1)
    rear = order_pad.gather(1, torch.where(rear_pos < 0, n, rear_pos).reshape(e, -1)).reshape(e, n, -1)
    return front, rear


def _mobil(s: TrafficState, road: HighwayRoad, p: IDMParams, k: _Flat, front: Tensor, rear: Tensor,
           rows: tuple[Tensor, Tensor], max_braking: Tensor, min_gain: Tensor,
           min_gap: Tensor | None = None) -> Tensor:
    """``IDMVehicle.mobil`` for the left (lane - 1) and right (lane + 1) lane of the vehicles ``rows``
    (episode, vehicle) ``[N]`` each: ``[N, 2]`` bool.

    Also checks what ``change_lane_policy`` checks first: the lane exists and is reachable, the vehicle
    moves. front, rear: :func:`_neighbours`; max_braking, min_gain: ``[N]`` thresholds. min_gap: ``[N]``
    m or None: where finite, the safety criterion is instead a bumper-to-bumper gap of at least that
    to the new follower and the new leader (an aggressive merge that ignores the braking it imposes).
    """
    ep, me = rows
    lane = s.lane[ep, me]
    side = lane[:, None] + torch.tensor([-1, 1])
    exists = (side >= 0) & (side < road.n_lanes)
    side_c = side.clamp(0, road.n_lanes - 1)
    lat = s.y[ep, me][:, None] - side_c.to(s.y.dtype) * road.lane_width
    x = s.x[ep, me][:, None]
    reachable = (lat.abs() <= 2 * road.lane_width) & (x >= 0.0) & (x < road.length + 5.0)
    moving = (s.speed[ep, me].abs() >= p.min_change_speed)[:, None]
    mec = me[:, None].expand(-1, 2)
    f_rows, r_rows = front[ep, me], rear[ep, me]  # [N, L]
    new_prec, new_fol = f_rows.gather(1, side_c), r_rows.gather(1, side_c)
    old_prec = f_rows.gather(1, lane[:, None]).expand(-1, 2)
    old_fol = r_rows.gather(1, lane[:, None]).expand(-1, 2)
    # The six accelerations MOBIL compares, in one call: (ego, front) pairs stacked on a leading axis.
    egos = torch.stack([new_fol, new_fol, mec, mec, old_fol, old_fol])
    fronts = torch.stack([new_prec, mec, new_prec, old_prec, mec, old_prec])
    accs = _acceleration(p, road, k, ep[:, None], egos, fronts, s.delta[ep, me][:, None])
    new_fol_a, new_fol_pred_a, self_pred_a, self_a, old_fol_a, old_fol_pred_a = accs.unbind(0)
    safe = ~(new_fol_pred_a < -max_braking[:, None])
    if min_gap is not None:
        x_me = s.x[ep, me][:, None]
        gap_behind = torch.where(new_fol < k.n, x_me - k.take(k.x, k.at(ep[:, None], new_fol)) - p.length, math.inf)
        gap_ahead = torch.where(new_prec < k.n, k.take(k.x, k.at(ep[:, None], new_prec)) - x_me - p.length, math.inf)
        by_gap = (gap_behind >= min_gap[:, None]) & (gap_ahead >= min_gap[:, None])
        safe = torch.where(torch.isfinite(min_gap)[:, None], by_gap, safe)
    politeness = s.politeness[ep, me][:, None]
    jerk = self_pred_a - self_a + politeness * (new_fol_pred_a - new_fol_a + old_fol_pred_a - old_fol_a)
    gain = ~(jerk < min_gain[:, None])
    return exists & reachable & moving & safe & gain


def _follower_controlled(s: TrafficState, road: HighwayRoad, rear: Tensor, rows: tuple[Tensor, Tensor],
                         controlled: Tensor | None) -> Tensor:
    """Whether the new follower in the left / right lane of the vehicles ``rows`` is driven from outside: [N, 2]."""
    ep, me = rows
    if controlled is None:
        return torch.zeros(len(ep), 2, dtype=torch.bool)
    side = (s.lane[ep, me][:, None] + torch.tensor([-1, 1])).clamp(0, road.n_lanes - 1)
    follower = rear[ep, me].gather(1, side)  # [N, 2] vehicle index, V: none
    padded = torch.cat([controlled, torch.zeros_like(controlled[:, :1])], dim=1)  # column V: no vehicle
    return padded[ep[:, None], follower]


def _aborts(s: TrafficState, k: _Flat, p: IDMParams, changing: Tensor, chosen: Tensor) -> Tensor:
    """Which changing vehicles abort their lane change (``change_lane_policy``'s first branch): [E, V] bool.

    Vehicle i aborts when some vehicle j, not in i's target lane, targets it and is ahead of i by
    ``0 < d < desired_gap(i, j)``. highway-env runs this inside ``road.act()``'s loop, so j's target is
    the one j chose this round if j comes earlier in the list (MOBIL's choice ``chosen``, or its
    own lane if j aborted) and the previous one otherwise. An abort only depends on earlier
    vehicles' aborts, so iterating from "nobody aborts" reaches highway-env's answer.
    """
    e, n = s.x.shape
    ep, me = changing.nonzero(as_tuple=True)  # the rows [N] of the changing vehicles
    ti = s.target_lane[ep, me][:, None]
    d = s.x[ep] - s.x[ep, me][:, None]  # [N, V]: x_j - x_i
    i_at = k.at(ep, me)[:, None]
    j_at = k.at(ep[:, None], torch.arange(n))
    v_i, ci, si = k.take(k.speed, i_at), k.take(k.cos, i_at), k.take(k.sin, i_at)
    v_j = s.speed[ep]
    dv = (v_i * ci - v_j * k.take(k.cos, j_at)) * ci + (v_i * si - v_j * k.take(k.sin, j_at)) * si
    blocking = (d > 0) & (d < _desired_gap(p, v_i, dv)) & (s.lane[ep] != ti)  # j = i is never ahead
    abort = torch.zeros(e, n, dtype=torch.bool)
    if not bool(blocking.any()):
        return abort
    earlier = torch.arange(n) < me[:, None]  # [N, V]: j < i
    for _ in range(n + 1):
        now = torch.where(abort, s.lane, chosen)  # targets after this round (chosen: the changers' own)
        target_seen = torch.where(earlier, now[ep], s.target_lane[ep])
        new = torch.zeros_like(abort).index_put_((ep, me), (blocking & (target_seen == ti)).any(-1))
        if torch.equal(new, abort):
            break
        abort = new
    return abort


def _steering(s: TrafficState, p: IDMParams, road: HighwayRoad, target: Tensor,
              offset: Tensor | None = None) -> Tensor:
    """``ControlledVehicle.steering_control(target_lane)`` on a straight lane, clipped: [E, V] rad.

    offset: [E, V] m added to the target lane's centre line (an announced merge's edge; None: 0)."""
    lat = s.y - target.to(s.y.dtype) * road.lane_width
    if offset is not None:
        lat = lat - offset
    lateral_speed = -(1 / p.tau_lateral) * lat
    heading_cmd = torch.arcsin((lateral_speed / _not_zero(s.speed)).clamp(-1, 1))
    heading_ref = 0.0 + heading_cmd.clamp(-math.pi / 4, math.pi / 4)
    heading_rate = (1 / p.tau_heading) * _wrap_to_pi(heading_ref - s.heading)
    slip = torch.arcsin((p.length / 2 / _not_zero(s.speed) * heading_rate).clamp(-1, 1))
    return torch.arctan(2 * torch.tan(slip)).clamp(-p.max_steering, p.max_steering)


def _collisions(x: Tensor, y: Tensor, heading: Tensor, speed: Tensor, p: IDMParams,
                dt: float) -> tuple[Tensor, Tensor, Tensor]:
    """``road.step``'s ``handle_collisions`` over every pair i < j in list order.

    Returns (crashed [E, V] bool: intersecting someone now, has_impact [E, V] bool, impact [E, V, 2] m):
    a pair that will intersect within ``dt`` at constant velocity (``are_polygons_intersecting``'s
    swept test) pushes i by half the separating translation and j by minus half; the last such pair
    of a vehicle in highway-env's loop order sets its impact.
    """
    e, n = x.shape
    crashed = torch.zeros(e, n, dtype=torch.bool)
    impact = torch.zeros(e, n, 2, dtype=x.dtype)
    pe, pi, pj = _near_pairs(x, y, speed, math.sqrt(p.length ** 2 + p.width ** 2), dt)
    if pe.numel() == 0:
        return crashed, crashed.clone(), impact
    hl, hw = p.length / 2, p.width / 2
    px = torch.tensor([-hl, -hl, hl, hl], dtype=x.dtype)
    py = torch.tensor([-hw, hw, hw, -hw], dtype=x.dtype)

    def corners(idx: Tensor) -> tuple[Tensor, Tensor, Tensor]:  # Vehicle.polygon: [N, 4] x and y; velocity * dt
        h, v = heading[pe, idx][:, None], speed[pe, idx][:, None]
        c, s_ = torch.cos(h), torch.sin(h)
        return (c * px - s_ * py + x[pe, idx][:, None], s_ * px + c * py + y[pe, idx][:, None],
                torch.cat([v * c, v * s_], dim=1) * dt)

    (ax, ay, da), (bx, by, db) = corners(pi), corners(pj)
    rel = da - db
    # The 8 edge normals in highway-env's order (a's four edges, then b's), each edge p1 -> p2.
    ex, ey = torch.cat([ax, bx], 1), torch.cat([ay, by], 1)  # [N, 8]
    ex2 = torch.cat([ax.roll(-1, 1), bx.roll(-1, 1)], 1)
    ey2 = torch.cat([ay.roll(-1, 1), by.roll(-1, 1)], 1)
    nx, ny = -ey2 + ey, ex2 - ex
    norm = torch.sqrt(nx * nx + ny * ny)
    nx, ny = nx / norm, ny / norm
    proj_a = ax[:, None, :] * nx[..., None] + ay[:, None, :] * ny[..., None]  # [N, 8, 4]
    proj_b = bx[:, None, :] * nx[..., None] + by[:, None, :] * ny[..., None]
    min_a, max_a = proj_a.amin(-1), proj_a.amax(-1)  # (min(-1) is 1000x slower here)
    min_b, max_b = proj_b.amin(-1), proj_b.amax(-1)
    intersecting = ~(_interval_distance(min_a, max_a, min_b, max_b) > 0).any(-1)
    vp = nx * rel[:, :1] + ny * rel[:, 1:]
    min_a, max_a = torch.where(vp < 0, min_a + vp, min_a), torch.where(vp < 0, max_a, max_a + vp)
    dist = _interval_distance(min_a, max_a, min_b, max_b)
    will = ~(dist > 0).any(-1)
    # (highway-env stops at the first edge where both are False; nothing below matters then.)
    best = dist.abs().argmin(-1, keepdim=True)  # the first smallest |distance|
    cx, cy = ax.mean(1) - bx.mean(1), ay.mean(1) - by.mean(1)
    bnx, bny = nx.gather(1, best)[:, 0], ny.gather(1, best)[:, 0]
    sign = torch.where(cx * bnx + cy * bny > 0, 1.0, -1.0)
    translation = dist.abs().gather(1, best) * torch.stack([sign * bnx, sign * bny], -1)
    flat = crashed.view(-1)
    hit = pe[intersecting] * n
    flat[hit + pi[intersecting]] = True
    flat[hit + pj[intersecting]] = True
    # Last pair of each vehicle in loop order: as i with the largest j, else as j with the largest i.
    has_impact = torch.zeros(e, n, dtype=torch.bool)
    w = will.nonzero(as_tuple=True)[0]
    for role, other, sign_ in ((pj, pi, -0.5), (pi, pj, 0.5)):  # the later assignment wins
        key = torch.full((e * n,), -1, dtype=torch.int64)
        slot = pe[w] * n + role[w]
        key.scatter_reduce_(0, slot, other[w], reduce="amax")
        last = w[other[w] == key[slot]]
        impact.view(-1, 2)[pe[last] * n + role[last]] = sign_ * translation[last]
        has_impact.view(-1)[pe[last] * n + role[last]] = True
    return crashed, has_impact, impact


def _near_pairs(x: Tensor, y: Tensor, speed: Tensor, diag: float, dt: float) -> tuple[Tensor, Tensor, Tensor]:
    """The pairs i < j that pass ``_is_colliding``'s spherical pre-check, ``|p_j - p_i| <= diag + speed_i dt``:
    (episode, i, j) ``[N]`` each, in highway-env's loop order (by episode, then i, then j).

    Only vehicles within the largest reach of each other in x can pass, so each vehicle is compared
    with the next W in x order, W doubled until no window's last vehicle is still within reach.
    """
    e, n = x.shape
    reach_max = diag + float(speed.max().clamp_min(0.0)) * dt
    xs, order = x.sort(dim=1)
    w = min(4, n - 1)
    while w < n - 1 and bool((xs[:, w:] - xs[:, :-w] <= reach_max).any()):
        w = min(2 * w, n - 1)
    if w <= 0:
        empty = torch.zeros(0, dtype=torch.int64)
        return empty, empty, empty

    def ahead(t: Tensor, fill: float) -> Tensor:  # [E, V, W]: t of the next W vehicles in x order
        return torch.cat([t, torch.full((e, w), fill, dtype=t.dtype)], dim=1).unfold(1, w + 1, 1)[..., 1:]

    ys, vs = y.gather(1, order), speed.gather(1, order)
    a, b = order[..., None].expand(-1, -1, w), ahead(order, -1)
    dx, dy = ahead(xs, math.inf) - xs[..., None], ahead(ys, 0.0) - ys[..., None]
    reach = diag + torch.where(a < b, vs[..., None], ahead(vs, 0.0)) * dt  # the lower index's speed
    near = (b >= 0) & (reach >= 0) & (dx * dx + dy * dy <= reach * reach)  # squared: no threaded sqrt
    pe = torch.arange(e)[:, None, None].expand_as(a)[near]
    pi, pj = torch.minimum(a, b)[near], torch.maximum(a, b)[near]
    key = (pe * n + pi) * n + pj
    srt = key.argsort()
    return pe[srt], pi[srt], pj[srt]


def _interval_distance(min_a: Tensor, max_a: Tensor, min_b: Tensor, max_b: Tensor) -> Tensor:
    """``utils.interval_distance``: negative when the intervals overlap."""
    return torch.where(min_a < min_b, min_b - max_a, min_a - max_b)


def step(state: TrafficState, road: HighwayRoad, cfg: TrafficConfig, noise: Noise | None = None,
         controlled: Tensor | None = None, accel: Tensor | None = None) -> TrafficState:
    """``road.act(); road.step(road.dt)`` for every episode. Pure: returns a new ``[E, V]`` state.

    noise: draws the aggressive vehicles' random check times; needed only when
    ``cfg.aggressive.rate > 0``.
    controlled, accel: ``[E, V]`` bool and m/s^2: vehicles driven from outside (an ego). Such a
    vehicle makes no lane decision, keeps its lane (steering to its target lane's centre: 0 on
    the centre) and takes ``accel`` as it is (no IDM, no clip); to the others it is a vehicle
    like any, the follower and the gap of their IDM and MOBIL. highway-env's ``ControlledVehicle``
    under a longitudinal action.
    """
    p, s, dt = cfg.idm, state, road.dt
    e, n = s.x.shape
    k = _Flat(s)
    front, rear = _neighbours(s, road, p)
    active = ~s.crashed
    free = active if controlled is None else active & ~controlled  # vehicles that decide for themselves

    # Lateral decision (change_lane_policy). A vehicle with an announced merge pending decides nothing else.
    changing = free & (s.lane != s.target_lane)
    pending = free & (s.merge_lane >= 0)
    due = free & ~changing & ~pending & (p.lane_change_delay < s.timer)
    check, max_braking, min_gain = due, s.max_braking_imposed, s.min_acc_gain
    agg = cfg.aggressive
    fire = torch.zeros_like(due)
    if agg.rate > 0:
        if noise is None:
            raise ValueError("aggressive merges (rate > 0) need a noise source")
        u = noise.uniform(_STREAM_AGGRESSIVE, (n,)).to(torch.float64)
        fire = free & ~changing & ~pending & s.aggressive & (u < -math.expm1(-agg.rate * dt))
        check = due | fire
        max_braking = torch.where(fire, agg.max_braking_imposed, max_braking)
        min_gain = torch.where(fire, agg.min_acc_gain, min_gain)
    target, merge_lane, merge_timer = s.target_lane, s.merge_lane, s.merge_timer
    if bool(check.any()):
        rows = check.nonzero(as_tuple=True)
        gap_rule = None
        if agg.min_front_gap is not None:
            gap_rule = torch.where(fire[rows], agg.min_front_gap, math.inf).to(s.x.dtype)
        ok = _mobil(s, road, p, k, front, rear, rows, max_braking[rows], min_gain[rows], gap_rule)
        if agg.ahead_of_controlled_only:
            ok = ok & ~(fire[rows][:, None] & ~_follower_controlled(s, road, rear, rows, controlled))
        lane = s.lane[rows]
        new = torch.where(ok[:, 1], lane + 1, torch.where(ok[:, 0], lane - 1, lane))  # right is tried last: wins
        if agg.announce_share > 0:  # an aggressive merge is announced first: pending, the target unchanged
            announce = noise.uniform(_STREAM_ANNOUNCE, (n,)).to(torch.float64)[rows] < agg.announce_share
            announce = announce & fire[rows] & (new != lane)
            merge_lane = merge_lane.index_put(rows, torch.where(announce, new, merge_lane[rows]))
            merge_timer = merge_timer.index_put(rows, torch.where(announce, 0.0, merge_timer[rows]))
            new = torch.where(announce, lane, new)
        target = target.index_put(rows, new)
    commit = pending & (s.merge_timer >= agg.announce_time)
    if bool(commit.any()):  # the announced merges that are due: checked again (aggressive thresholds or commit_gap)
        rows = commit.nonzero(as_tuple=True)

        def each(value: float) -> Tensor:
            return torch.full((len(rows[0]),), value, dtype=s.x.dtype)

        if agg.commit_gap is not None:  # decided: any gap that fits, no braking or gain criterion
            ok = _mobil(s, road, p, k, front, rear, rows, each(math.inf), each(-math.inf), each(agg.commit_gap))
        else:
            ok = _mobil(s, road, p, k, front, rear, rows, each(agg.max_braking_imposed), each(agg.min_acc_gain),
                        None if agg.min_front_gap is None else each(agg.min_front_gap))
        if agg.ahead_of_controlled_only:
            ok = ok & _follower_controlled(s, road, rear, rows, controlled)
        lane, wanted = s.lane[rows], s.merge_lane[rows]
        go = torch.where(wanted > lane, ok[:, 1], ok[:, 0]) & ((wanted - lane).abs() == 1)
        target = target.index_put(rows, torch.where(go, wanted, target[rows]))
        merge_lane = merge_lane.index_put(rows, torch.full_like(wanted, -1))
    merge_timer = torch.where(merge_lane >= 0, merge_timer + dt, torch.zeros_like(merge_timer))
    abort = _aborts(s, k, p, changing, target) if bool(changing.any()) else torch.zeros_like(changing)
    target = torch.where(abort, s.lane, target)
    timer = torch.where(due, torch.zeros_like(s.timer), s.timer)

    # Controls: steering to the target lane (an announced merge: to its edge); IDM in the current lane,
    # and the target lane while changing.
    edge = None
    if bool((merge_lane >= 0).any()):
        side = torch.sign((merge_lane - s.lane).to(s.y.dtype))
        edge = torch.where(merge_lane >= 0, side * agg.announce_offset, torch.zeros_like(s.y))
    steer = _steering(s, p, road, target, edge)
    me, episodes = torch.arange(n).expand(e, n), torch.arange(e)[:, None]
    lanes = torch.stack([s.lane, target], dim=-1)  # [E, V, 2]: the current lane's front, the target lane's
    acc, acc_target = _acceleration(p, road, k, episodes[..., None], me[..., None].expand(e, n, 2),
                                    front.gather(2, lanes), s.delta[..., None]).unbind(-1)
    acc = torch.where(s.lane != target, torch.minimum(acc, acc_target), acc).clamp(-p.acc_max, p.acc_max)
    steer = torch.where(active, steer, torch.zeros_like(steer))
    if controlled is not None:
        if accel is None:
            raise ValueError("controlled vehicles need their accel")
        acc = torch.where(controlled, accel.to(acc.dtype), acc)
    acc = torch.where(active, acc, -1.0 * s.speed)
    acc = torch.where(s.speed > p.max_speed, torch.minimum(acc, 1.0 * (p.max_speed - s.speed)), acc)
    acc = torch.where(s.speed < p.min_speed, torch.maximum(acc, 1.0 * (p.min_speed - s.speed)), acc)

    # Vehicle.step: kinematic bicycle model, then the pending collision impact.
    beta = torch.arctan(1 / 2 * torch.tan(steer))
    x = s.x + s.speed * torch.cos(s.heading + beta) * dt
    y = s.y + s.speed * torch.sin(s.heading + beta) * dt
    x = torch.where(s.has_impact, x + s.impact[..., 0], x)
    y = torch.where(s.has_impact, y + s.impact[..., 1], y)
    crashed = s.crashed | s.has_impact
    heading = s.heading + s.speed * torch.sin(beta) / (p.length / 2) * dt
    speed = s.speed + acc * dt
    lane = closest_lane(x, y, heading, road)
    hit, has_impact, impact = _collisions(x, y, heading, speed, p, dt)
    return TrafficState(x=x, y=y, heading=heading, speed=speed, lane=lane, target_lane=target, timer=timer + dt,
                        crashed=crashed | hit, impact=impact, has_impact=has_impact, target_speed=s.target_speed,
                        politeness=s.politeness, min_acc_gain=s.min_acc_gain,
                        max_braking_imposed=s.max_braking_imposed, delta=s.delta, aggressive=s.aggressive,
                        merge_lane=merge_lane, merge_timer=merge_timer)


def idm_acceleration(state: TrafficState, road: HighwayRoad, cfg: TrafficConfig, vehicle: int = 0) -> Tensor:
    """The IDM acceleration (its own traits, no clip) of ``vehicle`` behind the vehicle ahead in its lane:
    [E] m/s^2. What an ``IDMVehicle`` there would command; the scenario drives its ego with it before
    the start, so that the traffic around the ego starts from a state it could have driven into."""
    e, _ = state.x.shape
    front, _ = _neighbours(state, road, cfg.idm)
    ahead = front[torch.arange(e), vehicle, state.lane[:, vehicle]]  # [E]
    k, episodes = _Flat(state), torch.arange(e)
    me = torch.full((e,), vehicle, dtype=torch.int64)
    return _acceleration(cfg.idm, road, k, episodes, me, ahead, state.delta[:, vehicle])


def sample_futures(state: TrafficState, road: HighwayRoad, cfg: TrafficConfig, k: int, horizon: int,
                   generator: torch.Generator, controlled: Tensor | None = None) -> Tensor:
    """K sampled futures of every vehicle from ``state``: the oracle.

    Runs :func:`step` itself, with the vehicles' hidden traits, on ``K`` copies of the state; the
    aggressive check times are drawn from ``generator``. ``controlled`` ``[E, V]`` bool: vehicles
    driven from outside (the ego), which the oracle does not know the plan of and rolls out at
    constant speed in their lane. Returns ``[E, V, K, T, 2]`` float64 (x, y) m.
    """
    e, v = state.x.shape
    sim = state.repeat(k)
    noise = GeneratorNoise(e * k, generator)
    out = torch.empty(e * k, v, horizon, 2, dtype=state.x.dtype)
    held = None if controlled is None else controlled.repeat_interleave(k, dim=0)
    coast = None if held is None else torch.zeros(e * k, v, dtype=state.x.dtype)
    for t in range(horizon):
        sim = step(sim, road, cfg, noise, held, coast)
        out[:, :, t, 0], out[:, :, t, 1] = sim.x, sim.y
    return out.reshape(e, k, v, horizon, 2).transpose(1, 2)


__all__ = ["HighwayRoad", "IDMParams", "Traits", "TraitRanges", "AggressiveMerge", "SpawnConfig", "TrafficConfig",
           "TrafficState", "closest_lane", "make_state", "spawn", "step", "sample_futures", "idm_acceleration"]
