r"""``attention`` and ``attention_weight``: the attention CAPO (paper Section IV-B, Algorithm 1).

Both train an :class:`~capo.predictors.attention.AttentionPredictor` (ego query attending
over the agents; ``alpha [B, N]`` the head-averaged attention, eq. weight_attention):

- ``attention`` (baseline): mean agent NLL + mean ego NLL (Table II, q(y|x) + q(y_ego|x));
- ``attention_weight``: agents weighted by ``alpha`` (detached), ego unweighted:

  .. math:: \mathcal{L} = \frac{1}{B'} \sum_b \Big[\sum_n \alpha_{bn} (-\log q(y_{bn}|x_b))\Big]
            + \frac{1}{B} \sum_b -\log q(y^{ego}_b | x_b),

  ``B'`` the scenes with a valid agent. Through the shared reduction
  ``sum w (-log q) / |valid|`` this is ``w = alpha * |valid| / B'`` (alpha rescaled by the
  batch's mean agent count, so a uniform alpha recovers the baseline's agent term).
  The planner is never called: the model learns the ego's reactions offline.

A batch without a valid agent still trains the ego decoder (the ego future is always
there); it is counted in ``stats["empty_batches"]``.
"""

from __future__ import annotations

import inspect
from typing import Any, Callable, ClassVar

from torch import Tensor, nn

from capo.batch import SceneBatch
from capo.objectives.base import Objective, WeightOptions, require_likelihood
from planners.base import Planner

_UNIFORM = WeightOptions()


def _with_output(fn: Callable[..., Tensor], batch: SceneBatch, out: Any) -> Tensor:
    """``fn(batch, output=out)`` when ``fn`` accepts a precomputed forward pass, else ``fn(batch)``."""
    try:
        takes = "output" in inspect.signature(fn).parameters
    except (TypeError, ValueError):
        takes = False
    return fn(batch, output=out) if takes else fn(batch)


class AttentionObjective(Objective):
    """Mean agent NLL + mean ego NLL of an attention predictor (the unweighted baseline).

    Example:
        >>> result = AttentionObjective(planner).loss(AttentionPredictor(cfg), batch)  # a LossResult
    """

    predictor = "attention"
    label = "Attention"
    latex = "Attention"
    group = "baseline"
    order = 4
    likelihood_of_family = True
    weighted: ClassVar[bool] = False

    def check_model(self, model: Any) -> None:
        require_likelihood(self.name, model)
        if not callable(getattr(model, "ego_log_prob", None)):
            raise TypeError(f"objective {self.name!r} trains an attention predictor (forward(batch).alpha, "
                            f"ego_log_prob(batch)); got {type(model).__name__}")

    def _forward(self, model: nn.Module, batch: SceneBatch) -> tuple[Tensor, Tensor, Tensor]:
        """-> (agent log q [B, N], ego log q [B], alpha [B, N] detached)."""
        out = model(batch)
        logq = _with_output(model.log_prob, batch, out)
        ego = _with_output(model.ego_log_prob, batch, out)
        return logq, ego, out.alpha.detach()

    def agent_weights(self, alpha: Tensor, valid: Tensor) -> Tensor:
        """Raw agent weights ``[B, N]`` from the attention ``alpha`` (uniform here; overridden to weight)."""
        return valid.to(alpha.dtype)

    def compute_loss(self, model: nn.Module, batch: SceneBatch) -> tuple[Tensor, dict[str, float]]:
        logq, ego, alpha = self._forward(model, batch)
        options = self.options if self.weighted else _UNIFORM
        event = self.path_events(batch) if self.weighted else None
        agents, terms = self.weighted_nll(logq, self.agent_weights(alpha, batch.mask), batch.mask, options,
                                          event=event)
        if not self.weighted:  # uniform weights: no weight statistics to log
            terms = {"nll": terms["nll"]}
        ego_nll = -ego.mean()
        terms["ego_nll"] = float(ego_nll.detach())
        return agents + ego_nll, terms

    def empty_loss(self, model: nn.Module, batch: SceneBatch) -> tuple[Tensor, dict[str, float]]:
        ego_nll = -_with_output(model.ego_log_prob, batch, model(batch)).mean()
        return ego_nll, {"nll": 0.0, "ego_nll": float(ego_nll.detach())}


class AttentionWeightObjective(AttentionObjective):
    """Agents' NLL weighted by the head-averaged ego attention ``alpha`` (detached) + ego NLL (Algorithm 1)."""

    label = "Attention Weight_alpha"
    latex = r"Attention Weight$_{\alpha}$"
    group = "ours"
    order = 9
    likelihood_of_family = False
    Options = WeightOptions
    weighted = True

    def __init__(self, planner: Planner, **options: Any) -> None:
        super().__init__(planner, **options)
        self.estimator = "attention"

    def agent_weights(self, alpha: Tensor, valid: Tensor) -> Tensor:
        scenes = valid.any(dim=1).sum().clamp_min(1)
        return alpha * (valid.sum() / scenes).to(alpha.dtype)  # see the module docstring
