"""Result tables: the paper's Table III per planner, a planner x objective matrix, paired statistics, the protocol.

:func:`build_report` pools a grid's episode rows per (planner, objective) over training
seeds with :func:`capo.metrics.summarize`; the ``±`` of every table cell is the
standard error of the cell's mean over its (training seed, test episode) rows
*clustered by test episode* (:func:`capo.stats.clustered_se`): every seed replays the
same test episodes, so its rows are not independent draws. It compares every
objective (and baseline predictor) with the reference objective (``nll``, the paper's
R2P2 Gain_y) on the *same* test episodes, which the grid's common random numbers make
identical scenes: per test episode the difference is averaged over training seeds (a
baseline, evaluated once, pairs with every seed of the other arm), the interval is a
two-level cluster bootstrap over episodes and seeds, and the p-value treats episodes as
the independent units — an exact sign-flip test for collisions, success and timeouts
(exact McNemar with one seed), a paired t-test for speed (:mod:`capo.stats`).

With the cells' run configs (``runs=``, or read from a :class:`capo.store.ResultStore`)
the report states the protocol: training budget, batch size, learning rate, start
(scratch or pretrained), selection rule, K at training, seeds, test episodes per cell
and K at test. The columns, their order, units, precision and ranking direction come
from :data:`capo.metrics.METRICS`.

With the cells' training logs (``train_logs=``, or read from a store) each planner table
also shows the weighted objectives' weight statistics (:data:`WEIGHT_STATS`: event lift,
effective sample size, share of zero weights; :func:`weight_summary`), from the last
held-out scoring of each seed's log, averaged over seeds; they are not ranked and are not
episode metrics. A row whose every seed had all-zero weights in every scoring trained
nothing: it is marked :data:`DEGENERATE_MARK` ("degenerate (all weights zero)"), explained
under the table, and left out of the ranking.

With the cells' open-loop diagnostics (``diagnostics=``, or read from a store: the grid's
diagnose stage, :mod:`capo.diagnose`) the report adds per planner a table of the
:data:`DIAGNOSTIC_COLUMNS` (mean ± standard error over the row's cells) and a section
"Which open-loop metric predicts driving": the Spearman rank correlation of each metric
with the learned cells' closed-loop collision and success rates (:func:`metric_correlations`).

Renderers: :func:`to_markdown`, :func:`to_latex`, :func:`to_csv`, :func:`to_json`,
:func:`to_terminal` (rich), and :func:`write_tables` for all four files.

Example::

    with ResultStore("capo-results/results.sqlite") as store:
        report = build_report(store)  # rows and run configs
    write_tables(report, "capo-results/tables")
    rich.print(to_terminal(report))
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
from collections import defaultdict
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from capo.metrics import METRICS, Metric, summarize
from capo.stats import PAIRED_T, SIGN_FLIP, PairedTest, clustered_se, pair_arms, paired_test

REFERENCE_OBJECTIVE = "nll"
GROUPS = ("baseline", "reference", "ours", "other")
_SECTION_TITLES = {"baseline": "Baselines:", "reference": "", "ours": "Our methods:", "other": "Other objectives:"}


@dataclass(frozen=True)
class ObjectiveInfo:
    """How an objective (or baseline predictor) is shown: label, LaTeX label, table group."""

    name: str
    label: str
    latex: str
    group: str  # one of GROUPS; "reference" rows (oracle, constant velocity) are not ranked

    @property
    def ranked(self) -> bool:
        return self.group != "reference"


# Paper order (Table III): baselines, the oracle, then ours. Constant velocity sits with
# the oracle: both are reference predictors that no objective trained.
KNOWN_OBJECTIVES: tuple[ObjectiveInfo, ...] = (
    ObjectiveInfo("nll", "R2P2 Gain_y", r"R2P2 Gain$_{\mathbf{y}}$", "baseline"),
    ObjectiveInfo("control_error", "R2P2 Gain_pi1", r"R2P2 Gain$_{\pi 1}$", "baseline"),
    ObjectiveInfo("grad_pred", "R2P2 Weight_grad-yhat", r"R2P2 Weight$_{\nabla \hat{\mathbf{y}}}$", "baseline"),
    ObjectiveInfo("grad_true", "R2P2 Weight_grad-y", r"R2P2 Weight$_{\nabla \mathbf{y}}$", "baseline"),
    ObjectiveInfo("attention", "Attention", "Attention", "baseline"),
    ObjectiveInfo("oracle", "Oracle distribution", r"\textit{Oracle distribution}", "reference"),
    ObjectiveInfo("constant_velocity", "Constant velocity", r"\textit{Constant velocity}", "reference"),
    ObjectiveInfo("cf_mean", "R2P2 Weight_pi", r"R2P2 Weight$_{\pi}$", "ours"),
    ObjectiveInfo("cf_max", "R2P2 Weight_pik", r"R2P2 Weight$_{\pi k}$", "ours"),
    ObjectiveInfo("attention_weight", "Attention Weight_alpha", r"Attention Weight$_{\alpha}$", "ours"),
)
_KNOWN = {o.name: o for o in KNOWN_OBJECTIVES}


def objective_info(name: str) -> ObjectiveInfo:
    """Display info of an objective; a third-party one keeps its raw name, group "other"."""
    return _KNOWN.get(name) or ObjectiveInfo(name, name, latex_escape(name), "other")


def _order_key(name: str) -> tuple[int, str]:
    names = [o.name for o in KNOWN_OBJECTIVES]
    return (names.index(name), "") if name in _KNOWN else (len(names), name)


@dataclass(frozen=True)
class RowSummary:
    """The pooled summary of one (planner, objective): all its training seeds' episodes.

    ``summary`` is :func:`capo.metrics.summarize` with every ``_se`` replaced by the
    standard error clustered by test episode. ``test_episodes``: distinct test episodes;
    ``kind``: ``trained`` or ``baseline`` (a predictor evaluated once, seed-independent);
    ``protocol``: the cell's settings as text (:data:`PROTOCOL_FIELDS`; empty without run configs).
    """

    planner: str
    objective: str
    seeds: tuple[int, ...]
    summary: Mapping[str, float | int]
    test_episodes: int = 0
    kind: str = "trained"
    protocol: Mapping[str, str] = field(default_factory=dict)
    weights: Mapping[str, float] = field(default_factory=dict)  # WEIGHT_STATS key -> mean over seeds
    weight_seeds: int = 0  # seeds whose training log gave the weight statistics
    degenerate: bool = False  # every scoring of every seed had all-zero weights: the objective trained nothing
    # Open-loop diagnostics (the grid's diagnose stage): DIAGNOSTIC_KEYS key -> mean over the row's
    # diagnosed cells, key + "_se" -> standard error over them (NaN with one cell); empty without any.
    diagnostics: Mapping[str, float] = field(default_factory=dict)
    diagnostic_cells: int = 0  # cells (training seeds) the diagnostics average

    @property
    def info(self) -> ObjectiveInfo:
        return objective_info(self.objective)

    @property
    def episodes(self) -> int:
        return int(self.summary["episodes"])


@dataclass(frozen=True)
class PairedQuantity:
    """A quantity compared between paired arms: a binary outcome or a per-episode mean metric."""

    name: str  # key in PairedComparison.tests, CSV / JSON: "collision", "success", "timeout", "speed"
    metric: str  # the capo.metrics.METRICS entry it reads (its outcome or field)
    label: str  # as printed in the paired table's header
    binary: bool

    @property
    def unit(self) -> str:
        """Unit of the printed difference: percentage points for a binary outcome, else the metric's."""
        return "pp" if self.binary else METRICS[self.metric].unit

    @property
    def scale(self) -> float:
        return 100.0 if self.binary else 1.0

    @property
    def digits(self) -> int:
        return 1 if self.binary else METRICS[self.metric].digits

    def value(self, row: Mapping[str, Any]) -> float:
        """The row's value: 1.0 / 0.0 for a binary outcome, the metric's field otherwise (NaN when missing)."""
        m = METRICS[self.metric]
        if self.binary:
            return float(row.get(m.field) == m.outcome) if m.outcome is not None else float(bool(row.get(m.field)))
        v = row.get(m.field)
        return float("nan") if v is None else float(v)


# Compared for every objective against the reference (those whose metric is registered).
PAIRED_QUANTITIES: tuple[PairedQuantity, ...] = (
    PairedQuantity("collision", "collisions", "collisions", True),
    PairedQuantity("success", "success_rate", "success", True),
    PairedQuantity("timeout", "timeouts", "timeouts", True),
    PairedQuantity("speed", "speed", "speed", False),
)


def paired_quantities() -> tuple[PairedQuantity, ...]:
    return tuple(q for q in PAIRED_QUANTITIES if q.metric in METRICS)


