"""The oracle distribution: samples the scenario's own agent model (test time only)."""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor

from capo.batch import SceneBatch
from capo.predictors.base import Predictor
from capo.scenarios import default_config
from scenarios.base import ScenarioConfig


class OraclePredictor(Predictor):
    """K futures per agent from the very model that drives the simulation (``ScenarioConfig.oracle_sample``).

    Needs ``batch.sim_state`` (the simulation's hidden state); its samples come from its
    own generator, independent of the world's counter-based noise.
    """

    name = "oracle"
    default_k = 5  # the paper's K for the oracle distribution
    label = "Oracle distribution"
    latex = r"\textit{Oracle distribution}"
    order = 5

    def __init__(self, scenario: ScenarioConfig | None = None, seed: int = 0) -> None:
        self.scenario = scenario if scenario is not None else default_config()
        super().__init__(horizon=self.scenario.future_steps)
        self.seed = seed
        self.generator = torch.Generator().manual_seed(seed)

    def config_dict(self) -> dict[str, Any]:
        return {"seed": self.seed}

    @torch.no_grad()
    def sample(self, batch: SceneBatch, k: int) -> Tensor:
        """-> [B, N, K, T, 2]. Only the observed agents are simulated; the others stand still."""
        state = batch.sim_state
        if state is None:
            raise ValueError("the oracle needs the simulator's hidden state (batch.sim_state); "
                             "it can only be used in closed-loop evaluation")
        return self.scenario.oracle_sample(state, batch.mask, k, self.generator)
