"""A third-party training objective: the NLL weighted by how near each agent comes to the ego's lane.

Everything the grid and the tables know of it is declared here, on the class: its label,
LaTeX label and table group, its row position and the model family it trains. Installing
the package registers it (the ``capo.objectives`` entry point of its pyproject.toml); nothing
in ``capo/`` names it.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from capo.batch import SceneBatch
from capo.objectives.base import Objective, WeightOptions


@dataclass(frozen=True)
class LaneOptions(WeightOptions):
    """``scale``: the lateral distance over which an agent's weight falls by a factor e."""

    scale: float = 2.0  # [m]

    def __post_init__(self) -> None:
        super().__post_init__()
        if not self.scale > 0.0:
            raise ValueError(f"scale must be > 0 m, got {self.scale}")


class LaneWeightedNLL(Objective):
    r"""``sum w (-log q(y | x)) / valid count`` with ``w = exp(-d / scale)``.

    ``d`` [m]: the smallest lateral distance of the agent's true future ``[T, 2]`` to the
    ego's lane centre (``batch.road.lane_center``). A weight of the scene, not of the
    planner: no planner call.
    """

    predictor = "r2p2"
    label = "R2P2 Weight_lane"
    latex = r"R2P2 Weight$_{\mathrm{lane}}$"
    group = "ours"
    order = 10
    Options = LaneOptions

    def compute_loss(self, model: nn.Module, batch: SceneBatch) -> tuple[Tensor, dict[str, float]]:
        logq = model.log_prob(batch)  # [B, N]
        lateral = (batch.agents_future[..., 1] - batch.road.lane_center).abs()  # [B, N, T] m
        w = torch.exp(-lateral.min(dim=-1).values / self.options.scale).to(logq.dtype)  # [B, N]
        return self.weighted_nll(logq, w, batch.mask, self.options)
