r"""``grad_pred`` (Weight_grad-yhat) and ``grad_true`` (Weight_grad-y): NLL weighted by the planner's local sensitivity.

.. math::
    w^{\text{true}}_n = \|\nabla_{y_n} \pi(y)\|_1, \qquad
    w^{\text{pred}}_n = \mathbb{E}_{\hat y \sim q} \|\nabla_{\hat y_n} \pi(\hat y)\|_1,

the 1-norm summing ``|d u / d y_{n,t,xy}|`` over the T steps and both coordinates, then
the weighted NLL of :mod:`capo.objectives.base`. The paper's gradient baselines (after
Ivanovic et al. 2021) assume a differentiable planner; the estimator is picked by
:func:`capo.objectives.estimators.choose_estimator` from what the planner declares:

- ``"autograd"``: ``planner.differentiable`` -> ``torch.autograd.grad`` of ``plan``;
- ``"sensitivity"``: ``planner.has_control_gradient`` -> ``planner.control_gradient(inp)``
  ``[B, N, K, T, 2]`` (e.g. the MPC's KKT sensitivity of its solution);
- ``"smoothed"``: the gradient of the *smoothed* planner
  :math:`\nabla_{y_n} \mathbb{E}_v[\pi(y_n + \delta v)]`, ``v`` uniform in the unit ball
  of the agent's ``d = 2T`` coordinates, ``delta = smooth_sigma * sqrt(d)`` (each
  coordinate then spreads by about ``smooth_sigma``, as under
  :math:`\mathcal{N}(0, \sigma^2 I)`). Estimated with ``d`` antithetic pairs along the
  rows ``e_m = sqrt(d) q_m`` of a Haar-random orthogonal matrix (fixed seed per batch):

  .. math:: \hat g = \frac{1}{d} \sum_m \frac{\pi(y + \sigma e_m) - \pi(y - \sigma e_m)}{2 \sigma} e_m,

  unbiased for that smoothed gradient (each ``q_m`` is uniform on the sphere), and exact
  for a smooth planner as ``sigma -> 0`` (``sum_m e_m e_m^T = d I``). ``4 T`` rows per
  agent, as central differences, through the counterfactual engine. This is the
  estimator of a black-box planner (``stopper``): a step of centimetres never changes a
  piecewise-constant planner's decision, a spread of ``smooth_sigma = 0.5`` m does when
  the agent is near a threshold (the edge of the conflict band, a braking distance), so
  the weight is the *smoothed sensitivity* of the decision, not the almost-everywhere
  zero gradient;
- ``"finite_difference"``: central differences with step ``fd_step`` over each valid
  agent's ``T * 2`` coordinates, every perturbed problem batched through the
  counterfactual engine (``4 T`` rows per agent, de-duplicated, chunked). A piecewise
  constant planner (``stopper``) gives zero almost everywhere and ``jump / (2 h)``
  where a perturbation crosses a threshold (requested explicitly only).

``method="auto"`` picks the first that applies, in that order, and notes it
(``objective.notes``) when it is not autograd.
"""

from __future__ import annotations

import abc
import math
from dataclasses import dataclass, replace
from typing import Any, ClassVar, Literal

import torch
from torch import Tensor, nn

from capo.batch import SceneBatch
from capo.counterfactual import DEFAULT_CHUNK, swap_controls
from capo.objectives.base import (
    PlannerWeightedObjective,
    RawWeights,
    WeightOptions,
    finite_agents,
    per_sample_input,
    standing_still,
)
from capo.objectives.estimators import choose_estimator, estimator_note, planner_label
from planners.base import Planner, PlannerInput, as_planner

Method = Literal["auto", "autograd", "sensitivity", "smoothed", "finite_difference"]
METHODS = ("autograd", "sensitivity", "smoothed", "finite_difference")


