r"""``cf_mean`` (Weight_pi) and ``cf_max`` (Weight_pik): NLL weighted by counterfactual action discrepancy.

Paper Section IV-C, Algorithm 2: with ``k`` samples :math:`\hat y^k_n \sim q_\theta(Y_n | x)`
per agent (detached) and the counterfactual engine (:mod:`capo.counterfactual`),

.. math::
    w_n = \max_k |\pi(y) - \pi(\{\hat y^k_n\} \cup y \setminus \{y_n\})| \quad \text{(cf\_max)},
    \qquad w_n = \operatorname{mean}_k |\cdot| \quad \text{(cf\_mean)},

then the weighted NLL of :mod:`capo.objectives.base` (eq. whatif-loss). The planner is a
black box: only ``plan_many`` is called, so any planner works (estimator ``"counterfactual"``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

import torch
from torch import nn

from capo.batch import SceneBatch
from capo.counterfactual import DEFAULT_CHUNK, Reduce, counterfactual_controls
from capo.objectives.base import PlannerWeightedObjective, RawWeights, WeightOptions
from planners.base import Planner


@dataclass(frozen=True)
class CounterfactualOptions(WeightOptions):
    """Options of the counterfactual objectives (plus the weight options)."""

    k: int = 10  # [samples] per agent (the paper trains with K = 10)
    chunk_size: int = DEFAULT_CHUNK  # [scenes] per planner call

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.k < 1:
            raise ValueError(f"k must be >= 1, got {self.k}")
        if self.chunk_size < 1:
            raise ValueError(f"chunk_size must be >= 1, got {self.chunk_size}")


class CounterfactualObjective(PlannerWeightedObjective):
    """NLL weighted by a reduction over ``k`` of ``|u - u_nk|``; subclasses set ``reduce``."""

    Options = CounterfactualOptions
    samples_option = "k"
    reduce: ClassVar[Reduce]

    def __init__(self, planner: Planner, **options: Any) -> None:
        super().__init__(planner, **options)
        self.estimator = "counterfactual"

    def raw_weights(self, model: nn.Module, batch: SceneBatch) -> RawWeights:
        o: CounterfactualOptions = self.options
        with torch.no_grad():
            samples = model.sample(batch, o.k)
        res = counterfactual_controls(self.planner, batch, samples, o.chunk_size)
        self.count_planner(res.planner_calls, res.unique_rows)
        return RawWeights(res.weights(self.reduce), nan=bool(res.nonfinite.any()),
                          terms={"unique_frac": res.unique_rows / max(res.total_rows, 1)})


class CFMaxObjective(CounterfactualObjective):
    """NLL weighted by ``max_k |u - u_nk|`` (Table II, Weight_pik; the paper's best method).

    Example:
        >>> obj = build_objective("cf_max", MPCPlanner(), k=10)
        >>> result = obj.loss(model, batch)  # result.terms: w_mean, w_max, unique_frac, ...
    """

    label = "R2P2 Weight_pik"
    latex = r"R2P2 Weight$_{\pi k}$"
    group = "ours"
    order = 8
    reduce = "max"


class CFMeanObjective(CounterfactualObjective):
    """NLL weighted by ``mean_k |u - u_nk|`` (Table II, Weight_pi)."""

    label = "R2P2 Weight_pi"
    latex = r"R2P2 Weight$_{\pi}$"
    group = "ours"
    order = 7
    reduce = "mean"
