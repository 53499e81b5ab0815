r"""``grad_pred`` (Weight_grad-yhat) and ``grad_true`` (Weight_grad-y): NLL weighted by the planner's local sensitivity.

.. math::
    w^{\text{true}}_n = \|\nabla_{y_n} \pi(y)\|_1, \qquad
    w^{\text{pred}}_n = \mathbb{E}_{\hat y \sim q} \|\nabla_{\hat y_n} \pi(\hat y)\|_1,

the 1-norm summing ``|d u / d y_{n,t,xy}|`` over the T steps and both coordinates, then
the weighted NLL of :mod:`capo.objectives.base`. The paper's gradient baselines (after
Ivanovic et al. 2021) assume a differentiable planner; for the others we fall back:

- ``"autograd"``: ``planner.differentiable`` -> ``torch.autograd.grad`` of ``plan``;
- ``"adjoint"``: the planner offers ``control_gradient(inp) -> [B, N, K, T, 2]``
  (e.g. an optimiser differentiating its solution, OSQP adjoint derivatives);
- ``"finite_difference"``: central differences with step ``fd_step`` over each valid
  agent's ``T * 2`` coordinates, every perturbed problem batched through the
  counterfactual engine (``4 T`` rows per agent, de-duplicated, chunked). A piecewise
  constant planner (``stopper``) gives zero almost everywhere and ``jump / (2 h)``
  where a perturbation crosses a threshold; all-zero batches are counted in
  ``stats["zero_weight_batches"]``.

``method="auto"`` picks the first that applies, in that order, and warns once when it
is not autograd.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any, Literal

import torch
from torch import Tensor, nn

from capo.batch import SceneBatch
from capo.counterfactual import DEFAULT_CHUNK, swap_controls
from capo.objectives.base import Objective, WeightOptions, finite_agents, per_sample_input, standing_still
from planners.base import PlannerInput

Method = Literal["auto", "autograd", "adjoint", "finite_difference"]


@dataclass(frozen=True)
class GradientOptions(WeightOptions):
    """Options of :class:`GradTrueObjective` (plus the weight options)."""

    method: Method = "auto"
    fd_step: float = 0.05  # [m] central-difference step on each coordinate
    chunk_size: int = DEFAULT_CHUNK  # [scenes] per planner call (finite differences)

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.method not in ("auto", "autograd", "adjoint", "finite_difference"):
            raise ValueError(f"method must be auto, autograd, adjoint or finite_difference, got {self.method!r}")
        if not self.fd_step > 0:
            raise ValueError(f"fd_step must be > 0 m, got {self.fd_step}")


@dataclass(frozen=True)
class GradPredOptions(GradientOptions):
    """Options of :class:`GradPredObjective`."""

    k: int = 4  # [samples] joint samples over which the gradient norm is averaged

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.k < 1:
            raise ValueError(f"k must be >= 1, got {self.k}")


def control_gradient(planner: Any, inp: PlannerInput, method: str, fd_step: float = 0.05,
                     chunk_size: int = DEFAULT_CHUNK) -> tuple[Tensor, int, int]:
    """``d u / d futures`` for K = 1 inputs: (gradient [B, N, T, 2], planner calls, scenes planned).

    ``method`` is ``"autograd"``, ``"adjoint"`` or ``"finite_difference"`` (see module docstring).
    """
    b = inp.batch_size
    if method == "autograd":
        fut = inp.futures.detach().clone().requires_grad_(True)
        with torch.enable_grad():
            u = planner.plan(replace(inp, futures=fut))
            grad = torch.autograd.grad(u.sum(), fut, allow_unused=True)[0] if u.requires_grad else None
        return (torch.zeros_like(fut) if grad is None else grad)[:, :, 0].detach(), 1, b
    if method == "adjoint":
        with torch.no_grad():
            grad = planner.control_gradient(inp)
        return grad.detach()[:, :, 0], 1, b
    if method != "finite_difference":
        raise ValueError(f"unknown gradient method {method!r}")
    t = inp.futures.shape[3]
    unit = fd_step * torch.eye(2 * t, dtype=inp.futures.dtype).view(2 * t, t, 2)
    shifts = torch.cat([unit, -unit])  # [4T, T, 2]: +h then -h on each coordinate
    res = swap_controls(planner, inp, inp.futures[:, :, :1] + shifts, chunk_size)
    diff = (res.u_cf[..., : 2 * t] - res.u_cf[..., 2 * t:]) / (2.0 * fd_step)  # [B, N, 2T]
    return diff.view(*diff.shape[:2], t, 2), res.planner_calls, res.planner_rows


def l1_sensitivity(grad: Tensor, mask: Tensor) -> Tensor:
    """``||d u / d y_n||_1`` per agent: ``grad [B, N, T, 2]`` -> ``[B, N]``, 0 where masked."""
    w = grad.abs().sum(dim=(-2, -1))
    return torch.where(mask, w, torch.zeros_like(w))


class GradTrueObjective(Objective):
    """NLL weighted by ``||grad_{y_n} pi(y)||_1`` at the true futures (Table II, Weight_grad-y).

    Example:
        >>> obj = GradTrueObjective(IDMPlanner())  # autograd
        >>> obj = GradTrueObjective(StopperPlanner(), fd_step=0.05)  # finite differences (warns)
    """

    name = "grad_true"
    Options = GradientOptions

    def __init__(self, planner: Any, **options: Any) -> None:
        super().__init__(planner, **options)
        method = self.options.method
        differentiable = bool(getattr(planner, "differentiable", False))
        has_adjoint = callable(getattr(planner, "control_gradient", None))
        if method == "autograd" and not differentiable:
            raise ValueError(f"planner {type(planner).__name__} is not differentiable: no autograd gradient")
        if method == "adjoint" and not has_adjoint:
            raise ValueError(f"planner {type(planner).__name__} has no control_gradient(inp)")
        if method == "auto":
            method = "autograd" if differentiable else "adjoint" if has_adjoint else "finite_difference"
        self.estimator = method
        if method != "autograd" and self.options.method == "auto":
            self._fall_back(method, f"planner {type(planner).__name__} is not differentiable")

    def _gradient(self, inp: PlannerInput) -> Tensor:
        o = self.options
        try:
            grad, calls, rows = control_gradient(self.planner, inp, self.estimator, o.fd_step, o.chunk_size)
        except NotImplementedError:
            if self.estimator != "adjoint":
                raise
            self._fall_back("finite_difference", f"{type(self.planner).__name__}.control_gradient is not implemented")
            grad, calls, rows = control_gradient(self.planner, inp, self.estimator, o.fd_step, o.chunk_size)
        self._count_planner(calls, rows)
        return grad

    def _weights(self, model: nn.Module, batch: SceneBatch) -> Tensor:
        """Raw weights [B, N]; NaN where unusable (zeroed and counted by the reduction)."""
        return l1_sensitivity(self._gradient(batch.true_planner_input()), batch.mask)

    def _loss(self, model: nn.Module, batch: SceneBatch) -> tuple[Tensor, dict[str, float]]:
        w = self._weights(model, batch)
        return self._weighted_nll(model.log_prob(batch), w, batch.mask, self.options)


class GradPredObjective(GradTrueObjective):
    """NLL weighted by ``E_yhat ||grad_{yhat_n} pi(yhat)||_1`` over ``k`` joint samples (Weight_grad-yhat).

    Each joint sample is its own planning problem (K = 1); the gradient is taken at the
    sample, so the weight measures the planner's sensitivity where the model puts mass.
    """

    name = "grad_pred"
    Options = GradPredOptions

    def _weights(self, model: nn.Module, batch: SceneBatch) -> Tensor:
        k = self.options.k
        with torch.no_grad():
            samples = model.sample(batch, k)  # [B, N, K, T, 2], constants here
        finite = finite_agents(samples)
        inp = per_sample_input(batch.true_planner_input(), standing_still(samples, batch))
        w = l1_sensitivity(self._gradient(inp), inp.mask)  # [B*K, N]
        w = w.view(batch.batch_size, k, -1).mean(dim=1)
        return torch.where(finite, w, torch.full_like(w, float("nan")))  # a NaN agent gets weight 0
