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
  (``control_error``), else ``"nll"``.

For the best-state rules the untrained state is never kept, and ``patience`` scorings
without improvement stop training early.

Determinism: for a given seed on a given machine two runs give identical parameters
(``torch.manual_seed``, a ``torch.Generator`` for shuffling, a forked RNG for held-out
scoring, ``torch.use_deterministic_algorithms(True, warn_only=True)`` while training).
Agent slots masked in every scene of a batch are dropped before the objective sees it.

Each scoring gives one :class:`EpochRecord` (the training log's row, with its display info
per field); :class:`TensorBoardLog` writes records as TensorBoard scalars.
"""

from __future__ import annotations

import contextlib
import copy
import math
import time
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any, Callable, Iterator, Literal

import torch
from torch import Tensor, nn

from capo.batch import SceneBatch
from capo.data import FrameDataset
from capo.metrics import FieldInfo, field_info, record_fields
from capo.objectives.base import LossResult, Objective, WeightCache, epoch_weight_terms

_HELDOUT_SEED_OFFSET = 7919  # the held-out RNG stream differs from the training one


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


def _field(label: str, group: str, averaged: str | None = None, **info: Any) -> Any:
    """An :class:`EpochRecord` field, None when not recorded.

    ``group``: its TensorBoard section; ``averaged``: how :func:`train` fills it from the batches'
    terms: ``"steps"`` (mean over the applied steps since the last record) or ``"planner_batches"``
    (mean over those that called the planner); None for a value set directly.
    """
    return field_info(label, default=None, metadata={"group": group, "averaged": averaged}, **info)


@dataclass(frozen=True, kw_only=True)
class EpochRecord:
    """One training-log row: the state of training at one held-out scoring.

    Every field declares its display info (:class:`capo.metrics.FieldInfo`: label, unit,
    terminal format; :meth:`fields_info`) and its TensorBoard section. A field is None when
    not recorded: :func:`train` sets every one but the terms the objective does not have
    (``w_*`` only for weighted objectives, ``control_error`` for the control-error objective,
    ...); a stored row may lack more. :meth:`as_dict` is the stored JSON form (the store's
    ``train_logs``), :meth:`from_dict` reads it back.
    """

    epoch: int = field_info("Epoch", metadata={"group": "progress"}, short="epoch", fmt=">5d",
                            doc="held-out scoring index, from 1")
    step: int | None = _field("Step", "progress", fmt="d", doc="optimisation steps so far (applied or skipped)")
    loss: float | None = _field("Training loss", "train", "steps", short="loss", fmt=">10.4g",
                                doc="mean training loss over the applied steps since the last record")
    nll: float | None = _field("Training NLL", "train", "steps", unit="nats", short="nll", fmt=">9.4g",
                               doc="mean -log q(y | x) per valid agent over those steps")
    w_mean: float | None = _field("Mean weight", "weights", "steps", short="w_mean", fmt=">8.3g",
                                  doc="mean raw weight of the valid agents")
    w_max: float | None = _field("Max weight", "weights", "steps", fmt=">8.3g", doc="largest raw weight of a batch")
    w_zero_frac: float | None = _field("Zero w. %", "weights", "steps", latex=r"Zero w. \%", short="w_zero",
                                       unit="%", scale=100.0, digits=1, fmt=">7.2f", doc="share of zero weights")
    control_error: float | None = _field("Control error", "train", "steps", unit="m/s^2", fmt=">9.4g",
                                         doc="|pi(y) - pi(yhat)| of the training batches")
    ego_nll: float | None = _field("Ego NLL", "train", "steps", unit="nats", fmt=">9.4g",
                                   doc="NLL of the ego's own future (the attention model)")
    unique_frac: float | None = _field("Unique samples", "weights", "planner_batches", fmt=">7.2f",
                                       doc="share of distinct counterfactual plans, over the batches that planned")
    w_ess: float | None = _field("ESS", "weights", "steps", short="w_ess", fmt=">6.2f",
                                 doc="Kish effective sample size as a fraction of the valid agents")
    w_all_zero: float | None = _field("All-zero batches", "weights", "steps", fmt=">6.2f",
                                      doc="share of batches whose weights were all zero")
    w_event_sum: float | None = _field("Event weight sum", "weights", "steps", fmt=">9.4g",
                                       doc="weight sum of the agents entering the ego's path, per batch")
    w_event_n: float | None = _field("Event agents", "weights", "steps", fmt=">7.1f",
                                     doc="agents entering the ego's path, per batch")
    w_other_sum: float | None = _field("Other weight sum", "weights", "steps", fmt=">9.4g",
                                       doc="weight sum of the other valid agents, per batch")
    w_other_n: float | None = _field("Other agents", "weights", "steps", fmt=">7.1f",
                                     doc="other valid agents, per batch")
    weights_reused: float | None = _field("Weights reused", "weights", "steps", fmt=">6.2f",
                                          doc="share of batches whose weights came from the cache")
    event_lift: float | None = _field("Event lift", "weights", short="event_lift", fmt=">10.3g",
                                      doc="pooled mean weight of the agents entering the path over the others'")
    degenerate: float | None = _field("Degenerate", "weights", short="degen", fmt=">5d",
                                      doc="1.0 when every batch since the last record had all-zero weights")
    heldout_loss: float | None = _field("Held-out loss", "heldout", short="heldout", fmt=">9.4g",
                                        doc="the objective's metric_key on the held-out frames")
    heldout_nll: float | None = _field("Held-out NLL", "heldout", unit="nats", short="heldout_nll", fmt=">11.4g",
                                       doc="mean NLL per valid agent on the held-out frames")
    planner_calls: int | None = _field("Planner calls", "budget", short="planner_calls", fmt=">13d",
                                       doc="planner calls of the training steps since the last record")
    heldout_planner_calls: int | None = _field("Held-out planner calls", "budget", fmt=">13d",
                                               doc="planner calls of this held-out scoring")
    estimator: str | None = _field("Estimator", "budget", doc="how the loss or its weights were estimated")
    steps: int | None = _field("Steps", "budget", short="steps", fmt=">6d", doc="applied steps since the last record")
    skipped_steps: int | None = _field("Skipped steps", "budget", short="skipped", fmt=">7d",
                                       doc="steps skipped since the last record (non-finite loss or gradient)")
    wall_time: float | None = _field("Training time", "time", unit="s", short="wall_s", fmt=">7.1f",
                                     doc="wall time of the training steps since the last record")
    heldout_time: float | None = _field("Held-out time", "time", unit="s", fmt=">7.1f",
                                        doc="wall time of this held-out scoring")
    stats: dict[str, int] | None = _field("Objective counters", "stats",
                                          doc="the objective's cumulative counters (capo.objectives.base.STAT_KEYS)")

    @classmethod
    def fields_info(cls) -> tuple[FieldInfo, ...]:
        """Display info of every field, in order."""
        return record_fields(cls)

    @classmethod
    def info(cls, key: str) -> FieldInfo:
        """Display info of the field ``key``."""
        known = {f.key: f for f in cls.fields_info()}
        if key not in known:
            raise KeyError(f"unknown training-log field {key!r}; known: {', '.join(known)}")
        return known[key]

    def as_dict(self) -> dict[str, Any]:
        """The stored JSON form: every field that is not None, in field order."""
        out = {f.name: getattr(self, f.name) for f in fields(self) if getattr(self, f.name) is not None}
        if self.stats is not None:
            out["stats"] = dict(self.stats)
        return out

    @classmethod
    def from_dict(cls, row: Mapping[str, Any]) -> EpochRecord:
        """The record of a stored row (:meth:`as_dict`); a note row, an unknown key or a row without
        ``epoch`` is a ``ValueError``."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(row) - known)
        if unknown:
            raise ValueError(f"training-log row has unknown field {unknown[0]!r} (a note row is not a record); "
                             f"known fields: {', '.join(sorted(known))}")
        if "epoch" not in row:
            raise ValueError(f"training-log row {dict(row)!r} has no 'epoch'")
        return cls(**row)

    def scalars(self) -> dict[str, float]:
        """TensorBoard scalars ``{"<section>/<field>": value}``: every numeric field present but the
        epoch and step (the step is the x axis), and ``stats/<counter>``."""
        out: dict[str, float] = {}
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name in ("epoch", "step", "stats") or isinstance(value, str) or value is None:
                continue
            out[f"{f.metadata['group']}/{f.name}"] = float(value)
        out.update({f"stats/{k}": float(v) for k, v in (self.stats or {}).items()})
        return out


