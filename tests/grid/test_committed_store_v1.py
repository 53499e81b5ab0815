"""Scenario versions keep the committed stores: results/paper (jaywalk version 1) rebuilds bit for bit.

``results/paper/grid.toml`` names ``scenario = "jaywalk@1"``; its cells must hash as the store's
(version 1 is stored under the bare name, as before versions existed), and a cell rerun now must
give the store's rows float for float. The cheapest cell (the stopper with constant velocity, 300
test episodes) is rerun whole. The driving is compared float for float; ADE and FDE (scores of
the predictions, not of the driving) at 1e-6 relative: they have differed from the store by up
to 7e-7 since before scenario versions (measured at 4b8926e), the predictions' last float bit.
"""

from __future__ import annotations

import math
import sqlite3
from pathlib import Path

from capo.grid.cells import cell_configs, run_cell
from capo.grid.config import load_grid_config

ROOT = Path(__file__).resolve().parents[2]
PAPER = ROOT / "results" / "paper"
FIELDS = ("outcome", "steps", "distance", "speed", "jerk", "control_error", "planner_fallbacks",
          "prediction_fallbacks", "ade", "fde")
SCORES = 2  # the last two fields: compared at 1e-6 relative


def _stored(query: str, *args: object) -> list[tuple]:
    with sqlite3.connect(f"file:{PAPER / 'results.sqlite'}?mode=ro", uri=True) as db:
        return db.execute(query, args).fetchall()


def test_the_paper_config_gives_the_committed_hashes():
    cfg = load_grid_config(str(PAPER / "grid.toml"))
    assert cfg.scenario == "jaywalk@1"
    hashes = {c.hash for c in cell_configs(cfg)}
    stored = {h for (h,) in _stored("SELECT cell_hash FROM runs WHERE status = 'done'")}
    assert len(hashes) == 78 and hashes == stored
    assert {c.to_dict()["scenario"] for c in cell_configs(cfg)} == {"jaywalk"}


def test_a_committed_cell_reruns_bit_for_bit(tmp_path: Path):
    cfg = load_grid_config(str(PAPER / "grid.toml"))
    cell = next(c for c in cell_configs(cfg) if c.planner == "stopper" and c.objective == "constant_velocity")
    result = run_cell(cell, str(tmp_path))
    assert result.error is None, result.error
    stored = {row[0]: row[1:] for row in _stored(
        f"SELECT episode_seed, {', '.join(FIELDS)} FROM episodes WHERE cell_hash = ? ORDER BY episode_seed",
        cell.hash)}
    assert len(stored) == len(result.rows) == 300

    def same(a: object, b: object) -> bool:
        return a == b or (isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b))

    for row in result.rows:
        want = stored[row["episode_seed"]]
        got = tuple(row[f] for f in FIELDS)
        assert all(same(g, w) for g, w in zip(got[:-SCORES], want[:-SCORES])), (row["episode_seed"], got, want)
        assert all(same(g, w) or math.isclose(g, w, rel_tol=1e-6) for g, w in zip(got[-SCORES:], want[-SCORES:])), \
            (row["episode_seed"], got, want)
