"""Training loop: Adam on one objective, early stopping on a held-out split, best state kept.

Model selection (``select_on="auto"``, the default): after every epoch the held-out
frames are scored under ``torch.no_grad`` with a fixed RNG seed (the same samples every
epoch). Objectives whose ``metric_key`` names a real quantity (``control_error``: the
actual control error, not its score-function surrogate) are selected on it; every
likelihood-type objective, weighted ones included, is selected on the held-out NLL.
A weighted objective's own loss is no selection criterion: its weights move with the
model (an untrained flow with wide samples gets large weights and so a very negative
weighted loss), which made the untrained initial state "win" in the first grids.
``select_on="objective"`` restores selection on the objective's metric, ``"nll"``
forces the NLL. The initial state is never kept: at least one epoch is trained.

Determinism: for a given seed on a given machine two runs give identical parameters
(``torch.manual_seed``, a ``torch.Generator`` for shuffling, a forked RNG for held-out
scoring, ``torch.use_deterministic_algorithms(True, warn_only=True)`` while training).
A step whose loss or gradient norm is not finite is skipped and counted. Agent slots
masked in every scene of a batch are dropped before the objective sees it.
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
from capo.objectives.base import Objective

_HELDOUT_SEED_OFFSET = 7919  # the held-out RNG stream differs from the training one
_AVERAGED = ("loss", "nll", "w_mean", "w_max", "w_zero_frac", "control_error", "ego_nll", "unique_frac")


@dataclass(frozen=True)
class TrainConfig:
    """Options of :func:`train`."""

    epochs: int = 20  # [epochs] at most
    batch_size: int = 64  # [frames]
    lr: float = 1e-3  # Adam step size
    holdout: float = 0.2  # [-] fraction of frames held out for model selection
    patience: int = 3  # [epochs] without held-out improvement before stopping
    k: int | None = 10  # [samples] per agent of cf_mean / cf_max / control_error (the objective's
    # ``samples_option``; grad_pred keeps its own k, its finite differences scale with it); None: keep
    grad_clip: float | None = 1.0  # max global gradient norm; None disables
    seed: int = 0
    weight_decay: float = 0.0  # Adam L2 coefficient
    max_frames: int = 0  # [frames] train on a subset (seeded by ``seed``) of at most this many; 0 = all
    select_on: Literal["auto", "objective", "nll"] = "auto"
    deterministic: bool = True  # torch.use_deterministic_algorithms while training
    hidden: int = 64  # width of the predictor built for training (capo.grid.cells)

    def __post_init__(self) -> None:
        checks = [("epochs", self.epochs >= 0, ">= 0"), ("batch_size", self.batch_size >= 1, ">= 1"),
                  ("patience", self.patience >= 1, ">= 1"), ("lr", self.lr > 0, "> 0"),
                  ("holdout", 0.0 < self.holdout < 1.0, "in (0, 1)"),
                  ("k", self.k is None or self.k >= 1, ">= 1"), ("max_frames", self.max_frames >= 0, ">= 0"),
                  ("hidden", self.hidden >= 1, ">= 1"),
                  ("select_on", self.select_on in ("auto", "objective", "nll"), "'auto', 'objective' or 'nll'")]
        for name, ok, rule in checks:
            if not ok:
                raise ValueError(f"{name} must be {rule}, got {getattr(self, name)!r}")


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
    keep = batch.mask.any(dim=0)
    if bool(keep.all()):
        return batch
    idx = keep.nonzero().squeeze(1)
    return replace(batch, agents_past=batch.agents_past[:, idx], mask=batch.mask[:, idx],
                   agents_future=None if batch.agents_future is None else batch.agents_future[:, idx])


def _batches(n: int, size: int, generator: torch.Generator | None) -> Iterator[Tensor]:
    order = torch.randperm(n, generator=generator) if generator is not None else torch.arange(n)
    for start in range(0, n, size):
        yield order[start:start + size]


def evaluate(objective: Objective, model: nn.Module, data: FrameDataset, batch_size: int,
             seed: int) -> dict[str, float]:
    """Held-out scores: ``metric`` (the objective's ``metric_key``, frame-weighted mean), ``nll``
    (mean over valid agents), ``planner_calls``. Runs without gradients on a forked RNG."""
    was_training = model.training
    model.eval()
    metric = nll = frames = agents = 0.0
    calls = objective.stats["planner_calls"]
    with torch.no_grad(), torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        for idx in _batches(len(data), batch_size, None):
            batch = trimmed(data.batch(idx))
            _, terms = objective.loss(model, batch)
            n_valid = float(batch.mask.sum())
            metric += terms[objective.metric_key] * len(idx)
            nll += terms["nll"] * n_valid
            frames += len(idx)
            agents += n_valid
    model.train(was_training)
    return {"metric": metric / max(frames, 1.0), "nll": nll / max(agents, 1.0),
            "planner_calls": float(objective.stats["planner_calls"] - calls)}


def train(objective: Objective, model: nn.Module, dataset: FrameDataset, cfg: TrainConfig | None = None,
          on_epoch: Callable[[dict[str, Any]], None] | None = None) -> TrainResult:
    """Train ``model`` on ``dataset`` with ``objective``; returns the best held-out state.

    Log row keys: ``epoch, loss`` (mean training loss), ``heldout_loss`` (selection metric),
    ``heldout_nll``, the averaged training terms present (``nll, w_mean, w_max,
    w_zero_frac, control_error, ...``), ``planner_calls`` (training),
    ``heldout_planner_calls``, ``estimator``, ``skipped_steps``, ``steps``, ``wall_time`` [s] (the
    training pass), ``heldout_time`` [s], ``stats`` (a copy of the objective's cumulative counters).
    """
    cfg = cfg or TrainConfig()
    with _determinism(cfg.deterministic):
        torch.manual_seed(cfg.seed)
        data = dataset
        if cfg.max_frames and len(data) > cfg.max_frames:
            perm = torch.randperm(len(data), generator=torch.Generator().manual_seed(cfg.seed))
            data = data.subset(perm[: cfg.max_frames])
        train_set, held = data.split(cfg.holdout, cfg.seed)
        if cfg.k is not None and objective.samples_option is not None:
            objective.set_options(**{objective.samples_option: cfg.k})
        optimiser = torch.optim.Adam(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
        shuffle = torch.Generator().manual_seed(cfg.seed)
        held_seed = cfg.seed + _HELDOUT_SEED_OFFSET

        on_metric = cfg.select_on == "objective" or (cfg.select_on == "auto" and objective.metric_key != "loss")

        def score() -> dict[str, float]:
            s = evaluate(objective, model, held, cfg.batch_size, held_seed)
            s["select"] = s["metric"] if on_metric else s["nll"]
            return s

        best = math.inf  # the untrained state is never selected
        best_state, best_epoch, stale = copy.deepcopy(model.state_dict()), 0, 0
        log: list[dict[str, Any]] = []
        for epoch in range(1, cfg.epochs + 1):
            start = time.perf_counter()
            model.train()
            calls = objective.stats["planner_calls"]
            sums: dict[str, float] = {}
            steps = skipped = 0
            for idx in _batches(len(train_set), cfg.batch_size, shuffle):
                loss, terms = objective.loss(model, trimmed(train_set.batch(idx)))
                if not torch.isfinite(loss) or not loss.requires_grad:
                    skipped += 1
                    continue
                optimiser.zero_grad(set_to_none=True)
                loss.backward()
                if cfg.grad_clip is not None:
                    norm = torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
                    if not torch.isfinite(norm):
                        skipped += 1
                        continue
                optimiser.step()
                steps += 1
                for key in _AVERAGED:
                    if key in terms:
                        sums[key] = sums.get(key, 0.0) + terms[key]
            train_calls = objective.stats["planner_calls"] - calls
            wall = time.perf_counter() - start
            held_scores = score()
            row: dict[str, Any] = {"epoch": epoch, **{k: v / max(steps, 1) for k, v in sums.items()},
                                   "heldout_loss": held_scores["metric"], "heldout_nll": held_scores["nll"],
                                   "planner_calls": train_calls,
                                   "heldout_planner_calls": int(held_scores["planner_calls"]),
                                   "estimator": objective.estimator, "steps": steps, "skipped_steps": skipped,
                                   "wall_time": wall, "heldout_time": time.perf_counter() - start - wall,
                                   "stats": dict(objective.stats)}
            log.append(row)
            if math.isfinite(held_scores["select"]) and held_scores["select"] < best:
                best, best_state, best_epoch, stale = held_scores["select"], copy.deepcopy(model.state_dict()), epoch, 0
            else:
                stale += 1
            if on_epoch is not None:
                on_epoch(row)
            if stale >= cfg.patience:
                break
        model.load_state_dict(best_state)
    return TrainResult(model=model, log=log, best_epoch=best_epoch)
