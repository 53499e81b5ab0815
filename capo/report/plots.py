"""Report figures (matplotlib, Agg, no pyplot state): outcome rates, the other metrics, ADE against control error.

Every interval respects the grid's design: a cell's rows are (training seed, test
episode) pairs and the seeds replay the same episodes, so the rows are not independent.
The intervals come from the report's standard errors clustered by test episode
(:func:`capo.stats.clustered_se`). :func:`write_plots` writes

- ``outcomes.png``: per objective, one marker per planner, the rate of each outcome
  metric shown in the tables (``rate``/``count`` metrics of :data:`capo.metrics.METRICS`:
  success rate, collisions) with 95% Wilson intervals at the cell's *effective* number
  of episodes (:func:`effective_n`: ``p (1 - p) / se^2`` from the clustered standard
  error, the number of test episodes when the rate is 0 or 1), one panel per metric;
- ``metrics.png``: the same for every ``mean`` metric shown in the tables (speed, jerk,
  ADE, control error, planner time) with 95% normal intervals (± 1.96 clustered
  standard errors), one panel per metric;
- ``ade_vs_control_error.png``: per planner, each objective's mean ADE against its mean
  control error with 95% normal error bars (clustered), labelled by objective;
- ``collisions_vs_speed.png``: per planner, each objective's collision rate (Wilson
  interval as above) against its mean speed (normal interval): a predictor that cuts
  collisions by slowing the ego down moves left, one that does it at matched speed down.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from pathlib import Path

from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from capo.metrics import METRICS, Metric
from capo.plugin_info import display_info
from capo.report.model import Report
from capo.report.summaries import DEGENERATE_MARK

_Z95 = 1.959963984540054


def wilson_interval(k: float, n: float, z: float = _Z95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion k/n (stays inside [0, 1] at 0 or n hits).

    ``n`` may be an effective (non-integer) sample size, ``k`` then ``p * n``.
    """
    if n <= 0:
        return float("nan"), float("nan")
    p = k / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def _new_figure(width: float, height: float) -> Figure:
    fig = Figure(figsize=(width, height), layout="constrained")
    FigureCanvasAgg(fig)  # attach the Agg canvas without touching pyplot's global backend
    return fig


def _outcome_metrics() -> tuple[Metric, ...]:
    return tuple(m for m in METRICS.table() if m.aggregate in ("rate", "count"))


def _mean_metrics() -> tuple[Metric, ...]:
    return tuple(m for m in METRICS.table() if m.aggregate == "mean")


def _axis_title(metric: Metric, rate: bool = False) -> str:
    if rate:
        name = f"{metric.outcome.capitalize()} rate" if metric.outcome else metric.label
        return f"{name} (%) {metric.arrow}".rstrip()
    return f"{metric.label} {metric.arrow}".rstrip()


def effective_n(p: float, se: float, rows: int, episodes: int) -> float:
    """Episodes a rate ``p`` (a fraction) with clustered standard error ``se`` is worth.

    ``p (1 - p) / se^2``, the binomial sample size that would give that standard error,
    kept within [1, rows]; at p = 0 or 1 (no spread to estimate it from), or without a
    finite ``se``, the number of distinct test episodes: the independent units.
    """
    if 0.0 < p < 1.0 and math.isfinite(se) and se > 0.0:
        return min(float(rows), max(1.0, p * (1.0 - p) / se ** 2))
    return float(max(1, min(episodes, rows) if episodes else rows))


def _point(report: Report, planner: str, obj: str, metric: Metric) -> tuple[float, float, float] | None:
    """(value, lower and upper error) of one objective's marker, or None without a finite value."""
    row = report.row(planner, obj)
    if row is None:
        return None
    if metric.aggregate in ("rate", "count"):
        k, n = metric.hits(row.summary, row.episodes), row.episodes
        p = k / n
        se = float(row.summary.get(metric.name + "_se", float("nan")))
        se = se / 100.0 if metric.aggregate == "rate" else se / n  # as a fraction of episodes
        m = effective_n(p, se, n, row.test_episodes)
        a, b = wilson_interval(p * m, m)
        # Rounding can put a Wilson bound a hair past the estimate at 0 or n hits.
        return 100 * p, max(0.0, 100 * (p - a)), max(0.0, 100 * (b - p))
    v, se = float(row.summary.get(metric.name, float("nan"))), float(row.summary.get(metric.name + "_se", 0.0))
    if not math.isfinite(v):
        return None
    half = _Z95 * se if math.isfinite(se) else 0.0
    return v, half, half


