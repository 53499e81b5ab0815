"""Objective protocol, weight options and the weighted-NLL reduction shared by every weighted objective.

An objective holds its planner (as decision-focused-learning losses hold their solver)
and maps ``(model, batch)`` to a scalar loss plus named float terms to log::

    objective = build_objective("cf_max", planner, k=10)
    result = objective.loss(model, batch)        # a LossResult
    result.loss, result.terms                    # scalar tensor; terms["loss"], terms["nll"], ...
    result.weights                               # the raw planner-derived weights it used (or None)
    objective.name                               # the registry name it was built under
    objective.estimator                          # how the loss/weights were estimated
    objective.notes                              # user-facing notes (estimator choice), each once
    objective.stats                              # cumulative counters (ints)

A new objective subclasses :class:`Objective` and implements ``compute_loss``.

Weighted objectives (paper eq. whatif-loss) reduce as

    L = sum_{b,n valid} w_bn * (-log q(y_bn | x_b)) / (number of valid agents in the batch)

so uniform weights ``w = 1`` give the ``nll`` objective exactly. Weights are constants
(detached). Non-finite weights become 0 (counted in ``stats["nan_batches"]``); a batch
whose weights are all zero gives ``0 * sum(log q)`` (finite, zero gradient,
``stats["zero_weight_batches"]``); a batch without a valid agent gives a zero loss
(``stats["empty_batches"]``) without calling the planner.

Weight statistics (terms of every weighted objective, per batch, of the raw weights of
the valid agents, before floor and normalisation; :func:`weight_stats`):

- ``w_zero_frac``: share of zero weights; ``w_all_zero``: 1.0 when every weight is zero
  (the batch trains nothing), else 0.0;
- ``w_ess``: Kish effective sample size as a fraction of the valid count,
  ``(sum w)^2 / (n sum w^2)`` in ``[1/n, 1]`` (1: uniform, 1/n: one agent carries all the
  weight); 0.0 when every weight is zero;
- ``w_max_over_mean``: ``max w / mean w`` (1: uniform, n: one agent); NaN when all zero;
- ``event_lift``: mean weight of the valid agents whose *true* future enters the ego's
  path (:func:`enters_path`) over the mean weight of those that do not; NaN when either
  group is empty or both means are 0, inf when only the second is 0. A batch ratio is noisy and often undefined, so
  the terms also carry its pooled parts ``w_event_sum``, ``w_event_n``, ``w_other_sum``,
  ``w_other_n`` (sums and counts of the batch): averaged over an epoch's batches (a plain
  mean, like every logged term) they give the epoch's pooled lift
  ``(w_event_sum / w_event_n) / (w_other_sum / w_other_n)``, the ratio of the epoch's
  mean weights of the two groups (:func:`pooled_event_lift`).
"""

from __future__ import annotations

import abc
import logging
import math
from dataclasses import dataclass, field, fields, replace
from typing import Any, ClassVar, Literal

import torch
from torch import Tensor, nn

from capo.batch import SceneBatch
from planners.base import NO_CONFLICT, Planner, PlannerInput, PluginPlanner, as_planner, conflict_gaps

Normalize = Literal["none", "batch_mean", "sum_to_count"]
DEFAULT_LATERAL_MARGIN = 0.3  # [m] conflict-band margin of the event lift for a planner without config.lateral_margin
STAT_KEYS = ("batches", "planner_calls", "planner_rows", "zero_weight_batches", "nan_batches", "empty_batches")
log = logging.getLogger("capo")


@dataclass(frozen=True)
class NoOptions:
    """An objective without options."""


