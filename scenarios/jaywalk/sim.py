"""Batched closed-loop simulation of the jaywalking scenario.

``E`` episodes run in lockstep. The ego drives the right lane from x = 0 for
``route_length`` metres under an external longitudinal acceleration; pedestrians follow
:mod:`scenarios.jaywalk.pedestrians` and never react to the ego (the paper's
assumption), so an episode's pedestrians depend only on its seed.

Episode ends: success (route completed), collision (ego footprint overlaps a
pedestrian disc), timeout (more than ``max_time`` seconds).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import ClassVar, Sequence

import torch
from torch import Tensor

from ..base import COLLISION, RUNNING, SUCCESS, TIMEOUT, Observation, RoadLayout, check_split
from ..noise import CounterNoise
from .geometry import RoadGeometry
from .pedestrians import IntentPedestrianConfig, PedestrianConfig, PedestrianState, sample_futures, spawn, step


@dataclass(frozen=True)
class JaywalkConfig:
    """Everything that defines the scenario. ``split`` only labels the configuration.

    The defaults are fixed by the calibration in results/calibration.md and pinned
    by tests/scenarios/test_calibration_pin.py: changing one means re-running the calibration.
    """

    scenario: ClassVar[str] = "jaywalk"
    scenario_version: ClassVar[int] = 1  # checkpoints without a recorded scenario are of this version

    geometry: RoadGeometry = field(default_factory=RoadGeometry)
    pedestrians: PedestrianConfig = field(default_factory=PedestrianConfig)
    split: str = "train"
    past_steps: int = 10  # [steps] history given to predictors (1 s), last = current
    future_steps: int = 30  # [steps] prediction horizon (3 s)
    warmup_steps: int = 20  # [steps] pedestrians walk this long before the ego starts
    max_time: float = 60.0  # [s] timeout
    observe_behind: float = 10.0  # [m] pedestrians this far behind the ego front are observed
    observe_ahead: float = 80.0  # [m] ... and this far ahead
    accel_min: float = -9.0  # [m/s^2] the vehicle's physical braking limit
    accel_max: float = 4.0  # [m/s^2] the vehicle's physical acceleration limit
    test_cross_multiplier: float = 3.0  # [-] crossing hazard at test time relative to train
    # [m] pedestrians do not step within this of the ego's footprint; one blocked in front of the bumper
    # walks round it (see pedestrians.step: waiting there deadlocked the ego until the timeout)
    pedestrian_clearance: float = 0.8

    @property
    def max_steps(self) -> int:
        return int(round(self.max_time / self.geometry.dt))

    # -- scenarios.base.ScenarioConfig -------------------------------------------------
    @property
    def dt(self) -> float:
        return self.geometry.dt  # [s]

    @property
    def lane_center(self) -> float:
        return self.geometry.ego_lane_center  # [m]

    def simulation(self, seeds: Sequence[int]) -> "JaywalkSim":
        return JaywalkSim(self, seeds)

    def road(self) -> dict[str, float]:
        """The planners' view of the geometry (keyword arguments of ``planners.base.RoadSpec``)."""
        g = self.geometry
        return {"lane_center": g.ego_lane_center, "ego_length": g.ego_length, "ego_width": g.ego_width,
                "agent_radius": g.pedestrian_radius, "speed_limit": g.speed_limit, "dt": g.dt}

    def road_layout(self) -> RoadLayout:
        """The learned predictors' view: the two curbs and the shop doors (the same on both sides) as landmarks."""
        g = self.geometry
        return RoadLayout(y_curb_right=g.y_curb_right, y_curb_left=g.y_curb_left, landmark_spacing=g.shop_spacing,
                          landmark_x=g.x_min + g.shop_offset)

    def oracle_sample(self, state: PedestrianState, mask: Tensor, k: int, generator: torch.Generator) -> Tensor:
        """``K`` futures of the observed pedestrians (``mask [B, N]``) from the model itself: [B, N, K, T, 2].

        Only observed pedestrians are simulated (they are packed first, in a stable order);
        the others stand still at their current position.
        """
        b, n = mask.shape
        out = state.pos[:, :, None, None, :].expand(b, n, k, self.future_steps, 2).clone()
        width = int(mask.sum(dim=1).max()) if n else 0
        if width == 0:
            return out
        order = torch.sort((~mask).to(torch.int8), dim=1, stable=True).indices[:, :width]  # [B, W]
        sub = PedestrianState(**{name: t.gather(1, order.view(b, width, *([1] * (t.dim() - 2))).expand(
            b, width, *t.shape[2:])) for name, t in state.__dict__.items()})
        futures = oracle_sample(self, sub, k, generator)  # [B, W, K, T, 2]
        keep = mask.gather(1, order)[:, :, None, None, None]
        index = order[:, :, None, None, None].expand_as(futures)
        current = out.gather(1, index)
        out.scatter_(1, index, torch.where(keep, futures, current))
        return out