@dataclass(frozen=True)
class GradientOptions(WeightOptions):
    """Options of :class:`GradTrueObjective` (plus the weight options)."""

    method: Method = "auto"
    fd_step: float = 0.05  # [m] central-difference step on each coordinate
    smooth_sigma: float = 0.5  # [m] per-coordinate spread of the smoothed estimator
    smooth_seed: int = 0  # seed of the smoothed estimator's directions (one draw per batch)
    smooth_directions: int = 0  # [-] antithetic pairs of the smoothed estimator; 0 = all 2T (an
    # orthogonal basis); M < 2T takes M of its directions (still unbiased, noisier, 2T/M x cheaper)
    chunk_size: int = DEFAULT_CHUNK  # [scenes] per planner call (finite differences, smoothed)

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.method not in ("auto", *METHODS):
            raise ValueError(f"method must be auto, {', '.join(METHODS)}, got {self.method!r}")
        if not self.fd_step > 0:
            raise ValueError(f"fd_step must be > 0 m, got {self.fd_step}")
        if not self.smooth_sigma > 0:
            raise ValueError(f"smooth_sigma must be > 0 m, got {self.smooth_sigma}")
        if self.smooth_directions < 0:
            raise ValueError(f"smooth_directions must be >= 0, got {self.smooth_directions}")


@dataclass(frozen=True)
class GradPredOptions(GradientOptions):
    """Options of :class:`GradPredObjective`."""

    k: int = 4  # [samples] joint samples over which the gradient norm is averaged

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.k < 1:
            raise ValueError(f"k must be >= 1, got {self.k}")


def smoothing_directions(d: int, seed: int, dtype: torch.dtype = torch.float64) -> Tensor:
    """``[d, d]`` rows ``sqrt(d) q_m`` of a Haar-random orthogonal matrix (QR of a Gaussian, signs fixed)."""
    g = torch.Generator().manual_seed(int(seed))
    q, r = torch.linalg.qr(torch.randn(d, d, generator=g, dtype=torch.float64))
    q = q * torch.sign(torch.diagonal(r))[None, :]  # Haar measure: the sign convention of R removed
    return (q.T * math.sqrt(d)).to(dtype)


def control_gradient(planner: Planner, inp: PlannerInput, method: str, fd_step: float = 0.05,
                     chunk_size: int = DEFAULT_CHUNK, smooth_sigma: float = 0.5,
                     smooth_seed: int = 0, smooth_directions: int = 0) -> tuple[Tensor, int, int]:
    """``d u / d futures`` for K = 1 inputs: (gradient [B, N, T, 2], planner calls, scenes planned).

    ``method`` is ``"autograd"``, ``"sensitivity"``, ``"smoothed"`` or ``"finite_difference"``
    (see module docstring). ``smooth_directions`` M in (0, 2T) uses M of the smoothed
    estimator's 2T orthogonal directions, ``(1/M) sum_{m<M} D_m e_m`` (unbiased, since
    ``E[e_m e_m^T] = I`` for each direction of a Haar-random basis).
    """
    planner = as_planner(planner)
    b = inp.batch_size
    if method == "autograd":
        fut = inp.futures.detach().clone().requires_grad_(True)
        with torch.enable_grad():
            u = planner.plan(replace(inp, futures=fut))
            grad = torch.autograd.grad(u.sum(), fut, allow_unused=True)[0] if u.requires_grad else None
        return (torch.zeros_like(fut) if grad is None else grad)[:, :, 0].detach(), 1, b
    if method == "sensitivity":
        return planner.control_gradient(inp)[:, :, 0], 1, b
    t = inp.futures.shape[3]
    if method == "smoothed":
        d = 2 * t
        m = smooth_directions if 0 < smooth_directions < d else d
        e = smoothing_directions(d, smooth_seed, inp.futures.dtype)[:m]  # [m, d], row = e_m
        shifts = smooth_sigma * e.view(m, t, 2)
        res = swap_controls(planner, inp, inp.futures[:, :, :1] + torch.cat([shifts, -shifts]), chunk_size)
        diff = (res.u_cf[..., :m] - res.u_cf[..., m:]) / (2.0 * smooth_sigma)  # [B, N, m]
        grad = diff.to(e.dtype) @ e / m
        return grad.view(*grad.shape[:2], t, 2), res.planner_calls, res.unique_rows
    if method != "finite_difference":
        raise ValueError(f"unknown gradient method {method!r}")
    unit = fd_step * torch.eye(2 * t, dtype=inp.futures.dtype).view(2 * t, t, 2)
    shifts = torch.cat([unit, -unit])  # [4T, T, 2]: +h then -h on each coordinate
    res = swap_controls(planner, inp, inp.futures[:, :, :1] + shifts, chunk_size)
    diff = (res.u_cf[..., : 2 * t] - res.u_cf[..., 2 * t:]) / (2.0 * fd_step)  # [B, N, 2T]
    return diff.view(*diff.shape[:2], t, 2), res.planner_calls, res.unique_rows