@dataclass(frozen=True)
class PairedComparison:
    """One objective (or baseline) against the reference objective of the same planner.

    ``episodes``/``seeds``/``unpaired``: of the outcome pairing (test episodes kept,
    training seeds per episode, episodes of either arm dropped for want of a partner).
    ``tests``: quantity name (:data:`PAIRED_QUANTITIES`) -> :class:`capo.stats.PairedTest`.
    """

    planner: str
    objective: str
    reference: str
    episodes: int
    seeds: int
    unpaired: int
    tests: Mapping[str, PairedTest]
    baseline: bool = False  # the objective is a per-episode arm (a baseline predictor)

    @property
    def n_pairs(self) -> int:
        return self.episodes

    @property
    def collision(self) -> PairedTest | None:
        return self.tests.get("collision")

    @property
    def success(self) -> PairedTest | None:
        return self.tests.get("success")

    @property
    def timeout(self) -> PairedTest | None:
        return self.tests.get("timeout")

    @property
    def speed(self) -> PairedTest | None:
        return self.tests.get("speed")


# The protocol block: key, label. Values are text (see cell_protocol).
PROTOCOL_FIELDS: tuple[tuple[str, str], ...] = (
    ("budget", "Training budget"),
    ("batch_size", "Batch size"),
    ("lr", "Learning rate"),
    ("start", "Start"),
    ("selection", "Selection rule"),
    ("k_train", "K at training"),
    ("weight_refresh", "Planner-derived weights (grad_*, cf_*)"),
    ("seeds", "Training seeds"),
    ("test_episodes", "Test episodes per cell"),
    ("test_seed", "Test episode seed"),
    ("k_test_learned", "K at test, learned models"),
    ("k_test_oracle", "K at test, oracle"),
    ("control_error_every", "Control error scored on"),
)
_TRAIN_KEYS = ("budget", "batch_size", "lr", "start", "selection", "k_train", "weight_refresh", "seeds")
_SELECTION = {"auto": "the best held-out state, on the control error for objectives whose metric is the control "
                      "error, else on the NLL",
              "objective": "the best held-out state on the objective's metric",
              "nll": "the best held-out state on the NLL",
              "last": "the final state (held-out frames score the learning curve only)"}


def _budget(train: Mapping[str, Any]) -> str:
    """``N steps`` or ``N epochs``; "at most" with early stopping (every rule but ``last``)."""
    steps = int(train.get("steps") or 0)
    if steps > 0:
        text = f"{steps} step{'s' * (steps != 1)}"
    elif train.get("epochs") is not None:
        epochs = int(train["epochs"])
        text = f"{epochs} epoch{'s' * (epochs != 1)}"
    else:
        return "not recorded"
    every = int(train.get("eval_every") or 0)
    if steps > 0 and every > 0:
        text += f" (held-out scoring every {every} steps)"
    patience = train.get("patience")
    if train.get("select_on") == "last" or patience is None:
        return text
    return f"{text} at most (early stopping, patience {patience})"


def _start(train: Mapping[str, Any]) -> str:
    init = str(train.get("init") or "scratch")  # stores before train.init trained from scratch
    if init == "pretrained":
        steps = train.get("pretrain_steps")
        return f"pretrained ({steps} NLL pretraining steps)" if steps is not None else "pretrained"
    return init


def _selection(train: Mapping[str, Any]) -> str:
    rule = train.get("select_on")
    if rule is None:
        return "not recorded"
    text = f"{rule}: {_SELECTION[rule]}" if rule in _SELECTION else str(rule)
    holdout = train.get("holdout")
    return text + (f"; {100 * float(holdout):g}% held out" if holdout is not None else "")


def _weight_refresh(train: Mapping[str, Any]) -> str:
    refresh = int(train.get("weight_refresh", 1))  # absent: stores before the option, every batch
    if refresh == 1:
        return "recomputed every batch"
    if refresh == 0:
        return "computed in the first pass, reused after"
    return f"recomputed every {refresh} passes, reused between"


def cell_protocol(config: Mapping[str, Any]) -> dict[str, str]:
    """One cell config's protocol values as text (:data:`PROTOCOL_FIELDS` keys).

    A trained cell (``train`` present) gives every key; a baseline only the test keys.
    ``train.init`` / ``train.pretrain_steps`` may be absent (older stores): ``scratch``.
    """
    out: dict[str, str] = {}
    train = config.get("train")
    if isinstance(train, Mapping) and config.get("kind", "trained") != "baseline":
        if "k" not in train:
            k_train = "not recorded"
        else:  # None: each objective keeps its own sample count
            k_train = "the objective's default" if train["k"] is None else str(train["k"])
        out.update(budget=_budget(train), batch_size=str(train.get("batch_size", "not recorded")),
                   lr=f"{train['lr']:g}" if "lr" in train else "not recorded", start=_start(train),
                   selection=_selection(train), k_train=k_train, weight_refresh=_weight_refresh(train),
                   seeds=str(config.get("seed", "not recorded")))
    ev = config.get("eval")
    if isinstance(ev, Mapping):
        for key, name in (("test_episodes", "episodes"), ("test_seed", "seed"), ("k_test_learned", "k_learned"),
                          ("k_test_oracle", "k_oracle")):
            if name in ev:
                out[key] = str(ev[name])
        every = int(ev.get("control_error_every", 1))  # absent: stores before the option, every step
        out["control_error_every"] = "every step" if every == 1 else f"one step in {every} (t % {every} == 0)"
    return out


def protocol_of(configs: Iterable[Mapping[str, Any]]) -> dict[str, tuple[str, ...]]:
    """The distinct protocol values over cell configs (in order of appearance; seeds sorted)."""
    values: dict[str, list[str]] = {k: [] for k, _ in PROTOCOL_FIELDS}
    for config in configs:
        for k, v in cell_protocol(config).items():
            if v not in values[k]:
                values[k].append(v)
    def numeric(v: str) -> tuple[bool, int, str]:
        return (False, int(v), v) if v.lstrip("-").isdigit() else (True, 0, v)

    values["seeds"].sort(key=numeric)
    return {k: tuple(v) for k, v in values.items() if v}


@dataclass(frozen=True)
class Report:
    """Everything the renderers show; build it with :func:`build_report`.

    ``planners`` are table keys: the planner name, prefixed ``scenario/`` when the rows
    span several scenarios. ``rows[planner]`` is in display order. ``protocol``: the
    distinct values per :data:`PROTOCOL_FIELDS` key over the run configs (None when the
    report was built without them).
    """

    planners: tuple[str, ...]
    rows: Mapping[str, tuple[RowSummary, ...]]
    paired: Mapping[str, tuple[PairedComparison, ...]]
    notes: tuple[str, ...] = ()
    reference: str = REFERENCE_OBJECTIVE
    level: float = 0.95
    resamples: int = 2000
    bootstrap_seed: int = 0
    protocol: Mapping[str, tuple[str, ...]] | None = None
    weights_note: str = ""  # how the weight columns were computed; empty: no row has weight statistics
    # planner -> one rank correlation per open-loop metric against driving (empty without diagnostics)
    correlations: Mapping[str, tuple[MetricCorrelation, ...]] = field(default_factory=dict)

    @property
    def has_diagnostics(self) -> bool:
        """Whether some row has open-loop diagnostics (the report then shows their tables)."""
        return any(r.diagnostics for rs in self.rows.values() for r in rs)

    @property
    def has_weights(self) -> bool:
        """Whether the planner tables show the weight columns (some row has statistics or is degenerate)."""
        return any(r.weights or r.degenerate for rs in self.rows.values() for r in rs)

    def row(self, planner: str, objective: str) -> RowSummary | None:
        return next((r for r in self.rows.get(planner, ()) if r.objective == objective), None)

    @property
    def objectives(self) -> tuple[str, ...]:
        """Every objective present under any planner, in display order."""
        return tuple(sorted({r.objective for rs in self.rows.values() for r in rs}, key=_order_key))


SE_NOTE = ("± is the standard error of the cell's mean over its (training seed, test episode) rows, clustered by "
           "test episode (cluster-robust, from per-episode sums; with every seed on every episode: the standard "
           "deviation of the per-episode means over seeds / sqrt(episodes)); rates in %, counts in episodes.")


