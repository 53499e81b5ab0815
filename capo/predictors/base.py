"""Predictor protocol: ``sample`` futures and, where the model has one, ``log_prob``."""

from __future__ import annotations

from typing import Any, ClassVar

import torch
from torch import Tensor, nn

from capo.batch import SceneBatch


class Predictor(nn.Module):
    """A trajectory predictor for every agent of a scene.

    Subclasses are built as ``cls(scenario=JaywalkConfig, seed=int, **options)``.

    - ``sample(batch, k) -> [B, N, K, T, 2]`` futures in the road frame (metres);
    - ``log_prob(batch) -> [B, N]`` log-density of ``batch.agents_future`` (nats),
      only where ``has_likelihood``.
    """

    name: ClassVar[str] = "predictor"
    has_likelihood: ClassVar[bool] = False
    trainable: ClassVar[bool] = False

    def __init__(self, horizon: int) -> None:
        super().__init__()
        self.horizon = horizon

    def sample(self, batch: SceneBatch, k: int) -> Tensor:
        raise NotImplementedError

    def log_prob(self, batch: SceneBatch) -> Tensor:
        raise NotImplementedError(f"predictor {self.name!r} has no likelihood")

    def config_dict(self) -> dict[str, Any]:
        """JSON-serialisable constructor options (for checkpoints)."""
        return {}


def check_futures(futures: Tensor, batch: SceneBatch) -> tuple[Tensor, Tensor]:
    """Replace NaN/inf futures by the agent standing still.

    A standing agent is the conservative reading of "no usable prediction": a planner
    keeps away from where the agent is now. Returns (futures [B, N, K, T, 2],
    per-scene count [B] of masked agents whose prediction was replaced).
    """
    bad = ~torch.isfinite(futures).flatten(2).all(dim=-1)  # [B, N]
    counts = (bad & batch.mask).sum(dim=1)
    if not bad.any():
        return futures, counts
    still = batch.agents_now[:, :, None, None, :].expand_as(futures)
    fixed = torch.where(bad[:, :, None, None, None], still.to(futures.dtype), futures)
    return fixed, counts
