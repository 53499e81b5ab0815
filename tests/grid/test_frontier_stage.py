"""The grid's frontier stage: points stored with their episodes, resumed, reused, failures recorded."""

from __future__ import annotations

import math
import shutil
import sqlite3
from dataclasses import replace
from pathlib import Path

import pytest
from stores import copy_store

from capo.grid.cells import cell_configs
from capo.grid.config import ConfigError, load_grid_config
from capo.grid.driver import run_grid
from capo.grid.frontier_stage import FrontierTask, _cell_k, frontier_settings, frontier_task, plan_points, road_limit
from capo.store import ResultStore

LIMIT = road_limit("jaywalk")
WITH_ORACLE = ["baselines=[\"constant_velocity\", \"oracle\"]", "eval.k_oracle=2", "frontier.extra_k_oracle=[1]",
               "frontier.objectives=[\"nll\", \"cf_max\"]", "frontier.baselines=[]"]


def _same(a: dict, b: dict) -> bool:
    """Rows equal in every episode field of ``b`` but the planner's wall time (NaN equal to NaN)."""
    keys = [k for k in b if k in a and k != "planner_ms"]
    return all(a[k] == b[k] or (isinstance(a[k], float) and math.isnan(a[k]) and math.isnan(b[k])) for k in keys)


@pytest.fixture(scope="module")
def frontier_grid(smoke_store):
    """The shared smoke store (its preset has a frontier: 12 m/s and the limit, K = 2 at 12 m/s)."""
    return smoke_store.path, load_grid_config("smoke"), smoke_store.summary


def test_plan_points_covers_each_arm_speed_and_k_in_headline_order():
    cfg = load_grid_config("smoke", WITH_ORACLE)
    points = plan_points(cfg, cell_configs(cfg))
    got = {(p.cell.objective, p.cruise_speed, p.k, p.reuses_cell) for p in points}
    assert got == {("nll", 12.0, 1, False), ("nll", LIMIT, 1, True), ("nll", 12.0, 2, False),
                   ("cf_max", 12.0, 1, False), ("cf_max", LIMIT, 1, True), ("cf_max", 12.0, 2, False),
                   ("constant_velocity", 12.0, 1, False), ("constant_velocity", LIMIT, 1, True),
                   ("oracle", 12.0, 2, False), ("oracle", LIMIT, 2, True),
                   ("oracle", 12.0, 1, False), ("oracle", LIMIT, 1, False)}
    # The headline first: every cell's own K and the learned arms' K (the oracle's K = 1 points, the
    # value of foresight at one sample), then the other K (the learned arms' K = 2).
    later = [p.k not in (p.cell.eval.k_learned, _cell_k(p.cell)) for p in points]
    assert later == sorted(later) and sum(later) == 2
    assert {(p.cell.objective, p.k) for p, is_later in zip(points, later) if is_later} == {("nll", 2), ("cf_max", 2)}
    assert [p.cell.objective for p in points[:2]] == ["nll", "nll"]


def test_extra_speeds_add_points_for_one_arm_of_one_planner_only():
    cfg = load_grid_config("smoke", [*WITH_ORACLE, "frontier.extra_speeds={\"idm/nll\" = [8.5, 10]}"])
    assert cfg.frontier.extra_speeds == {"idm/nll": (8.5, 10.0)}
    base = load_grid_config("smoke", WITH_ORACLE)
    extra = {(p.cell.objective, p.cruise_speed, p.k) for p in plan_points(cfg, cell_configs(cfg))} - {
        (p.cell.objective, p.cruise_speed, p.k) for p in plan_points(base, cell_configs(base))}
    assert extra == {("nll", 8.5, 1), ("nll", 10.0, 1)}  # the arm's own K only; no other arm


def test_extra_speeds_at_a_named_k_add_points_at_that_k_only():
    extra_speeds = "frontier.extra_speeds={\"idm/nll@3\" = [8.5], \"idm/oracle@1\" = 9}"
    cfg = load_grid_config("smoke", [*WITH_ORACLE, extra_speeds])
    base = load_grid_config("smoke", WITH_ORACLE)
    points = plan_points(cfg, cell_configs(cfg))
    extra = {(p.cell.objective, p.cruise_speed, p.k) for p in points} - {
        (p.cell.objective, p.cruise_speed, p.k) for p in plan_points(base, cell_configs(base))}
    assert extra == {("nll", 8.5, 3), ("oracle", 9.0, 1)}
    assert not any(p.reuses_cell for p in points if (p.cell.objective, p.k) == ("nll", 3))
    later = [p.k not in (p.cell.eval.k_learned, _cell_k(p.cell)) for p in points]
    assert later == sorted(later)  # nll's K = 3 after the headline; the oracle's K = 1 is in it
    assert {(p.cell.objective, p.k) for p, is_later in zip(points, later) if is_later} == {
        ("nll", 2), ("nll", 3), ("cf_max", 2)}


