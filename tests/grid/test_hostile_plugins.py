"""A plugin cannot take a grid down: a planner that hangs on its third call and one that SIGKILLs its own
process fail their cells, with errors naming the plugin and the stage; the other cells finish, `capo grid`
exits non-zero, and a rerun retries exactly the failed cells. On the local process pool and on Ray."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from capo.store import ResultStore

# Baseline cells only: the honest cell (idm's) is one test episode, well inside the time limit even on a
# loaded machine (its eval stage: 1.3 s on a local worker, 3.2 s on Ray, at a load average of 5 to 7 on
# 2 cores); the hostile planners' third plan call falls in their first test episode, so the sleeper's cell
# takes the whole limit.
LIMIT_S = 8
GRID = ['planners=["idm", "hostile_sleeper", "hostile_killer"]', "objectives=[]",
        'baselines=["constant_velocity"]', "eval.episodes=1", "diagnose.frames=0"]


def _grid(env: dict[str, str], out: Path, executor: str, *overrides: str) -> subprocess.CompletedProcess[str]:
    cmd = [sys.executable, "-m", "capo.cli", "grid", "--preset", "smoke", "--out", str(out), "--executor", executor,
           "--workers", "2", "--quiet", *overrides]
    return subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300)


def _runs(out: Path) -> dict[str, dict]:
    with ResultStore(out / "results.sqlite") as store:
        return {r["planner"]: r for r in store.runs()}


@pytest.mark.parametrize("executor", ["local", "ray"])
def test_hung_and_dying_plugins_fail_their_cells_only(hostile_env, tmp_path, executor):
    if executor == "ray":
        pytest.importorskip("ray")
    first = _grid(hostile_env, tmp_path, executor, *GRID, f"cell_timeout_s={LIMIT_S}")
    assert first.returncode == 1, first.stdout + first.stderr
    assert "3 cells: 0 already done, 3 run, 2 failed" in first.stdout
    runs = _runs(tmp_path)
    assert runs["idm"]["status"] == "done"
    sleeper, killer = runs["hostile_sleeper"], runs["hostile_killer"]
    assert sleeper["status"] == killer["status"] == "failed"
    assert sleeper["error"].splitlines()[-1] == (
        "the eval stage of planner 'hostile_sleeper', predictor 'constant_velocity', scenario 'jaywalk@2' ran past "
        f"the grid's time limit of {LIMIT_S} s (cell_timeout_s); its worker process was killed")
    last = killer["error"].splitlines()[-1]
    assert last.startswith("the eval stage of planner 'hostile_killer', predictor 'constant_velocity', "
                           "scenario 'jaywalk@2' lost its"), last
    assert "worker process" in last and (executor == "ray" or "SIGKILL" in last)
    assert "failed: hostile_killer/constant_velocity/s0: the eval stage" in first.stdout

    # A rerun retries the failed cells (the limit is no part of a cell's hash) and skips the done one.
    again = _grid(hostile_env, tmp_path, executor, *GRID, "cell_timeout_s=3")
    assert again.returncode == 1, again.stdout + again.stderr
    assert "3 cells: 1 already done, 2 run, 2 failed" in again.stdout
    runs = _runs(tmp_path)
    assert runs["idm"]["attempts"] == 1 and runs["idm"]["status"] == "done"
    assert runs["hostile_sleeper"]["attempts"] == runs["hostile_killer"]["attempts"] == 2
    assert "time limit of 3 s" in runs["hostile_sleeper"]["error"]


def test_a_collection_that_dies_fails_the_cells_that_need_it(hostile_env, tmp_path):
    res = _grid(hostile_env, tmp_path, "local", 'planners=["hostile_killer"]', 'objectives=["nll", "cf_max"]',
                "baselines=[]", "diagnose.frames=0")
    assert res.returncode == 1, res.stdout + res.stderr
    runs = ResultStore(tmp_path / "results.sqlite").runs()
    assert sorted(r["objective"] for r in runs) == ["cf_max", "nll"]
    for r in runs:
        assert r["status"] == "failed"
        assert r["error"].startswith("the collect stage of planner 'hostile_killer', scenario 'jaywalk@2' lost its "
                                     "worker process, which was killed by SIGKILL"), r["error"]
