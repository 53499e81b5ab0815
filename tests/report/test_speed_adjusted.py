"""``capo speed-adjusted`` (capo.report.speed): the cell-level fit recovers a known speed slope and offset."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from capo.cli import main
from capo.report.speed import adjusted, speed_adjusted_lines
from capo.store import ResultStore


def _cell(store: ResultStore, objective: str, seed: int, speed: float, collision_pct: int,
          kind: str = "trained") -> None:
    """A cell of 10 episodes at one speed, ``collision_pct`` % of them collisions."""
    rows = [{"episode_seed": e, "outcome": "collision" if e < collision_pct // 10 else "success", "steps": 100,
             "distance": 200.0, "speed": speed} for e in range(10)]
    store.finish({"scenario": "jaywalk", "planner": "idm", "objective": objective, "seed": seed, "kind": kind}, rows)


def test_the_fit_recovers_slope_and_offset_at_matched_speed(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # collision % = 0 + 5 * speed - 10 [cf_max]: cf_max is 20 pp lower raw but only 10 pp at matched speed.
    with ResultStore(tmp_path / "results.sqlite") as store:
        for seed, speed in ((0, 10.0), (1, 12.0)):
            _cell(store, "nll", seed, speed, int(5 * speed))
        for seed, speed in ((0, 8.0), (1, 10.0)):
            _cell(store, "cf_max", seed, speed, int(5 * speed - 10))
        _cell(store, "oracle", 0, 30.0, 0, kind="baseline")  # not a learned cell: left out
    lines = speed_adjusted_lines(tmp_path)
    assert lines == ["idm: 4 cells, 1 residual dof; slope +5.00 ± 0.00 collision pp per m/s",
                     "  cf_max − nll: -20.00 pp raw, -10.00 ± 0.00 pp at matched speed"]
    assert speed_adjusted_lines(tmp_path, objectives=["nll", "grad_pred"]) == ["idm: not enough cells (nll)"]
    assert main(["speed-adjusted", str(tmp_path / "results.sqlite"), "--planner", "idm"]) == 0
    assert capsys.readouterr().out.splitlines() == lines


def test_adjusted_standard_errors_with_noise() -> None:
    rng = np.random.default_rng(0)
    speeds = rng.uniform(5, 15, 40)
    objective = ["nll" if i % 2 else "cf_max" for i in range(40)]
    collision = 2.0 * speeds - 3.0 * np.array([o == "cf_max" for o in objective]) + rng.normal(0, 1, 40)
    beta, se, dof = adjusted(list(zip(objective, collision, speeds)), ["nll", "cf_max"])
    assert dof == 37 and abs(beta[1] - 2.0) < 3 * se[1] and abs(beta[2] + 3.0) < 3 * se[2]
    assert 0 < se[2] < 1
