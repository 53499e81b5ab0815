"""Scenario worlds. Nothing here imports ``capo`` or ``planners``."""