def paired_note(report: Report) -> str:
    """How the paired statistics were computed, as printed under their tables."""
    return (f"Per test episode, d = mean over training seeds of (objective − {report.reference}); a baseline, "
            f"evaluated once, pairs with every seed. Δ = mean of d (pp for rates, m/s for speed); interval: "
            f"{int(round(100 * report.level))}% percentile two-level bootstrap resampling test episodes (each with "
            f"all its seeds) and training seeds, {report.resamples} resamples, seed {report.bootstrap_seed}; "
            f"p: {SIGN_FLIP} test of the d for collisions, success and timeouts (exact McNemar with one seed), "
            f"{PAIRED_T}-test of the d for speed; p treats the training seeds as fixed (it asks whether these "
            f"trained models differ on this episode population), the interval also resamples seeds, so with few "
            f"seeds p can be far smaller than the interval's width suggests. Episodes: paired test episodes; "
            f"Seeds: training seeds per episode; "
            f"Unpaired: episodes of either arm dropped for want of a partner.")


# -- weight statistics from the training logs ----------------------------------------------

# Training-log terms of the weighted objectives the report shows (not episode metrics, not
# ranked): key, label, LaTeX label, scale, digits. ``w_zero_frac`` is shown in %.
WEIGHT_STATS: tuple[tuple[str, str, str, float, int], ...] = (
    ("event_lift", "Event lift", "Event lift", 1.0, 2),
    ("w_ess", "ESS", "ESS", 1.0, 2),
    ("w_zero_frac", "Zero w. %", r"Zero w. \%", 100.0, 1),
)
DEGENERATE_MARK = "†"
DEGENERATE_TEXT = "degenerate (all weights zero)"
DEGENERATE_NOTE = (f"{DEGENERATE_MARK} {DEGENERATE_TEXT}: in every held-out scoring of every training seed all "
                   f"weights were zero, so the objective trained nothing; the row shows the untrained (or "
                   f"pretrained start) model, not a result, and is not ranked.")


def weights_note(selection: Iterable[str] = ()) -> str:
    """How the weight columns were computed; ``selection``: the cells' select_on rules."""
    text = ("Event lift, ESS, Zero w. %: the weighted objectives' training-log terms (pooled event lift, Kish "
            "effective sample size as a fraction of the agents, share of zero weights), from the last held-out "
            "scoring of each training seed's log, averaged over seeds (NaN seeds left out; inf: only agents "
            "that do not enter the ego's path had zero weight); shown, not ranked; – for objectives without "
            "weights and baselines.")
    other = sorted({str(r) for r in selection} - {"last"})
    if other:
        text += (f" The last scoring is the selected state only under select_on=last; these cells select on "
                 f"{', '.join(other)}, so the columns describe the final training state.")
    return text


def _metric_rows(log: Sequence[Mapping[str, Any]]) -> list[Mapping[str, Any]]:
    """A training log's scoring rows (note rows ``{"note": ...}`` left out)."""
    return [r for r in log if isinstance(r, Mapping) and "note" not in r]


def _as_float(v: Any) -> float:
    try:
        return float(v)
    except (TypeError, ValueError):
        return math.nan


def weight_summary(logs: Sequence[Sequence[Mapping[str, Any]]]) -> tuple[dict[str, float], int, bool]:
    """(mean over seeds of the last scoring's :data:`WEIGHT_STATS`, seeds with any of them, degenerate).

    ``logs``: one training log per seed of a row. A stat's mean leaves out seeds where it is
    NaN (NaN when all are); an inf seed makes it inf. ``degenerate``: every seed's log has
    scoring rows and every one of them has ``degenerate == 1``.
    """
    scored = [_metric_rows(log) for log in logs]
    values: dict[str, list[float]] = {k: [] for k, *_ in WEIGHT_STATS}
    seeds = 0
    for rows in scored:
        if not rows:
            continue
        last = rows[-1]
        present = [k for k in values if k in last]
        seeds += bool(present)
        for k in present:
            values[k].append(_as_float(last[k]))
    means = {}
    for k, vs in values.items():
        if vs:
            kept = [v for v in vs if not math.isnan(v)]
            means[k] = float(np.mean(kept)) if kept else math.nan
    degenerate = bool(scored) and all(rows and all(_as_float(r.get("degenerate")) == 1.0 for r in rows)
                                      for rows in scored)
    return means, seeds, degenerate


# -- open-loop diagnostics (the grid's diagnose stage) -------------------------------------

@dataclass(frozen=True)
class DiagnosticColumn:
    """An open-loop metric of :func:`capo.diagnose.diagnose` as the report shows it (lower is better)."""

    key: str  # the diagnose() key; CSV column ``diag_<key>``
    label: str
    latex: str
    unit: str  # "%" for a rate (shown x 100)
    digits: int

    @property
    def scale(self) -> float:
        return 100.0 if self.unit == "%" else 1.0

    def format(self, value: float | None, se: bool = False) -> str:
        if value is None or not math.isfinite(float(value)):
            return "n/a"
        text = f"{self.scale * float(value):.{self.digits + se}f}"
        return text + "%" if self.unit == "%" and not se else text


DIAGNOSTIC_COLUMNS: tuple[DiagnosticColumn, ...] = (
    DiagnosticColumn("nll", "NLL", "NLL", "nats", 2),
    DiagnosticColumn("ade", "ADE", "ADE", "m", 2),
    DiagnosticColumn("fde", "FDE", "FDE", "m", 2),
    DiagnosticColumn("min_ade", "minADE10", r"minADE$_{10}$", "m", 2),
    DiagnosticColumn("phantom_brake_rate", "Phantom brake", "Phantom brake", "%", 1),
    DiagnosticColumn("missed_brake_rate", "Missed brake", "Missed brake", "%", 1),
    DiagnosticColumn("weighted_nll", "w-NLL", r"$w$-NLL", "nats", 2),
    DiagnosticColumn("weighted_ade", "w-ADE", r"$w$-ADE", "m", 2),
)
DIAGNOSTIC_KEYS = tuple(c.key for c in DIAGNOSTIC_COLUMNS)
DIAGNOSTICS_NOTE = ("Open-loop diagnostics (capo diagnose) on the planner's held-out test-configuration frames, "
                    "recorded with the expert (the planner on the oracle) and shared by every cell of the planner: "
                    "NLL per agent (nats; n/a without a likelihood), ADE / FDE of one sample and minADE of 10 (m), "
                    "phantom / missed brake: share of frames where the plan from a sampled future brakes at "
                    "least 1 m/s^2 harder / softer than the plan from the true futures, w-NLL / w-ADE: weighted "
                    "by the oracle's counterfactual control weights. Mean over the row's cells (training seeds) "
                    "± the standard error over them (none with one cell); all lower is better; not episode "
                    "metrics.")
CORRELATION_NOTE = ("Spearman rank correlation (ρ, with its p-value) between each open-loop metric and the cell's "
                    "closed-loop collision rate and success rate, across the planner's learned cells (objectives "
                    "× training seeds, one point per cell; cells whose metric is NaN left out). A good open-loop "
                    "metric has ρ > 0 with collisions and ρ < 0 with success. With few cells the correlations are "
                    "noisy: read them as a hint, not a result; – where fewer than 3 cells or a constant column "
                    "leave ρ undefined.")


@dataclass(frozen=True)
class MetricCorrelation:
    """How one open-loop metric ranks a planner's learned cells against their driving."""

    metric: str  # a DIAGNOSTIC_KEYS key
    cells: int  # cells with a finite metric (and rates)
    collision_rho: float
    collision_p: float
    success_rho: float
    success_p: float


def rank_correlation(x: Sequence[float], y: Sequence[float]) -> tuple[float, float, int]:
    """(Spearman's rho, its two-sided p-value, n) over the pairs where both are finite.

    NaN rho and p when fewer than 3 pairs remain or either column is constant.
    """
    from scipy.stats import spearmanr

    a, b = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    keep = np.isfinite(a) & np.isfinite(b)
    a, b = a[keep], b[keep]
    n = int(keep.sum())
    if n < 3 or np.ptp(a) == 0 or np.ptp(b) == 0:
        return math.nan, math.nan, n
    result = spearmanr(a, b)
    return float(result.statistic), float(result.pvalue), n


def diagnostic_summary(cells: Sequence[Mapping[str, Any]]) -> dict[str, float]:
    """Mean and standard error (``_se``, sample standard deviation / sqrt(n)) over cells' diagnostics.

    Per key the cells with a finite value count; NaN when none (the mean) or fewer than two (the SE).
    """
    out: dict[str, float] = {}
    for key in DIAGNOSTIC_KEYS:
        v = np.array([_as_float(c.get(key)) for c in cells], dtype=float)
        v = v[np.isfinite(v)]
        out[key] = float(v.mean()) if len(v) else math.nan
        out[key + "_se"] = float(v.std(ddof=1) / math.sqrt(len(v))) if len(v) > 1 else math.nan
    return out


def _cell_rates(rows: Sequence[Mapping[str, Any]]) -> tuple[float, float]:
    """(collision rate, success rate) of one cell's episode rows, as fractions."""
    if not rows:
        return math.nan, math.nan
    return (sum(r.get("outcome") == "collision" for r in rows) / len(rows),
            sum(r.get("outcome") == "success" for r in rows) / len(rows))