@pytest.mark.parametrize("value, says", [
    ("{\"idm\" = [8.5]}", "'planner/objective'"),
    ("{\"idm/nll@\" = [8.5]}", "'planner/objective@K'"),
    ("{\"idm/nll@0\" = [8.5]}", "whole number of samples >= 1"),
    ("{\"idm/nll@five\" = [8.5]}", "whole number of samples >= 1"),
    ("{\"idm/nll@5\" = [99.0]}", "above the road's limit"),
    ("{\"idm/nll\" = \"fast\"}", "list of speeds"),
    ("{\"idm/nll\" = [-1.0]}", "positive and finite"),
    ("{\"idm/nll\" = [99.0]}", "above the road's limit"),
    ("{\"idm/no_such_arm\" = [8.5]}", "no_such_arm"),
    ("{\"no_such_planner/nll\" = [8.5]}", "no_such_planner"),
])
def test_a_malformed_extra_speeds_entry_names_the_field(value, says):
    with pytest.raises(ConfigError, match="extra_speeds") as info:
        load_grid_config("smoke", [f"frontier.extra_speeds={value}"])
    assert says in str(info.value)


def test_frontier_points_are_stored_with_the_cells_episodes(frontier_grid):
    out, cfg, summary = frontier_grid
    assert summary.frontier_failed == [] and summary.failed == []
    with ResultStore(out / "results.sqlite", read_only=True) as store:
        points = store.frontier_points()
        rows = store.frontier_episodes()
        assert len(points) == 5 and summary.frontier_points == 5 - 2  # 2 reuse their cell's rows
        assert all(p["settings"] == frontier_settings(cfg) for p in points.values())
        by_point: dict = {}
        for r in rows:
            by_point.setdefault((r["cell_hash"], r["cruise_speed"], r["k"]), []).append(r)
        assert set(by_point) == set(points)
        seeds = {tuple(r["episode_seed"] for r in group) for group in by_point.values()}
        assert seeds == {(0, 1, 2)}  # every point: the cells' own test episodes
        for (h, speed, k), group in by_point.items():
            if points[(h, speed, k)]["reuses_cell"]:
                assert all(_same(a, b) for a, b in zip(group, store.episodes(cell_hash=h)))
        kinds = {(r["objective"], r["kind"]) for r in rows}
        assert kinds == {("constant_velocity", "baseline"), ("nll", "trained")}  # the preset's frontier arms


def test_a_point_at_the_limit_measured_afresh_equals_the_cells_rows(frontier_grid):
    out, cfg, _ = frontier_grid
    with ResultStore(out / "results.sqlite", read_only=True) as store:
        for cell in [c for c in cell_configs(cfg) if c.objective in ("nll", "constant_velocity")]:
            checkpoint = store.artifacts(cell.hash).get("checkpoint", {}).get("path")
            k = cell.eval.k_learned if cell.kind == "trained" else cell.eval.k_for(cell.objective)
            result = frontier_task(FrontierTask(cell, LIMIT, k, 3, reuses_cell=False), checkpoint)
            assert result.error is None, result.error
            assert all(_same(a, b) for a, b in zip(result.rows, store.episodes(cell_hash=cell.hash)))


def test_lower_cruise_speed_gives_lower_mean_speed(frontier_grid):
    out, _, _ = frontier_grid
    with ResultStore(out / "results.sqlite", read_only=True) as store:
        rows = store.frontier_episodes(objective="constant_velocity")
    mean = {s: sum(r["speed"] for r in rows if r["cruise_speed"] == s) / 3 for s in (12.0, LIMIT)}
    assert mean[12.0] < mean[LIMIT]