@dataclass(frozen=True)
class WeightOptions:
    """How raw weights become the weights of the NLL. Defaults are the paper's raw ``w``.

    ``floor``: ``w := max(w, floor)`` for valid agents, before normalising (so every
    agent keeps some likelihood signal). ``normalize``:

    - ``"none"``: raw weights (paper eq. whatif-loss);
    - ``"batch_mean"``: divide by the mean weight over the batch's valid agents (the
      loss is then on the scale of the NLL whatever the planner's units);
    - ``"sum_to_count"``: per scene, scale so the valid agents' weights sum to their
      count (each scene contributes like in ``nll``; all-zero scenes stay zero).
    """

    normalize: Normalize = "none"
    floor: float = 0.0  # [weight units: m/s^2 for control-based weights]

    def __post_init__(self) -> None:
        if self.normalize not in ("none", "batch_mean", "sum_to_count"):
            raise ValueError(f"normalize must be 'none', 'batch_mean' or 'sum_to_count', got {self.normalize!r}")
        if not self.floor >= 0.0:
            raise ValueError(f"floor must be >= 0, got {self.floor}")

    def apply(self, w: Tensor, valid: Tensor) -> Tensor:
        """Raw finite weights ``[B, N]`` (0 where not valid) -> the NLL's weights ``[B, N]``."""
        zero = torch.zeros_like(w)
        w = torch.where(valid, w.clamp_min(self.floor), zero)
        if self.normalize == "batch_mean":
            mean = w.sum() / valid.sum().clamp_min(1)
            return w / mean if mean > 0 else w
        if self.normalize == "sum_to_count":
            total = w.sum(dim=1, keepdim=True)
            count = valid.sum(dim=1, keepdim=True).to(w.dtype)
            return torch.where(total > 0, w * count / total.clamp_min(torch.finfo(w.dtype).tiny), zero)
        return w


def make_options(cls: type, objective: str, options: dict[str, Any]) -> Any:
    """``cls(**options)`` with a message naming the objective and its options on a bad key."""
    known = [f.name for f in fields(cls)]
    unknown = sorted(set(options) - set(known))
    if unknown:
        raise TypeError(f"objective {objective!r} has no option(s) {', '.join(unknown)}; "
                        f"its options: {', '.join(known) or '(none)'}")
    return cls(**options)


# --- helpers shared by the objectives ----------------------------------------------------------


def zero_loss(model: nn.Module) -> Tensor:
    """A scalar 0 connected to every parameter (backward gives zero gradients)."""
    params = [p for p in model.parameters() if p.requires_grad]
    if not params:
        return torch.zeros(())
    return sum((0.0 * p.sum() for p in params), torch.zeros((), dtype=params[0].dtype))


def per_sample_input(inp: PlannerInput, futures: Tensor) -> PlannerInput:
    """One planning problem per joint sample: ``futures [B, N, K, T, 2]`` -> ``B*K`` scenes with K = 1.

    Scene-major (row ``b*K + k``). A planner given ``[B, N, K, T, 2]`` would plan against
    the worst case over the K samples; ``pi(yhat_k)`` needs each sample on its own.
    """
    b, n, k = futures.shape[:3]
    fut = futures.transpose(1, 2).reshape(b * k, n, 1, *futures.shape[3:])
    rep = lambda x: x.repeat_interleave(k, dim=0)  # noqa: E731
    return PlannerInput(ego=rep(inp.ego), agents=rep(inp.agents), futures=fut, mask=rep(inp.mask), road=inp.road)


def log_prob_of(model: nn.Module, batch: SceneBatch, futures: Tensor) -> Tensor:
    """``log q(futures | x)`` ``[B, N, K]`` for futures ``[B, N, K, T, 2]`` held fixed.

    Uses the model's ``log_prob_futures`` when it has one (R2P2), else ``log_prob`` once
    per sample on a batch whose ``agents_future`` is that sample.
    """
    fn = getattr(model, "log_prob_futures", None)
    if fn is not None:
        return fn(batch, futures)
    return torch.stack([model.log_prob(replace(batch, agents_future=futures[:, :, j]))
                        for j in range(futures.shape[2])], dim=2)


def logged_nll(model: nn.Module, batch: SceneBatch) -> float:
    """Mean ``-log q(y_n | x)`` over valid agents, without a graph (for logging)."""
    with torch.no_grad():
        logq = model.log_prob(batch)
    valid = batch.mask
    return float(-torch.where(valid, logq, torch.zeros_like(logq)).sum() / valid.sum().clamp_min(1))


def finite_agents(samples: Tensor) -> Tensor:
    """``[B, N]`` bool: every sample of the agent is finite. ``samples [B, N, K, T, 2]``."""
    return torch.isfinite(samples).flatten(2).all(dim=-1)


def standing_still(samples: Tensor, batch: SceneBatch) -> Tensor:
    """Samples with non-finite agents replaced by the agent standing still (planner-safe input)."""
    bad = ~finite_agents(samples)
    if not bad.any():
        return samples
    still = batch.agents_now[:, :, None, None, :].to(samples.dtype).expand_as(samples)
    return torch.where(bad[:, :, None, None, None], still.nan_to_num(0.0, 0.0, 0.0), samples)


