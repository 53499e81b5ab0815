"""Per-cell outcome rates and mean speed of a (possibly live) result store, read-only, one line per seed.

    python scripts/store_peek.py results/paper/results.sqlite

``capo table`` aggregates over seeds; this shows each finished cell on its own while a grid runs.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from collections import defaultdict

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from capo.store import ResultStore


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("store", help="path to results.sqlite")
    args = ap.parse_args()
    if not os.path.exists(args.store):
        raise SystemExit(f"no store at {args.store}")
    cells: dict[tuple[str, str, str, int, str], list[dict]] = defaultdict(list)
    with ResultStore(args.store, read_only=True) as store:
        for row in store.episodes():
            cells[(row["scenario"], row["planner"], row["objective"], row["seed"], row["cell_hash"])].append(row)
    print(f"{'scenario':10} {'planner':8} {'objective':17} {'seed':>4} {'eps':>4} {'succ%':>6} {'coll%':>6} "
          f"{'tout%':>6} {'speed':>6} {'ade':>6}  cell")
    for (scenario, planner, objective, seed, cell), rows in cells.items():
        n = len(rows)
        share = {o: 100 * sum(r["outcome"] == o for r in rows) / n for o in ("success", "collision", "timeout")}
        ades = [r["ade"] for r in rows if r["ade"] is not None and math.isfinite(r["ade"])]
        ade = f"{sum(ades) / len(ades):6.2f}" if ades else "     –"
        speed = sum(r["speed"] for r in rows) / n
        print(f"{scenario:10} {planner:8} {objective:17} {seed:4d} {n:4d} {share['success']:6.1f} "
              f"{share['collision']:6.1f} {share['timeout']:6.1f} {speed:6.2f} {ade}  {cell[:12]}")


if __name__ == "__main__":
    main()
