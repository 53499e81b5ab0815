"""The scene batch every predictor and objective consumes."""

from __future__ import annotations

from dataclasses import dataclass, fields, replace
from typing import Any

import torch
from torch import Tensor

from planners.base import PlannerInput, RoadSpec


@dataclass(frozen=True)
class SceneBatch:
    """``B`` scenes of ``N`` padded agents with ``P`` past and ``T`` future steps.

    Positions are in the road frame (x along travel, y left), metres; the last past
    step is the current position. Futures are present for training data and absent
    at test time; ``sim_state`` carries the scenario's hidden state for the oracle;
    ``noise_seed`` / ``noise_step`` key the predictors' sampling noise at test time
    (:func:`capo.predictors.base.standard_normal`).
    """

    ego: Tensor  # [B, 3] front-bumper x (m), speed (m/s), last acceleration (m/s^2)
    ego_past: Tensor  # [B, P, 2]
    agents_past: Tensor  # [B, N, P, 2]
    mask: Tensor  # [B, N] bool
    road: RoadSpec
    agents_future: Tensor | None = None  # [B, N, T, 2]
    ego_future: Tensor | None = None  # [B, T, 2]
    sim_state: Any = None
    noise_seed: Tensor | None = None  # [B] int64 episode seeds: prediction noise is common across cells
    noise_step: int = 0  # [steps] the closed-loop step the batch was observed at

    @property
    def batch_size(self) -> int:
        return self.ego.shape[0]

    @property
    def n_agents(self) -> int:
        return self.agents_past.shape[1]

    @property
    def agents_now(self) -> Tensor:
        """[B, N, 2] current positions."""
        return self.agents_past[:, :, -1]

    def validate(self) -> None:
        """Raise ``ValueError`` naming the first field with a wrong shape or type."""
        b, n, p = self.agents_past.shape[:3]
        expect = {"ego": (b, 3), "ego_past": (b, p, 2), "agents_past": (b, n, p, 2), "mask": (b, n)}
        for name, shape in expect.items():
            got = tuple(getattr(self, name).shape)
            if got != shape:
                raise ValueError(f"SceneBatch.{name} must have shape {shape}, got {got}")
        if self.mask.dtype != torch.bool:
            raise ValueError(f"SceneBatch.mask must be bool, got {self.mask.dtype}")
        if self.agents_future is not None and self.agents_future.shape[:2] != (b, n):
            raise ValueError(f"SceneBatch.agents_future must be [B={b}, N={n}, T, 2], got "
                             f"{tuple(self.agents_future.shape)}")

    def planner_input(self, futures: Tensor) -> PlannerInput:
        """Pair this scene with futures ``[B, N, K, T, 2]``."""
        return PlannerInput(ego=self.ego, agents=self.agents_now, futures=futures, mask=self.mask, road=self.road)

    def true_planner_input(self) -> PlannerInput:
        """The planner's input under the recorded futures (K = 1)."""
        if self.agents_future is None:
            raise ValueError("this batch has no agents_future (test-time batch)")
        return self.planner_input(self.agents_future[:, :, None])

    def index(self, idx: Tensor | slice) -> "SceneBatch":
        """Sub-batch along ``B`` (``sim_state`` is dropped unless it supports indexing)."""
        out = {}
        for f in fields(self):
            v = getattr(self, f.name)
            out[f.name] = v[idx] if isinstance(v, Tensor) else v
        return replace(self, **out)

    def to(self, device: torch.device | str) -> "SceneBatch":
        out = {f.name: getattr(self, f.name).to(device) for f in fields(self)
               if isinstance(getattr(self, f.name), Tensor)}
        return replace(self, **out)
