"""The pedestrian model of Section V-A, vectorised over episodes x pedestrians.

Each pedestrian walks its sidewalk towards a long-range goal drawn uniformly on that
sidewalk (redrawn when reached). At every step it heads for a short-range goal 4 m
along the path with a lateral offset that follows

    beta_{t+1} = (1 - eps) * beta_t + N(0, sigma^2),

avoids other pedestrians, sometimes pauses outside a shop, and sometimes decides to
cross the road: the hazard of that decision rises when its velocity points to the
road and rises greatly near the curb. Crossing is at 2 m/s, perpendicular to the road.
Pedestrian *types* carry their own noise ``sigma``, commitment ``eps``, stopping
chance and crossing propensity.

The same :func:`step` is used by the simulation and by :func:`sample_futures` (the
oracle); only the noise source differs.

Version 2 (:class:`IntentPedestrianConfig`, scenario version 2) announces most crossings: see
:class:`CrossingIntent`. Version 1's arithmetic is untouched by it (the version-2 step runs after
version 1's and only where the config asks for it).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from ..noise import GeneratorNoise, Noise, box_muller
from .geometry import RoadGeometry

WALK, PAUSE, CROSS = 0, 1, 2
APPROACH, WAIT, LOITER = 3, 4, 5  # version 2: to the kerb; at the kerb, then crossing; at the kerb, then on


@dataclass(frozen=True)
class PedestrianType:
    """One kind of pedestrian."""

    sigma: float  # [m] std of the lateral-offset noise per step
    commitment: float  # [-] eps in [0, 1): pull of the lateral offset back to the path
    stop_chance: float  # [-] probability of pausing when passing a shop door
    cross_propensity: float  # [-] multiplier on the crossing hazard
    share: float  # [-] relative frequency in the population


# Crossing is concentrated in a minority of erratic pedestrians, whose type is hidden but
# shows in their motion (larger lateral noise, weaker commitment): a rare, partly
# predictable event, the regime the paper argues likelihood training handles badly.
DEFAULT_TYPES = (
    PedestrianType(sigma=0.10, commitment=0.20, stop_chance=0.10, cross_propensity=0.05, share=0.45),  # purposeful
    PedestrianType(sigma=0.20, commitment=0.10, stop_chance=0.35, cross_propensity=0.2, share=0.45),  # stroller
    PedestrianType(sigma=0.40, commitment=0.04, stop_chance=0.15, cross_propensity=6.0, share=0.10),  # erratic
)


@dataclass(frozen=True)
class PedestrianConfig:
    """Behaviour parameters. ``cross_rate`` is the one the test configuration raises.

    Fixed by the calibration in results/calibration.md (as are DEFAULT_TYPES) and pinned by
    tests/scenarios/test_calibration_pin.py.
    """

    n_pedestrians: int = 40
    speed_mean: float = 2.0  # [m/s] preferred walking speed
    speed_std: float = 0.2  # [m/s]
    lookahead: float = 4.0  # [m] distance of the short-range goal along the path
    max_offset: float = 2.0  # [m] |beta| cap
    goal_radius: float = 1.0  # [m] long-range goal counts as reached within this
    avoid_radius: float = 1.0  # [m] other pedestrians closer than this repel
    avoid_gain: float = 1.5  # [m/s] repulsion speed at contact
    shop_radius: float = 1.0  # [m] |x - door| under which a pedestrian is "outside a shop"
    pause_min: float = 2.0  # [s]
    pause_max: float = 6.0  # [s]
    pause_cooldown: float = 4.0  # [s] no new pause this long after one ends
    cross_rate: float = 0.003  # [1/s] base crossing hazard on the sidewalk
    cross_heading_gain: float = 4.0  # [-] hazard x (1 + gain * cos(angle to road)+)
    cross_curb_gain: float = 3.0  # [-] hazard x (1 + gain * exp(-curb distance / scale))
    curb_scale: float = 0.5  # [m]
    cross_speed: float = 2.0  # [m/s]
    types: tuple[PedestrianType, ...] = DEFAULT_TYPES


@dataclass(frozen=True)
class CrossingIntent:
    """Version 2's announced crossings: what a pedestrian who decides to cross does first.

    A crossing decision (the version-1 hazard, without its curb term) is *announced* with
    probability ``announce_share``: the pedestrian leaves its path and walks straight to the kerb,
    ``approach_ahead`` metres further along its way, and stands there. On arrival its intent is
    drawn: it waits ``wait_min``-``wait_max`` seconds and crosses (mode WAIT), or, with probability
    ``balk_chance``, waits as long and walks on along its sidewalk (mode LOITER). The rest of the
    decisions are *sudden*: the crossing starts where the pedestrian stands, as in version 1. The
    intent and the time left are hidden state: the oracle knows them, a learned model sees a
    pedestrian who turned to the kerb and stands there, constant velocity sees one standing still.
    """

    announce_share: float = 0.9  # [-] share of crossing decisions that are announced
    approach_ahead: float = 2.0  # [m] along the pedestrian's way, of the kerb point it walks to
    wait_min: float = 1.0  # [s] time at the kerb before it crosses (or walks on)
    wait_max: float = 3.0  # [s]
    balk_chance: float = 0.2  # [-] an announced crosser that walks on instead


@dataclass(frozen=True)
class IntentPedestrianConfig(PedestrianConfig):
    """Version 2's behaviour: version 1's, with announced crossings (:class:`CrossingIntent`) and no
    curb term in the crossing hazard (the kerb is where announced crossers wait, not where sudden
    ones start; sudden crossings start anywhere on the sidewalk, most of them metres from the road)."""

    cross_rate: float = 0.0045  # [1/s] 1.5x version 1's: the test split's CV-oracle gap (results/calibration.md)
    cross_curb_gain: float = 0.0  # [-]
    intent: CrossingIntent = CrossingIntent()


@dataclass
class PedestrianState:
    """State of ``E`` episodes x ``M`` pedestrians. All tensors lead with ``[E, M]``."""

    pos: Tensor  # [E, M, 2] m
    vel: Tensor  # [E, M, 2] m/s
    goal: Tensor  # [E, M, 2] long-range goal, m
    beta: Tensor  # [E, M] lateral offset of the short-range goal, m
    speed: Tensor  # [E, M] preferred speed, m/s
    kind: Tensor  # [E, M] int64 index into the type table
    traits: Tensor  # [E, M, 4] the type's sigma, commitment, stop chance, crossing propensity
    side: Tensor  # [E, M] int64 sidewalk: 0 right, 1 left (target side while crossing)
    mode: Tensor  # [E, M] int64 WALK / PAUSE / CROSS (version 2 also APPROACH / WAIT / LOITER)
    timer: Tensor  # [E, M] s: pause or kerb-wait time left (>0) or cooldown left (<0)

    def repeat(self, k: int) -> "PedestrianState":
        """[E, M] -> [E*K, M], each episode repeated K times consecutively."""
        return PedestrianState(**{n: t.repeat_interleave(k, dim=0) for n, t in self.__dict__.items()})

    def select(self, idx: Tensor | slice) -> "PedestrianState":
        """Sub-batch along the episode axis."""
        return PedestrianState(**{n: t[idx] for n, t in self.__dict__.items()})

    def clone(self) -> "PedestrianState":
        return PedestrianState(**{n: t.clone() for n, t in self.__dict__.items()})


def _type_table(cfg: PedestrianConfig) -> Tensor:
    """[n_types, 4]: sigma, commitment, per-door stop chance, crossing propensity."""
    return torch.tensor([[t.sigma, t.commitment, t.stop_chance, t.cross_propensity] for t in cfg.types])


def _sample_goals(geo: RoadGeometry, side: Tensor, u_x: Tensor, u_y: Tensor) -> Tensor:
    lo, hi = geo.sidewalk_bounds(side)
    x = geo.x_min + u_x * (geo.x_max - geo.x_min)
    return torch.stack([x, lo + u_y * (hi - lo)], dim=-1)


def spawn(geo: RoadGeometry, cfg: PedestrianConfig, noise: Noise) -> PedestrianState:
    """Pedestrians at uniform random sidewalk positions. Returns ``[E, M]`` state."""
    m = cfg.n_pedestrians
    u = noise.uniform(0, (m, 7))
    side = (u[..., 0] < 0.5).long()
    pos = _sample_goals(geo, side, u[..., 1], u[..., 2])
    goal = _sample_goals(geo, side, u[..., 3], u[..., 4])
    shares = torch.tensor([t.share for t in cfg.types])
    kind = torch.bucketize(u[..., 5].contiguous(), torch.cumsum(shares / shares.sum(), 0)[:-1])
    speed = (cfg.speed_mean + cfg.speed_std * box_muller(u[..., 6], noise.uniform(1, (m,)))).clamp(1.2, 2.8)
    zeros = torch.zeros_like(speed)
    return PedestrianState(pos=pos, vel=torch.zeros_like(pos), goal=goal, beta=zeros, speed=speed,
                           kind=kind, traits=_type_table(cfg)[kind], side=side, mode=torch.zeros_like(side),
                           timer=zeros.clone())


def _length(v: Tensor) -> Tensor:
    """Euclidean length over the last axis of size 2 (hypot beats ``norm`` on these small shapes)."""
    return torch.hypot(v[..., 0], v[..., 1])


def _unit(v: Tensor, eps: float = 1e-6) -> Tensor:
    return v / _length(v).clamp_min(eps)[..., None]


def _avoidance(pos: Tensor, radius: float, window: int = 3) -> Tensor:
    """Sum of linear repulsions from neighbours closer than ``radius``; [E, M, 2], unitless.

    Neighbours are looked for among the ``window`` nearest pedestrians on each side in
    x order, which finds every neighbour unless more than ``window`` pedestrians share
    one metre of road, and costs O(M * window) instead of O(M^2).
    """
    e, m = pos.shape[:2]
    w = min(window, m - 1)
    if w <= 0:
        return torch.zeros_like(pos)
    order = pos[..., 0].argsort(dim=1)  # [E, M]
    sorted_pos = pos.gather(1, order[..., None].expand(-1, -1, 2))
    far = torch.full((e, w, 2), 1.0e6)  # sentinels beyond any radius
    padded = torch.cat([far, sorted_pos, far], dim=1)  # [E, M + 2w, 2]
    windows = padded.unfold(1, 2 * w + 1, 1)  # [E, M, 2, 2w + 1], a view
    diff = sorted_pos[..., None] - windows  # the centre column is the pedestrian itself: zero
    dist = torch.hypot(diff[:, :, 0:1], diff[:, :, 1:2])  # [E, M, 1, 2w + 1]
    strength = ((radius - dist) / (radius * dist.clamp_min(1e-6))).clamp_min(0.0) * (dist > 1e-6)
    push_sorted = (strength * diff).sum(dim=-1)
    return torch.empty_like(pos).scatter_(1, order[..., None].expand(-1, -1, 2), push_sorted)


def step(state: PedestrianState, geo: RoadGeometry, cfg: PedestrianConfig, noise: Noise,
         obstacles: Tensor | None = None) -> PedestrianState:
    """Advance every pedestrian by ``geo.dt``. Pure: returns a new state.

    obstacles: optional ``[E, 4]`` rectangles (x_lo, x_hi, y_lo, y_hi) in metres that a
    pedestrian will not step into, or ``[E, 5]`` with the x of the rectangle's front face
    (the ego's front bumper) as fifth column. A blocked pedestrian waits, except one at or
    beyond that front face: it walks round the front of the car (along +x at its crossing
    speed) until its path is clear. The simulation passes the ego's footprint so that
    pedestrians do not walk into the side of the car; pedestrians still never anticipate
    the car's *motion* (the paper's assumption), so the oracle passes none. (Waiting in
    front of the bumper deadlocked: the ego waits for the crossing the oracle predicts
    there, the pedestrian waits for the ego.)
    """
    dt = geo.dt
    m = state.pos.shape[1]
    sigma, commit, stop_chance, propensity = state.traits.unbind(-1)
    u = noise.uniform(2, (m, 7))  # one draw per step: hashing dominates the cost of counter noise
    z = box_muller(u[..., 5], u[..., 6])
    walking, paused, crossing = state.mode == WALK, state.mode == PAUSE, state.mode == CROSS

    # Walking: short-range goal 4 m along the path to the long-range goal, offset by beta.
    to_goal = state.goal - state.pos
    heading = _unit(to_goal)
    normal = torch.stack([-heading[..., 1], heading[..., 0]], dim=-1)
    beta = ((1.0 - commit) * state.beta + sigma * z).clamp(-cfg.max_offset, cfg.max_offset)
    ahead = _length(to_goal).clamp(max=cfg.lookahead)
    short_goal = state.pos + ahead[..., None] * heading + beta[..., None] * normal
    v_walk = state.speed[..., None] * _unit(short_goal - state.pos)
    v_walk = v_walk + cfg.avoid_gain * _avoidance(state.pos, cfg.avoid_radius)
    lo, hi = geo.sidewalk_bounds(state.side)

    # Crossing decision: hazard rises with heading to the road and, greatly, near the curb.
    to_road = torch.where(state.side == 0, 1.0, -1.0)  # +y from the right sidewalk, -y from the left
    cos_road = (v_walk[..., 1] * to_road / _length(v_walk).clamp_min(1e-6)).clamp_min(0.0)
    curb_y = torch.where(state.side == 0, geo.y_curb_right, geo.y_curb_left)
    curb_dist = (state.pos[..., 1] - curb_y).abs()
    hazard = (cfg.cross_rate * propensity * (1.0 + cfg.cross_heading_gain * cos_road)
              * (1.0 + cfg.cross_curb_gain * torch.exp(-curb_dist / cfg.curb_scale)))
    start_cross = walking & (u[..., 0] < -torch.expm1(-hazard * dt))

    # Pause outside a shop: the per-door chance spread over the steps spent passing the door.
    # Doors are evenly spaced: the distance to the nearest one is a folded remainder.
    phase = torch.remainder(state.pos[..., 0] - (geo.x_min + geo.shop_offset), geo.shop_spacing)
    near_door = torch.minimum(phase, geo.shop_spacing - phase) < cfg.shop_radius
    steps_at_door = 2.0 * cfg.shop_radius / (state.speed * dt)
    p_stop = 1.0 - (1.0 - stop_chance) ** (1.0 / steps_at_door)
    start_pause = walking & ~start_cross & near_door & (state.timer >= 0.0) & (u[..., 1] < p_stop)
    pause_len = cfg.pause_min + u[..., 2] * (cfg.pause_max - cfg.pause_min)

    # Velocities per mode.
    # While crossing, ``side`` already names the target sidewalk.
    cross_dir = torch.where(crossing, torch.where(state.side == 1, 1.0, -1.0), to_road)
    v_cross = torch.stack([torch.zeros_like(cross_dir), cross_dir * cfg.cross_speed], dim=-1)
    keep_walking = walking & ~start_cross & ~start_pause
    now_crossing = crossing | start_cross
    vel = torch.where(keep_walking[..., None], v_walk, torch.zeros_like(v_walk))
    vel = torch.where(now_crossing[..., None], v_cross, vel)
    pos = state.pos + vel * dt
    if obstacles is not None:
        o = obstacles[:, None, :]
        inside = ((pos[..., 0] > o[..., 0]) & (pos[..., 0] < o[..., 1])
                  & (pos[..., 1] > o[..., 2]) & (pos[..., 1] < o[..., 3]))
        blocked_vel = torch.zeros_like(vel)
        blocked_pos = state.pos
        if obstacles.shape[-1] > 4:
            in_front = inside & (state.pos[..., 0] >= o[..., 4])
            step_round = torch.stack([torch.full_like(pos[..., 0], cfg.cross_speed), torch.zeros_like(pos[..., 0])], -1)
            blocked_vel = torch.where(in_front[..., None], step_round, blocked_vel)
            blocked_pos = torch.where(in_front[..., None], state.pos + step_round * dt, blocked_pos)
        vel = torch.where(inside[..., None], blocked_vel, vel)
        pos = torch.where(inside[..., None], blocked_pos, pos)
    y_clamped = torch.minimum(torch.maximum(pos[..., 1], lo), hi)
    pos = torch.stack([pos[..., 0], torch.where(keep_walking, y_clamped, pos[..., 1])], dim=-1)

    # Mode transitions.
    timer = torch.where(start_pause, pause_len, state.timer)
    timer = torch.where(paused, timer - dt, timer)
    end_pause = paused & (timer <= 0.0)
    timer = torch.where(end_pause, torch.full_like(timer, -cfg.pause_cooldown), timer)
    timer = torch.where(keep_walking & (timer < 0.0), (timer + dt).clamp(max=0.0), timer)
    side = torch.where(start_cross, 1 - state.side, state.side)
    # A crosser arrives once it is fully on the far sidewalk.
    far_lo, far_hi = geo.sidewalk_bounds(side)
    arrived = now_crossing & (pos[..., 1] >= far_lo) & (pos[..., 1] <= far_hi)
    mode = torch.where(start_pause, PAUSE, state.mode)
    mode = torch.where(end_pause, WALK, mode)
    mode = torch.where(start_cross, CROSS, mode)
    mode = torch.where(arrived, WALK, mode)

    # Long-range goal: redrawn when reached, and on arrival across the road.
    reached = keep_walking & (_length(state.goal - pos) < cfg.goal_radius)
    new_goal = _sample_goals(geo, side, u[..., 3], u[..., 4])
    redraw = reached | arrived
    goal = torch.where(redraw[..., None], new_goal, state.goal)
    beta = torch.where(keep_walking, beta, torch.where(arrived, torch.zeros_like(beta), state.beta))
    new = PedestrianState(pos=pos, vel=vel, goal=goal, beta=beta, speed=state.speed, kind=state.kind,
                          traits=state.traits, side=side, mode=mode, timer=timer)
    if isinstance(cfg, IntentPedestrianConfig):
        new = _announced_crossings(state, new, start_cross, geo, cfg, noise, u)
    return new


def _announced_crossings(state: PedestrianState, new: PedestrianState, start_cross: Tensor, geo: RoadGeometry,
                         cfg: IntentPedestrianConfig, noise: Noise, u: Tensor) -> PedestrianState:
    """Version 2 on top of version 1's step ``state -> new``: announce part of the crossing decisions
    ``start_cross [E, M]`` and move the pedestrians in APPROACH / WAIT / LOITER (version 1 leaves them still).

    ``u [E, M, 7]``: version 1's uniforms of this step (its goal draws are reused for a loiterer's new
    goal: version 1 does not use them for a pedestrian that is not walking).
    """
    intent, dt = cfg.intent, geo.dt
    v = noise.uniform(3, (state.pos.shape[1], 3))  # announce?, balk?, wait length
    approaching, at_kerb = state.mode == APPROACH, (state.mode == WAIT) | (state.mode == LOITER)
    announce = start_cross & (v[..., 0] < intent.announce_share)

    # An announced decision: back to the state before the step, heading for a kerb point ahead.
    along = torch.sign(state.goal[..., 0] - state.pos[..., 0])
    lo, hi = geo.sidewalk_bounds(state.side)
    kerb_y = torch.where(state.side == 0, hi, lo)
    kerb = torch.stack([state.pos[..., 0] + along * intent.approach_ahead, kerb_y], dim=-1)
    goal = torch.where(announce[..., None], kerb, new.goal)
    side = torch.where(announce, state.side, new.side)

    # Walking to the kerb point (a fresh announcer makes its first step now), straight, at its own speed.
    heading = approaching | announce
    to_kerb = goal - state.pos
    dist = _length(to_kerb)
    reach = state.speed * dt
    step_len = torch.minimum(dist, reach)
    arrive = heading & (dist <= reach)
    walk_vel = _unit(to_kerb) * (step_len / dt)[..., None]

    # At the kerb: the time left counts down; then a WAIT crosses, a LOITER walks on.
    timer = torch.where(at_kerb, state.timer - dt, new.timer)
    done = at_kerb & (timer <= 0.0)
    crosses = done & (state.mode == WAIT)
    walks_on = done & (state.mode == LOITER)
    to_road = torch.where(state.side == 0, 1.0, -1.0)
    cross_vel = torch.stack([torch.zeros_like(to_road), to_road * cfg.cross_speed], dim=-1)

    vel = torch.where(heading[..., None], walk_vel, new.vel)
    vel = torch.where((at_kerb & ~crosses)[..., None], torch.zeros_like(vel), vel)
    vel = torch.where(crosses[..., None], cross_vel, vel)
    moved = heading | at_kerb
    pos = torch.where(moved[..., None], state.pos + vel * dt, new.pos)

    wait_len = intent.wait_min + v[..., 2] * (intent.wait_max - intent.wait_min)
    kerb_mode = torch.where(v[..., 1] < intent.balk_chance, LOITER, WAIT)
    mode = torch.where(heading, APPROACH, new.mode)
    mode = torch.where(arrive, kerb_mode, mode)
    mode = torch.where(crosses, CROSS, mode)
    mode = torch.where(walks_on, WALK, mode)
    timer = torch.where(arrive, wait_len, timer)
    timer = torch.where(walks_on, torch.full_like(timer, -cfg.pause_cooldown), timer)
    side = torch.where(crosses, 1 - state.side, side)
    goal = torch.where(walks_on[..., None], _sample_goals(geo, state.side, u[..., 3], u[..., 4]), goal)
    beta = torch.where(moved, torch.zeros_like(new.beta), new.beta)
    return PedestrianState(pos=pos, vel=vel, goal=goal, beta=beta, speed=state.speed, kind=state.kind,
                           traits=state.traits, side=side, mode=mode, timer=timer)


def sample_futures(state: PedestrianState, geo: RoadGeometry, cfg: PedestrianConfig, k: int, horizon: int,
                   generator: torch.Generator) -> Tensor:
    """K sampled futures of every pedestrian from ``state``: the oracle.

    Runs :func:`step` itself on ``K`` copies of the state. Returns ``[E, M, K, T, 2]``.
    """
    e, m = state.pos.shape[:2]
    sim = state.repeat(k)
    noise = GeneratorNoise(e * k, generator)
    out = torch.empty(e * k, m, horizon, 2)
    for t in range(horizon):
        sim = step(sim, geo, cfg, noise)
        out[:, :, t] = sim.pos
    return out.reshape(e, k, m, horizon, 2).transpose(1, 2)


__all__ = ["PedestrianConfig", "IntentPedestrianConfig", "CrossingIntent", "PedestrianState", "PedestrianType",
           "spawn", "step", "sample_futures", "WALK", "PAUSE", "CROSS", "APPROACH", "WAIT", "LOITER"]
