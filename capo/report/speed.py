"""Collisions at matched speed: a cell-level linear adjustment of each objective's collision rate for its speed.

A predictor can cut collisions by making the ego slower. Across the learned cells of a planner
(one point per (objective, training seed)), fit by least squares

    collision rate [%] = a + b * mean speed [m/s] + sum_o c_o [objective = o]

with the first objective (``nll``) the reference: ``c_o`` is objective o's collision difference
to it at the same mean speed, under the assumption of one common, linear speed-collision slope.
Printed with its standard error and residual degrees of freedom. Few cells: a rough check, not a test.

:func:`speed_fit` is the fit (:func:`adjusted`'s numbers as a :class:`SpeedFit`); ``capo
speed-adjusted`` prints it (:func:`speed_adjusted_lines`), and the report shows, beside each
measured matched-speed difference of the frontier, the pairwise fit of the same arm against the
reference (:func:`arm_fits`: that arm's and the reference's cells, at their own operating point).
"""

from __future__ import annotations

import math
import os
from collections import defaultdict
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from capo.frontier_stats import ArmKey
from capo.report.stored import read_cells

FITTED_RULE = ("pairwise cell-level least-squares fit collision % = a + b · mean speed + c · [arm] over the "
               "reference's and the arm's trained cells at their own operating point (the grid's cells: the road's "
               "limit, their test-time K; one point per training seed; capo speed-adjusted --objectives REFERENCE "
               "ARM), c ± its standard error; one common linear slope assumed, so one value at every target speed; "
               "– where the cells do not determine it (fewer than its 3 coefficients, or neither arm's cells at two "
               "speeds) or none is at the table's K; ± n/a without a residual degree of freedom")


def adjusted(points: Sequence[tuple[str, float, float]], objectives: Sequence[str]
             ) -> tuple[np.ndarray, np.ndarray, int]:
    """points (objective, collision %, speed) -> (coefficients [a, b, c_o...], standard errors, dof).

    ``objectives[0]`` is the reference (no indicator of its own). Coefficients NaN where the fit
    is not determined (the design matrix lacks full column rank), standard errors NaN also
    without residual degrees of freedom.
    """
    rows = [[1.0, speed] + [float(obj == o) for o in objectives[1:]] for obj, _, speed in points]
    x, y = np.array(rows).reshape(len(rows), 1 + len(objectives)), np.array([c for _, c, _ in points])
    if np.linalg.matrix_rank(x) < x.shape[1]:  # e.g. every cell at one speed: lstsq would pick one of many fits
        nan = np.full(x.shape[1], np.nan)
        return nan, nan.copy(), len(y) - x.shape[1]
    beta, *_ = np.linalg.lstsq(x, y, rcond=None)
    dof = len(y) - x.shape[1]
    resid = y - x @ beta
    cov = (resid @ resid / dof) * np.linalg.inv(x.T @ x) if dof > 0 else np.full((x.shape[1],) * 2, np.nan)
    return beta, np.sqrt(np.diag(cov)), dof


@dataclass(frozen=True)
class SpeedFit:
    """The fit of one planner's cells: the common slope and each objective's offset to the reference.

    Every value NaN where the cells do not determine the fit (see :func:`adjusted`).
    """

    objectives: tuple[str, ...]  # those with cells, the reference first
    cells: int  # cells (points) in the fit
    dof: int  # residual degrees of freedom: cells minus coefficients
    slope: float  # [collision pp per m/s] b
    slope_se: float
    offsets: Mapping[str, float]  # [pp] objective -> c_o, its collision difference to the reference at matched speed
    offsets_se: Mapping[str, float]  # [pp]
    raw: Mapping[str, float]  # [pp] objective -> its mean cell collision rate minus the reference's

    @property
    def defined(self) -> bool:
        return math.isfinite(self.slope)


def speed_fit(points: Sequence[tuple[str, float, float]], objectives: Sequence[str]) -> SpeedFit | None:
    """The fit of points (objective, collision %, mean speed [m/s]) of ``objectives`` (the first the reference).

    None without a cell of the reference and of one other objective; points without a finite
    speed are left out (they cannot be placed on the line).
    """
    points = [p for p in points if p[0] in objectives and math.isfinite(p[2])]
    have = {o for o, _, _ in points}
    if objectives[0] not in have or len(have) < 2:
        return None
    names = [o for o in objectives if o in have]
    beta, se, dof = adjusted(points, names)
    mean = {o: float(np.mean([c for q, c, _ in points if q == o])) for o in names}
    return SpeedFit(tuple(names), len(points), dof, float(beta[1]), float(se[1]),
                    {o: float(beta[i]) for i, o in enumerate(names[1:], start=2)},
                    {o: float(se[i]) for i, o in enumerate(names[1:], start=2)},
                    {o: mean[o] - mean[names[0]] for o in names[1:]})