_AVERAGED = tuple(f.name for f in fields(EpochRecord) if f.metadata.get("averaged"))
_OF_PLANNER_CALLS = tuple(f.name for f in fields(EpochRecord) if f.metadata.get("averaged") == "planner_batches")
# The columns of `capo train`'s per-epoch lines
TRAIN_COLUMNS = ("epoch", "loss", "nll", "heldout_loss", "heldout_nll", "w_mean", "w_zero_frac", "w_ess",
                 "event_lift", "degenerate", "steps", "skipped_steps", "planner_calls", "wall_time")


def epoch_records(log: Iterable[Mapping[str, Any]]) -> list[EpochRecord]:
    """The records of a stored training log (its note rows ``{"note": ...}`` left out)."""
    return [EpochRecord.from_dict(row) for row in log if "note" not in row]


def format_epoch(record: EpochRecord | None) -> str:
    """One record as the fixed-width columns of :data:`TRAIN_COLUMNS` (blank where the objective has no
    such term); ``None`` gives the header line."""
    cells = []
    for key in TRAIN_COLUMNS:
        info = EpochRecord.info(key)
        fmt = info.fmt or ""
        width = max(len(format(0 if fmt.endswith("d") else 0.0, fmt)), len(info.header))
        if record is None:
            cells.append(info.header.rjust(width))
        else:
            value = getattr(record, key)
            cells.append(("" if value is None else info.format(value)).rjust(width))
    return " ".join(cells)


