"""CAPO: control-aware prediction objectives, for any planner.

Composition layer: predictors, objectives, the counterfactual engine, data,
training, closed-loop evaluation, metrics, grid, store, report and CLI.
"""

__version__ = "0.1.0"