def l1_sensitivity(grad: Tensor, mask: Tensor) -> Tensor:
    """``||d u / d y_n||_1`` per agent: ``grad [B, N, T, 2]`` -> ``[B, N]``, 0 where masked."""
    w = grad.abs().sum(dim=(-2, -1))
    return torch.where(mask, w, torch.zeros_like(w))


class GradientObjective(PlannerWeightedObjective):
    """NLL weighted by the L1 norm of the planner's control gradient; subclasses implement ``sensitivities``."""

    Options = GradientOptions
    estimators: ClassVar[tuple[str, ...]] = METHODS

    def __init__(self, planner: Planner, **options: Any) -> None:
        super().__init__(planner, **options)
        self.estimator = choose_estimator(self.planner, self.options.method, self.estimators)
        note = estimator_note(self.planner, self.estimator)
        if note and self.options.method == "auto":
            self.note(note)

    @abc.abstractmethod
    def sensitivities(self, model: nn.Module, batch: SceneBatch) -> Tensor:
        """Raw weights [B, N]; NaN where unusable (zeroed and counted by the reduction)."""

    def raw_weights(self, model: nn.Module, batch: SceneBatch) -> RawWeights:
        return RawWeights(self.sensitivities(model, batch))

    def gradient(self, inp: PlannerInput) -> Tensor:
        """``d u / d futures`` ``[B, N, T, 2]`` of K = 1 problems with the objective's estimator (counted).

        The smoothed estimator draws its directions from ``smooth_seed`` and the batch count,
        so every batch gets its own fixed draw and a run is reproducible.
        """
        o = self.options

        def run() -> tuple[Tensor, int, int]:
            seed = o.smooth_seed * 1_000_003 + self.stats["batches"]
            return control_gradient(self.planner, inp, self.estimator, o.fd_step, o.chunk_size,
                                    o.smooth_sigma, seed, o.smooth_directions)

        try:
            grad, calls, rows = run()
        except NotImplementedError:  # a plugin's control_gradient that turns out not to be implemented
            if self.estimator != "sensitivity":
                raise
            self.estimator = "smoothed"
            self.note(f"{planner_label(self.planner)}.control_gradient is not implemented; "
                      "using the smoothed estimator")
            grad, calls, rows = run()
        self.count_planner(calls, rows)
        return grad


class GradTrueObjective(GradientObjective):
    """NLL weighted by ``||grad_{y_n} pi(y)||_1`` at the true futures (Table II, Weight_grad-y).

    Example:
        >>> obj = build_objective("grad_true", IDMPlanner())  # autograd
        >>> obj = build_objective("grad_true", StopperPlanner())  # smoothed differences, 0.5 m (noted)
    """

    label = "R2P2 Weight_grad-y"
    latex = r"R2P2 Weight$_{\nabla \mathbf{y}}$"
    group = "baseline"
    order = 3

    def sensitivities(self, model: nn.Module, batch: SceneBatch) -> Tensor:
        return l1_sensitivity(self.gradient(batch.true_planner_input()), batch.mask)


class GradPredObjective(GradientObjective):
    """NLL weighted by ``E_yhat ||grad_{yhat_n} pi(yhat)||_1`` over ``k`` joint samples (Weight_grad-yhat).

    Each joint sample is its own planning problem (K = 1); the gradient is taken at the
    sample, so the weight measures the planner's sensitivity where the model puts mass.
    """

    label = "R2P2 Weight_grad-yhat"
    latex = r"R2P2 Weight$_{\nabla \hat{\mathbf{y}}}$"
    group = "baseline"
    order = 2
    Options = GradPredOptions

    def sensitivities(self, model: nn.Module, batch: SceneBatch) -> Tensor:
        k = self.options.k
        with torch.no_grad():
            samples = model.sample(batch, k)  # [B, N, K, T, 2], constants here
        finite = finite_agents(samples)
        inp = per_sample_input(batch.true_planner_input(), standing_still(samples, batch))
        w = l1_sensitivity(self.gradient(inp), inp.mask)  # [B*K, N]
        w = w.view(batch.batch_size, k, -1).mean(dim=1)
        return torch.where(finite, w, torch.full_like(w, float("nan")))  # a NaN agent gets weight 0
