"""Grid configs, resume after SIGKILL, and the Ray executor and the process pool against one local worker."""

from __future__ import annotations

import dataclasses
import math
import os
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest
from stores import reuse_caches

from capo.grid import ConfigError, cell_configs, load_grid_config, preset_names, run_grid
from capo.store import ResultStore

PAPER_EIGHT = ("nll", "control_error", "grad_pred", "grad_true", "cf_mean", "cf_max", "attention", "attention_weight")

# The smoke grid's cells without its diagnose stage (tested on its own; no part of a cell's hash), so the
# shared smoke store (tests/conftest.py, one local worker) holds the reference rows.
SMOKE = ["diagnose.frames=0"]


def test_presets_load_and_cover_the_paper_protocol():
    assert {"smoke", "quick", "paper"} <= set(preset_names())
    quick = load_grid_config("quick")
    assert set(quick.planners) == {"idm", "stopper", "mpc"} and set(quick.objectives) >= set(PAPER_EIGHT)
    assert "oracle" in quick.baselines and len(quick.seeds) == 1
    paper = load_grid_config("paper")
    # Power: >= 3 training seeds x >= 300 paired test episodes, K = 10 / 1 / 5.
    assert paper.eval.episodes >= 300 and paper.train.k == 10 and paper.eval.k_learned == 1
    assert paper.eval.k_oracle == 5 and len(paper.seeds) >= 3
    # One budget and one rule for every arm.
    assert paper.train.steps > 0 and paper.train.select_on == "last" and paper.train.init == "pretrained"


def test_overrides_and_errors():
    cfg = load_grid_config("smoke", ["eval.episodes=7", "planners=[\"stopper\"]", "train.lr=0.01", "seeds=[1,2]"])
    assert cfg.eval.episodes == 7 and cfg.planners == ("stopper",) and cfg.train.lr == 0.01 and cfg.seeds == (1, 2)
    with pytest.raises(ConfigError, match="train.nope"):
        load_grid_config("smoke", ["train.nope=1"])
    with pytest.raises(ConfigError, match="eval.episodes.*int"):
        load_grid_config("smoke", ["eval.episodes=1.5"])
    with pytest.raises(ConfigError, match="unknown preset"):
        load_grid_config("nope")
    with pytest.raises(ConfigError, match="known planners"):
        load_grid_config("smoke", ["planners=[\"warp_drive\"]"])


def test_cells_share_episode_seeds_and_hash_uniquely():
    from capo.store import cell_hash

    cells = cell_configs(load_grid_config("quick"))
    assert len({c.hash for c in cells}) == len(cells) == 3 * (8 + 2)
    assert all(c.hash == cell_hash(c.to_dict()) for c in cells)  # the hash is that of the stored JSON
    assert len({c.eval for c in cells}) == 1  # common random numbers: one test-episode list
    trained = [c for c in cells if c.kind == "trained"]
    assert all(c.train.seed == c.seed for c in trained)  # one seed per cell, used by training and subsetting
    with pytest.raises(dataclasses.FrozenInstanceError):
        cells[0].seed = 3


@pytest.mark.parametrize("override, field", [
    ("train.k=0", "k"), ("train.holdout=1.5", "holdout"), ("eval.episodes=0", "episodes"),
    ("collect.frame_stride=0", "frame_stride"), ("train.select_on=best", "select_on"), ("scenario=moon", "scenario"),
    ("train.max_frames=-1", "max_frames")])
def test_bad_fields_are_rejected_when_the_grid_is_loaded(override, field):
    with pytest.raises(ConfigError, match=field):
        load_grid_config("smoke", [override])


def _rows(out: Path) -> list[tuple]:
    with ResultStore(out / "results.sqlite") as store:
        rows = store.episodes()
    keys = ("cell_hash", "episode_seed", "outcome", "steps", "speed", "jerk", "ade", "control_error")
    return sorted(tuple(r[k] for k in keys) for r in rows)


def _same(a: list[tuple], b: list[tuple]) -> None:
    assert len(a) == len(b)
    for x, y in zip(a, b):
        assert x[:4] == y[:4]
        for u, v in zip(x[4:], y[4:]):
            assert (math.isnan(u) and math.isnan(v)) or u == pytest.approx(v, rel=1e-6, abs=1e-9)


@pytest.fixture(scope="module")
def reference(smoke_store) -> Path:
    """The rows of the smoke grid run uninterrupted on one local worker: the shared smoke store (read only)."""
    assert not smoke_store.summary.failed
    assert [c.hash for c in cell_configs(load_grid_config("smoke", SMOKE))] == smoke_store.summary.hashes
    return smoke_store.path


def test_resume_after_sigkill_gives_exactly_the_uninterrupted_rows(smoke_store, reference, tmp_path):
    # Killed between cells: the expert data is the smoke store's (the executor tests below collect their own).
    out = reuse_caches(smoke_store, tmp_path / "killed")
    cmd = [sys.executable, "-m", "capo.cli", "grid", "--preset", "smoke", "--out", str(out), "--workers", "1",
           "--quiet", *SMOKE]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    db = out / "results.sqlite"
    deadline = time.time() + 300
    try:
        while time.time() < deadline:  # kill once one cell is done and the next is under way
            if db.exists():
                try:
                    with sqlite3.connect(db) as c:
                        done = c.execute("SELECT COUNT(*) FROM runs WHERE status='done'").fetchone()[0]
                        running = c.execute("SELECT COUNT(*) FROM runs WHERE status='running'").fetchone()[0]
                except sqlite3.OperationalError:
                    done = running = 0
                if done >= 1 and running >= 1:
                    break
            if proc.poll() is not None:
                break
            time.sleep(0.05)
    finally:
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    partial = _rows(out)
    assert len(partial) < len(_rows(reference)), "the grid finished before it could be killed"
    summary = run_grid(load_grid_config("smoke", SMOKE), out, progress=False)
    assert summary.skipped >= 1 and not summary.failed
    _same(_rows(out), _rows(reference))


def test_ray_executor_gives_the_local_rows(reference, tmp_path):
    pytest.importorskip("ray")
    out = tmp_path / "ray"
    summary = run_grid(load_grid_config("smoke", SMOKE), out, executor="ray", workers=2, progress=False)
    assert not summary.failed, summary.failed
    _same(_rows(out), _rows(reference))


def test_process_pool_gives_the_local_rows(reference, tmp_path):
    out = tmp_path / "pool"
    summary = run_grid(load_grid_config("smoke", SMOKE), out, workers=2, progress=False)
    assert not summary.failed, summary.failed
    _same(_rows(out), _rows(reference))


def test_the_time_limit_is_a_grid_field_outside_every_cell_hash():
    default = load_grid_config("smoke")
    assert default.cell_timeout_s >= 3600.0  # generous: hours
    short = load_grid_config("smoke", ["cell_timeout_s=2.5"])
    assert short.cell_timeout_s == 2.5 and load_grid_config("smoke", ["cell_timeout_s=0"]).cell_timeout_s == 0.0
    assert [c.hash for c in cell_configs(short)] == [c.hash for c in cell_configs(default)]
    with pytest.raises(ConfigError, match="cell_timeout_s"):
        load_grid_config("smoke", ["cell_timeout_s=-1"])
    with pytest.raises(ConfigError, match="cell_timeout_s"):
        load_grid_config("smoke", ["cell_timeout_s=soon"])
