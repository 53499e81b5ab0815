"""An empty one-lane road with one pedestrian that always crosses in front of the ego.

The pedestrian waits beside the right kerb at a seed-dependent x, starts crossing at
``start_time`` and walks straight across at ``walk_speed``. Everything a capo scenario needs
is here and nothing is borrowed from the built-in scenario: its own road geometry (the lane
centred on y = 0, so the right kerb is at y = -lane_width / 2), train/test configurations, a
batched simulation, the road for the planners and for the learned predictors, the oracle (the
crossing is deterministic given the state), no renderer and no gymnasium environment. See
docs/scenarios.md for the protocol it implements.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import ClassVar, Sequence

import torch
from torch import Tensor

from scenarios.base import COLLISION, RUNNING, SUCCESS, TIMEOUT, Observation, RoadLayout, Scenario, check_split


@dataclass(frozen=True)
class CrossingGeometry:
    """A straight one-lane road along +x, the ego's lane centred on y = 0."""

    lane_width: float = 3.5  # [m]
    route_length: float = 120.0  # [m] the ego succeeds after this distance
    ego_length: float = 4.5  # [m]
    ego_width: float = 1.8  # [m]
    pedestrian_radius: float = 0.3  # [m]
    speed_limit: float = 15.0  # [m/s]
    dt: float = 0.1  # [s]

    @property
    def y_kerb_right(self) -> float:
        return -0.5 * self.lane_width  # [m]

    @property
    def y_kerb_left(self) -> float:
        return 0.5 * self.lane_width  # [m]

    @property
    def ego_band(self) -> tuple[float, float]:
        """Lateral extent of the ego footprint, [m]."""
        return -0.5 * self.ego_width, 0.5 * self.ego_width


@dataclass
class CrossingState:
    """Hidden state of E episodes with one pedestrian each."""

    pos: Tensor  # [E, 1, 2] m
    clock: Tensor  # [E] s since the ego started
    start_time: float  # [s] when the crossing starts
    walk_speed: float  # [m/s]
    y_goal: float  # [m] far sidewalk

    def select(self, idx: Tensor) -> CrossingState:
        return CrossingState(self.pos[idx], self.clock[idx], self.start_time, self.walk_speed, self.y_goal)

    def advanced(self, dt: float) -> CrossingState:
        walking = (self.clock >= self.start_time)[:, None]
        y = torch.where(walking, (self.pos[..., 1] + self.walk_speed * dt).clamp(max=self.y_goal), self.pos[..., 1])
        return CrossingState(torch.stack([self.pos[..., 0], y], dim=-1), self.clock + dt, self.start_time,
                             self.walk_speed, self.y_goal)


@dataclass(frozen=True)
class CrossingConfig:
    scenario: ClassVar[str] = "crossing_demo"
    scenario_version: ClassVar[int] = 1

    geometry: CrossingGeometry = field(default_factory=CrossingGeometry)
    split: str = "train"
    past_steps: int = 8  # [steps]
    future_steps: int = 20  # [steps]
    accel_min: float = -9.0  # [m/s^2]
    accel_max: float = 4.0  # [m/s^2]
    max_time: float = 30.0  # [s]
    start_time: float = 1.0  # [s] the pedestrian starts crossing
    walk_speed: float = 1.5  # [m/s]
    crossing_x: float = 45.0  # [m] + a seed-dependent 0-20 m
    observe_ahead: float = 80.0  # [m]

    @property
    def dt(self) -> float:
        return self.geometry.dt

    @property
    def lane_center(self) -> float:
        return 0.0  # [m]

    def simulation(self, seeds: Sequence[int]) -> CrossingSim:
        return CrossingSim(self, seeds)

    def road(self) -> dict[str, float]:
        g = self.geometry
        return {"lane_center": self.lane_center, "ego_length": g.ego_length, "ego_width": g.ego_width,
                "agent_radius": g.pedestrian_radius, "speed_limit": g.speed_limit, "dt": g.dt}

    def road_layout(self) -> RoadLayout:
        g = self.geometry  # no landmarks along the road
        return RoadLayout(y_curb_right=g.y_kerb_right, y_curb_left=g.y_kerb_left)

    def oracle_sample(self, state: CrossingState, mask: Tensor, k: int, generator: torch.Generator) -> Tensor:
        steps, s = [], state
        for _ in range(self.future_steps):
            s = s.advanced(self.dt)
            steps.append(s.pos)
        futures = torch.stack(steps, dim=2)  # [B, 1, T, 2]
        return futures[:, :, None].expand(-1, -1, k, -1, -1).clone()


