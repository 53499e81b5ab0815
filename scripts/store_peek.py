"""Per-cell outcome rates and mean speed of a (possibly live) result store, read-only.

    python scripts/store_peek.py results/paper/results.sqlite
"""

from __future__ import annotations

import sqlite3
import sys

QUERY = """SELECT r.planner, r.objective, r.seed, COUNT(*), AVG(e.outcome = 'success'),
                  AVG(e.outcome = 'collision'), AVG(e.outcome = 'timeout'), AVG(e.speed), AVG(e.ade)
           FROM episodes e JOIN runs r ON r.cell_hash = e.cell_hash
           GROUP BY r.cell_hash ORDER BY r.planner, r.objective, r.seed"""


def main() -> None:
    con = sqlite3.connect(f"file:{sys.argv[1]}?mode=ro", uri=True)
    print(f"{'planner':8} {'objective':17} {'seed':>4} {'eps':>4} {'succ%':>6} {'coll%':>6} {'tout%':>6} "
          f"{'speed':>6} {'ade':>6}")
    for p, o, s, n, succ, coll, tout, speed, ade in con.execute(QUERY):
        ade_text = f"{ade:6.2f}" if ade is not None else "     –"
        print(f"{p:8} {o:17} {s:4d} {n:4d} {100 * succ:6.1f} {100 * coll:6.1f} {100 * tout:6.1f} "
              f"{speed:6.2f} {ade_text}")


if __name__ == "__main__":
    main()