def metric_correlations(cells: Sequence[tuple[Mapping[str, Any], Sequence[Mapping[str, Any]]]]
                        ) -> tuple[MetricCorrelation, ...]:
    """One :class:`MetricCorrelation` per :data:`DIAGNOSTIC_KEYS` key over ``(diagnostics, episode rows)``
    of a planner's learned cells."""
    rates = [_cell_rates(rows) for _, rows in cells]
    collision, success = [c for c, _ in rates], [s for _, s in rates]
    out = []
    for key in DIAGNOSTIC_KEYS:
        x = [_as_float(d.get(key)) for d, _ in cells]
        rc, pc, n = rank_correlation(x, collision)
        rs, ps, _ = rank_correlation(x, success)
        out.append(MetricCorrelation(key, n, rc, pc, rs, ps))
    return tuple(out)


def _load_diagnostics(source: Any) -> dict[str, Mapping[str, Any]]:
    """cell hash -> metrics from a store's ``diagnostics()`` (done diagnoses); {} for anything else."""
    if not callable(getattr(source, "diagnostics", None)):
        return {}
    out = {}
    for h, d in source.diagnostics().items():
        metrics = d.get("metrics") if isinstance(d, Mapping) and "metrics" in d else d
        if isinstance(metrics, Mapping):
            out[h] = metrics
    return out


# -- building ------------------------------------------------------------------------------


def _load_rows(source: Any) -> list[Mapping[str, Any]]:
    # Duck-typed so any store with ResultStore.episodes() works, not only ours.
    return list(source.episodes()) if hasattr(source, "episodes") else list(source)


def _load_configs(source: Any, runs: Iterable[Mapping[str, Any]] | None) -> list[Mapping[str, Any]] | None:
    """Cell configs from ``runs`` (store run dicts with ``config``, or configs), else from a store's done runs."""
    if runs is None:
        if not hasattr(source, "runs"):
            return None
        runs = source.runs(status="done")
    return [r["config"] if isinstance(r.get("config"), Mapping) else r for r in runs]


def _metric_values(metric: Metric, rows: Sequence[Mapping[str, Any]]) -> np.ndarray:
    """Per row the value a metric averages: its 0/1 indicator (rate, count) or its field (mean)."""
    if metric.aggregate in ("rate", "count"):
        if metric.outcome is not None:
            return np.array([r.get(metric.field) == metric.outcome for r in rows], dtype=float)
        return np.array([bool(r.get(metric.field)) for r in rows], dtype=float)
    return np.array([np.nan if r.get(metric.field) is None else float(r.get(metric.field)) for r in rows],
                    dtype=float)


def clustered_summary(rows: Sequence[Mapping[str, Any]]) -> dict[str, float | int]:
    """:func:`capo.metrics.summarize` with every ``_se`` clustered by test episode (``episode_seed``)."""
    out = dict(summarize(rows))
    episodes = np.array([r["episode_seed"] for r in rows])
    for m in METRICS:
        if not m.has_se:
            continue
        se = clustered_se(_metric_values(m, rows), episodes)
        out[m.name + "_se"] = {"rate": 100.0 * se, "count": len(rows) * se}.get(m.aggregate, se)
    return out


def build_report(source: Any, *, runs: Iterable[Mapping[str, Any]] | None = None, scenario: str | None = None,
                 reference: str = REFERENCE_OBJECTIVE, resamples: int = 2000, level: float = 0.95,
                 seed: int = 0, train_logs: Mapping[str, Sequence[Mapping[str, Any]]] | None = None,
                 diagnostics: Mapping[str, Mapping[str, Any]] | None = None) -> Report:
    """Aggregate episode rows (a :class:`capo.store.ResultStore` or an iterable of row dicts).

    Each row needs ``planner, objective, seed, episode_seed, outcome`` and the metric
    keys of :func:`capo.metrics.summarize`; ``scenario`` is optional (filtered on when
    given). ``runs``: the cells' run configs for the protocol and the arms' kinds —
    :meth:`capo.store.ResultStore.runs` dicts (their ``config``) or the config dicts
    themselves; read from ``source`` when it is a store and ``runs`` is None. Without
    configs, ``oracle`` and ``constant_velocity`` are taken for baselines.
    ``resamples``/``level``/``seed`` configure the cluster bootstrap. ``train_logs``: cell
    hash -> training log (:meth:`capo.store.ResultStore.train_log`), read from ``source``
    when it is a store and ``train_logs`` is None; a cell's hash is its episode rows'
    ``cell_hash`` or its config's :func:`capo.store.cell_hash`. Each row's weight statistics
    and degeneracy come from its seeds' logs (:func:`weight_summary`); a degenerate row is
    marked and not ranked. ``diagnostics``: cell hash -> open-loop metrics (the grid's diagnose
    stage, :meth:`capo.store.ResultStore.diagnostics`), read from ``source`` when it is a store
    and ``diagnostics`` is None; each row shows the mean and standard error over its cells
    (:func:`diagnostic_summary`) and each planner the rank correlations of the metrics with its
    learned cells' collision and success rates (:func:`metric_correlations`).
    """
    rows = [r for r in _load_rows(source) if scenario is None or r.get("scenario") == scenario]
    configs = _load_configs(source, runs)
    if configs is not None and scenario is not None:
        configs = [c for c in configs if c.get("scenario") == scenario]
    scenarios = {r.get("scenario") for r in rows}
    multi = len(scenarios) > 1
    # With several scenarios, pooling them would mix worlds: key tables by scenario too.
    def key(r: Mapping[str, Any]) -> str:
        return f"{r.get('scenario')}/{r['planner']}" if multi else str(r["planner"])

    cells: dict[str, dict[str, list[Mapping[str, Any]]]] = defaultdict(lambda: defaultdict(list))
    for r in rows:
        cells[key(r)][str(r["objective"])].append(r)
    cell_configs: dict[tuple[str, str], list[Mapping[str, Any]]] = defaultdict(list)
    for c in configs or ():
        if "planner" in c and "objective" in c:
            cell_configs[(key(c), str(c["objective"]))].append(c)

    def kind(planner: str, obj: str) -> str:
        kinds = {str(c["kind"]) for c in cell_configs.get((planner, obj), ()) if "kind" in c}
        if kinds:
            return "baseline" if kinds == {"baseline"} else "trained"
        return "baseline" if objective_info(obj).group == "reference" else "trained"

    def row_protocol(planner: str, obj: str) -> dict[str, str]:
        return {k: ", ".join(v) for k, v in protocol_of(cell_configs.get((planner, obj), ())).items()}

    row_hashes: dict[tuple[str, str], set[str]] = defaultdict(set)
    for r in rows:
        if r.get("cell_hash"):
            row_hashes[(key(r), str(r["objective"]))].add(str(r["cell_hash"]))
    if any(cell_configs.values()):
        from capo.store import cell_hash

        for k, cs in cell_configs.items():
            for c in cs:
                if "scenario" in c and "seed" in c:
                    row_hashes[k].add(cell_hash(c))
    if train_logs is None and callable(getattr(source, "train_log", None)):
        train_logs = {h: source.train_log(h) for hs in row_hashes.values() for h in sorted(hs)}
    logs_of = train_logs or {}
    diag_of = _load_diagnostics(source) if diagnostics is None else dict(diagnostics)

    def row_diagnostics(planner: str, obj: str) -> tuple[dict[str, float], int]:
        found = [diag_of[h] for h in sorted(row_hashes.get((planner, obj), ())) if h in diag_of]
        return (diagnostic_summary(found), len(found)) if found else ({}, 0)

    def row_weights(planner: str, obj: str) -> tuple[dict[str, float], int, bool]:
        hashes = sorted(row_hashes.get((planner, obj), ()))
        if not any(h in logs_of for h in hashes):
            return {}, 0, False
        return weight_summary([logs_of.get(h, ()) for h in hashes])

    notes: list[str] = []
    selection: set[str] = set()
    tables: dict[str, tuple[RowSummary, ...]] = {}
    paired: dict[str, tuple[PairedComparison, ...]] = {}
    correlations: dict[str, tuple[MetricCorrelation, ...]] = {}
    for planner in sorted(cells):
        by_obj = cells[planner]
        kinds = {obj: kind(planner, obj) for obj in by_obj}
        tables[planner] = tuple(
            RowSummary(planner, obj, tuple(sorted({int(r["seed"]) for r in by_obj[obj]})),
                       clustered_summary(by_obj[obj]), len({r["episode_seed"] for r in by_obj[obj]}), kinds[obj],
                       row_protocol(planner, obj), *row_weights(planner, obj), *row_diagnostics(planner, obj))
            for obj in sorted(by_obj, key=_order_key))
        learned = []
        for obj in by_obj:
            if kinds[obj] == "baseline":
                continue
            by_hash: dict[str, list[Mapping[str, Any]]] = defaultdict(list)
            for r in by_obj[obj]:
                if r.get("cell_hash"):
                    by_hash[str(r["cell_hash"])].append(r)
            learned += [(diag_of[h], cell_rows) for h, cell_rows in sorted(by_hash.items()) if h in diag_of]
        if learned:
            correlations[planner] = metric_correlations(learned)
        for r in tables[planner]:
            if r.degenerate:
                notes.append(f"{planner}/{r.objective}: {DEGENERATE_TEXT} in every scoring of seeds "
                             f"{', '.join(map(str, r.seeds))}; marked {DEGENERATE_MARK}, not ranked.")
            if r.weights:
                selection.update(str(c["train"]["select_on"]) for c in cell_configs.get((planner, r.objective), ())
                                 if isinstance(c.get("train"), Mapping) and c["train"].get("select_on"))
        counts = {r.episodes for r in tables[planner] if r.info.ranked}
        if len(counts) > 1:
            notes.append(f"{planner}: rows have different episode counts {sorted(counts)}; "
                         f"collisions are ranked by rate, not count.")
        paired[planner] = _pair_planner(planner, by_obj, kinds, reference, resamples, level, seed, notes)
    protocol = None if configs is None else protocol_of(configs)
    if configs is not None and not configs:
        notes.append("no run configs: the protocol is not recorded.")
    weighted = any(r.weights or r.degenerate for rs in tables.values() for r in rs)
    return Report(tuple(tables), tables, paired, tuple(notes), reference, level, resamples, seed, protocol,
                  weights_note(selection) if weighted else "", correlations)


