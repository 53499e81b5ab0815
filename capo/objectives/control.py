r"""``control_error`` (the paper's R2P2 Gain_pi1): expected control error of the model's joint samples.

.. math::
    \mathcal{L}(\theta) = \mathbb{E}_{\hat y \sim q_\theta(\cdot | x)} |\pi(y) - \pi(\hat y)|,

with :math:`\hat y` a joint sample of every agent and :math:`\pi(\hat y)` the planner's
control on that sample alone (K = 1 per planning problem), estimated with ``k`` samples.

Two estimators, picked from the planner by :func:`capo.objectives.estimators.choose_estimator`:

- ``"autograd"`` (``planner.differentiable``): reparameterised samples through
  ``planner.plan`` with autograd, ``mean_k |u - pi(yhat_k)|``;
- ``"score_function"`` (any other planner, a black box). The paper gives no estimator
  for non-differentiable planners; this one is ours. With ``c_k = |u - pi(yhat_k)|``
  (no gradient), ``log q_k = sum_n log q(yhat_kn | x)`` over valid agents (samples held
  fixed) and the leave-one-out baseline ``b_k = mean_{j != k} c_j``, the surrogate

  .. math:: S(\theta) = \frac{1}{K} \sum_k (c_k - b_k) \log q_\theta(\hat y_k | x)

  has :math:`\nabla S` an unbiased estimate of :math:`\nabla \mathbb{E}[c]` (the baseline
  of sample k does not depend on sample k). ``S`` itself is not the control error, so the
  term ``control_error`` (the mean ``c_k``) is the value to monitor and select on
  (``metric_key``). ``baseline="none"`` uses ``b_k = 0`` (higher variance).

Scenes without a valid agent and scenes with a non-finite sample (counted in
``stats["nan_batches"]``) are left out of the mean; the loss is averaged over the rest.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass
from typing import Any, ClassVar, Literal

import torch
from torch import Tensor, nn

from capo.batch import SceneBatch
from capo.counterfactual import DEFAULT_CHUNK, plan_in_chunks
from capo.objectives.base import (
    Objective,
    finite_agents,
    log_prob_of,
    logged_nll,
    per_sample_input,
    standing_still,
    zero_loss,
)
from capo.objectives.estimators import choose_estimator, estimator_note
from planners.base import Planner


@dataclass(frozen=True)
class ControlErrorOptions:
    """Options of :class:`ControlErrorObjective`."""

    k: int = 4  # [samples] joint samples per scene
    baseline: Literal["leave_one_out", "none"] = "leave_one_out"  # score-function control variate
    chunk_size: int = DEFAULT_CHUNK  # [scenes] per planner call (score function)

    def __post_init__(self) -> None:
        if self.k < 1:
            raise ValueError(f"k must be >= 1, got {self.k}")
        if self.baseline not in ("leave_one_out", "none"):
            raise ValueError(f"baseline must be 'leave_one_out' or 'none', got {self.baseline!r}")


class ControlErrorObjective(Objective):
    """E |pi(y) - pi(yhat)| over joint samples; reparameterised or score-function (see module docstring).

    Example:
        >>> obj = ControlErrorObjective(IDMPlanner(), k=4)
        >>> obj.loss(model, batch).terms["control_error"]  # m/s^2
    """

    label = "R2P2 Gain_pi1"
    latex = r"R2P2 Gain$_{\pi 1}$"
    group = "baseline"
    order = 1
    Options = ControlErrorOptions
    metric_key = "control_error"
    samples_option = "k"

    estimators: ClassVar[tuple[str, ...]] = ("autograd", "score_function")

    def __init__(self, planner: Planner, **options: Any) -> None:
        super().__init__(planner, **options)
        self.estimator = choose_estimator(self.planner, "auto", self.estimators)
        note = estimator_note(self.planner, self.estimator)
        if note:
            self.note(note)

    def compute_loss(self, model: nn.Module, batch: SceneBatch) -> tuple[Tensor, dict[str, float]]:
        o: ControlErrorOptions = self.options
        b = batch.batch_size
        true_inp = batch.true_planner_input()
        with torch.no_grad():
            u = self.planner.plan(true_inp).detach()  # [B]
        self.count_planner(1, b)
        score = self.estimator == "score_function"
        with torch.no_grad() if score else contextlib.nullcontext():
            samples = model.sample(batch, o.k)  # [B, N, K, T, 2]
        ok_agents = finite_agents(samples) | ~batch.mask
        scenes = batch.mask.any(dim=1) & ok_agents.all(dim=1)  # [B]
        if not bool(ok_agents.all()):
            self.stats["nan_batches"] += 1
        samples = standing_still(samples, batch)  # planner-safe; those scenes are left out below
        inp = per_sample_input(true_inp, samples)
        if score:
            u_hat, calls = plan_in_chunks(self.planner, inp.index, b * o.k, o.chunk_size)
            self.count_planner(calls, b * o.k)
        else:
            u_hat = self.planner.plan(inp)
            self.count_planner(1, b * o.k)
        cost = (u[:, None].to(u_hat.dtype) - u_hat.view(b, o.k)).abs()  # [B, K]
        cost = torch.where(scenes[:, None], cost, torch.zeros_like(cost))
        n_scenes = scenes.sum().clamp_min(1)
        control_error = cost.detach().sum() / (n_scenes * o.k)
        terms = {"nll": logged_nll(model, batch), "control_error": float(control_error)}
        if not bool(scenes.any()):  # every scene had a non-finite sample (counted above)
            return zero_loss(model), terms
        if not score:
            return cost.sum() / (n_scenes * o.k), terms
        logq = log_prob_of(model, batch, samples.detach())  # [B, N, K], the score function's log q
        logq = torch.where(batch.mask[:, :, None], logq, torch.zeros_like(logq)).sum(dim=1)  # [B, K]
        c = cost.detach().to(logq.dtype)
        if o.baseline == "leave_one_out" and o.k > 1:
            c = c - (c.sum(dim=1, keepdim=True) - c) / (o.k - 1)
        advantage = torch.where(scenes[:, None], c, torch.zeros_like(c))
        surrogate = (advantage * torch.where(scenes[:, None], logq, torch.zeros_like(logq))).sum() / (n_scenes * o.k)
        return surrogate, terms
