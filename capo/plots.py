"""Report figures (matplotlib, Agg, no pyplot state): outcome rates and ADE against control error.

:func:`write_plots` writes

- ``outcomes.png``: collision and success rate per objective, one marker per planner,
  with 95% Wilson intervals (one panel per metric);
- ``ade_vs_control_error.png``: per planner, each objective's mean ADE against its mean
  control error with 95% normal error bars, labelled by objective.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from capo.report import Report, RowSummary, objective_info

_Z95 = 1.959963984540054


def wilson_interval(k: int, n: int, z: float = _Z95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion k/n (stays inside [0, 1] at 0 or n hits)."""
    if n <= 0:
        return float("nan"), float("nan")
    p = k / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def _hits(row: RowSummary, metric: str) -> int:
    # summarize() gives collisions as a count and success as a percentage.
    s = row.summary
    return int(s["collisions"]) if metric == "collisions" else int(round(float(s["success_rate"]) * row.episodes / 100))


def _new_figure(width: float, height: float) -> Figure:
    fig = Figure(figsize=(width, height), layout="constrained")
    FigureCanvasAgg(fig)  # attach the Agg canvas without touching pyplot's global backend
    return fig


def _outcomes_plot(report: Report, path: Path) -> None:
    objectives = report.objectives
    planners = report.planners
    fig = _new_figure(max(6.0, 0.9 * len(objectives) + 2.5), 7.0)
    axes = fig.subplots(2, 1, sharex=True)
    width = 0.8 / max(1, len(planners))
    panels = ((axes[0], "collisions", "Collision rate (%) ↓"), (axes[1], "success", "Success rate (%) ↑"))
    for ax, metric, title in panels:
        for j, planner in enumerate(planners):
            xs, ys, lo, hi = [], [], [], []
            for i, obj in enumerate(objectives):
                row = report.row(planner, obj)
                if row is None:
                    continue
                k, n = _hits(row, metric), row.episodes
                a, b = wilson_interval(k, n)
                xs.append(i - 0.4 + width * (j + 0.5))
                ys.append(100 * k / n)
                # Rounding can put a Wilson bound a hair past the estimate at 0 or n hits.
                lo.append(max(0.0, 100 * (k / n - a)))
                hi.append(max(0.0, 100 * (b - k / n)))
            ax.errorbar(xs, ys, yerr=[lo, hi], fmt="o", capsize=3, label=planner)
        ax.set_ylabel(title)
        ax.grid(axis="y", alpha=0.3)
        for i, obj in enumerate(objectives):
            if not objective_info(obj).ranked:
                ax.axvspan(i - 0.5, i + 0.5, color="0.92", zorder=0)  # shade reference predictors
    axes[0].legend(title="planner", fontsize="small")
    axes[1].set_xticks(range(len(objectives)), [objective_info(o).label for o in objectives],
                       rotation=30, ha="right")
    axes[0].set_title("Closed-loop outcomes, 95% Wilson intervals (shaded: reference predictors)")
    fig.savefig(path, dpi=120)


def _ade_control_plot(report: Report, path: Path) -> None:
    planners = report.planners
    fig = _new_figure(5.0 * len(planners), 4.5)
    axes = fig.subplots(1, len(planners), squeeze=False)[0]
    for ax, planner in zip(axes, planners):
        for row in report.rows[planner]:
            s = row.summary
            x, y = float(s["control_error"]), float(s["ade"])
            if not (math.isfinite(x) and math.isfinite(y)):
                continue  # e.g. a predictor without ADE
            xe, ye = (_Z95 * float(s[k + "_se"]) for k in ("control_error", "ade"))
            info = row.info
            ax.errorbar(x, y, xerr=xe if math.isfinite(xe) else None, yerr=ye if math.isfinite(ye) else None,
                        fmt="s" if not info.ranked else "o", capsize=2,
                        color="tab:green" if info.group == "ours" else ("0.4" if not info.ranked else "tab:blue"))
            ax.annotate(info.label, (x, y), xytext=(4, 4), textcoords="offset points", fontsize=7)
        ax.set_title(f"{planner}")
        ax.set_xlabel("Control error |π(y) − π(ŷ)| (m/s²)")
        ax.set_ylabel("ADE (m)")
        ax.grid(alpha=0.3)
    fig.suptitle("ADE against control error (mean ± 95% normal interval; green: ours, grey: reference)")
    fig.savefig(path, dpi=120)


def write_plots(report: Report, out_dir: str | os.PathLike[str]) -> list[Path]:
    """Write the report's PNG figures into ``out_dir``; returns their paths (none without rows)."""
    if not report.planners:
        return []
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = [out / "outcomes.png", out / "ade_vs_control_error.png"]
    _outcomes_plot(report, paths[0])
    _ade_control_plot(report, paths[1])
    return paths
