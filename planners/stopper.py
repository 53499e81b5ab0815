"""Rule-based stopper: cruise, hold or brake by thresholds. Piecewise constant, not differentiable."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any, ClassVar

import torch
from torch import Tensor

from .base import Planner, PlannerInput, closest_conflict


@dataclass(frozen=True)
class StopperConfig:
    """Thresholds of the stopper."""

    cruise_accel: float = 1.5  # [m/s^2] output while below the cruise speed and clear (its negative above it)
    speed_tolerance: float = 0.3  # [m/s] within v0 +- tolerance it neither accelerates nor slows
    brake_decel: float = 5.0  # [m/s^2] braking output, also used for the braking distance
    max_brake: float = 8.0  # [m/s^2] output when inside the stop gap
    stop_gap: float = 3.0  # [m] gap the ego keeps to a conflict
    reaction_time: float = 0.5  # [s] added to the braking distance
    hold_margin: float = 10.0  # [m] beyond the braking distance, stop accelerating
    lateral_margin: float = 0.3  # [m] extra clearance beside the ego footprint


class StopperPlanner(Planner):
    """Cruise / hold / brake by comparing the conflict gap with the braking distance.

    With ``d = v^2 / (2 b) + v t_r`` the distance needed to stop:
    gap < stop_gap -> -max_brake (or 0 at rest); gap - stop_gap < d -> -b;
    gap - stop_gap < d + hold_margin -> min(0, cruise); otherwise cruise: ``cruise_accel`` below
    ``v0 - tol``, ``-cruise_accel`` above ``v0 + tol``, else 0, with ``v0 = road.target_speed`` (the
    cruise speed, by default the limit, which the simulation never exceeds: there it only accelerates).
    Its output is piecewise constant, so its gradient is zero almost everywhere.
    """

    differentiable: ClassVar[bool] = False
    honours_cruise_speed: ClassVar[bool] = True

    def __init__(self, config: StopperConfig | None = None, **overrides: Any) -> None:
        self.config = StopperConfig(**{**asdict(config or StopperConfig()), **overrides})

    def spec(self) -> dict[str, Any]:
        return {"name": "stopper", "config": asdict(self.config)}

    @torch.no_grad()
    def compute_plan(self, inp: PlannerInput) -> Tensor:
        """inp -> ``[B]`` acceleration (m/s^2)."""
        c = self.config
        dtype = inp.futures.dtype
        v = inp.ego[:, 1].to(dtype).clamp_min(0.0)
        room = closest_conflict(inp, c.lateral_margin).to(dtype) - c.stop_gap
        braking = v**2 / (2.0 * c.brake_decel) + v * c.reaction_time
        v0 = inp.road.target_speed
        cruise = torch.where(v < v0 - c.speed_tolerance, c.cruise_accel, 0.0).to(dtype)
        cruise = torch.where(v > v0 + c.speed_tolerance, -c.cruise_accel, cruise)  # above the cruise speed
        accel = torch.where(room < braking + c.hold_margin, cruise.clamp_max(0.0), cruise)
        accel = torch.where(room < braking, torch.full_like(v, -c.brake_decel), accel)
        accel = torch.where(room < 0.0, torch.full_like(v, -c.max_brake), accel)
        return torch.where((v <= 0.0) & (accel < 0.0), torch.zeros_like(v), accel)