class CrossingSim:
    """E episodes in lockstep (scenarios.base.Simulation)."""

    def __init__(self, cfg: CrossingConfig, seeds: Sequence[int]) -> None:
        self.cfg, n, g = cfg, len(seeds), cfg.geometry
        x = torch.tensor([cfg.crossing_x + float(s % 21) for s in seeds])
        pos = torch.stack([x, torch.full_like(x, g.y_kerb_right - 1.0)], dim=-1)[:, None]
        self.state = CrossingState(pos, torch.zeros(n), cfg.start_time, cfg.walk_speed, g.y_kerb_left + 1.0)
        self.history = [pos] * cfg.past_steps
        self.t = 0
        self.x, self.v, self.a = torch.zeros(n), torch.full((n,), g.speed_limit), torch.zeros(n)
        self.ego_history = [self.x - g.speed_limit * g.dt * (cfg.past_steps - 1 - i) for i in range(cfg.past_steps)]
        self.outcome = torch.full((n,), RUNNING, dtype=torch.int64)
        self.steps_taken = torch.zeros(n, dtype=torch.int64)

    @property
    def active(self) -> Tensor:
        return self.outcome == RUNNING

    def observe(self) -> Observation:
        p = self.cfg.past_steps
        ego_x = torch.stack(self.ego_history[-p:], dim=1)
        ego_past = torch.stack([ego_x, torch.full_like(ego_x, self.cfg.lane_center)], dim=-1)
        rel = self.state.pos[..., 0] - self.x[:, None]
        mask = (rel >= 0.0) & (rel <= self.cfg.observe_ahead)
        return Observation(torch.stack([self.x, self.v, self.a], dim=-1), ego_past,
                           torch.stack(self.history[-p:], dim=2), mask, self.state, self.active)

    def step_world(self) -> None:
        self.state = self.state.advanced(self.cfg.dt)
        self.history.append(self.state.pos)
        self.t += 1

    def step(self, accel: Tensor) -> None:
        g, run = self.cfg.geometry, self.active
        a = accel.to(torch.float32).clamp(self.cfg.accel_min, self.cfg.accel_max)
        v_new = (self.v + a * g.dt).clamp(0.0, g.speed_limit)
        x_new = self.x + 0.5 * (self.v + v_new) * g.dt
        self.a = torch.where(run, (v_new - self.v) / g.dt, self.a)
        self.x, self.v = torch.where(run, x_new, self.x), torch.where(run, v_new, self.v)
        self.ego_history.append(self.x)
        self.step_world()
        self.steps_taken += run.long()
        lo, hi = g.ego_band
        px, py = self.state.pos[:, 0, 0], self.state.pos[:, 0, 1]
        dx = torch.minimum(torch.maximum(px, self.x - g.ego_length), self.x) - px
        dy = py.clamp(lo, hi) - py
        hit = run & ((dx**2 + dy**2) < g.pedestrian_radius**2)
        done = run & ~hit & (self.x >= g.route_length)
        late = run & ~hit & ~done & (self.steps_taken * g.dt >= self.cfg.max_time)
        for flag, code in ((hit, COLLISION), (done, SUCCESS), (late, TIMEOUT)):
            self.outcome = torch.where(flag, code, self.outcome)

    def realised_futures(self, t: int) -> Tensor:
        start = self.cfg.past_steps + t
        return torch.stack(self.history[start:start + self.cfg.future_steps], dim=2)


class CrossingScenario(Scenario):
    """Empty road, one pedestrian that always crosses (test: faster walker)."""

    name = "crossing_demo"

    def config(self, split: str = "train") -> CrossingConfig:
        check_split(split)
        cfg = CrossingConfig()
        return replace(cfg, split="test", walk_speed=1.8) if split == "test" else cfg