@dataclass(frozen=True)
class JaywalkV2Config(JaywalkConfig):
    """Version 2: most crossings are announced (``pedestrians.CrossingIntent``: a pedestrian walks to
    the kerb and waits there before it steps out), and a pedestrian ahead of the ego's front bumper
    ignores the car (version 1 froze it in the lane or walked it round the bumper, which the oracle
    cannot foresee: the colliding episodes of version 1's oracle were those). Beside the car a
    pedestrian still does not step into it. Everything else is version 1's."""

    scenario_version: ClassVar[int] = 2
    pedestrians: PedestrianConfig = field(default_factory=IntentPedestrianConfig)


VERSIONS: dict[int, type[JaywalkConfig]] = {1: JaywalkConfig, 2: JaywalkV2Config}
DEFAULT_VERSION = 2  # what a bare "jaywalk" gives (new grids); "jaywalk@1" is the paper-store world


def jaywalk_config(split: str = "train", version: int = DEFAULT_VERSION, **overrides: object) -> JaywalkConfig:
    """The train or test configuration of scenario ``version``; the test one raises the crossing hazard."""
    check_split(split)
    if version not in VERSIONS:
        raise ValueError(f"jaywalk has versions {', '.join(map(str, VERSIONS))}, got {version!r}")
    base = VERSIONS[version]()
    cfg = replace(base, **overrides) if overrides else base
    if split == "test":
        peds = replace(cfg.pedestrians, cross_rate=cfg.pedestrians.cross_rate * cfg.test_cross_multiplier)
        cfg = replace(cfg, pedestrians=peds, split="test")
    return cfg


