"""The oracle distribution: samples the scenario's own pedestrian model (test time only)."""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor

from capo.batch import SceneBatch
from capo.predictors.base import Predictor
from scenarios.jaywalk import JaywalkConfig, PedestrianState, oracle_sample


class OraclePredictor(Predictor):
    """K futures per pedestrian from the very pedestrian model that drives the simulation.

    Needs ``batch.sim_state`` (a :class:`PedestrianState`); its samples come from its
    own generator, independent of the world's counter-based noise.
    """

    name = "oracle"

    def __init__(self, scenario: JaywalkConfig | None = None, seed: int = 0) -> None:
        self.scenario = scenario or JaywalkConfig()
        super().__init__(horizon=self.scenario.future_steps)
        self.seed = seed
        self.generator = torch.Generator().manual_seed(seed)

    def config_dict(self) -> dict[str, Any]:
        return {"seed": self.seed}

    @torch.no_grad()
    def sample(self, batch: SceneBatch, k: int) -> Tensor:
        """-> [B, N, K, T, 2]. Only the observed pedestrians are simulated; the others stand still."""
        state = batch.sim_state
        if not isinstance(state, PedestrianState):
            raise ValueError("the oracle needs the simulator's pedestrian state (batch.sim_state); "
                             "it can only be used in closed-loop evaluation")
        b, n = batch.mask.shape
        out = batch.agents_now[:, :, None, None, :].expand(b, n, k, self.horizon, 2).clone()
        width = int(batch.mask.sum(dim=1).max()) if n else 0
        if width == 0:
            return out
        # Observed pedestrians first (stable order), then simulate only the first `width` columns.
        order = torch.sort((~batch.mask).to(torch.int8), dim=1, stable=True).indices[:, :width]  # [B, W]
        sub = PedestrianState(**{name: t.gather(1, order.view(b, width, *([1] * (t.dim() - 2))).expand(
            b, width, *t.shape[2:])) for name, t in state.__dict__.items()})
        futures = oracle_sample(self.scenario, sub, k, self.generator)  # [B, W, K, T, 2]
        keep = batch.mask.gather(1, order)[:, :, None, None, None]
        index = order[:, :, None, None, None].expand_as(futures)
        current = out.gather(1, index)
        out.scatter_(1, index, torch.where(keep, futures, current))
        return out
