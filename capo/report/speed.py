"""Collisions at matched speed: a cell-level linear adjustment of each objective's collision rate for its speed.

A predictor can cut collisions by making the ego slower. Across the learned cells of a planner
(one point per (objective, training seed)), fit by least squares

    collision rate [%] = a + b * mean speed [m/s] + sum_o c_o [objective = o]

with the first objective (``nll``) the reference: ``c_o`` is objective o's collision difference
to it at the same mean speed, under the assumption of one common, linear speed-collision slope.
Printed with its standard error and residual degrees of freedom. Few cells: a rough check, not a test.
"""

from __future__ import annotations

import os
from collections.abc import Sequence

import numpy as np

from capo.report.stored import read_cells


def adjusted(points: Sequence[tuple[str, float, float]], objectives: Sequence[str]
             ) -> tuple[np.ndarray, np.ndarray, int]:
    """points (objective, collision %, speed) -> (coefficients [a, b, c_o...], standard errors, dof).

    ``objectives[0]`` is the reference (no indicator of its own).
    """
    rows = [[1.0, speed] + [float(obj == o) for o in objectives[1:]] for obj, _, speed in points]
    x, y = np.array(rows), np.array([c for _, c, _ in points])
    beta, *_ = np.linalg.lstsq(x, y, rcond=None)
    dof = len(y) - x.shape[1]
    resid = y - x @ beta
    cov = (resid @ resid / dof) * np.linalg.inv(x.T @ x) if dof > 0 else np.full((x.shape[1],) * 2, np.nan)
    return beta, np.sqrt(np.diag(cov)), dof


def cell_points(store: str | os.PathLike[str]) -> list[tuple[str, str, float, float]]:
    """(planner, objective, collision %, mean speed) of every done trained cell, ordered by cell hash."""
    out = []
    for c in read_cells(store):
        if c.kind != "trained" or not c.rows:
            continue
        speeds = [float(r["speed"]) for r in c.rows if r.get("speed") is not None and np.isfinite(r["speed"])]
        collision = 100.0 * sum(r["outcome"] == "collision" for r in c.rows) / len(c.rows)
        out.append((c.planner, c.objective, collision, float(np.mean(speeds)) if speeds else float("nan")))
    return out


def speed_adjusted_lines(store: str | os.PathLike[str], planners: Sequence[str] | None = None,
                         objectives: Sequence[str] = ("nll", "cf_max")) -> list[str]:
    """The fit per planner as printed lines (the first objective is the reference)."""
    cells = cell_points(store)
    lines = []
    for planner in planners or sorted({p for p, *_ in cells}):
        points = [(o, c, s) for p, o, c, s in cells if p == planner and o in objectives]
        have = sorted({o for o, _, _ in points})
        if objectives[0] not in have or len(have) < 2:
            lines.append(f"{planner}: not enough cells ({', '.join(have) or 'none'})")
            continue
        names = [o for o in objectives if o in have]
        beta, se, dof = adjusted(points, names)
        lines.append(f"{planner}: {len(points)} cells, {dof} residual dof; slope {beta[1]:+.2f} ± {se[1]:.2f} "
                     f"collision pp per m/s")
        for i, name in enumerate(names[1:], start=2):
            mean = {o: np.mean([c for q, c, _ in points if q == o]) for o in (name, names[0])}
            raw = mean[name] - mean[names[0]]
            lines.append(f"  {name} − {names[0]}: {raw:+.2f} pp raw, {beta[i]:+.2f} ± {se[i]:.2f} pp at matched speed")
    return lines
