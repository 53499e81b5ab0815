"""Intelligent Driver Model stopping ahead of the closest predicted conflict (the paper's planner)."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any, ClassVar

import torch
from torch import Tensor

from .base import NO_CONFLICT, Planner, PlannerInput, closest_conflict, conflict_gaps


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
    # False (the paper's): every predicted conflict point is a standing obstacle, the gap the closest one.
    # True: each agent is a moving leader: its gap where it first conflicts, with the ego carried on at
    # its speed until then, and the standard IDM term v dv / (2 sqrt(a b)) with dv = v - the agent's
    # speed along x there (traffic; a standing agent gives the paper's v^2 term)
    moving_obstacles: bool = False


_LATER_OPTIONS = {"moving_obstacles": False}  # IDMConfig fields added after the committed stores, at their default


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
        config = asdict(self.config)
        # options added after stores were committed enter the spec (and so every cell hash and dataset
        # key) only when set, so the paper's planner keeps the hashes it had
        for name, default in _LATER_OPTIONS.items():
            if config[name] == default:
                del config[name]
        return {"name": "idm", "config": config}

    def compute_plan(self, inp: PlannerInput) -> Tensor:
        """inp -> ``[B]`` acceleration (m/s^2), dtype of ``inp.futures``."""
        c = self.config
        dtype = inp.futures.dtype
        v = inp.ego[:, 1].to(dtype).clamp_min(0.0)
        v0 = inp.road.target_speed
        free = 1.0 - (v / v0) ** c.delta
        if c.moving_obstacles:
            interaction = self._moving_interaction(inp, v)
        else:
            gap = closest_conflict(inp, c.lateral_margin).to(dtype)
            s_star = c.min_gap + v * c.time_headway + v**2 / (2.0 * (c.max_accel * c.comfort_decel) ** 0.5)
            has_conflict = gap < NO_CONFLICT
            s = torch.where(has_conflict, gap, torch.ones_like(gap)).clamp_min(0.1)
            interaction = torch.where(has_conflict, (s_star / s) ** 2, torch.zeros_like(s))
        return (c.max_accel * (free - interaction)).clamp(-c.max_brake, c.max_accel)

    def _moving_interaction(self, inp: PlannerInput, v: Tensor) -> Tensor:
        """``max`` over agents and samples of ``(s* / s)^2`` with each agent a moving leader: ``[B]``.

        For an agent (and sample) whose points conflict, ``tau`` is its first conflicting step;
        ``s`` its gap there (``conflict_gaps``) less the ego's travel at its current speed until then,
        ``v_a`` its speed along x at ``tau`` (finite difference of its points), and
        ``s* = s0 + v T + v (v - v_a) / (2 sqrt(a b))``.
        """
        c = self.config
        dtype = inp.futures.dtype
        gaps = conflict_gaps(inp, c.lateral_margin).to(dtype)  # [B, N, K, T + 1], step 0 = now
        conflict = gaps < NO_CONFLICT
        if gaps.numel() == 0 or not bool(conflict.any()):
            return torch.zeros_like(v)
        steps = gaps.shape[-1]
        tau = torch.where(conflict, torch.arange(steps), steps).amin(-1, keepdim=True)  # [B, N, K, 1]
        has = tau[..., 0] < steps
        tau = tau.clamp_max(steps - 1)
        k = inp.futures.shape[2]
        now = inp.agents[:, :, None, None, 0].expand(-1, -1, k, 1).to(dtype)
        x = torch.cat([now, inp.futures[..., 0].to(dtype)], dim=-1)  # [B, N, K, T + 1]
        after = (tau + 1).clamp_max(steps - 1)
        before = torch.where(after == tau, tau - 1, tau).clamp_min(0)
        span = (after - before).clamp_min(1).to(dtype) * inp.road.dt
        v_agent = ((x.gather(-1, after) - x.gather(-1, before)) / span)[..., 0]
        v_agent = torch.where(torch.isfinite(v_agent) & has, v_agent, torch.zeros_like(v_agent))
        ego_v = v[:, None, None]
        travel = ego_v * tau[..., 0].to(dtype) * inp.road.dt
        gap = torch.where(has, gaps.gather(-1, tau)[..., 0], torch.ones_like(v_agent)) - travel
        s = gap.clamp_min(0.1)
        s_star = c.min_gap + ego_v * c.time_headway + ego_v * (ego_v - v_agent) / (
            2.0 * (c.max_accel * c.comfort_decel) ** 0.5)
        ratio = torch.where(has, (s_star.clamp_min(0.0) / s) ** 2, torch.zeros_like(s))
        return ratio.flatten(1).amax(1)  # N >= 1 here: an empty scene returned above
