"""Collisions at matched speed: a cell-level linear adjustment of each objective's collision rate for its speed.

A predictor can cut collisions by making the ego slower. Across the learned cells of a planner
(one point per (objective, training seed)), fit by least squares

    collision rate [%] = a + b * mean speed [m/s] + sum_o c_o [objective = o]

with ``nll`` the reference: ``c_o`` is objective o's collision difference to ``nll`` at the same mean
speed, under the assumption of one common, linear speed-collision slope. Printed with its
standard error and residual degrees of freedom. Few cells: a rough check, not a test.

    python scripts/speed_adjusted.py results/paper/results.sqlite [--planner idm] [--objectives nll cf_max]
"""

from __future__ import annotations

import argparse
import sqlite3

import numpy as np

QUERY = """SELECT r.planner, r.objective, r.seed, AVG(e.outcome = 'collision') * 100, AVG(e.speed)
           FROM episodes e JOIN runs r ON r.cell_hash = e.cell_hash
           WHERE r.status = 'done' AND json_extract(r.config_json, '$.kind') = 'trained'
           GROUP BY r.cell_hash"""


def adjusted(points: list[tuple[str, float, float]], objectives: list[str]) -> tuple[np.ndarray, np.ndarray, int]:
    """points (objective, collision %, speed) -> (coefficients [a, b, c_o...], standard errors, dof)."""
    rows = [[1.0, speed] + [float(obj == o) for o in objectives[1:]] for obj, _, speed in points]
    x, y = np.array(rows), np.array([c for _, c, _ in points])
    beta, *_ = np.linalg.lstsq(x, y, rcond=None)
    dof = len(y) - x.shape[1]
    resid = y - x @ beta
    cov = (resid @ resid / dof) * np.linalg.inv(x.T @ x) if dof > 0 else np.full((x.shape[1],) * 2, np.nan)
    return beta, np.sqrt(np.diag(cov)), dof


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("store")
    ap.add_argument("--planner", nargs="*", default=None)
    ap.add_argument("--objectives", nargs="+", default=["nll", "cf_max"], help="the first is the reference")
    args = ap.parse_args()
    con = sqlite3.connect(f"file:{args.store}?mode=ro", uri=True)
    cells = con.execute(QUERY).fetchall()
    planners = args.planner or sorted({p for p, *_ in cells})
    for planner in planners:
        points = [(o, c, s) for p, o, _, c, s in cells if p == planner and o in args.objectives]
        have = sorted({o for o, _, _ in points})
        if args.objectives[0] not in have or len(have) < 2:
            print(f"{planner}: not enough cells ({', '.join(have) or 'none'})")
            continue
        names = [o for o in args.objectives if o in have]
        beta, se, dof = adjusted(points, names)
        print(f"{planner}: {len(points)} cells, {dof} residual dof; slope {beta[1]:+.2f} ± {se[1]:.2f} "
              f"collision pp per m/s")
        for i, name in enumerate(names[1:], start=2):
            mean = {o: np.mean([c for q, c, _ in points if q == o]) for o in (name, names[0])}
            raw = mean[name] - mean[names[0]]
            print(f"  {name} − {names[0]}: {raw:+.2f} pp raw, {beta[i]:+.2f} ± {se[i]:.2f} pp at matched speed")


if __name__ == "__main__":
    main()