def test_rerun_measures_only_missing_points_and_a_failed_point_is_retried(frontier_grid, tmp_path):
    out, cfg, _ = frontier_grid
    copy = copy_store(out, tmp_path / "copy")
    again = run_grid(cfg, copy, workers=0, progress=False)
    assert again.ran == 0 and again.frontier_points == 0

    more = replace(cfg, frontier=replace(cfg.frontier, cruise_speeds=(10.0, 12.0)))
    nll = next(c for c in cell_configs(cfg) if c.objective == "nll")
    with sqlite3.connect(copy / "results.sqlite") as db:  # the nll checkpoint is gone from both places
        db.execute("UPDATE artifacts SET path = '/nonexistent/' || path WHERE cell_hash = ? AND kind = 'checkpoint'",
                   (nll.hash,))
        stored = db.execute("SELECT path FROM artifacts WHERE cell_hash = ? AND kind = 'checkpoint'",
                            (nll.hash,)).fetchone()[0]
    local = copy / "checkpoints" / Path(stored).name
    if local.exists():
        local.unlink()
    failing = run_grid(more, copy, workers=0, progress=False)
    assert failing.frontier_points == 1 and len(failing.frontier_failed) == 1  # constant velocity at 10 m/s
    assert "idm/nll/s0 @ 10 m/s, K = 1" in failing.frontier_failed[0]
    with ResultStore(copy / "results.sqlite", read_only=True) as store:
        failed = store.frontier_points(status="failed")
        assert [key[1:] for key in failed] == [(10.0, 1)]
        assert not [r for r in store.frontier_episodes(cell_hash=nll.hash) if r["cruise_speed"] == 10.0]
    shutil.copy(Path(stored[len("/nonexistent"):]), local)  # the checkpoint is back where a moved store has it
    retried = run_grid(more, copy, workers=0, progress=False)
    assert retried.frontier_points == 1 and retried.frontier_failed == []


def test_a_cell_that_runs_again_loses_its_points(frontier_grid, tmp_path):
    out, cfg, _ = frontier_grid
    copy = copy_store(out, tmp_path / "copy")
    cell = next(c for c in cell_configs(cfg) if c.objective == "constant_velocity")
    with ResultStore(copy / "results.sqlite") as store:
        store.mark_running(cell.to_dict())
        assert all(key[0] != cell.hash for key in store.frontier_points(status=None))
        assert store.frontier_episodes(cell_hash=cell.hash) == []
        with pytest.raises(KeyError, match="not done"):
            store.finish_frontier_point(cell.hash, 12.0, 1, {"episodes": 3}, [])


def test_a_store_without_frontier_tables_reads_no_points():
    store_path = Path(__file__).parents[2] / "results" / "paper-cached" / "results.sqlite"
    with ResultStore(store_path, read_only=True) as store:
        assert store.frontier_points() == {} and store.frontier_episodes() == []


@pytest.mark.parametrize("override, field", [
    ("frontier.cruise_speeds=[25.0]", "frontier.cruise_speeds"),
    ("frontier.cruise_speeds=[-1.0]", "frontier"),
    ("frontier.extra_k_speeds=[13.0]", "frontier.extra_k_speeds"),
    ("frontier.objectives=[\"no_such_objective\"]", "frontier.objectives"),
    ("frontier.episodes=10", "frontier.episodes"),
    ("planner_options.idm.no_such_field=1", "planner_options.idm"),
    ("planner_options.nope.x=1", "planner_options.nope"),
])
def test_malformed_frontier_and_planner_options_name_the_field(override, field):
    with pytest.raises(ConfigError, match=field.replace(".", r"\.")):
        load_grid_config("smoke", ["frontier.cruise_speeds=[12.0]", override])


def test_a_narrowed_grid_keeps_the_frontier_of_the_arms_it_runs():
    cfg = load_grid_config("paper", ["objectives=[\"nll\", \"attention\"]", "baselines=[]", "seeds=[0]",
                                     "planners=[\"idm\"]"])
    assert {p.cell.objective for p in plan_points(cfg, cell_configs(cfg))} == {"nll"}


def test_planner_options_enter_the_planner_spec_and_the_hash():
    plain = {c.label: c for c in cell_configs(load_grid_config("smoke"))}
    tuned = {c.label: c for c in cell_configs(load_grid_config("smoke", ["planner_options.idm.min_gap=3.0"]))}
    for label, cell in tuned.items():
        assert cell.planner_spec["config"]["min_gap"] == 3.0 and cell.hash != plain[label].hash