def cell_point(rows: Sequence[Mapping[str, Any]]) -> tuple[float, float]:
    """(collision % of the rows, their mean speed [m/s], NaN without a finite one) of one cell's episode rows."""
    speeds = [float(r["speed"]) for r in rows if r.get("speed") is not None and np.isfinite(r["speed"])]
    collision = 100.0 * sum(r["outcome"] == "collision" for r in rows) / len(rows)
    return collision, float(np.mean(speeds)) if speeds else float("nan")


def cell_points(store: str | os.PathLike[str]) -> list[tuple[str, str, float, float]]:
    """(planner, objective, collision %, mean speed) of every done trained cell, ordered by cell hash."""
    return [(c.planner, c.objective, *cell_point(c.rows)) for c in read_cells(store)
            if c.kind == "trained" and c.rows]


def arm_fits(rows: Iterable[Mapping[str, Any]], configs: Iterable[Mapping[str, Any]], reference: str
             ) -> dict[ArmKey, SpeedFit]:
    """Per trained arm at its cells' own K, the pairwise fit of its cells and the reference's (``reference``
    itself has none).

    ``rows``: the grid's episode rows (``scenario, planner, objective, seed, outcome, speed``);
    ``configs``: the cells' run configs, which give each cell's kind and test-time K
    (``eval.k_learned``); a row without a trained config is not a point. The key is the arm as
    the frontier names it (:class:`capo.frontier_stats.ArmKey`); an arm whose fit is not
    defined is present with NaN values.
    """
    k_of: dict[tuple[str, str, str, int], int] = {}
    for c in configs:
        ev = c.get("eval")
        if (c.get("kind") == "trained" and isinstance(ev, Mapping) and ev.get("k_learned") is not None
                and all(k in c for k in ("planner", "objective", "seed"))):
            key = (str(c.get("scenario")), str(c["planner"]), str(c["objective"]), int(c["seed"]))
            k_of[key] = int(ev["k_learned"])
    cells: dict[tuple[str, str, str, int], list[Mapping[str, Any]]] = defaultdict(list)
    for r in rows:
        key = (str(r.get("scenario")), str(r["planner"]), str(r["objective"]), int(r["seed"]))
        if key in k_of:
            cells[key].append(r)
    points: dict[tuple[str, str, int], list[tuple[str, float, float]]] = defaultdict(list)
    for (scenario, planner, objective, seed), cell_rows in sorted(cells.items()):
        points[(scenario, planner, k_of[(scenario, planner, objective, seed)])].append(
            (objective, *cell_point(cell_rows)))
    out = {}
    for (scenario, planner, k), pts in sorted(points.items()):
        for objective in sorted({o for o, _, _ in pts} - {reference}):
            fit = speed_fit(pts, (reference, objective))
            if fit is not None:
                out[ArmKey(scenario, planner, objective, k)] = fit
    return out


def speed_adjusted_lines(store: str | os.PathLike[str], planners: Sequence[str] | None = None,
                         objectives: Sequence[str] = ("nll", "cf_max")) -> list[str]:
    """The fit per planner as printed lines (the first objective is the reference)."""
    cells = cell_points(store)
    lines = []
    for planner in planners or sorted({p for p, *_ in cells}):
        points = [(o, c, s) for p, o, c, s in cells if p == planner and o in objectives]
        fit = speed_fit(points, objectives)
        if fit is None or not fit.defined:
            have = sorted({o for o, _, _ in points})
            why = "" if fit is None else f": {len(points)} cells do not determine the fit"
            lines.append(f"{planner}: not enough cells ({', '.join(have) or 'none'}){why}")
            continue
        lines.append(f"{planner}: {fit.cells} cells, {fit.dof} residual dof; slope {fit.slope:+.2f} ± "
                     f"{fit.slope_se:.2f} collision pp per m/s")
        for name in fit.objectives[1:]:
            lines.append(f"  {name} − {fit.objectives[0]}: {fit.raw[name]:+.2f} pp raw, {fit.offsets[name]:+.2f} ± "
                         f"{fit.offsets_se[name]:.2f} pp at matched speed")
    return lines
