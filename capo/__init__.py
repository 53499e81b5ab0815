"""CAPO: control-aware prediction objectives, for any planner.

Composition layer: predictors, objectives, the counterfactual engine, data,
training, closed-loop evaluation, metrics, grid, store, report and CLI.

Importing the package registers every scenario's gymnasium environments (highway-env's
convention), so ``gymnasium.make("capo/Jaywalk-v0")`` works after ``import capo``.
"""

__version__ = "0.1.0"


def _register_envs() -> None:
    from capo.scenarios import register_envs

    register_envs()


_register_envs()
