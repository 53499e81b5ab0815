"""The grid's diagnose stage: open-loop diagnostics of every done cell, resumable, in the report."""

from __future__ import annotations

import dataclasses
import json
import math
import shutil
import sqlite3
from pathlib import Path

import pytest
from stores import copy_store

from capo.diagnose import KEYS
from capo.grid import cell_configs, driver, load_grid_config, report_grid, run_grid
from capo.grid.config import ConfigError
from capo.report import build_report, metric_correlations, rank_correlation, to_csv, to_json, to_latex, to_markdown
from capo.store import ResultStore

# The shared smoke store (tests/conftest.py): constant velocity + 2 trained cells of one planner, diagnosed
# on 16 frames recorded 4 episodes at a time (the oracle's closed loop is the slowest cell, so its diagnosis
# is tested on its own on the grid's frames).
FRAMES, BATCH = 16, 4
SETTINGS = {"frames": FRAMES, "seed": 0, "batch_episodes": BATCH}


def _stages(out: Path, stage: str = "diagnose") -> list[dict]:
    return [e for e in map(json.loads, (out / "stages.jsonl").read_text().splitlines()) if e["stage"] == stage]


@pytest.fixture(scope="module")
def grid(smoke_store) -> tuple[Path, object]:
    """The smoke store's folder (read only) and its grid summary."""
    summary = smoke_store.summary
    assert not summary.failed and not summary.diagnose_failed, (summary.failed, summary.diagnose_failed)
    assert dataclasses.asdict(load_grid_config("smoke").diagnose) == SETTINGS
    return smoke_store.path, summary


def test_the_diagnose_config_leaves_cell_hashes_alone():
    off = [c.hash for c in cell_configs(load_grid_config("smoke", ["diagnose.frames=0"]))]
    on = [c.hash for c in cell_configs(load_grid_config("smoke", ["diagnose.frames=64", "diagnose.seed=3"]))]
    assert off == on
    assert load_grid_config("paper").diagnose.frames == 512 and load_grid_config("quick").diagnose.frames == 128
    with pytest.raises(ConfigError, match="frames"):
        load_grid_config("smoke", ["diagnose.frames=-1"])
    with pytest.raises(ConfigError, match="diagnose.nope"):
        load_grid_config("smoke", ["diagnose.nope=1"])


def test_every_done_cell_gets_its_diagnostics(grid):
    out, summary = grid
    with ResultStore(out / "results.sqlite") as store:
        diags = store.diagnostics()
        objectives = {r["cell_hash"]: r["objective"] for r in store.runs()}
    assert set(diags) == set(summary.hashes) and summary.diagnosed == len(summary.hashes) == 3
    for h, d in diags.items():
        assert d["status"] == "done" and d["settings"] == SETTINGS
        m = d["metrics"]
        assert set(KEYS) <= set(m) and m["frames"] == FRAMES
        assert math.isfinite(m["ade"]) and 0 <= m["phantom_brake_rate"] <= 1 and 0 <= m["missed_brake_rate"] <= 1
        assert math.isfinite(m["nll"]), objectives[h]  # learned models, and constant velocity's fitted spread
    # The stage log: the planner's frames once, then one line per cell, with wall seconds.
    lines = _stages(out)
    assert [e["what"] for e in lines if "objective" not in e] == ["idm frames"]
    assert sorted(e["objective"] for e in lines if "objective" in e) == sorted(objectives.values())
    assert all(e["wall_s"] >= 0 for e in lines)
    assert len(list((out / "diagnose").glob("diagnose-idm-*.oracle.safetensors"))) == 1  # frames shared


def test_the_oracle_is_scored_on_the_frames_stored_samples(grid):
    out, _ = grid
    cfg = load_grid_config("smoke")
    cv = next(c for c in cell_configs(cfg) if c.objective == "constant_velocity")
    oracle = dataclasses.replace(cv, objective="oracle")
    result = driver.diagnose_cell_task(oracle, str(out), FRAMES, 0, None, cfg.collect, BATCH)
    assert result.error is None, result.error
    m = result.metrics
    assert math.isnan(m["nll"]) and math.isnan(m["weighted_nll"])  # no likelihood
    assert 0 < m["min_ade"] <= m["ade"] and m["frames"] == FRAMES and m["prediction_fallbacks"] == 0


