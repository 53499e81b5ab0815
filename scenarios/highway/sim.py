"""Batched closed-loop simulation of the highway scenario: the ego keeps its lane among highway-env traffic.

``E`` episodes run in lockstep. The road is :class:`~scenarios.highway.traffic.HighwayRoad`'s
straight multi-lane road; the other vehicles follow highway-env's IDM and MOBIL
(:mod:`scenarios.highway.traffic`) with hidden per-vehicle traits, and some of them are
*aggressive*: at random times they merge into a short gap, often just ahead of the ego. The
ego is vehicle 0 of the traffic (first in ``road.vehicles``, as highway-env puts it): the others
follow it and judge their lane changes against it, but it is driven from outside, by the
longitudinal planner, and never leaves its lane.

Frames: the traffic runs in highway-env's world frame (y grows with the lane index, down the
screen); everything capo sees is in the road frame of ``scenarios.base`` (x along the travel,
y to the left): ``y_road = -y_highway``, so lane ``l``'s centre is at ``y = -l * lane_width``.
Positions of vehicles are their centres; the ego's ``x`` is its front bumper.

Episode ends: success (``route_length`` metres driven), collision (the ego's rectangle meets
another vehicle's: highway-env's ``crashed``, rear-end collisions included), timeout (more
than ``max_time`` seconds). A finished ego leaves the road (the others no longer see it), so
that the traffic the last predictions were about runs on undisturbed.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import ClassVar, Sequence

import torch
from torch import Tensor

from ..base import COLLISION, RUNNING, SUCCESS, TIMEOUT, Observation, RoadLayout, check_split
from ..noise import CounterNoise
from .traffic import (
    AggressiveMerge,
    HighwayRoad,
    TrafficConfig,
    TrafficState,
    TraitRanges,
    idm_acceleration,
    sample_futures,
    spawn,
    step,
)

PARKED_X = -1.0e4  # [m] where a vehicle off the road waits (beyond every lane: nobody's neighbour)

# Training traffic: traits spread around highway-env's defaults; a few aggressive mergers.
TRAIN_TRAITS = TraitRanges(target_speed=(20.0, 30.0), politeness=(0.0, 0.5), min_acc_gain=(0.1, 0.3),
                           max_braking_imposed=(1.5, 3.0), delta=(4.0, 4.0), aggressive_share=0.15)


def default_traffic() -> TrafficConfig:
    return TrafficConfig(n_vehicles=30, traits=TRAIN_TRAITS, aggressive=AggressiveMerge(rate=0.3))


@dataclass(frozen=True)
class HighwayConfig:
    """Everything that defines the highway scenario. ``split`` only labels the configuration."""

    scenario: ClassVar[str] = "highway"
    scenario_version: ClassVar[int] = 1

    road_geometry: HighwayRoad = field(default_factory=HighwayRoad)
    traffic: TrafficConfig = field(default_factory=default_traffic)
    split: str = "train"
    ego_lane: int = 1  # [-] highway-env lane index of the ego (0 = leftmost); a middle lane: cut-ins from both sides
    ego_start_x: float = 150.0  # [m] the ego's centre at the start, among the spawned traffic
    ego_start_speed: float = 22.0  # [m/s]
    ego_length: float = 5.0  # [m] highway-env's Vehicle.LENGTH
    ego_width: float = 2.0  # [m]
    start_clearance: tuple[float, float] = (25.0, 20.0)  # [m] behind / ahead of the ego's centre, its lane left free
    route_length: float = 500.0  # [m] driven to succeed
    past_steps: int = 10  # [steps] history given to predictors (1 s), last = current
    future_steps: int = 30  # [steps] prediction horizon (3 s)
    warmup_steps: int = 20  # [steps] the traffic drives this long (the ego by highway-env's IDM) before the start
    max_time: float = 60.0  # [s] timeout
    observe_behind: float = 20.0  # [m] vehicles whose centre is this far behind the ego's front are observed
    observe_ahead: float = 100.0  # [m] ... and this far ahead
    speed_limit: float = 30.0  # [m/s] the ego's legal limit (= the lanes' limit)
    accel_min: float = -9.0  # [m/s^2] the ego's physical braking limit
    accel_max: float = 4.0  # [m/s^2]
    test_aggressive_multiplier: float = 2.0  # [-] share of aggressive vehicles at test time relative to train

    def __post_init__(self) -> None:
        if not 0 <= self.ego_lane < self.road_geometry.n_lanes:
            raise ValueError(f"HighwayConfig.ego_lane must be a lane index in [0, {self.road_geometry.n_lanes}), "
                             f"got {self.ego_lane}")
        if self.warmup_steps < self.past_steps:
            raise ValueError(f"HighwayConfig.warmup_steps ({self.warmup_steps}) must be >= past_steps "
                             f"({self.past_steps}): the history is the warm-up's")

    @property
    def max_steps(self) -> int:
        return int(round(self.max_time / self.dt))

    # -- scenarios.base.ScenarioConfig -------------------------------------------------
    @property
    def dt(self) -> float:
        return self.road_geometry.dt  # [s]

    @property
    def lane_center(self) -> float:
        return -self.ego_lane * self.road_geometry.lane_width  # [m], road frame

    def simulation(self, seeds: Sequence[int]) -> "HighwaySim":
        return HighwaySim(self, seeds)

    def road(self) -> dict[str, float]:
        """The planners' view: the ego's lane, 5 m x 2 m vehicles (boxes without a disc around them)."""
        idm = self.traffic.idm
        return {"lane_center": self.lane_center, "ego_length": self.ego_length, "ego_width": self.ego_width,
                "agent_radius": 0.0, "speed_limit": self.speed_limit, "dt": self.dt,
                "agent_length": idm.length, "agent_width": idm.width}

    def road_layout(self) -> RoadLayout:
        """The learned predictors' view: the road's two edges (no landmarks)."""
        g = self.road_geometry
        return RoadLayout(y_curb_right=-(g.n_lanes - 0.5) * g.lane_width, y_curb_left=0.5 * g.lane_width)

    def oracle_sample(self, state: TrafficState, mask: Tensor, k: int, generator: torch.Generator) -> Tensor:
        """``K`` futures of the observed vehicles from the traffic model with their hidden traits: [B, N, K, T, 2].

        ``state`` holds the ego as vehicle 0, which the oracle rolls out at constant speed in its
        lane (it does not know the plan); the unobserved vehicles stand still.
        """
        b, n = mask.shape
        controlled = torch.zeros(b, n + 1, dtype=torch.bool)
        controlled[:, 0] = True
        futures = sample_futures(state, self.road_geometry, self.traffic, k, self.future_steps, generator,
                                 controlled=controlled)[:, 1:]  # [B, N, K, T, 2], highway frame
        futures = to_road(futures).to(torch.float32)
        now = to_road(state.position[:, 1:]).to(torch.float32)[:, :, None, None, :].expand_as(futures)
        return torch.where(mask[:, :, None, None, None], futures, now)


def parked_x(x: Tensor, first: int = 0) -> Tensor:
    """[E, V] x of each slot's parking place, 10 m apart (parked vehicles must not overlap: they would
    collide forever); ``first``: the traffic index of column 0."""
    return PARKED_X - 10.0 * (first + torch.arange(x.shape[1], dtype=x.dtype)).expand_as(x)


def to_road(xy: Tensor) -> Tensor:
    """highway-env's world frame -> the road frame (y to the left of travel): [..., 2] -> [..., 2]."""
    return xy * torch.tensor([1.0, -1.0], dtype=xy.dtype)