def _arm_rows(planner: str, objective: str, rows: Sequence[Mapping[str, Any]],
              notes: list[str]) -> dict[tuple[int, int], Mapping[str, Any]]:
    """(seed, episode_seed) -> row of one cell group's rows."""
    out = {(int(r["seed"]), int(r["episode_seed"])): r for r in rows}
    if len(out) < len(rows):
        notes.append(f"{planner}/{objective}: {len(rows) - len(out)} duplicate (seed, episode_seed) rows; "
                     f"pairing kept the last of each.")
    return out


def _pair_planner(planner: str, by_obj: Mapping[str, Sequence[Mapping[str, Any]]], kinds: Mapping[str, str],
                  reference: str, resamples: int, level: float, seed: int,
                  notes: list[str]) -> tuple[PairedComparison, ...]:
    if reference not in by_obj:
        notes.append(f"{planner}: no {reference} cell, so no paired statistics.")
        return ()
    ref = _arm_rows(planner, reference, by_obj[reference], notes)
    quantities = paired_quantities()
    out = []
    for obj in sorted(by_obj, key=_order_key):
        if obj == reference:
            continue
        mine = _arm_rows(planner, obj, by_obj[obj], notes)
        tests: dict[str, PairedTest] = {}
        outcome_pairing = None
        for q in quantities:
            pairing = pair_arms({k: q.value(r) for k, r in mine.items()}, {k: q.value(r) for k, r in ref.items()},
                                arm_per_seed=kinds[obj] != "baseline", ref_per_seed=kinds[reference] != "baseline")
            if outcome_pairing is None and q.binary:
                outcome_pairing = pairing
            tests[q.name] = paired_test(q.name, pairing.x, pairing.y, binary=q.binary, dropped=pairing.dropped,
                                        resamples=resamples, level=level, seed=seed)
        if outcome_pairing is None:  # no binary quantity registered: use the first one's pairing
            outcome_pairing = pair_arms({k: 0.0 for k in mine}, {k: 0.0 for k in ref},
                                        arm_per_seed=kinds[obj] != "baseline",
                                        ref_per_seed=kinds[reference] != "baseline")
        where = f"{planner}/{obj} vs {reference}"
        if not outcome_pairing.episodes:
            notes.append(f"{where}: no test episode in both arms for a common seed; no paired statistics.")
            continue
        if outcome_pairing.dropped_seeds:
            notes.append(f"{where}: training seeds {', '.join(map(str, outcome_pairing.dropped_seeds))} are not in "
                         f"both arms and were left out of the pairing.")
        if outcome_pairing.dropped:
            notes.append(f"{where}: {outcome_pairing.dropped} test episodes without a partner (missing in one arm "
                         f"or for one seed) were dropped from the pairing; {len(outcome_pairing.episodes)} paired.")
        for q in quantities:
            t = tests[q.name]
            if not q.binary and t.dropped > outcome_pairing.dropped:
                notes.append(f"{where}: {q.name} paired on {t.episodes} episodes ({t.dropped} dropped: missing or "
                             f"non-finite values).")
        out.append(PairedComparison(planner, obj, reference, len(outcome_pairing.episodes),
                                    max(1, len(outcome_pairing.seeds)), outcome_pairing.dropped, tests,
                                    kinds[obj] == "baseline"))
    return tuple(out)


# -- ranking -------------------------------------------------------------------------------


def _rank_value(row: RowSummary, metric: Metric) -> float:
    """The value ranked for a metric: as displayed (rounded), a count as a rate of the row's episodes."""
    v = float(row.summary[metric.name])
    if metric.aggregate == "count":
        return v / row.episodes
    return round(v, metric.digits) if math.isfinite(v) else v


def column_ranks(rows: Sequence[RowSummary], metric: Metric) -> dict[str, int]:
    """objective -> 1 (best), 2 (second) or 0; ties share a rank; reference and degenerate rows are skipped.

    Empty for a metric that is not ranked (:attr:`capo.metrics.Metric.ranked`).
    """
    if not metric.ranked:
        return {}
    values = {r.objective: _rank_value(r, metric) for r in rows if r.info.ranked and not r.degenerate}
    finite = sorted({v for v in values.values() if math.isfinite(v)}, reverse=bool(metric.higher_is_better))
    place = {v: i + 1 for i, v in enumerate(finite[:2])}
    return {o: place.get(v, 0) for o, v in values.items()}


def ranks(report: Report, planner: str) -> dict[str, dict[str, int]]:
    """objective -> metric name -> rank (1 bold, 2 underlined, 0 plain) for one planner's ranked columns."""
    rows = report.rows[planner]
    per_col = {m.name: column_ranks(rows, m) for m in METRICS.table() if m.ranked}
    return {r.objective: {k: per_col[k].get(r.objective, 0) for k in per_col} for r in rows}


# -- a neutral table model, rendered by markdown / latex / rich ----------------------------


@dataclass(frozen=True)
class _Cell:
    text: str
    se: str = ""
    rank: int = 0
    tex: str | None = None  # LaTeX source when it differs from escaping ``text``


@dataclass(frozen=True)
class _Table:
    title: str
    header: tuple[_Cell, ...]
    lines: tuple[tuple[_Cell, ...] | str, ...]  # a str line starts a section (its heading, maybe "")
    footnotes: tuple[str, ...] = ()  # printed under the table


def _value_cell(row: RowSummary, metric: Metric, rank: int) -> _Cell:
    """A summary value (± its standard error when finite); ``n/a`` for a missing or NaN value."""
    v = row.summary.get(metric.name, float("nan"))
    se = row.summary.get(metric.name + "_se", float("nan")) if metric.has_se else float("nan")
    return _Cell(metric.format(v), metric.format(se, se=True) if math.isfinite(se) else "", rank)


def _title_cell(metric: Metric) -> _Cell:
    """A column header: the metric's label and the arrow of its preferred direction."""
    arrow = {"↑": r" $\uparrow$", "↓": r" $\downarrow$"}.get(metric.arrow, "")
    latex = metric.latex if metric.latex is not None else latex_escape(metric.label)
    return _Cell(f"{metric.label} {metric.arrow}".rstrip(), tex=latex + arrow)


def _label_cell(objective: str, degenerate: bool = False) -> _Cell:
    """An objective's label; a degenerate row's with :data:`DEGENERATE_MARK` (explained under the table)."""
    info = objective_info(objective)
    if degenerate:
        return _Cell(f"{info.label} {DEGENERATE_MARK}", tex=info.latex + r"$^\dagger$")
    return _Cell(info.label, tex=info.latex)


def format_weight(value: float | None, scale: float = 1.0, digits: int = 2) -> str:
    """A weight statistic as printed: ``inf``, ``n/a`` for NaN, ``–`` when absent."""
    if value is None:
        return "–"
    v = float(value)
    if math.isnan(v):
        return "n/a"
    if math.isinf(v):
        return "inf" if v > 0 else "-inf"
    return f"{scale * v:.{digits}f}"


