"""Training objectives: plugins of the ``capo.objectives`` entry-point group (paper Table II).

``build_objective(name, planner, **options)`` builds one through the registry; the
objective's ``name`` is the name it was registered under (built-ins: the package's
entry points). A new objective subclasses :class:`Objective` and implements
``compute_loss``; :mod:`capo.objectives.estimators` decides its gradient estimator.
"""

from __future__ import annotations

from typing import Any

from capo.objectives.attention import AttentionObjective, AttentionWeightObjective
from capo.objectives.base import (
    STAT_KEYS,
    LossResult,
    Objective,
    PlannerWeightedObjective,
    RawWeights,
    WeightCache,
    WeightOptions,
)
from capo.objectives.control import ControlErrorObjective
from capo.objectives.counterfactual import CFMaxObjective, CFMeanObjective, CounterfactualObjective
from capo.objectives.estimators import ESTIMATORS, choose_estimator
from capo.objectives.gradient import GradientObjective, GradPredObjective, GradTrueObjective
from capo.objectives.likelihood import NLLObjective
from capo.registry import OBJECTIVES
from planners.base import Planner

__all__ = ["ESTIMATORS", "STAT_KEYS", "AttentionObjective", "AttentionWeightObjective", "CFMaxObjective",
           "LossResult", "PlannerWeightedObjective", "RawWeights", "WeightCache",
           "CFMeanObjective", "ControlErrorObjective", "CounterfactualObjective", "GradPredObjective",
           "GradTrueObjective", "GradientObjective", "NLLObjective", "Objective", "WeightOptions", "build_objective",
           "choose_estimator"]


def build_objective(name: str, planner: Planner, **options: Any) -> Objective:
    """The objective registered as ``name``, holding ``planner``; an unknown name lists the known ones."""
    return OBJECTIVES.get(name)(planner, name=name, **options)