# Version 2's traffic (results/highway/calibration.md, "Slow mergers into a fast lane", world F): the
# ego's lane is the fast one (targets +4 m/s), the others 6-10 m/s slower; half the vehicles at test
# time (a quarter at training time) are aggressive and, three times a second, check for a gap of 8 m
# just ahead of the ego, announce the merge for 2.5 s by edging 1 m towards it, then commit into
# any 0.5 m gap that is left. Every other lane change is MOBIL's.
V2_TRAITS = replace(TRAIN_TRAITS, target_speed=(18.0, 28.0), aggressive_share=0.25,
                    lane_speed_offset=(-6.0, 4.0, -6.0, -10.0))
V2_MERGES = AggressiveMerge(rate=3.0, min_acc_gain=-1e9, min_front_gap=8.0, commit_gap=0.5,
                            ahead_of_controlled_only=True, announce_share=1.0, announce_time=2.5,
                            announce_offset=1.0)


def v2_traffic() -> TrafficConfig:
    return TrafficConfig(n_vehicles=40, traits=V2_TRAITS, aggressive=V2_MERGES)


@dataclass(frozen=True)
class HighwayV2Config(HighwayConfig):
    """Version 2: slow mergers into a fast lane. The ego's lane carries the fast traffic and the
    lanes beside it traffic 10 m/s slower; aggressive vehicles there announce a cut-in just ahead
    of the ego (2.5 s edging 1 m towards its lane) and then commit into whatever gap is left, so a
    cut-in is dangerous at any ego speed above ~15 m/s and foreseeable from the observed past
    (the offset) and from the hidden intent (the oracle's). Everything else is version 1's."""

    scenario_version: ClassVar[int] = 2
    traffic: TrafficConfig = field(default_factory=v2_traffic)


VERSIONS: dict[int, type[HighwayConfig]] = {1: HighwayConfig, 2: HighwayV2Config}
DEFAULT_VERSION = 2  # what a bare "highway" gives; "highway@1" is the first, benign world


