"""Training loop: Adam on one objective for a fixed budget, held-out scoring, one documented selection rule.

Budget: ``steps > 0`` trains exactly that many optimisation steps (reshuffling the
training frames every pass), so every arm of a comparison gets the same number of
updates; ``steps = 0`` trains ``epochs`` passes. A step whose loss or gradient norm is not
finite is skipped; it still counts against the budget.

Held-out scoring runs every ``eval_every`` steps (every epoch when 0) under
``torch.no_grad`` with a fixed RNG seed, on episodes held out from training (the split is
by episode, :meth:`capo.data.FrameDataset.split`). It gives the learning curve and, for
some rules, the selection. Selection rules (``select_on``):

- ``"last"``: the final state. No arm is selected by a criterion it optimises, and the
  held-out frames are used for the curve only. The rule of the fair presets.
- ``"nll"``: the scored state with the lowest held-out NLL (the baseline's own criterion).
- ``"objective"``: the scored state with the lowest held-out value of the objective's
  ``metric_key``.
- ``"auto"``: ``"objective"`` for objectives whose ``metric_key`` is a real quantity
  (``control_error``), else ``"nll"`` (the rule of the first grids, kept for comparison).

For the best-state rules the untrained state is never kept, and ``patience`` scorings
without improvement stop training early.

Determinism: for a given seed on a given machine two runs give identical parameters
(``torch.manual_seed``, a ``torch.Generator`` for shuffling, a forked RNG for held-out
scoring, ``torch.use_deterministic_algorithms(True, warn_only=True)`` while training).
Agent slots masked in every scene of a batch are dropped before the objective sees it.
"""

from __future__ import annotations

import contextlib
import copy
import math
import time
from dataclasses import dataclass, field, replace
from typing import Any, Callable, Iterator, Literal

import torch
from torch import Tensor, nn

from capo.batch import SceneBatch
from capo.data import FrameDataset
from capo.objectives.base import Objective, RawWeights, epoch_weight_terms

_HELDOUT_SEED_OFFSET = 7919  # the held-out RNG stream differs from the training one
_AVERAGED = ("loss", "nll", "w_mean", "w_max", "w_zero_frac", "control_error", "ego_nll", "unique_frac",
             "w_ess", "w_all_zero", "w_event_sum", "w_event_n", "w_other_sum", "w_other_n", "weights_reused")
_OF_PLANNER_CALLS = ("unique_frac",)  # averaged over the batches that called the planner (absent when reused)


