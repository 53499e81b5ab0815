"""Constant-velocity extrapolation: the natural naive baseline."""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor

from capo.batch import SceneBatch
from capo.predictors.base import Predictor
from scenarios.jaywalk import JaywalkConfig


class ConstantVelocityPredictor(Predictor):
    """Extrapolates each agent's mean velocity over the last ``window`` steps; K identical samples."""

    name = "constant_velocity"

    def __init__(self, scenario: JaywalkConfig | None = None, seed: int = 0, window: int = 2) -> None:
        scenario = scenario or JaywalkConfig()
        super().__init__(horizon=scenario.future_steps)
        if window < 1:
            raise ValueError(f"window must be >= 1 step, got {window}")
        self.window = window

    def config_dict(self) -> dict[str, Any]:
        return {"window": self.window}

    @torch.no_grad()
    def sample(self, batch: SceneBatch, k: int) -> Tensor:
        """-> [B, N, K, T, 2]."""
        past = batch.agents_past
        w = min(self.window, past.shape[2] - 1)
        vel = (past[:, :, -1] - past[:, :, -1 - w]) / (w * batch.road.dt) if w > 0 else torch.zeros_like(past[:, :, -1])
        steps = torch.arange(1, self.horizon + 1, dtype=past.dtype) * batch.road.dt  # [T]
        fut = past[:, :, -1, None, :] + vel[:, :, None, :] * steps[:, None]  # [B, N, T, 2]
        return fut[:, :, None].expand(-1, -1, k, -1, -1).contiguous()