def lateral_margin_of(planner: Any) -> float:
    """The planner's ``config.lateral_margin`` (every built-in has one, 0.3 m), else ``DEFAULT_LATERAL_MARGIN``."""
    inner = planner.inner if isinstance(planner, PluginPlanner) else planner
    margin = getattr(getattr(inner, "config", None), "lateral_margin", None)
    return float(margin) if isinstance(margin, (int, float)) and math.isfinite(margin) else DEFAULT_LATERAL_MARGIN


def enters_path(batch: SceneBatch, lateral_margin: float = DEFAULT_LATERAL_MARGIN) -> Tensor:
    """``[B, N]`` bool: the valid agent's *true* future enters the ego's path within the horizon.

    A point of ``batch.agents_future`` (steps 1..T, not the current position) lies in the
    conflict band of :meth:`planners.base.RoadSpec.band` (``lateral_margin`` beside the
    ego footprint) and ahead of the ego's current front bumper: the points
    :func:`planners.base.conflict_gaps` reports as conflicts.
    """
    gaps = conflict_gaps(batch.true_planner_input(), lateral_margin)  # [B, N, 1, T + 1], step 0 = now
    return (gaps[..., 1:] < NO_CONFLICT).flatten(2).any(dim=-1) & batch.mask


def weight_stats(w: Tensor, valid: Tensor, event: Tensor | None = None) -> dict[str, float]:
    """The weight statistics of the module docstring for raw finite weights ``w [B, N]`` (0 where not valid).

    ``event [B, N]`` bool (agents entering the ego's path) adds the event-lift terms.
    """
    wv = w[valid].to(torch.float64)
    n = wv.numel()
    total, square = float(wv.sum()), float((wv * wv).sum())
    zero = n == 0 or not bool((wv != 0).any())
    terms = {
        "w_zero_frac": float((wv == 0).to(torch.float64).mean()) if n else 1.0,
        "w_all_zero": 1.0 if zero else 0.0,
        "w_ess": 0.0 if zero or square <= 0.0 else total * total / (n * square),
        "w_max_over_mean": math.nan if zero or total <= 0.0 else float(wv.max()) * n / total,
    }
    if event is not None:
        ev = event[valid]
        w_event, w_other = wv[ev], wv[~ev]
        terms.update(w_event_sum=float(w_event.sum()), w_event_n=float(w_event.numel()),
                     w_other_sum=float(w_other.sum()), w_other_n=float(w_other.numel()))
        terms["event_lift"] = pooled_event_lift(terms)
    return terms


def pooled_event_lift(terms: dict[str, float]) -> float:
    """``(w_event_sum / w_event_n) / (w_other_sum / w_other_n)`` of (averaged) terms.

    NaN when a group is empty or both groups' weights are all zero (or the terms are
    missing); inf when only the agents that do not enter the path have zero weight.
    """
    try:
        event_n, other_n, other = terms["w_event_n"], terms["w_other_n"], terms["w_other_sum"]
        event = terms["w_event_sum"]
    except KeyError:
        return math.nan
    if not (event_n > 0 and other_n > 0) or (event <= 0 and other <= 0):
        return math.nan
    return math.inf if other <= 0 else (event / event_n) / (other / other_n)


def epoch_weight_terms(means: dict[str, float]) -> dict[str, float]:
    """Terms an epoch's log row derives from the batch means of the weight terms (empty for an unweighted objective).

    ``event_lift``: :func:`pooled_event_lift` of the means; ``degenerate``: 1.0 when every
    batch of the epoch had all-zero weights (``w_all_zero`` averaged to 1: the objective
    trained nothing, the row shows the untrained model), else 0.0.
    """
    out: dict[str, float] = {}
    if "w_event_n" in means:
        out["event_lift"] = pooled_event_lift(means)
    if "w_all_zero" in means:
        out["degenerate"] = 1.0 if means["w_all_zero"] >= 1.0 else 0.0
    return out


def require_likelihood(objective: str, model: Any) -> None:
    if not getattr(model, "has_likelihood", False) or not callable(getattr(model, "log_prob", None)):
        raise TypeError(f"objective {objective!r} trains a likelihood model (has_likelihood, log_prob(batch) "
                        f"[B, N]); got {type(model).__name__}")