@dataclass(frozen=True)
class TrainConfig:
    """Options of :func:`train` (and the grid's ``[train]`` table)."""

    epochs: int = 20  # [passes] the budget when ``steps`` is 0
    steps: int = 0  # [optimisation steps] the exact budget when > 0 (equal for every arm)
    eval_every: int = 0  # [steps] held-out scoring interval when ``steps`` > 0; 0: every pass
    batch_size: int = 64  # [frames]
    lr: float = 1e-3  # Adam step size
    holdout: float = 0.2  # [-] fraction of *episodes* held out for scoring
    heldout_frames: int = 0  # [frames] score on a fixed subset (seeded by ``seed``) of at most this many
    # held-out frames; 0 = all. Scoring only feeds learning curves and weight statistics under
    # select_on="last", so a cap saves its cost without touching what is trained or kept.
    patience: int = 3  # [scorings] without held-out improvement before stopping (best-state rules)
    k: int | None = 10  # [samples] per agent of cf_mean / cf_max / control_error (the objective's
    # ``samples_option``; grad_pred keeps its own k, its finite differences scale with it); None: keep
    grad_clip: float | None = 1.0  # max global gradient norm; None disables
    seed: int = 0
    weight_decay: float = 0.0  # Adam L2 coefficient
    max_frames: int = 0  # [frames] train on a subset (seeded by ``seed``) of at most this many; 0 = all
    select_on: Literal["auto", "objective", "nll", "last"] = "auto"
    deterministic: bool = True  # torch.use_deterministic_algorithms while training
    hidden: int = 64  # width of the predictor built for training (capo.grid.cells)
    init: Literal["scratch", "pretrained"] = "scratch"  # grid arms start from init or a shared NLL pretraining
    pretrain_steps: int = 0  # [optimisation steps] of that NLL pretraining, once per (planner, seed, model)
    # [passes] planner-derived weights (grad_*, cf_*) of a frame are computed when it is drawn in a pass
    # whose index is a multiple of this, and reused from a per-frame cache in the passes between;
    # 1 = recomputed every batch (exact, the paper); 0 = computed in the first pass only. An
    # approximation that saves planner calls (WeightCache); held-out frames follow the same rule.
    weight_refresh: int = 1

    def __post_init__(self) -> None:
        checks = [("epochs", self.epochs >= 0, ">= 0"), ("steps", self.steps >= 0, ">= 0"),
                  ("eval_every", self.eval_every >= 0, ">= 0"), ("batch_size", self.batch_size >= 1, ">= 1"),
                  ("patience", self.patience >= 1, ">= 1"), ("lr", self.lr > 0, "> 0"),
                  ("holdout", 0.0 < self.holdout < 1.0, "in (0, 1)"),
                  ("heldout_frames", self.heldout_frames >= 0, ">= 0"),
                  ("k", self.k is None or self.k >= 1, ">= 1"), ("max_frames", self.max_frames >= 0, ">= 0"),
                  ("hidden", self.hidden >= 1, ">= 1"),
                  ("select_on", self.select_on in ("auto", "objective", "nll", "last"),
                   "'auto', 'objective', 'nll' or 'last'"),
                  ("init", self.init in ("scratch", "pretrained"), "'scratch' or 'pretrained'"),
                  ("weight_refresh", self.weight_refresh >= 0, ">= 0 (passes; 1 = every batch, 0 = first pass only)"),
                  ("pretrain_steps", self.pretrain_steps >= 0 and (self.init == "scratch" or self.pretrain_steps > 0),
                   ">= 1 with init='pretrained'")]
        for name, ok, rule in checks:
            if not ok:
                raise ValueError(f"{name} must be {rule}, got {getattr(self, name)!r}")

    def describe(self) -> str:
        """The budget, start and selection rule in words (for reports)."""
        budget = f"{self.steps} steps" if self.steps else f"{self.epochs} epochs"
        start = f"from a {self.pretrain_steps}-step NLL pretraining" if self.init == "pretrained" else "from scratch"
        text = f"{budget} of batch {self.batch_size}, lr {self.lr:g}, {start}, selection: {self.select_on}"
        if self.weight_refresh != 1:
            when = "in the first pass only" if self.weight_refresh == 0 else f"every {self.weight_refresh} passes"
            text += f", planner-derived weights computed {when} and reused between"
        return text


@dataclass
class TrainResult:
    """The model with its best held-out state loaded, one log row per epoch, the best epoch (>= 1 if trained)."""

    model: nn.Module
    log: list[dict[str, Any]] = field(default_factory=list)
    best_epoch: int = 0


@contextlib.contextmanager
def _determinism(enabled: bool) -> Iterator[None]:
    before, warn = torch.are_deterministic_algorithms_enabled(), torch.is_deterministic_algorithms_warn_only_enabled()
    if enabled:
        torch.use_deterministic_algorithms(True, warn_only=True)
    try:
        yield
    finally:
        torch.use_deterministic_algorithms(before, warn_only=warn)


def trimmed(batch: SceneBatch) -> SceneBatch:
    """Drop the agent slots masked in every scene of the batch (padding carries no information
    for a predictor that respects the mask; it only costs samples and planner work)."""
    return trimmed_slots(batch)[0]


def trimmed_slots(batch: SceneBatch) -> tuple[SceneBatch, Tensor]:
    """:func:`trimmed` and the kept slot indices ``[N']`` of the original batch."""
    keep = batch.mask.any(dim=0)
    idx = keep.nonzero().squeeze(1)
    if bool(keep.all()):
        return batch, idx
    return replace(batch, agents_past=batch.agents_past[:, idx], mask=batch.mask[:, idx],
                   agents_future=None if batch.agents_future is None else batch.agents_future[:, idx]), idx