def test_a_rerun_computes_no_diagnosis_again(grid, tmp_path):
    out = copy_store(grid[0], tmp_path / "store")
    before = len(_stages(out))
    summary = run_grid(load_grid_config("smoke"), out, progress=False)
    assert summary.ran == 0 and summary.diagnosed == 0 and not summary.diagnose_failed
    assert len(_stages(out)) == before


def test_an_old_store_opens_and_gets_only_the_missing_diagnostics(grid, tmp_path, monkeypatch, capsys):
    src, summary = grid
    out = tmp_path / "old"
    out.mkdir()
    shutil.copy(src / "results.sqlite", out / "results.sqlite")
    for sub in ("datasets", "diagnose"):  # checkpoints are found through the store's absolute paths
        shutil.copytree(src / sub, out / sub)
    with sqlite3.connect(out / "results.sqlite") as c:  # a store written before the diagnose stage
        c.execute("DROP TABLE diagnostics")
    with ResultStore(out / "results.sqlite") as store:
        assert store.diagnostics() == {} and len(store.done_hashes()) == 3
    # One diagnosis fails: recorded, printed, the grid goes on.
    real = driver.diagnose_cell_task

    def flaky(cell, *args):
        if cell.objective == "cf_max":
            return driver.DiagnosisResult(cell, None, 0.0, "Traceback ...\nRuntimeError: boom")
        return real(cell, *args)

    monkeypatch.setattr(driver, "diagnose_cell_task", flaky)
    from capo.cli import main

    # --workers 0: the tasks run in this process, where the monkeypatch is
    assert main(["grid", "--preset", "smoke", "--out", str(out), "--workers", "0", "--quiet"]) == 1
    printed = capsys.readouterr().out
    assert "0 run, 0 failed" in printed and "diagnose failed: idm/cf_max/s0: RuntimeError: boom" in printed
    with ResultStore(out / "results.sqlite") as store:
        failed = store.diagnostics(status="failed")
        assert [d["error"] for d in failed.values()] == ["Traceback ...\nRuntimeError: boom"]
        same = store.diagnostics()
    with ResultStore(src / "results.sqlite") as store:  # the same frames and models give the same numbers
        ref = store.diagnostics()
    for h, d in same.items():
        assert d["metrics"]["ade"] == pytest.approx(ref[h]["metrics"]["ade"])
    monkeypatch.setattr(driver, "diagnose_cell_task", real)
    second = run_grid(load_grid_config("smoke"), out, workers=0, progress=False)  # only the failed one again
    assert second.diagnosed == 1 and not second.diagnose_failed
    # Other settings: every cell is diagnosed again (the frames are new).
    with ResultStore(out / "results.sqlite") as store:
        assert len(store.diagnostics(settings=SETTINGS)) == 3
        assert store.diagnostics(settings={**SETTINGS, "frames": FRAMES + 1}) == {}


def test_the_report_shows_the_diagnostic_columns_and_correlations(grid):
    out, summary = grid
    report = report_grid(out, summary.hashes)
    assert report.has_diagnostics and set(report.correlations) == {"idm"}
    md = to_markdown(report)
    assert "## Open-loop diagnostics" in md and "## Which open-loop metric predicts driving" in md
    assert "noisy" in md
    table = md.split("#### Planner idm: open-loop diagnostics")[1].split("####")[0]
    for label in ("NLL ↓", "ADE ↓", "minADE10 ↓", "Phantom brake ↓", "Missed brake ↓", "w-NLL ↓", "w-ADE ↓"):
        assert label in table
    assert "Constant velocity" in table and "R2P2 Weight_pik" in table
    corr = md.split("#### Planner idm: which open-loop metric predicts driving")[1].split("##")[0]
    assert "| ADE | 2 | – | – | – | – |" in corr  # two learned cells: undefined
    header = to_csv(report).splitlines()[0].split(",")
    for key in ("nll", "ade", "min_ade", "phantom_brake_rate", "missed_brake_rate", "weighted_nll", "weighted_ade"):
        assert f"diag_{key}" in header and f"diag_{key}_se" in header
    data = to_json(report)
    assert data["tables"]["idm"]["nll"]["diagnostics"]["cells"] == 1
    ade = data["correlations"]["idm"]["ade"]
    assert ade["cells"] == 2 and ade["collision_rho"] is None
    assert r"open-loop diagnostics" in to_latex(report) and r"$\rho$ collision rate" in to_latex(report)