def _weight_cells(row: RowSummary) -> tuple[_Cell, ...]:
    cells = []
    for k, _, _, scale, digits in WEIGHT_STATS:
        text = format_weight(row.weights.get(k), scale, digits)
        cells.append(_Cell(text, tex="--" if text == "–" else None))
    return tuple(cells)


def _planner_table(report: Report, planner: str) -> _Table:
    rk = ranks(report, planner)
    columns = METRICS.table()
    lines: list[tuple[_Cell, ...] | str] = []
    group = None
    for row in report.rows[planner]:
        if row.info.group != group:
            group = row.info.group
            lines.append(_SECTION_TITLES[group])
        weights = _weight_cells(row) if report.has_weights else ()
        lines.append((_label_cell(row.objective, row.degenerate),
                      *(_value_cell(row, m, rk[row.objective].get(m.name, 0)) for m in columns), *weights))
    header = (_Cell("Predictive Model"), *(_title_cell(m) for m in columns))
    if report.has_weights:
        header += tuple(_Cell(label, tex=tex) for _, label, tex, _, _ in WEIGHT_STATS)
    footnotes = (DEGENERATE_NOTE,) if any(r.degenerate for r in report.rows[planner]) else ()
    return _Table(f"Planner {planner}", header, tuple(lines), footnotes)


def _matrix_metrics() -> tuple[Metric, ...]:
    return tuple(m for m in METRICS if m.matrix)


def _matrix_cell(row: RowSummary, metric: Metric) -> _Cell:
    """A matrix value; a degenerate row's with :data:`DEGENERATE_MARK` after it."""
    cell = _value_cell(row, metric, 0)
    return _Cell(f"{cell.text} {DEGENERATE_MARK}", cell.se) if row.degenerate else cell


def _matrix_tables(report: Report) -> tuple[_Table, ...]:
    header = (_Cell("Objective"), *(_Cell(p) for p in report.planners))
    out = []
    for metric in _matrix_metrics():
        lines = []
        for obj in report.objectives:
            cells = [report.row(p, obj) for p in report.planners]
            lines.append((_label_cell(obj), *(_Cell("–", tex="--") if r is None else _matrix_cell(r, metric)
                                              for r in cells)))
        footnotes = (DEGENERATE_NOTE,) if any(r.degenerate for rs in report.rows.values() for r in rs) else ()
        out.append(_Table(f"{metric.label} by planner and objective", header, tuple(lines), footnotes))
    return tuple(out)


def _signed(x: float, digits: int) -> str:
    return f"{x:+.{digits}f}" if math.isfinite(x) else "n/a"


def _diff_text(t: PairedTest, q: PairedQuantity) -> str:
    """Δ with its interval in printed units: ``-10.0 [-18.0, -2.0]``."""
    d = q.digits
    return (f"{_signed(q.scale * t.diff, d)} [{_signed(q.scale * t.ci_low, d)}, "
            f"{_signed(q.scale * t.ci_high, d)}]")


def format_p(p: float) -> str:
    """A p-value to 3 significant digits (n/a when undefined)."""
    return f"{p:.3g}" if math.isfinite(p) else "n/a"


def _paired_tables(report: Report) -> tuple[_Table, ...]:
    pct = int(round(100 * report.level))
    quantities = paired_quantities()
    header = [_Cell("Objective"), _Cell("Episodes"), _Cell("Seeds"), _Cell("Unpaired")]
    for q in quantities:
        header += [_Cell(f"Δ {q.label} {q.unit} [{pct}% CI]"), _Cell(f"p ({SIGN_FLIP if q.binary else PAIRED_T})")]
    out = []
    for planner in report.planners:
        lines = []
        for pc in report.paired[planner]:
            row = report.row(planner, pc.objective)
            cells = [_label_cell(pc.objective, row is not None and row.degenerate), _Cell(str(pc.episodes)),
                     _Cell(str(pc.seeds)), _Cell(str(pc.unpaired))]
            for q in quantities:
                t = pc.tests[q.name]
                cells += [_Cell(_diff_text(t, q)), _Cell(format_p(t.p_value))]
            lines.append(tuple(cells))
        if lines:
            title = f"Planner {planner}: paired against {objective_info(report.reference).label} ({report.reference})"
            out.append(_Table(title, tuple(header), tuple(lines)))
    return tuple(out)


def diagnostic_ranks(rows: Sequence[RowSummary], column: DiagnosticColumn) -> dict[str, int]:
    """objective -> 1 (lowest), 2 (second) or 0 for one diagnostic column, as printed (rounded);
    reference and degenerate rows are skipped, like :func:`column_ranks`."""
    values = {}
    for r in rows:
        v = r.diagnostics.get(column.key, math.nan)
        if r.info.ranked and not r.degenerate and math.isfinite(v):
            values[r.objective] = round(column.scale * v, column.digits)
    place = {v: i + 1 for i, v in enumerate(sorted(set(values.values()))[:2])}
    return {o: place.get(v, 0) for o, v in values.items()}


def _diagnostic_cell(row: RowSummary, column: DiagnosticColumn, rank: int) -> _Cell:
    if not row.diagnostics:
        return _Cell("–", tex="--")
    v, se = row.diagnostics.get(column.key, math.nan), row.diagnostics.get(column.key + "_se", math.nan)
    text = column.format(v)
    return _Cell(text, column.format(se, se=True) if math.isfinite(se) else "", rank,
                 tex=text.replace("%", r"\%"))


def _diagnostics_tables(report: Report) -> tuple[_Table, ...]:
    """Per planner with diagnostics: one line per row, the :data:`DIAGNOSTIC_COLUMNS` ± SE over seeds."""
    header = (_Cell("Predictive Model"),
              *(_Cell(f"{c.label} ↓", tex=c.latex + r" $\downarrow$") for c in DIAGNOSTIC_COLUMNS), _Cell("Cells"))
    out = []
    for planner in report.planners:
        rows = report.rows[planner]
        if not any(r.diagnostics for r in rows):
            continue
        rk = {c.key: diagnostic_ranks(rows, c) for c in DIAGNOSTIC_COLUMNS}
        lines: list[tuple[_Cell, ...] | str] = []
        group = None
        for row in rows:
            if row.info.group != group:
                group = row.info.group
                lines.append(_SECTION_TITLES[group])
            lines.append((_label_cell(row.objective, row.degenerate),
                          *(_diagnostic_cell(row, c, rk[c.key].get(row.objective, 0)) for c in DIAGNOSTIC_COLUMNS),
                          _Cell(str(row.diagnostic_cells) if row.diagnostics else "–")))
        footnotes = (DEGENERATE_NOTE,) if any(r.degenerate for r in rows) else ()
        out.append(_Table(f"Planner {planner}: open-loop diagnostics", header, tuple(lines), footnotes))
    return tuple(out)


def _rho_cell(x: float, digits: int = 2) -> _Cell:
    return _Cell(f"{x:+.{digits}f}") if math.isfinite(x) else _Cell("–", tex="--")


def _pcell(p: float) -> _Cell:
    return _Cell(f"{p:.3g}") if math.isfinite(p) else _Cell("–", tex="--")


def _correlation_tables(report: Report) -> tuple[_Table, ...]:
    """Per planner: which open-loop metric predicts driving (Spearman ρ against collision / success rate)."""
    header = (_Cell("Open-loop metric"), _Cell("Cells"), _Cell("ρ collision rate", tex=r"$\rho$ collision rate"),
              _Cell("p"), _Cell("ρ success rate", tex=r"$\rho$ success rate"), _Cell("p"))
    labels = {c.key: c for c in DIAGNOSTIC_COLUMNS}
    out = []
    for planner in report.planners:
        corr = report.correlations.get(planner)
        if not corr:
            continue
        lines = tuple((_Cell(labels[c.metric].label, tex=labels[c.metric].latex), _Cell(str(c.cells)),
                       _rho_cell(c.collision_rho), _pcell(c.collision_p), _rho_cell(c.success_rho),
                       _pcell(c.success_p)) for c in corr)
        out.append(_Table(f"Planner {planner}: which open-loop metric predicts driving", header, lines))
    return tuple(out)


def _protocol_table(report: Report) -> _Table:
    header = (_Cell("Setting"), _Cell("Value"))
    if report.protocol is None:
        return _Table("Protocol", header, (
            (_Cell("Run configs"), _Cell("not recorded (the report was built from episode rows only)")),))
    lines = tuple((_Cell(label), _Cell(", ".join(report.protocol[k]))) for k, label in PROTOCOL_FIELDS
                  if k in report.protocol)
    return _Table("Protocol", header, lines or ((_Cell("Run configs"), _Cell("record no protocol setting")),))


