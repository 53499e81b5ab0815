"""``nll`` (the paper's R2P2 Gain_y): the plain likelihood objective, control-agnostic."""

from __future__ import annotations

from torch import Tensor, nn

from capo.batch import SceneBatch
from capo.objectives.base import Objective, WeightOptions

_UNIFORM = WeightOptions()


class NLLObjective(Objective):
    r"""Mean negative log-likelihood over the batch's valid agents.

    .. math:: \mathcal{L}(\theta) = -\frac{1}{|V|} \sum_{(b, n) \in V} \log q_\theta(y_{bn} | x_b)

    Every agent counts alike (Table II, Gain_y); the planner is not used.

    Example:
        >>> result = NLLObjective(planner).loss(model, batch)  # result.loss, result.terms
    """

    label = "R2P2 Gain_y"
    latex = r"R2P2 Gain$_{\mathbf{y}}$"
    group = "baseline"
    order = 0
    likelihood_of_family = True

    def compute_loss(self, model: nn.Module, batch: SceneBatch) -> tuple[Tensor, dict[str, float]]:
        logq = model.log_prob(batch)
        w = batch.mask.to(logq.dtype)  # uniform: the shared reduction then is the plain mean
        loss, terms = self.weighted_nll(logq, w, batch.mask, _UNIFORM)
        return loss, {"nll": terms["nll"]}