class WeightCache:
    """Raw planner-derived weights per frame of one dataset and the pass each was computed in.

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


def _weighted_loss(objective: Objective, model: nn.Module, data: FrameDataset, idx: Tensor,
                   cache: WeightCache | None, current_pass: int) -> tuple[Tensor, dict[str, float]]:
    """``objective.loss`` of the frames ``idx`` of ``data``, reusing and filling ``cache`` when given."""
    batch, slots = trimmed_slots(data.batch(idx))
    if cache is None:
        return objective.loss(model, batch)
    cached = cache.get(idx, slots, current_pass)
    loss, terms = objective.loss(model, batch, weights=cached)
    if objective.last_weights is not None:
        cache.put(idx, slots, objective.last_weights, current_pass)
    terms["weights_reused"] = 0.0 if cached is None else 1.0
    return loss, terms


def weight_cache(objective: Objective, data: FrameDataset, refresh: int) -> WeightCache | None:
    """A cache for ``data`` when ``refresh`` reuses weights and the objective has planner-derived ones."""
    if refresh == 1 or not objective.caches_weights:
        return None
    return WeightCache(len(data), data.mask.shape[1], refresh)


def _batches(n: int, size: int, generator: torch.Generator | None) -> Iterator[Tensor]:
    order = torch.randperm(n, generator=generator) if generator is not None else torch.arange(n)
    for start in range(0, n, size):
        yield order[start:start + size]


def evaluate(objective: Objective, model: nn.Module, data: FrameDataset, batch_size: int,
             seed: int, cache: WeightCache | None = None, current_pass: int = 0) -> dict[str, float]:
    """Held-out scores: ``metric`` (the objective's ``metric_key``, frame-weighted mean), ``nll``
    (mean over valid agents), ``planner_calls``. Runs without gradients on a forked RNG; ``cache``
    (of ``data``) reuses weights under its rule, ``current_pass`` being the training pass."""
    was_training = model.training
    model.eval()
    metric = nll = frames = agents = 0.0
    calls = objective.stats["planner_calls"]
    with torch.no_grad(), torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        for idx in _batches(len(data), batch_size, None):
            _, terms = _weighted_loss(objective, model, data, idx, cache, current_pass)
            n_valid = float(data.mask[idx].sum())
            metric += terms[objective.metric_key] * len(idx)
            nll += terms["nll"] * n_valid
            frames += len(idx)
            agents += n_valid
    model.train(was_training)
    return {"metric": metric / max(frames, 1.0), "nll": nll / max(agents, 1.0),
            "planner_calls": float(objective.stats["planner_calls"] - calls)}


def train(objective: Objective, model: nn.Module, dataset: FrameDataset, cfg: TrainConfig | None = None,
          on_epoch: Callable[[dict[str, Any]], None] | None = None) -> TrainResult:
    """Train ``model`` on ``dataset`` with ``objective`` for the configured budget; returns the selected state.

    One log row per held-out scoring: ``epoch`` (scoring index, from 1), ``step`` (optimisation
    steps so far), ``loss`` (mean training loss since the last row), ``heldout_loss`` (the
    objective's metric), ``heldout_nll``, the averaged training terms present (``nll, w_mean,
    w_max, w_zero_frac, control_error, ...``), ``planner_calls`` (training),
    ``heldout_planner_calls``, ``estimator``, ``skipped_steps``, ``steps`` (applied since the
    last row), ``wall_time`` [s] (training), ``heldout_time`` [s], ``stats`` (the objective's
    cumulative counters).
    """
    cfg = cfg or TrainConfig()
    with _determinism(cfg.deterministic):
        torch.manual_seed(cfg.seed)
        data = dataset
        if cfg.max_frames and len(data) > cfg.max_frames:
            perm = torch.randperm(len(data), generator=torch.Generator().manual_seed(cfg.seed))
            data = data.subset(perm[: cfg.max_frames])
        train_set, held = data.split(cfg.holdout, cfg.seed)
        if cfg.heldout_frames and len(held) > cfg.heldout_frames:
            keep = torch.randperm(len(held), generator=torch.Generator().manual_seed(cfg.seed + 1))
            held = held.subset(keep[: cfg.heldout_frames].sort().values)
        if cfg.k is not None and objective.samples_option is not None:
            objective.set_options(**{objective.samples_option: cfg.k})
        optimiser = torch.optim.Adam(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
        shuffle = torch.Generator().manual_seed(cfg.seed)
        held_seed = cfg.seed + _HELDOUT_SEED_OFFSET
        rule = cfg.select_on
        if rule == "auto":
            rule = "objective" if objective.metric_key != "loss" else "nll"

        per_pass = math.ceil(len(train_set) / cfg.batch_size)
        budget = cfg.steps if cfg.steps else cfg.epochs * per_pass
        every = (cfg.eval_every or per_pass) if cfg.steps else per_pass
        best = math.inf  # the untrained state is never selected
        best_state, best_epoch, stale = copy.deepcopy(model.state_dict()), 0, 0
        log: list[dict[str, Any]] = []
        attempted = 0
        window = _Window(objective)
        batches = _endless_batches(len(train_set), cfg.batch_size, shuffle)
        cache, held_cache = weight_cache(objective, train_set, cfg.weight_refresh), \
            weight_cache(objective, held, cfg.weight_refresh)
        model.train()
        while attempted < budget:
            idx = next(batches)
            attempted += 1
            current_pass = (attempted - 1) // per_pass  # each pass is exactly per_pass batches
            loss, terms = _weighted_loss(objective, model, train_set, idx, cache, current_pass)
            applied = torch.isfinite(loss) and loss.requires_grad
            if applied:
                optimiser.zero_grad(set_to_none=True)
                loss.backward()
                if cfg.grad_clip is not None:
                    norm = torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
                    applied = bool(torch.isfinite(norm))
                if applied:
                    optimiser.step()
            window.add(terms if applied else None)
            if attempted % every and attempted < budget:
                continue
            wall = window.elapsed()
            held_start = time.perf_counter()
            held_scores = evaluate(objective, model, held, cfg.batch_size, held_seed, held_cache, current_pass)
            model.train()
            means = window.means()
            row: dict[str, Any] = {"epoch": len(log) + 1, "step": attempted, **means, **epoch_weight_terms(means),
                                   "heldout_loss": held_scores["metric"], "heldout_nll": held_scores["nll"],
                                   "planner_calls": window.planner_calls(),
                                   "heldout_planner_calls": int(held_scores["planner_calls"]),
                                   "estimator": objective.estimator, "steps": window.steps,
                                   "skipped_steps": window.skipped, "wall_time": wall,
                                   "heldout_time": time.perf_counter() - held_start, "stats": dict(objective.stats)}
            log.append(row)
            window = _Window(objective)
            if on_epoch is not None:
                on_epoch(row)
            if rule == "last":
                continue
            select = held_scores["metric"] if rule == "objective" else held_scores["nll"]
            if math.isfinite(select) and select < best:
                best, best_state, best_epoch, stale = select, copy.deepcopy(model.state_dict()), row["epoch"], 0
            else:
                stale += 1
                if stale >= cfg.patience:
                    break
        if rule == "last":
            best_epoch = len(log)
        else:
            model.load_state_dict(best_state)
    return TrainResult(model=model, log=log, best_epoch=best_epoch)


def _endless_batches(n: int, size: int, generator: torch.Generator) -> Iterator[Tensor]:
    """Batches of a fresh shuffle per pass, for ever."""
    while True:
        yield from _batches(n, size, generator)


class _Window:
    """Training terms and counters between two held-out scorings."""

    def __init__(self, objective: Objective) -> None:
        self.objective = objective
        self.calls = objective.stats["planner_calls"]
        self.start = time.perf_counter()
        self.sums: dict[str, float] = {}
        self.planner_batches = 0  # batches that reported _OF_PLANNER_CALLS terms
        self.steps = self.skipped = 0

    def add(self, terms: dict[str, float] | None) -> None:
        if terms is None:
            self.skipped += 1
            return
        self.steps += 1
        self.planner_batches += any(key in terms for key in _OF_PLANNER_CALLS)
        for key in _AVERAGED:
            if key in terms:
                self.sums[key] = self.sums.get(key, 0.0) + terms[key]

    def means(self) -> dict[str, float]:
        return {k: v / max(self.planner_batches if k in _OF_PLANNER_CALLS else self.steps, 1)
                for k, v in self.sums.items()}

    def planner_calls(self) -> int:
        return int(self.objective.stats["planner_calls"] - self.calls)

    def elapsed(self) -> float:
        return time.perf_counter() - self.start