def _all_tables(report: Report) -> tuple[tuple[_Table, ...], tuple[_Table, ...], tuple[_Table, ...]]:
    return (tuple(_planner_table(report, p) for p in report.planners), _matrix_tables(report), _paired_tables(report))


# -- markdown ------------------------------------------------------------------------------


def _md_cell(cell: _Cell) -> str:
    text = cell.text.replace("|", r"\|")
    text = {1: f"**{text}**", 2: f"<u>{text}</u>"}.get(cell.rank, text)
    return f"{text} ± {cell.se}" if cell.se else text


def _md_table(table: _Table, heading: bool = True, align: str = "---:|") -> str:
    width = len(table.header)
    out = [f"#### {table.title}", ""] if heading else []
    out += ["| " + " | ".join(_md_cell(c) for c in table.header) + " |", "|" + "---|" + align * (width - 1)]
    for line in table.lines:
        if isinstance(line, str):
            if line:
                out.append(f"| *{line}* |" + " |" * (width - 1))
            continue
        out.append("| " + " | ".join(_md_cell(c) for c in line) + " |")
    if table.footnotes:
        out += [""] + [f"*{n}*" for n in table.footnotes]
    return "\n".join(out)


def to_markdown(report: Report) -> str:
    """All tables as GitHub Markdown (best in **bold**, second <u>underlined</u>), the protocol first."""
    planner_tables, matrix, paired = _all_tables(report)
    parts = ["## Protocol", _md_table(_protocol_table(report), heading=False, align="---|")]
    parts.append("## Closed-loop results (mean ± standard error clustered by test episode, "
                 "pooled over training seeds)")
    parts.append(SE_NOTE)
    parts += [_md_table(t) for t in planner_tables]
    if report.weights_note:
        parts.append(report.weights_note)
    if report.has_diagnostics:
        parts.append("## Open-loop diagnostics (held-out test frames, mean ± standard error over training seeds)")
        parts.append(DIAGNOSTICS_NOTE)
        parts += [_md_table(t) for t in _diagnostics_tables(report)]
        parts.append("## Which open-loop metric predicts driving")
        parts.append(CORRELATION_NOTE)
        parts += [_md_table(t) for t in _correlation_tables(report)] or [
            "No learned cell has diagnostics, so no correlations."]
    parts.append("## Planner × objective")
    parts += [_md_table(t) for t in matrix]
    parts.append(f"## Paired statistics against {report.reference} (clustered by test episode)")
    parts.append(paired_note(report))
    parts += [_md_table(t) for t in paired] or ["No paired statistics."]
    if report.notes:
        parts.append("## Notes\n\n" + "\n".join(f"- {n}" for n in report.notes))
    return "\n\n".join(parts) + "\n"


# -- latex ---------------------------------------------------------------------------------

_LATEX_SPECIALS = {"\\": r"\textbackslash{}", "&": r"\&", "%": r"\%", "$": r"\$", "#": r"\#", "_": r"\_",
                   "{": r"\{", "}": r"\}", "~": r"\textasciitilde{}", "^": r"\textasciicircum{}",
                   "Δ": r"$\Delta$", "–": "--", "×": r"$\times$", "±": r"$\pm$", "−": "-", "†": r"$\dagger$"}


def latex_escape(text: str) -> str:
    """Text safe for LaTeX (special characters escaped)."""
    return "".join(_LATEX_SPECIALS.get(ch, ch) for ch in text)


def _tex_cell(cell: _Cell) -> str:
    text = cell.tex if cell.tex is not None else latex_escape(cell.text)
    text = {1: rf"\textbf{{{text}}}", 2: rf"\underline{{{text}}}"}.get(cell.rank, text)
    return rf"{text} \scriptsize{{$\pm {cell.se}$}}" if cell.se else text


def _tex_table(table: _Table, columns: str | None = None) -> str:
    width = len(table.header)
    out = [f"% {latex_escape(table.title)}", rf"\begin{{tabular}}{{{columns or 'l' + 'c' * (width - 1)}}}", r"\hline",
           " & ".join(_tex_cell(c) for c in table.header) + r" \\", r"\hline"]
    for i, line in enumerate(table.lines):
        if isinstance(line, str):
            if i > 0:
                out.append(r"\hline")
            if line:
                out.append(rf"\textit{{{latex_escape(line)}}} \\")
            continue
        out.append(" & ".join(_tex_cell(c) for c in line) + r" \\")
    out += [r"\hline", r"\end{tabular}"]
    out += [_tex_comment(n) for n in table.footnotes]
    return "\n".join(out)


def _tex_comment(text: str) -> str:
    return f"% {latex_escape(text)}"


def to_latex(report: Report) -> str:
    """All tables as plain LaTeX tabulars in the paper's style (needs no package), the protocol first.

    How the ``±`` and the paired statistics were computed is written as comments (a caption's text).
    """
    planner_tables, matrix, paired = _all_tables(report)
    parts = [_tex_table(_protocol_table(report), "ll"), _tex_comment(SE_NOTE)]
    parts += [_tex_table(t) for t in planner_tables]
    if report.weights_note:
        parts.append(_tex_comment(report.weights_note))
    if report.has_diagnostics:
        parts.append(_tex_comment(DIAGNOSTICS_NOTE))
        parts += [_tex_table(t) for t in _diagnostics_tables(report)]
        parts.append(_tex_comment(CORRELATION_NOTE))
        parts += [_tex_table(t) for t in _correlation_tables(report)]
    parts += [_tex_table(t) for t in matrix]
    if paired:
        parts.append(_tex_comment(paired_note(report)))
    parts += [_tex_table(t) for t in paired]
    parts += [f"% note: {latex_escape(n)}" for n in report.notes]
    return "\n\n".join(parts) + "\n"


# -- csv / json ----------------------------------------------------------------------------

_TEST_KEYS = ("diff", "ci_low", "ci_high", "p_value", "test", "unit", "mean", "reference_mean", "episodes", "seeds",
              "dropped", "b", "c")


def _test_fields(t: PairedTest, q: PairedQuantity) -> dict[str, Any]:
    """A test in printed units: diff, interval and means in pp (binary) or the metric's unit."""
    return {"diff": q.scale * t.diff, "ci_low": q.scale * t.ci_low, "ci_high": q.scale * t.ci_high,
            "p_value": t.p_value, "test": t.test, "unit": q.unit, "mean": q.scale * t.mean,
            "reference_mean": q.scale * t.reference_mean, "episodes": t.episodes, "seeds": t.seeds,
            "dropped": t.dropped, "b": t.b, "c": t.c}


def _paired_keys() -> tuple[str, ...]:
    return ("reference", "paired_episodes", "paired_seeds", "unpaired_episodes",
            *(f"{q.name}_{k}" for q in paired_quantities() for k in _TEST_KEYS))


def _paired_fields(pc: PairedComparison | None) -> dict[str, Any]:
    if pc is None:
        return {k: float("nan") for k in _paired_keys()} | {"reference": ""}
    out: dict[str, Any] = {"reference": pc.reference, "paired_episodes": pc.episodes, "paired_seeds": pc.seeds,
                           "unpaired_episodes": pc.unpaired}
    for q in paired_quantities():
        out.update({f"{q.name}_{k}": v for k, v in _test_fields(pc.tests[q.name], q).items()})
    return out


_PROTOCOL_COLUMNS = tuple(f"protocol_{k}" for k, _ in PROTOCOL_FIELDS)
_DIAGNOSTIC_CSV = (*(f"diag_{k}{se}" for k in DIAGNOSTIC_KEYS for se in ("", "_se")), "diag_cells")


def _diagnostic_fields(row: RowSummary) -> dict[str, Any]:
    """A row's ``diag_*`` CSV columns (rates as fractions; empty strings without diagnostics)."""
    if not row.diagnostics:
        return {k: "" for k in _DIAGNOSTIC_CSV}
    return {**{f"diag_{k}": row.diagnostics.get(k, math.nan) for k in DIAGNOSTIC_KEYS + tuple(
        f"{k}_se" for k in DIAGNOSTIC_KEYS)}, "diag_cells": row.diagnostic_cells}
_WEIGHT_KEYS = tuple(k for k, *_ in WEIGHT_STATS)


