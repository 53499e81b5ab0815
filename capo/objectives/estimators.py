"""Which gradient estimator an objective uses with a planner: decided here, from the planner's declared capabilities.

- ``"autograd"``: ``planner.differentiable``, torch autograd through ``plan``;
- ``"sensitivity"``: ``planner.has_control_gradient``, the planner's own ``d plan / d futures``;
- ``"smoothed"``: the gradient of the Gaussian-like smoothed ``plan`` from antithetic
  differences of ``plan`` (any planner, a black box): the choice for a planner that is
  neither differentiable nor has a ``control_gradient`` (a piecewise-constant one's
  exact gradient is zero almost everywhere; see :mod:`capo.objectives.gradient`);
- ``"finite_difference"``: central differences of ``plan`` (any planner, a black box);
- ``"score_function"``: the likelihood-ratio estimator over ``plan``'s values (any planner).

An objective names the estimators it can use, in the order listed here (the preferred
first); ``"auto"`` takes the first of those the planner supports.

Example:
    >>> choose_estimator(make_planner("mpc"), "auto", ("autograd", "sensitivity", "finite_difference"))
    'sensitivity'
"""

from __future__ import annotations

from typing import Sequence

from planners.base import Planner, PluginPlanner

__all__ = ["ESTIMATORS", "choose_estimator", "estimator_note", "planner_label", "supported_estimators"]

ESTIMATORS = ("autograd", "sensitivity", "smoothed", "finite_difference", "score_function")  # preference order


def planner_label(planner: Planner) -> str:
    """The planner's class name (of the plugin object for a wrapped one), for messages."""
    return type(planner.inner if isinstance(planner, PluginPlanner) else planner).__name__


def supported_estimators(planner: Planner) -> tuple[str, ...]:
    """The estimators ``planner`` supports, in preference order (black-box ones always)."""
    own = (("autograd",) if planner.differentiable else ()) + (("sensitivity",) if planner.has_control_gradient else ())
    return own + ("smoothed", "finite_difference", "score_function")


def choose_estimator(planner: Planner, requested: str = "auto", allowed: Sequence[str] = ESTIMATORS) -> str:
    """The estimator to use: ``requested``, or with ``"auto"`` the first of ``allowed`` the planner supports.

    Raises ``ValueError`` when ``requested`` is not one of ``allowed`` or the planner lacks it.
    """
    supported = supported_estimators(planner)
    if requested == "auto":
        for name in allowed:
            if name in supported:
                return name
        raise ValueError(f"planner {planner_label(planner)} supports none of {', '.join(allowed)}")
    if requested not in allowed:
        raise ValueError(f"unknown estimator {requested!r}; choose auto or one of {', '.join(allowed)}")
    if requested not in supported:
        why = ("is not differentiable: no autograd gradient" if requested == "autograd"
               else "has no control_gradient(inp)")
        raise ValueError(f"planner {planner_label(planner)} {why}")
    return requested


def estimator_note(planner: Planner, estimator: str) -> str | None:
    """The user-facing note for a chosen estimator (``None`` for autograd, the default case)."""
    if estimator == "autograd":
        return None
    return f"planner {planner_label(planner)} is not differentiable; using the {estimator.replace('_', '-')} estimator"
