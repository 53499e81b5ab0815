"""Planner protocol and the conflict geometry shared by the built-in planners.

A planner maps predicted futures of the agents around the ego to one longitudinal
acceleration per scene. Shapes: ``B`` scenes, ``N`` agents (padded, ``mask``),
``K`` samples per agent, ``T`` future steps.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar, Protocol, runtime_checkable

import torch
from torch import Tensor

NO_CONFLICT = 1.0e4  # [m] gap reported when nothing is in the ego's path


@dataclass(frozen=True)
class RoadSpec:
    """What a planner knows about the road and the ego vehicle."""

    lane_center: float = 1.75  # [m] y of the ego lane centre
    ego_length: float = 4.5  # [m] front bumper to rear bumper
    ego_width: float = 1.8  # [m]
    agent_radius: float = 0.3  # [m] radius of an agent's disc
    speed_limit: float = 20.1168  # [m/s]
    dt: float = 0.1  # [s] step of the predicted futures

    def band(self, lateral_margin: float) -> tuple[float, float]:
        """y-interval in which an agent conflicts with the ego path, [m]."""
        half = 0.5 * self.ego_width + self.agent_radius + lateral_margin
        return self.lane_center - half, self.lane_center + half


@dataclass(frozen=True)
class PlannerInput:
    """One batch of planning problems."""

    ego: Tensor  # [B, 3] front-bumper x (m), speed (m/s), last acceleration (m/s^2)
    agents: Tensor  # [B, N, 2] current agent positions (m)
    futures: Tensor  # [B, N, K, T, 2] predicted futures (K = 1 for ground truth)
    mask: Tensor  # [B, N] bool, valid agents
    road: RoadSpec

    def validate(self) -> None:
        """Raise ``ValueError`` naming the first malformed field."""
        b = self.ego.shape[0]
        if self.ego.shape != (b, 3):
            raise ValueError(f"ego must be [B, 3], got {tuple(self.ego.shape)}")
        n = self.agents.shape[1] if self.agents.dim() == 3 else -1
        if self.agents.shape != (b, n, 2):
            raise ValueError(f"agents must be [B, N, 2] with B={b}, got {tuple(self.agents.shape)}")
        if self.futures.dim() != 5 or self.futures.shape[:2] != (b, n) or self.futures.shape[-1] != 2:
            raise ValueError(f"futures must be [B, N, K, T, 2] with B={b}, N={n}, got {tuple(self.futures.shape)}")
        if self.mask.shape != (b, n) or self.mask.dtype != torch.bool:
            raise ValueError(f"mask must be bool [B, N] = [{b}, {n}], got {self.mask.dtype} {tuple(self.mask.shape)}")

    @property
    def batch_size(self) -> int:
        return self.ego.shape[0]

    def index(self, idx: Tensor | slice) -> "PlannerInput":
        """Sub-batch along ``B``."""
        return PlannerInput(self.ego[idx], self.agents[idx], self.futures[idx], self.mask[idx], self.road)


@runtime_checkable
class Planner(Protocol):
    """A longitudinal planner. ``plan`` returns ``[B]`` accelerations in m/s^2.

    ``differentiable`` says whether ``plan`` is torch-differentiable in ``futures``.
    A planner may define ``spec() -> dict`` (picklable, rebuilds it in a worker) and
    a fast path ``plan_many(inp)``; callers must not rely on either.
    """

    differentiable: ClassVar[bool]

    def plan(self, inp: PlannerInput) -> Tensor: ...


def conflict_gaps(inp: PlannerInput, lateral_margin: float) -> Tensor:
    """Gap from the ego front bumper to every point of every agent that lies in its path.

    The current position is step 0, the predicted futures steps 1..T. A point
    conflicts when it is inside the lateral band and ahead of the front bumper; a
    point beside or behind the ego is no reason to brake (braking cannot avoid it).
    Masked agents and non-conflicting points get ``NO_CONFLICT``. Differentiable in
    the x coordinates of the points.

    Returns ``[B, N, K, T + 1]`` metres.
    """
    k = inp.futures.shape[2]
    now = inp.agents[:, :, None, None, :].expand(-1, -1, k, 1, 2)
    points = torch.cat([now.to(inp.futures.dtype), inp.futures], dim=3)  # [B, N, K, T+1, 2]
    lo, hi = inp.road.band(lateral_margin)
    ego_x = inp.ego[:, 0].to(points.dtype)[:, None, None, None]
    gap = points[..., 0] - ego_x
    in_band = (points[..., 1] >= lo) & (points[..., 1] <= hi)
    valid = in_band & (gap >= 0.0) & inp.mask[:, :, None, None] & torch.isfinite(gap)
    safe_gap = torch.where(valid, gap, torch.zeros_like(gap))  # keep NaN/inf out of the graph
    return torch.where(valid, safe_gap, torch.full_like(gap, NO_CONFLICT))


def closest_conflict(inp: PlannerInput, lateral_margin: float) -> Tensor:
    """Smallest conflict gap over agents, samples and time: ``[B]`` metres."""
    gaps = conflict_gaps(inp, lateral_margin)
    return gaps.flatten(1).min(dim=1).values if gaps.numel() else torch.full((inp.batch_size,), NO_CONFLICT)


def describe(planner: Any) -> str:
    """One-line description used by ``capo planners``."""
    doc = (type(planner).__doc__ or "").strip().splitlines()
    return doc[0] if doc else type(planner).__name__
