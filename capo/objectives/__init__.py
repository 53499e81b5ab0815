"""Training objectives: plugins of the ``capo.objectives`` entry-point group (paper Table II).

``build_objective(name, planner, **options)`` builds one through the registry;
:data:`BUILTIN` maps the built-in names to their classes (``register_builtins`` adds any
missing from the registry in-process, e.g. before the package metadata is refreshed).
"""

from __future__ import annotations

from typing import Any

from capo.objectives.attention import AttentionObjective, AttentionWeightObjective
from capo.objectives.base import STAT_KEYS, Objective, WeightOptions
from capo.objectives.control import ControlErrorObjective
from capo.objectives.counterfactual import CFMaxObjective, CFMeanObjective
from capo.objectives.gradient import GradPredObjective, GradTrueObjective
from capo.objectives.likelihood import NLLObjective
from capo.registry import OBJECTIVES

BUILTIN: dict[str, type[Objective]] = {cls.name: cls for cls in (
    NLLObjective, ControlErrorObjective, GradPredObjective, GradTrueObjective, CFMeanObjective, CFMaxObjective,
    AttentionObjective, AttentionWeightObjective)}


def build_objective(name: str, planner: Any, **options: Any) -> Objective:
    """The objective registered as ``name``, holding ``planner``; an unknown name lists the known ones."""
    return OBJECTIVES.get(name)(planner, **options)


def register_builtins() -> None:
    """Register every built-in objective the registry does not know yet (in-process)."""
    known = set(OBJECTIVES.names())
    for name, cls in BUILTIN.items():
        if name not in known:
            OBJECTIVES.register(name, cls)


__all__ = ["BUILTIN", "STAT_KEYS", "AttentionObjective", "AttentionWeightObjective", "CFMaxObjective",
           "CFMeanObjective", "ControlErrorObjective", "GradPredObjective", "GradTrueObjective", "NLLObjective",
           "Objective", "WeightOptions", "build_objective", "register_builtins"]