@dataclass(frozen=True)
class RawWeights:
    """A batch's raw planner-derived weights, as the weighted NLL takes them.

    ``w [B, N]`` (NaN where unusable), ``nan`` (non-finite inputs were found upstream, for
    ``stats["nan_batches"]``), ``terms`` (extra log terms of the computation, e.g. ``unique_frac``).
    """

    w: Tensor
    nan: bool = False
    terms: dict[str, float] = field(default_factory=dict)


@dataclass(frozen=True)
class LossResult:
    """What :meth:`Objective.loss` gives for one batch.

    ``loss``: the scalar loss (with its graph); ``terms``: named floats to log, always with
    ``loss``, ``nll`` and ``planner_calls``; ``weights``: the raw planner-derived weights the
    loss used (computed for this batch or passed in), None for an objective without them or
    a batch without a valid agent.
    """

    loss: Tensor
    terms: dict[str, float]
    weights: RawWeights | None = None


# --- the base class ---------------------------------------------------------------------------


class Objective(abc.ABC):
    """Base of every objective: ``Objective(planner, **options)``, ``loss(model, batch)``.

    Subclasses implement ``compute_loss`` (and may override ``empty_loss``, the loss of a
    batch without a valid agent). Class attributes: ``predictor`` (the predictor it
    trains by default), ``Options`` (frozen dataclass of its options), ``metric_key``
    (the term a held-out evaluation should select on), ``samples_option`` (the option
    that ``TrainConfig.k`` sets, if any). Instances: ``name`` (the registry name given by
    ``build_objective``; the class name otherwise), ``planner`` (a
    :class:`planners.base.Planner`), ``options``, ``estimator`` (str), ``notes`` (each
    user-facing note once, also logged to the ``capo`` logger), ``stats`` (cumulative
    ints, keys ``STAT_KEYS``).
    """

    predictor: ClassVar[str] = "r2p2"  # the model family it trains (a registered predictor name)
    # How tables show it (capo.plugin_info): label, LaTeX label, group ("baseline" / "ours" /
    # "other") and position (lower first; unset = after the built-ins, by name).
    label: ClassVar[str | None] = None
    latex: ClassVar[str | None] = None
    group: ClassVar[str] = "other"
    order: ClassVar[float] = float("inf")
    # True for the plain likelihood of its model family: the grid pretrains that family with it
    likelihood_of_family: ClassVar[bool] = False
    Options: ClassVar[type] = NoOptions
    metric_key: ClassVar[str] = "loss"
    samples_option: ClassVar[str | None] = None

    def __init__(self, planner: Planner, *, name: str | None = None, **options: Any) -> None:
        self.name = name or type(self).__name__
        self.planner = as_planner(planner)
        self.options = make_options(self.Options, self.name, options)
        self.estimator = "likelihood"
        self.notes: list[str] = []
        self.stats: dict[str, int] = {k: 0 for k in STAT_KEYS}

    def set_options(self, **options: Any) -> None:
        """Replace some options (e.g. the sample count from a training config)."""
        current = {f.name: getattr(self.options, f.name) for f in fields(self.options)}
        self.options = make_options(self.Options, self.name, {**current, **options})

    def check_model(self, model: Any) -> None:
        """Raise ``TypeError`` when ``model`` is not a predictor this objective can train."""
        require_likelihood(self.name, model)

    def loss(self, model: nn.Module, batch: SceneBatch, weights: RawWeights | None = None) -> LossResult:
        """The :class:`LossResult` of a training batch (``batch.agents_future`` set).

        ``weights``: raw weights computed earlier for this batch (a :class:`PlannerWeightedObjective`
        only, from its :class:`WeightCache`); the planner is then not called.
        """
        self.check_model(model)
        if batch.agents_future is None:
            raise ValueError(f"objective {self.name!r} needs a training batch (agents_future)")
        if weights is not None and not isinstance(self, PlannerWeightedObjective):
            raise TypeError(f"objective {self.name!r} has no planner-derived weights to reuse")
        self.stats["batches"] += 1
        calls = self.stats["planner_calls"]
        if not bool(batch.mask.any()):
            self.stats["empty_batches"] += 1
            loss, terms = self.empty_loss(model, batch)
            used = None
        else:
            loss, terms, used = self._valid_batch_loss(model, batch, weights)
        terms["loss"] = float(loss.detach())
        terms["planner_calls"] = float(self.stats["planner_calls"] - calls)
        return LossResult(loss, terms, used)

    def _valid_batch_loss(self, model: nn.Module, batch: SceneBatch,
                          weights: RawWeights | None) -> tuple[Tensor, dict[str, float], RawWeights | None]:
        """(loss, terms, raw weights used) of a batch with at least one valid agent."""
        loss, terms = self.compute_loss(model, batch)
        return loss, terms, None

    def weight_cache(self, frames: int, slots: int, refresh: int) -> WeightCache | None:
        """A cache of this objective's raw weights for a data set of ``frames`` frames and ``slots`` agent
        slots under ``TrainConfig.weight_refresh = refresh``; None when there is nothing to reuse."""
        return None

    @abc.abstractmethod
    def compute_loss(self, model: nn.Module, batch: SceneBatch) -> tuple[Tensor, dict[str, float]]:
        """(scalar loss, terms with at least ``nll``) of a batch with at least one valid agent."""

    def empty_loss(self, model: nn.Module, batch: SceneBatch) -> tuple[Tensor, dict[str, float]]:
        """Loss of a batch without a valid agent: zero, with zero gradients."""
        return zero_loss(model), {"nll": 0.0}

    # --- for subclasses -------------------------------------------------------------------------

    def note(self, message: str) -> None:
        """Keep a user-facing note (e.g. the estimator choice) once, and log it once."""
        message = f"objective {self.name!r}: {message}"
        if message not in self.notes:
            self.notes.append(message)
            log.info(message)

    def count_planner(self, calls: int, rows: int) -> None:
        """Add planner calls and scenes planned to ``stats``."""
        self.stats["planner_calls"] += int(calls)
        self.stats["planner_rows"] += int(rows)

    def path_events(self, batch: SceneBatch) -> Tensor:
        """``[B, N]`` bool: valid agents whose true future enters the ego's path (with the planner's margin)."""
        return enters_path(batch, lateral_margin_of(self.planner))

    def weighted_nll(self, logq: Tensor, w: Tensor, valid: Tensor, options: WeightOptions,
                      nan: bool = False, event: Tensor | None = None) -> tuple[Tensor, dict[str, float]]:
        """``sum w (-log q) / valid count`` with the bad-input rules of the module docstring.

        ``logq, w, valid``: ``[B, N]``; ``nan`` flags non-finite inputs found upstream;
        ``event [B, N]`` the agents entering the ego's path (:meth:`path_events`).
        Terms: ``nll`` (unweighted mean), ``w_mean``, ``w_max`` and the statistics of
        :func:`weight_stats` (raw weights of valid agents, before floor and normalisation).
        """
        w = w.detach().to(logq.dtype)
        finite = torch.isfinite(w)
        if nan or bool((valid & ~finite).any()):
            self.stats["nan_batches"] += 1
        raw = torch.where(valid & finite, w, torch.zeros_like(w))
        nll = torch.where(valid, -logq, torch.zeros_like(logq))
        count = valid.sum().clamp_min(1)
        raw_valid = raw[valid]
        terms = {
            "nll": float(nll.detach().sum() / count),
            "w_mean": float(raw_valid.mean()) if raw_valid.numel() else 0.0,
            "w_max": float(raw_valid.max()) if raw_valid.numel() else 0.0,
            **weight_stats(raw, valid, event),
        }
        weights = options.apply(raw, valid & finite)  # a NaN agent stays at 0, floor or not
        positive = weights > 0
        if not bool(positive.any()):
            self.stats["zero_weight_batches"] += 1
            return 0.0 * nll.nan_to_num(0.0, 0.0, 0.0).sum(), terms
        loss = (weights * torch.where(positive, nll, torch.zeros_like(nll))).sum() / count
        return loss, terms


