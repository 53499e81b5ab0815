"""Intelligent Driver Model stopping ahead of the closest predicted conflict (the paper's planner)."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any, ClassVar

import torch
from torch import Tensor

from .base import NO_CONFLICT, Planner, PlannerInput, closest_conflict


@dataclass(frozen=True)
class IDMConfig:
    """IDM parameters (Treiber et al., 2000); the obstacle is the closest conflict, at rest."""

    max_accel: float = 2.0  # [m/s^2] a
    comfort_decel: float = 3.0  # [m/s^2] b
    time_headway: float = 1.0  # [s] T
    min_gap: float = 2.0  # [m] s0, the gap the ego stops at
    delta: float = 4.0  # [-] free-road exponent
    # [m/s^2] output floor is -max_brake: the hardest *planned* braking (plausible 6-9; the vehicle itself
    # brakes to the scenario's accel_min, -9 in jaywalk). 6 because with 8 m/s^2 a constant-velocity
    # predictor could stop for almost every crossing it saw (2.5 % collisions; results/calibration.md).
    max_brake: float = 6.0
    lateral_margin: float = 0.3  # [m] extra clearance beside the ego footprint


class IDMPlanner(Planner):
    """IDM: free-road term towards the cruise speed, interaction term to the closest predicted conflict.

    ``a = a_max [1 - (v / v0)^delta - (s*(v) / s)^2]``, ``s* = s0 + v T + v^2 / (2 sqrt(a_max b))``,
    with ``s`` the gap to the closest point of any agent, sample or time in the ego's path and
    ``v0 = road.target_speed`` (the cruise speed, by default the limit).
    At rest in front of a static obstacle the equilibrium gap is ``s0``.
    Differentiable almost everywhere in the futures' x coordinates.
    """

    differentiable: ClassVar[bool] = True
    honours_cruise_speed: ClassVar[bool] = True

    def __init__(self, config: IDMConfig | None = None, **overrides: Any) -> None:
        self.config = IDMConfig(**{**asdict(config or IDMConfig()), **overrides})

    def spec(self) -> dict[str, Any]:
        return {"name": "idm", "config": asdict(self.config)}

    def compute_plan(self, inp: PlannerInput) -> Tensor:
        """inp -> ``[B]`` acceleration (m/s^2), dtype of ``inp.futures``."""
        c = self.config
        dtype = inp.futures.dtype
        v = inp.ego[:, 1].to(dtype).clamp_min(0.0)
        v0 = inp.road.target_speed
        gap = closest_conflict(inp, c.lateral_margin).to(dtype)
        free = 1.0 - (v / v0) ** c.delta
        s_star = c.min_gap + v * c.time_headway + v**2 / (2.0 * (c.max_accel * c.comfort_decel) ** 0.5)
        has_conflict = gap < NO_CONFLICT
        s = torch.where(has_conflict, gap, torch.ones_like(gap)).clamp_min(0.1)
        interaction = torch.where(has_conflict, (s_star / s) ** 2, torch.zeros_like(s))
        return (c.max_accel * (free - interaction)).clamp(-c.max_brake, c.max_accel)
