"""Planner plugins. Nothing here imports ``capo`` or ``scenarios``."""

from .base import (
    NO_CONFLICT,
    Planner,
    PlannerInput,
    PlannerStats,
    PlanReport,
    PluginPlanner,
    RoadSpec,
    as_planner,
    closest_conflict,
    conflict_gaps,
)

__all__ = ["NO_CONFLICT", "PlanReport", "Planner", "PlannerInput", "PlannerStats", "PluginPlanner", "RoadSpec",
           "as_planner", "closest_conflict", "conflict_gaps"]