class PlannerWeightedObjective(Objective):
    """A weighted NLL whose raw weights come from the planner (``grad_*``, ``cf_*``): ``raw_weights``.

    The weights are constants of the loss, so a trainer may compute them for a frame once and
    reuse them for a while (``TrainConfig.weight_refresh``): :meth:`weight_cache` gives the
    cache, :meth:`WeightCache.loss` answers from it or computes and keeps what
    ``loss(model, batch)`` used (``LossResult.weights``); ``loss(model, batch, weights=...)``
    skips the planner.
    """

    @abc.abstractmethod
    def raw_weights(self, model: nn.Module, batch: SceneBatch) -> RawWeights:
        """Raw weights of a batch with at least one valid agent (calls the planner)."""

    def compute_loss(self, model: nn.Module, batch: SceneBatch) -> tuple[Tensor, dict[str, float]]:
        return self.loss_with_weights(model, batch, self.raw_weights(model, batch))

    def _valid_batch_loss(self, model: nn.Module, batch: SceneBatch,
                          weights: RawWeights | None) -> tuple[Tensor, dict[str, float], RawWeights | None]:
        weights = weights if weights is not None else self.raw_weights(model, batch)
        loss, terms = self.loss_with_weights(model, batch, weights)
        return loss, terms, weights

    def loss_with_weights(self, model: nn.Module, batch: SceneBatch,
                          weights: RawWeights) -> tuple[Tensor, dict[str, float]]:
        """The weighted NLL of a batch with raw weights ``weights.w [B, N]`` given."""
        loss, terms = self.weighted_nll(model.log_prob(batch), weights.w, batch.mask, self.options,
                                        nan=weights.nan, event=self.path_events(batch))
        terms.update(weights.terms)
        return loss, terms

    def weight_cache(self, frames: int, slots: int, refresh: int) -> WeightCache | None:
        return None if refresh == 1 else WeightCache(frames, slots, refresh)