class TensorBoardLog:
    """Writes each :class:`EpochRecord` as TensorBoard scalars (:meth:`EpochRecord.scalars`) at its step.

    ``log_dir``: the run's directory (TensorBoard shows each directory as a run). Needs the
    ``tensorboard`` package (``pip install 'capo[tensorboard]'``). Use as a context manager or
    call :meth:`close`.
    """

    def __init__(self, log_dir: str | Path) -> None:
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError as exc:
            raise ImportError("writing TensorBoard scalars needs the tensorboard package: "
                              "pip install 'capo[tensorboard]'") from exc
        self.log_dir = Path(log_dir)
        self._writer = SummaryWriter(log_dir=str(self.log_dir))

    def __call__(self, record: EpochRecord) -> None:
        for tag, value in record.scalars().items():
            self._writer.add_scalar(tag, value, global_step=record.step)

    def close(self) -> None:
        self._writer.close()

    def __enter__(self) -> TensorBoardLog:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@dataclass
class TrainResult:
    """The model with its best held-out state loaded, one record per held-out scoring, the best epoch (>= 1 if
    trained)."""

    model: nn.Module
    log: list[EpochRecord] = field(default_factory=list)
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


def _batch_loss(objective: Objective, model: nn.Module, data: FrameDataset, idx: Tensor,
                cache: WeightCache | None, current_pass: int) -> LossResult:
    """``objective.loss`` of the frames ``idx`` of ``data``, through ``cache`` (of ``data``) when given."""
    batch, slots = trimmed_slots(data.batch(idx))
    if cache is None:
        return objective.loss(model, batch)
    return cache.loss(objective, model, batch, idx, slots, current_pass)


def weight_cache(objective: Objective, data: FrameDataset, refresh: int) -> WeightCache | None:
    """The objective's weight cache for ``data`` under ``weight_refresh = refresh`` (None: nothing to reuse)."""
    return objective.weight_cache(len(data), data.mask.shape[1], refresh)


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
            terms = _batch_loss(objective, model, data, idx, cache, current_pass).terms
            n_valid = float(data.mask[idx].sum())
            metric += terms[objective.metric_key] * len(idx)
            nll += terms["nll"] * n_valid
            frames += len(idx)
            agents += n_valid
    model.train(was_training)
    return {"metric": metric / max(frames, 1.0), "nll": nll / max(agents, 1.0),
            "planner_calls": float(objective.stats["planner_calls"] - calls)}


def train(objective: Objective, model: nn.Module, dataset: FrameDataset, cfg: TrainConfig | None = None,
          on_epoch: Callable[[EpochRecord], None] | None = None) -> TrainResult:
    """Train ``model`` on ``dataset`` with ``objective`` for the configured budget; returns the selected state.

    One :class:`EpochRecord` per held-out scoring (its fields say what each value is), passed
    to ``on_epoch`` as it is made and kept in :attr:`TrainResult.log`.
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
        log: list[EpochRecord] = []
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
            result = _batch_loss(objective, model, train_set, idx, cache, current_pass)
            loss, terms = result.loss, result.terms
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
            row = EpochRecord(epoch=len(log) + 1, step=attempted, **means, **epoch_weight_terms(means),
                              heldout_loss=held_scores["metric"], heldout_nll=held_scores["nll"],
                              planner_calls=window.planner_calls(),
                              heldout_planner_calls=int(held_scores["planner_calls"]),
                              estimator=objective.estimator, steps=window.steps, skipped_steps=window.skipped,
                              wall_time=wall, heldout_time=time.perf_counter() - held_start,
                              stats=dict(objective.stats))
            log.append(row)
            window = _Window(objective)
            if on_epoch is not None:
                on_epoch(row)
            if rule == "last":
                continue
            select = held_scores["metric"] if rule == "objective" else held_scores["nll"]
            if math.isfinite(select) and select < best:
                best, best_state, best_epoch, stale = select, copy.deepcopy(model.state_dict()), row.epoch, 0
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
