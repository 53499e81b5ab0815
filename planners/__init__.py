"""Planner plugins. Nothing here imports ``capo`` or ``scenarios``."""

from .base import NO_CONFLICT, Planner, PlannerInput, RoadSpec, closest_conflict, conflict_gaps

__all__ = ["NO_CONFLICT", "Planner", "PlannerInput", "RoadSpec", "closest_conflict", "conflict_gaps"]