class WeightCache:
    """Raw planner-derived weights per frame of one data set and the pass each was computed in.

    The rule of ``TrainConfig.weight_refresh`` (``R`` passes): a frame drawn in pass ``p`` reuses
    its weights when they were computed in pass ``p - p % R`` or later (``R = 0``: in any pass),
    else the batch is recomputed. Weights are constants of the weighted NLL, so reusing them
    changes only which model state they were computed with (at most ``R`` passes old).
    """

    def __init__(self, frames: int, slots: int, refresh: int) -> None:
        if refresh < 0:
            raise ValueError(f"weight_refresh must be >= 0, got {refresh}")
        self.refresh = refresh
        self.w = torch.zeros(frames, slots, dtype=torch.float64)  # [frames, N] raw weights (NaN kept)
        self.nan = torch.zeros(frames, dtype=torch.bool)  # the frame's batch saw non-finite inputs
        self.computed = torch.full((frames,), -1, dtype=torch.int64)  # pass of the last computation; -1 never
        self.hits = self.misses = 0

    def _oldest_allowed(self, current_pass: int) -> int:
        return 0 if self.refresh == 0 else current_pass - current_pass % self.refresh

    def get(self, frames: Tensor, slots: Tensor, current_pass: int) -> RawWeights | None:
        """Cached weights ``[B, N']`` of ``frames [B]`` at ``slots [N']``, or ``None`` when any is due."""
        if bool((self.computed[frames] < self._oldest_allowed(current_pass)).any()):
            self.misses += 1
            return None
        self.hits += 1
        return RawWeights(self.w[frames][:, slots], nan=bool(self.nan[frames].any()))

    def put(self, frames: Tensor, slots: Tensor, raw: RawWeights, current_pass: int) -> None:
        """Store a batch's computed weights ``raw.w [B, N']`` (masked slots are never read back)."""
        self.w[frames] = 0.0
        self.w[frames[:, None], slots[None, :]] = raw.w.detach().to(torch.float64)
        self.nan[frames] = raw.nan
        self.computed[frames] = current_pass

    def loss(self, objective: PlannerWeightedObjective, model: nn.Module, batch: SceneBatch, frames: Tensor,
             slots: Tensor, current_pass: int) -> LossResult:
        """``objective.loss`` of ``batch`` (the frames ``frames [B]`` of the cached data set, its agent
        slots ``slots [N']``), reusing the cached weights when allowed, else computing and keeping them.
        Adds the term ``weights_reused`` (1.0 or 0.0)."""
        cached = self.get(frames, slots, current_pass)
        result = objective.loss(model, batch, weights=cached)
        if cached is None and result.weights is not None:
            self.put(frames, slots, result.weights, current_pass)
        return replace(result, terms={**result.terms, "weights_reused": 0.0 if cached is None else 1.0})