class JaywalkSim:
    """Lockstep simulation of ``len(seeds)`` episodes."""

    def __init__(self, cfg: JaywalkConfig, seeds: Sequence[int]) -> None:
        self.cfg = cfg
        self.geo = cfg.geometry
        self.n = len(seeds)
        self.noise = CounterNoise(torch.as_tensor(list(seeds), dtype=torch.int64), step=-cfg.warmup_steps - 1)
        self.peds = spawn(self.geo, cfg.pedestrians, self.noise)
        self.ped_history: list[Tensor] = []  # [E, M, 2] per step; index warmup_steps-1 is t = 0
        # Nobody starts crossing during the warm-up, so no episode opens with a pedestrian already in the road.
        warmup_peds = replace(cfg.pedestrians, cross_rate=0.0)
        for w in range(cfg.warmup_steps):
            self.noise.step = -cfg.warmup_steps + w
            self.peds = step(self.peds, self.geo, warmup_peds, self.noise)
            self.ped_history.append(self.peds.pos)
        self.t = 0
        v0 = self.geo.speed_limit
        self.x = torch.zeros(self.n)
        self.v = torch.full((self.n,), v0)
        self.a = torch.zeros(self.n)
        p = cfg.past_steps
        self.ego_history = [self.x - v0 * self.geo.dt * (p - 1 - i) for i in range(p)]
        self.outcome = torch.full((self.n,), RUNNING, dtype=torch.int64)
        self.steps_taken = torch.zeros(self.n, dtype=torch.int64)
        self.end_x = torch.zeros(self.n)

    @property
    def active(self) -> Tensor:
        return self.outcome == RUNNING

    @property
    def origin(self) -> int:
        """Index in ``ped_history`` of the current step."""
        return self.cfg.warmup_steps - 1 + self.t

    def observe(self) -> Observation:
        p = self.cfg.past_steps
        hist = torch.stack(self.ped_history[-p:], dim=2)  # [E, M, P, 2]
        ego_x = torch.stack(self.ego_history[-p:], dim=1)  # [E, P]
        ego_past = torch.stack([ego_x, torch.full_like(ego_x, self.geo.ego_lane_center)], dim=-1)
        rel = self.peds.pos[..., 0] - self.x[:, None]
        mask = (rel >= -self.cfg.observe_behind) & (rel <= self.cfg.observe_ahead)
        ego = torch.stack([self.x, self.v, self.a], dim=-1)
        return Observation(ego=ego, ego_past=ego_past, agents_past=hist, mask=mask, state=self.peds,
                           active=self.active)

    def ego_footprints(self, clearance: float) -> Tensor:
        """[E, 4] ego rectangles (x_lo, x_hi, y_lo, y_hi) grown by ``clearance`` metres."""
        lo, hi = self.geo.ego_band
        return torch.stack([self.x - self.geo.ego_length - clearance, self.x + clearance,
                            torch.full_like(self.x, lo - clearance), torch.full_like(self.x, hi + clearance)], dim=-1)

    def step_world(self) -> None:
        """Advance the pedestrians only (also used after the ego is done, to realise futures)."""
        self.noise.step = self.t
        footprints = self.ego_footprints(self.cfg.pedestrian_clearance)
        if self.cfg.scenario_version >= 2:  # only beside the car: ahead of the bumper a pedestrian ignores it
            footprints = torch.cat([footprints[:, :1], self.x[:, None], footprints[:, 2:]], dim=-1)
        else:  # the fifth column, the front bumper, lets a pedestrian blocked in front of the ego walk round it
            footprints = torch.cat([footprints, self.x[:, None]], dim=-1)
        self.peds = step(self.peds, self.geo, self.cfg.pedestrians, self.noise, obstacles=footprints)
        self.ped_history.append(self.peds.pos)
        self.t += 1

    def step(self, accel: Tensor) -> None:
        """Apply ``accel [E]`` (m/s^2) to running episodes and advance the world by one step."""
        dt = self.geo.dt
        run = self.active
        a = accel.detach().to(torch.float32).clamp(self.cfg.accel_min, self.cfg.accel_max)
        v_new = (self.v + a * dt).clamp(0.0, self.geo.speed_limit)
        a_eff = (v_new - self.v) / dt
        x_new = self.x + 0.5 * (self.v + v_new) * dt
        self.x = torch.where(run, x_new, self.x)
        self.v = torch.where(run, v_new, self.v)
        self.a = torch.where(run, a_eff, self.a)
        self.ego_history.append(self.x)
        self.step_world()
        self.steps_taken += run.long()
        collided = run & self.collisions(self.x, self.peds.pos)
        succeeded = run & ~collided & (self.x >= self.geo.route_length)
        timed_out = run & ~collided & ~succeeded & (self.steps_taken >= self.cfg.max_steps)
        self.outcome = torch.where(collided, COLLISION, self.outcome)
        self.outcome = torch.where(succeeded, SUCCESS, self.outcome)
        self.outcome = torch.where(timed_out, TIMEOUT, self.outcome)

    def collisions(self, ego_x: Tensor, ped_pos: Tensor) -> Tensor:
        """Ego rectangle against pedestrian discs. ego_x [E], ped_pos [E, M, 2] -> [E] bool."""
        lo, hi = self.geo.ego_band
        px, py = ped_pos[..., 0], ped_pos[..., 1]
        dx = torch.minimum(torch.maximum(px, (ego_x - self.geo.ego_length)[:, None]), ego_x[:, None]) - px
        dy = py.clamp(lo, hi) - py
        return ((dx**2 + dy**2) < self.geo.pedestrian_radius**2).any(dim=1)

    def realised_futures(self, t: int) -> Tensor:
        """Pedestrian positions after step ``t`` for ``future_steps`` steps: [E, M, T, 2]."""
        start = self.cfg.warmup_steps + t
        return torch.stack(self.ped_history[start:start + self.cfg.future_steps], dim=2)


def oracle_sample(cfg: JaywalkConfig, peds: PedestrianState, k: int, generator: torch.Generator) -> Tensor:
    """K futures per pedestrian from any pedestrian state: [E, M, K, T, 2]."""
    return sample_futures(peds, cfg.geometry, cfg.pedestrians, k, cfg.future_steps, generator)