def _flat_rows(report: Report) -> list[dict[str, Any]]:
    out = []
    for planner in report.planners:
        pcs = {pc.objective: pc for pc in report.paired[planner]}
        for row in report.rows[planner]:
            out.append({"planner": planner, "objective": row.objective, "label": row.info.label,
                        "group": row.info.group, "kind": row.kind, "seeds": " ".join(map(str, row.seeds)),
                        "test_episodes": row.test_episodes, "degenerate": int(row.degenerate),
                        **{k: row.summary.get(k, float("nan")) for k in METRICS.summary_keys()},
                        **{k: row.weights.get(k, "") for k in _WEIGHT_KEYS}, "weight_seeds": row.weight_seeds or "",
                        **{f"protocol_{k}": row.protocol.get(k, "") for k, _ in PROTOCOL_FIELDS},
                        **_diagnostic_fields(row), **_paired_fields(pcs.get(row.objective))})
    return out


def to_csv(report: Report) -> str:
    """One line per (planner, objective): summary means, clustered standard errors, the cell's protocol
    (``protocol_*``, empty without run configs) and the paired statistics against the reference.

    Missing values are ``nan``; summary values are in the units of summarize (success in
    %, collisions and timeouts as counts), ``*_se`` clustered by test episode; a paired
    quantity's ``diff``, ``ci_low``, ``ci_high``, ``mean`` and ``reference_mean`` are in
    its ``unit`` (``pp``: percentage points of episodes; ``m/s`` for speed); ``b``/``c``:
    episodes where the objective's mean over seeds is above / below the reference's.
    ``degenerate``: 1 for a row marked degenerate (all weights zero), else 0;
    ``event_lift``, ``w_ess``, ``w_zero_frac`` (a fraction): the weight statistics
    (:func:`weight_summary`; ``inf`` / ``nan`` as such), empty for a row without them;
    ``weight_seeds``: the seeds they average. ``diag_<key>`` / ``diag_<key>_se``: the open-loop
    diagnostics (:data:`DIAGNOSTIC_KEYS`, rates as fractions) mean and standard error over the
    row's ``diag_cells`` diagnosed cells, empty for a row without them.
    """
    buf = io.StringIO()
    rows = _flat_rows(report)
    fields = ["planner", "objective", "label", "group", "kind", "seeds", "test_episodes", "degenerate",
              *METRICS.summary_keys(), *_WEIGHT_KEYS, "weight_seeds", *_PROTOCOL_COLUMNS, *_DIAGNOSTIC_CSV,
              *_paired_keys()]
    writer = csv.DictWriter(buf, fieldnames=fields, lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    return buf.getvalue()


def json_safe(x: Any) -> Any:
    """``x`` with NaN/inf as None, numpy scalars as Python ones, mapping keys as strings (for ``json.dumps``)."""
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, Mapping):
        return {str(k): json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [json_safe(v) for v in x]
    if isinstance(x, np.generic):
        return json_safe(x.item())
    return x


def _json_weights(row: RowSummary) -> dict[str, Any] | None:
    """A row's weight statistics for JSON: inf as the string ``"inf"``, NaN as None; None without any."""
    if not row.weights:
        return None
    out: dict[str, Any] = {k: ("inf" if v > 0 else "-inf") if math.isinf(v) else v for k, v in row.weights.items()}
    return out | {"seeds": row.weight_seeds, "source": "last held-out scoring of each seed's training log"}


def to_json(report: Report) -> dict[str, Any]:
    """A JSON-ready dict: the protocol, per planner per objective every summary key, the matrix, paired stats.

    NaN becomes None. ``statistics`` says how the ``_se`` and the paired statistics were
    computed; ``protocol`` is None without run configs. Each table row has ``degenerate``
    (true: all weights zero in every scoring, not ranked), ``weights`` (the
    :data:`WEIGHT_STATS` means, ``"inf"`` for inf, or None without statistics) and
    ``diagnostics`` (the open-loop metrics' means, ``<key>_se`` and ``cells``, rates as
    fractions, or None); ``correlations``: planner -> metric -> Spearman rho and p against
    the collision and success rates over the learned cells, with ``cells``.
    """
    tables = {}
    for planner in report.planners:
        rk = ranks(report, planner)
        tables[planner] = {r.objective: {"label": r.info.label, "group": r.info.group, "kind": r.kind,
                                         "seeds": list(r.seeds), "test_episodes": r.test_episodes, **r.summary,
                                         "rank": rk[r.objective], "protocol": dict(r.protocol),
                                         "degenerate": r.degenerate, "weights": _json_weights(r),
                                         "diagnostics": ({**r.diagnostics, "cells": r.diagnostic_cells}
                                                         if r.diagnostics else None)}
                           for r in report.rows[planner]}
    matrix = {m.name: {obj: {p: (None if report.row(p, obj) is None else report.row(p, obj).summary.get(m.name))
                             for p in report.planners} for obj in report.objectives}
              for m in _matrix_metrics()}
    paired = {planner: {pc.objective: {"reference": pc.reference, "episodes": pc.episodes, "seeds": pc.seeds,
                                       "unpaired": pc.unpaired, "baseline": pc.baseline,
                                       **{q.name: _test_fields(pc.tests[q.name], q) for q in paired_quantities()}}
                        for pc in report.paired[planner]} for planner in report.planners}
    protocol = None if report.protocol is None else {
        k: {"label": label, "values": list(report.protocol[k])} for k, label in PROTOCOL_FIELDS if k in report.protocol}
    statistics = {"se": SE_NOTE, "paired": paired_note(report),
                  "interval": "two-level cluster bootstrap (test episodes x training seeds), percentile",
                  "tests": {q.name: SIGN_FLIP if q.binary else PAIRED_T for q in paired_quantities()}}
    return json_safe({"reference": report.reference, "level": report.level, "resamples": report.resamples,
                       "bootstrap_seed": report.bootstrap_seed, "statistics": statistics, "protocol": protocol,
                       "planners": list(report.planners), "objectives": list(report.objectives), "tables": tables,
                       "matrix": matrix, "paired": paired, "notes": list(report.notes),
                       "weights_note": report.weights_note or None,
                       "diagnostics_note": DIAGNOSTICS_NOTE if report.has_diagnostics else None,
                       "correlations": {p: {c.metric: {"cells": c.cells, "collision_rho": c.collision_rho,
                                                       "collision_p": c.collision_p, "success_rho": c.success_rho,
                                                       "success_p": c.success_p} for c in cs}
                                        for p, cs in report.correlations.items()},
                       "correlation_note": CORRELATION_NOTE if report.correlations else None,
                       "degenerate_note": DEGENERATE_NOTE if any(r.degenerate for rs in report.rows.values()
                                                                 for r in rs) else None})


def write_tables(report: Report, out_dir: str | os.PathLike[str]) -> list[Path]:
    """Write table.md, table.tex, table.csv and table.json into ``out_dir``; returns the paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    texts = {"table.md": to_markdown(report), "table.tex": to_latex(report), "table.csv": to_csv(report),
             "table.json": json.dumps(to_json(report), indent=2, allow_nan=False) + "\n"}
    paths = []
    for name, text in texts.items():
        (out / name).write_text(text, encoding="utf-8")
        paths.append(out / name)
    return paths


# -- terminal ------------------------------------------------------------------------------


def to_terminal(report: Report) -> Any:
    """A rich renderable of the protocol and all tables (``rich.print(to_terminal(report))``); Markdown without rich."""
    try:
        from rich.console import Group
        from rich.table import Table
        from rich.text import Text
    except ImportError:  # rich is a dependency, but a report must still print without it
        return to_markdown(report)
    styles = {1: "bold", 2: "underline"}

    def render(t: _Table) -> Any:
        table = Table(title=t.title, title_justify="left")
        for i, c in enumerate(t.header):
            table.add_column(c.text, justify="left" if i == 0 else "right")
        for line in t.lines:
            if isinstance(line, str):
                if table.row_count:
                    table.add_section()
                if line:
                    table.add_row(Text(line, style="italic"))
                continue
            table.add_row(*(Text.assemble((c.text, styles.get(c.rank, "")), f" ± {c.se}" if c.se else "")
                            for c in line))
        return table

    planner_tables, matrix, paired = _all_tables(report)
    renderables: list[Any] = [render(_protocol_table(report))]
    for t in planner_tables:
        renderables.append(render(t))
        renderables += [Text(n, style="dim") for n in t.footnotes]
    if report.weights_note:
        renderables.append(Text(report.weights_note, style="dim"))
    if report.has_diagnostics:
        renderables += [render(t) for t in _diagnostics_tables(report)]
        renderables.append(Text(DIAGNOSTICS_NOTE, style="dim"))
        renderables += [render(t) for t in _correlation_tables(report)]
        renderables.append(Text(CORRELATION_NOTE, style="dim"))
    renderables += [render(t) for t in matrix]
    renderables.append(Text(SE_NOTE, style="dim"))
    renderables += [render(t) for t in paired]
    if paired:
        renderables.append(Text(paired_note(report), style="dim"))
    renderables += [Text(f"note: {n}", style="dim") for n in report.notes]
    return Group(*renderables)