def test_rank_correlation_known_values():
    rho, p, n = rank_correlation([1, 2, 3, 4, 5], [2, 1, 4, 3, 5])  # sum d^2 = 4: 1 - 6 * 4 / (5 * 24)
    assert rho == pytest.approx(0.8) and n == 5 and 0 < p < 1
    rho, _, n = rank_correlation([1, 2, float("nan"), 4, 3], [10, 20, 30, 35, 40])  # NaN pair left out
    assert rho == pytest.approx(0.8) and n == 4
    for x, y in (([1, 2], [1, 2]), ([1, 1, 1], [1, 2, 3]), ([1, 2, 3], [0, 0, 0])):
        rho, p, _ = rank_correlation(x, y)
        assert math.isnan(rho) and math.isnan(p)


def _episodes(h: str, objective: str, seed: int, collisions: int, n: int = 4) -> list[dict]:
    return [{"cell_hash": h, "planner": "idm", "objective": objective, "seed": seed, "episode_seed": e,
             "outcome": "collision" if e < collisions else "success", "steps": 10, "speed": 5.0}
            for e in range(n)]


def test_report_correlations_on_hand_made_cells():
    # Four learned cells whose ADE orders their collision counts exactly, the reverse for success.
    cells = [("a", "nll", 0, 0, 0.1), ("b", "nll", 1, 1, 0.2), ("c", "cf_max", 0, 2, 0.3), ("d", "cf_max", 1, 3, 0.4)]
    rows = [r for h, obj, seed, coll, _ in cells for r in _episodes(h, obj, seed, coll)]
    nan = float("nan")
    diagnostics = {h: {"nll": nan, "ade": ade, "fde": 2 * ade, "min_ade": 1.0, "phantom_brake_rate": 0.1 * k,
                       "missed_brake_rate": 0.0, "weighted_nll": nan, "weighted_ade": ade}
                   for k, (h, _, _, _, ade) in enumerate(cells)}
    report = build_report(rows, diagnostics=diagnostics, resamples=50)
    corr = {c.metric: c for c in report.correlations["idm"]}
    assert corr["ade"].cells == 4 and corr["ade"].collision_rho == pytest.approx(1.0)
    assert corr["ade"].success_rho == pytest.approx(-1.0)
    assert math.isnan(corr["nll"].collision_rho) and corr["nll"].cells == 0  # no likelihood anywhere
    assert math.isnan(corr["min_ade"].collision_rho)  # a constant column
    row = report.row("idm", "cf_max")
    assert row.diagnostic_cells == 2 and row.diagnostics["ade"] == pytest.approx(0.35)
    assert row.diagnostics["ade_se"] == pytest.approx(0.05)  # std (ddof 1) 0.0707 / sqrt 2
    md = to_markdown(report)
    assert "| ADE | 4 | +1.00 |" in md and "| minADE10 | 4 | – | – | – | – |" in md
    assert "<u>0.35</u> ± 0.050" in md  # ranked: lowest bold, second underlined
    assert metric_correlations([]) and all(c.cells == 0 for c in metric_correlations([]))
    # Without diagnostics nothing changes in the report's text.
    assert "Open-loop" not in to_markdown(build_report(rows, resamples=50))
