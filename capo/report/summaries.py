"""What a report row summarises: episode metrics (clustered), weight statistics, open-loop diagnostics.

- :func:`clustered_summary`: :func:`capo.metrics.summarize` with every standard error
  clustered by test episode (:func:`capo.stats.clustered_se`);
- :func:`weight_summary`: the :data:`~capo.report.columns.WEIGHT_COLUMNS` terms of the last
  held-out scoring of each seed's training log, averaged over seeds, and whether the row is
  degenerate (every scoring had all-zero weights);
- :func:`diagnostic_summary`: mean and standard error over a row's cells of the
  :data:`~capo.report.columns.DIAGNOSTIC_COLUMNS`;
- :func:`metric_correlations`: how each open-loop metric ranks a planner's learned cells
  against their closed-loop collision and success rates (Spearman).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from capo.metrics import METRICS, Metric, summarize
from capo.report.columns import DIAGNOSTIC_KEYS, WEIGHT_COLUMNS
from capo.stats import clustered_se

SE_NOTE = ("± is the standard error of the cell's mean over its (training seed, test episode) rows, clustered by "
           "test episode (cluster-robust, from per-episode sums; with every seed on every episode: the standard "
           "deviation of the per-episode means over seeds / sqrt(episodes)); rates in %, counts in episodes.")
DEGENERATE_MARK = "†"
DEGENERATE_TEXT = "degenerate (all weights zero)"
DEGENERATE_NOTE = (f"{DEGENERATE_MARK} {DEGENERATE_TEXT}: in every held-out scoring of every training seed all "
                   f"weights were zero, so the objective trained nothing; the row shows the untrained (or "
                   f"pretrained start) model, not a result, and is not ranked.")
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


def as_float(v: Any) -> float:
    """``float(v)``, NaN for anything that is not a number."""
    try:
        return float(v)
    except (TypeError, ValueError):
        return math.nan


# -- closed-loop metrics ---------------------------------------------------------------------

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


# -- weight statistics from the training logs ----------------------------------------------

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


def weight_summary(logs: Sequence[Sequence[Mapping[str, Any]]]) -> tuple[dict[str, float], int, bool]:
    """(mean over seeds of the last scoring's weight terms, seeds with any of them, degenerate).

    ``logs``: one training log per seed of a row. A term's mean leaves out seeds where it is
    NaN (NaN when all are); an inf seed makes it inf. ``degenerate``: every seed's log has
    scoring rows and every one of them has ``degenerate == 1``.
    """
    scored = [_metric_rows(log) for log in logs]
    values: dict[str, list[float]] = {c.key: [] for c in WEIGHT_COLUMNS}
    seeds = 0
    for rows in scored:
        if not rows:
            continue
        last = rows[-1]
        present = [k for k in values if k in last]
        seeds += bool(present)
        for k in present:
            values[k].append(as_float(last[k]))
    means = {}
    for k, vs in values.items():
        if vs:
            kept = [v for v in vs if not math.isnan(v)]
            means[k] = float(np.mean(kept)) if kept else math.nan
    degenerate = bool(scored) and all(rows and all(as_float(r.get("degenerate")) == 1.0 for r in rows)
                                      for rows in scored)
    return means, seeds, degenerate


# -- open-loop diagnostics (the grid's diagnose stage) -------------------------------------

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
        v = np.array([as_float(c.get(key)) for c in cells], dtype=float)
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
    """One :class:`MetricCorrelation` per diagnose key over ``(diagnostics, episode rows)`` of a planner's
    learned cells."""
    rates = [_cell_rates(rows) for _, rows in cells]
    collision, success = [c for c, _ in rates], [s for _, s in rates]
    out = []
    for key in DIAGNOSTIC_KEYS:
        x = [as_float(d.get(key)) for d, _ in cells]
        rc, pc, n = rank_correlation(x, collision)
        rs, ps, _ = rank_correlation(x, success)
        out.append(MetricCorrelation(key, n, rc, pc, rs, ps))
    return tuple(out)