def highway_config(split: str = "train", version: int = DEFAULT_VERSION, **overrides: object) -> HighwayConfig:
    """The train or test configuration of scenario ``version``; the test one has more aggressive vehicles."""
    check_split(split)
    if version not in VERSIONS:
        raise ValueError(f"highway has versions {', '.join(map(str, VERSIONS))}, got {version!r}")
    base = VERSIONS[version]()
    cfg = replace(base, **overrides) if overrides else base
    if split == "test":
        traits = cfg.traffic.traits
        share = min(1.0, traits.aggressive_share * cfg.test_aggressive_multiplier)
        traffic = replace(cfg.traffic, traits=replace(traits, aggressive_share=share))
        cfg = replace(cfg, traffic=traffic, split="test")
    return cfg


class HighwaySim:
    """Lockstep simulation of ``len(seeds)`` highway episodes."""

    def __init__(self, cfg: HighwayConfig, seeds: Sequence[int]) -> None:
        self.cfg = cfg
        self.n = len(seeds)
        g = cfg.road_geometry
        self.noise = CounterNoise(torch.as_tensor(list(seeds), dtype=torch.int64), step=-cfg.warmup_steps - 1)
        traffic = spawn(g, cfg.traffic, self.noise)
        self.traffic = self._with_ego(traffic)
        e = self.n
        self.controlled = torch.zeros(e, self.traffic.x.shape[1], dtype=torch.bool)
        self.controlled[:, 0] = True
        self.positions: list[Tensor] = []  # [E, V, 2] road frame per step (V = the other vehicles)
        ego_front: list[Tensor] = []
        accel = torch.zeros(e, self.traffic.x.shape[1], dtype=torch.float64)
        for w in range(cfg.warmup_steps):
            # before the start the ego drives as highway-env's IDM would behind its lead (its target: its start
            # speed), so that no episode starts with a vehicle cut in just ahead at a speed it cannot shed
            accel[:, 0] = idm_acceleration(self.traffic, g, cfg.traffic).clamp(cfg.accel_min, cfg.accel_max)
            self.noise.step = -cfg.warmup_steps + w
            self.traffic = step(self.traffic, g, cfg.traffic, self.noise, self.controlled, accel)
            self.positions.append(to_road(self.traffic.position[:, 1:]).to(torch.float32))
            ego_front.append((self.traffic.x[:, 0] + 0.5 * cfg.ego_length).to(torch.float32))
        self.t = 0
        self.x = ego_front[-1].clone()
        self.start_x = self.x.clone()
        self.v = self.traffic.speed[:, 0].to(torch.float32)
        self.a = torch.zeros(e)
        self.ego_history = ego_front[-cfg.past_steps:]
        self.outcome = torch.full((e,), RUNNING, dtype=torch.int64)
        self.steps_taken = torch.zeros(e, dtype=torch.int64)
        # a vehicle that hit the ego during the warm-up is an episode that never started cleanly: count it
        self._fail_crashed_at_start()

    def _with_ego(self, traffic: TrafficState) -> TrafficState:
        """The spawned traffic with the ego prepended as vehicle 0 and its lane cleared around it."""
        c, g = self.cfg, self.cfg.road_geometry
        e = traffic.x.shape[0]
        lane_y = c.ego_lane * g.lane_width
        behind, ahead = c.start_clearance
        blocking = ((traffic.y - lane_y).abs() < g.lane_width) & (traffic.x > c.ego_start_x - behind) & \
                   (traffic.x < c.ego_start_x + ahead)
        parked = traffic.clone()
        parked.x = torch.where(blocking, parked_x(parked.x, first=1), parked.x)  # index 0 is the ego's
        parked.speed = torch.where(blocking, torch.zeros_like(parked.speed), parked.speed)
        parked.crashed = parked.crashed | blocking  # a crashed vehicle stands still: it waits off the road
        ego = {name: t[:, :1].clone() for name, t in parked.__dict__.items()}
        ego["x"] = torch.full((e, 1), c.ego_start_x, dtype=torch.float64)
        ego["y"] = torch.full((e, 1), lane_y, dtype=torch.float64)
        ego["heading"] = torch.zeros(e, 1, dtype=torch.float64)
        ego["speed"] = torch.full((e, 1), c.ego_start_speed, dtype=torch.float64)
        ego["target_speed"] = torch.full((e, 1), c.ego_start_speed, dtype=torch.float64)  # its warm-up IDM's
        ego["delta"] = torch.full((e, 1), 4.0, dtype=torch.float64)
        ego["lane"] = ego["target_lane"] = torch.full((e, 1), c.ego_lane, dtype=torch.int64)
        ego["timer"] = torch.zeros(e, 1, dtype=torch.float64)
        ego["crashed"] = ego["has_impact"] = ego["aggressive"] = torch.zeros(e, 1, dtype=torch.bool)
        ego["impact"] = torch.zeros(e, 1, 2, dtype=torch.float64)
        return TrafficState(**{name: torch.cat([ego[name], t], dim=1) for name, t in parked.__dict__.items()})

    def _fail_crashed_at_start(self) -> None:
        crashed = self.traffic.crashed[:, 0]
        self.outcome = torch.where(crashed, COLLISION, self.outcome)
        self._park(crashed)

    def _park(self, rows: Tensor) -> None:
        """Take the egos of ``rows`` [E] bool off the road (they no longer take part in the traffic)."""
        if not bool(rows.any()):
            return
        s = self.traffic
        col = torch.zeros_like(s.crashed)
        col[:, 0] = rows
        s.x = torch.where(col, parked_x(s.x), s.x)
        s.speed = torch.where(col, torch.zeros_like(s.speed), s.speed)
        s.crashed = s.crashed | col
        s.has_impact = s.has_impact & ~col

    @property
    def active(self) -> Tensor:
        return self.outcome == RUNNING

    def observe(self) -> Observation:
        p = self.cfg.past_steps
        hist = torch.stack(self.positions[-p:], dim=2)  # [E, M, P, 2]
        ego_x = torch.stack(self.ego_history[-p:], dim=1)  # [E, P]
        ego_past = torch.stack([ego_x, torch.full_like(ego_x, self.cfg.lane_center)], dim=-1)
        rel = hist[:, :, -1, 0] - self.x[:, None]
        on_road = self.traffic.x[:, 1:] > PARKED_X / 2
        mask = (rel >= -self.cfg.observe_behind) & (rel <= self.cfg.observe_ahead) & on_road
        ego = torch.stack([self.x, self.v, self.a], dim=-1)
        return Observation(ego=ego, ego_past=ego_past, agents_past=hist, mask=mask, state=self.traffic,
                           active=self.active)

    def _advance(self, accel: Tensor) -> None:
        """One step of the traffic with the egos' accelerations ``accel`` [E] (m/s^2, float64)."""
        self.noise.step = self.t
        acc = torch.zeros_like(self.traffic.x)
        acc[:, 0] = accel
        self.traffic = step(self.traffic, self.cfg.road_geometry, self.cfg.traffic, self.noise, self.controlled, acc)
        self.positions.append(to_road(self.traffic.position[:, 1:]).to(torch.float32))
        self.t += 1

    def step_world(self) -> None:
        """Advance the traffic only (the egos are off the road by then, or stand still)."""
        self._advance(torch.zeros(self.n, dtype=torch.float64))

    def step(self, accel: Tensor) -> None:
        """Apply ``accel [E]`` (m/s^2) to the running egos and advance the world by one step."""
        dt = self.cfg.dt
        run = self.active
        a = accel.detach().to(torch.float64).clamp(self.cfg.accel_min, self.cfg.accel_max)
        v = self.traffic.speed[:, 0]
        v_new = (v + a * dt).clamp(0.0, self.cfg.speed_limit)
        a_eff = torch.where(run, (v_new - v) / dt, torch.zeros_like(v))
        self._advance(a_eff)
        s = self.traffic
        front = (s.x[:, 0] + 0.5 * self.cfg.ego_length).to(torch.float32)
        self.x = torch.where(run, front, self.x)
        self.v = torch.where(run, s.speed[:, 0].to(torch.float32), self.v)
        self.a = torch.where(run, a_eff.to(torch.float32), self.a)
        self.ego_history.append(self.x)
        self.steps_taken += run.long()
        collided = run & s.crashed[:, 0]
        succeeded = run & ~collided & (self.x - self.start_x >= self.cfg.route_length)
        timed_out = run & ~collided & ~succeeded & (self.steps_taken >= self.cfg.max_steps)
        self.outcome = torch.where(collided, COLLISION, self.outcome)
        self.outcome = torch.where(succeeded, SUCCESS, self.outcome)
        self.outcome = torch.where(timed_out, TIMEOUT, self.outcome)
        self._park(run & ~self.active)

    def realised_futures(self, t: int) -> Tensor:
        """Vehicle positions after step ``t`` for ``future_steps`` steps: [E, M, T, 2]."""
        start = self.cfg.warmup_steps + t
        return torch.stack(self.positions[start:start + self.cfg.future_steps], dim=2)


__all__ = ["HighwayConfig", "HighwayV2Config", "HighwaySim", "highway_config", "to_road", "TRAIN_TRAITS", "V2_TRAITS",
           "V2_MERGES", "VERSIONS", "DEFAULT_VERSION", "PARKED_X"]