def _per_objective_plot(report: Report, metrics: Sequence[Metric], path: Path, title: str) -> None:
    """One panel per metric: each objective's value, one marker per planner, with error bars."""
    objectives = report.objectives
    planners = report.planners
    fig = _new_figure(max(6.0, 0.9 * len(objectives) + 2.5), 3.5 * len(metrics))
    axes = fig.subplots(len(metrics), 1, sharex=True, squeeze=False)[:, 0]
    width = 0.8 / max(1, len(planners))
    for ax, metric in zip(axes, metrics):
        rate = metric.aggregate in ("rate", "count")
        for j, planner in enumerate(planners):
            xs, ys, lo, hi = [], [], [], []
            for i, obj in enumerate(objectives):
                p = _point(report, planner, obj, metric)
                if p is None:
                    continue
                xs.append(i - 0.4 + width * (j + 0.5))
                ys.append(p[0])
                lo.append(p[1])
                hi.append(p[2])
            ax.errorbar(xs, ys, yerr=[lo, hi], fmt="o", capsize=3, label=planner)
        ax.set_ylabel(_axis_title(metric, rate))
        ax.grid(axis="y", alpha=0.3)
        for i, obj in enumerate(objectives):
            if not display_info(obj).ranked:
                ax.axvspan(i - 0.5, i + 0.5, color="0.92", zorder=0)  # shade reference predictors
    axes[0].legend(title="planner", fontsize="small")
    axes[-1].set_xticks(range(len(objectives)), [display_info(o).label for o in objectives],
                        rotation=30, ha="right")
    axes[0].set_title(title)
    fig.savefig(path, dpi=120)


def _scatter_plot(report: Report, path: Path, x_metric: Metric, y_metric: Metric, title: str,
                  x_label: str | None = None) -> None:
    """Per planner, each row's ``y_metric`` against its ``x_metric`` with 95% error bars, labelled.

    Rates (and counts, shown as a % of episodes) get Wilson intervals at the clustered effective
    n, means ± 1.96 clustered standard errors (:func:`_point`).
    """
    planners = report.planners
    fig = _new_figure(5.0 * len(planners), 4.5)
    axes = fig.subplots(1, len(planners), squeeze=False)[0]
    for ax, planner in zip(axes, planners):
        for row in report.rows[planner]:
            px, py = _point(report, planner, row.objective, x_metric), _point(report, planner, row.objective, y_metric)
            if px is None or py is None or not (math.isfinite(px[0]) and math.isfinite(py[0])):
                continue  # e.g. a predictor without ADE
            info = row.info
            color = "tab:green" if info.group == "ours" else ("0.4" if not info.ranked else "tab:blue")
            ax.errorbar(px[0], py[0], xerr=[[px[1]], [px[2]]], yerr=[[py[1]], [py[2]]],
                        fmt="s" if not info.ranked else "o", capsize=2, color="0.6" if row.degenerate else color,
                        mfc="none" if row.degenerate else None)
            label = f"{info.label} {DEGENERATE_MARK}" if row.degenerate else info.label
            ax.annotate(label, (px[0], py[0]), xytext=(4, 4), textcoords="offset points", fontsize=7)
        ax.set_title(f"{planner}")
        ax.set_xlabel(x_label or _axis_title(x_metric, x_metric.aggregate in ("rate", "count")))
        ax.set_ylabel(_axis_title(y_metric, y_metric.aggregate in ("rate", "count")))
        ax.grid(alpha=0.3)
    degenerate = any(r.degenerate for rs in report.rows.values() for r in rs)
    fig.suptitle(title + "\n(95% intervals clustered by episode; green: ours, grey: reference"
                 + (f"; hollow {DEGENERATE_MARK}: degenerate, all weights zero)" if degenerate else ")"),
                 fontsize="small")
    fig.savefig(path, dpi=120)


def write_plots(report: Report, out_dir: str | os.PathLike[str]) -> list[Path]:
    """Write the report's PNG figures into ``out_dir``; returns their paths (none without rows)."""
    if not report.planners:
        return []
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for name, metrics, title in (
            ("outcomes.png", _outcome_metrics(),
             "Closed-loop outcomes, 95% Wilson intervals at the episode-clustered effective n "
             "(shaded: reference predictors)"),
            ("metrics.png", _mean_metrics(), "Closed-loop metrics, mean ± 95% normal interval clustered by episode "
             "(shaded: reference)")):
        if metrics:
            paths.append(out / name)
            _per_objective_plot(report, metrics, paths[-1], title)
    if "control_error" in METRICS and "ade" in METRICS:
        paths.append(out / "ade_vs_control_error.png")
        control = METRICS["control_error"]
        _scatter_plot(report, paths[-1], control, METRICS["ade"], "ADE against control error",
                      x_label=f"{control.label} |π(y) − π(ŷ)| ({control.unit})")
    if "speed" in METRICS and "collisions" in METRICS:
        # A predictor can cut collisions by making the ego slower: the frontier shows which it is.
        paths.append(out / "collisions_vs_speed.png")
        _scatter_plot(report, paths[-1], METRICS["speed"], METRICS["collisions"],
                      "Collisions against mean speed (the safety-speed frontier)")
    if report.frontier is not None:  # the measured frontier: every arm's curve over cruise speeds
        from capo.report.frontier import write_frontier_plots

        paths += write_frontier_plots(report.frontier, out)
    return paths
