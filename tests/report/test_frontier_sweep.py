"""A config field swept at matched speed (``capo frontier-sweep``, capo.report.frontier_sweep).

On hand-built frontiers with known answers (every episode of a point drives its mean speed, the
first n collide; linear curves, so interpolation is exact): at ``train.hidden`` 16 the arm collides
2 pp less than the reference at every speed, at 64 as often. And end to end on two tiny grids
that differ in ``train.hidden`` only, read from their stores by the command.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
from stores import copy_store, reuse_caches
from test_frontier_stats import arm_rows, nll_rate

from capo.cli import main
from capo.grid import load_grid_config, run_grid
from capo.report.frontier_sweep import analyse_sweep, arm_name, config_value, sweep_rows


def _relabel(rows, value):
    return [{**r, "objective": arm_name(r["objective"], value), "cell_hash": f"{r['cell_hash']}-h{value}"}
            for r in rows]


def _width(value, gain, speeds=(10.0, 12.0, 14.0), seeds=(0, 1, 2)):
    """nll and cf_max at one width: cf_max ``gain`` (a fraction) below nll at every speed, on the same speeds."""
    return _relabel(arm_rows("nll", speeds, nll_rate, seeds=seeds, offsets=[0.0, 0.01, -0.01][:len(seeds)])
                    + arm_rows("cf_max", speeds, lambda v: nll_rate(v) + gain, seeds=seeds), value)


def test_each_value_gets_its_own_difference_and_the_contrast_between_them():
    rows = _width(16, -0.02) + _width(64, 0.0)
    s = analyse_sweep(rows, [16, 64], resamples=200)
    assert s.values == (16, 64) and s.baseline == 64 and s.targets[0].scope == "joint"
    assert len(s.targets[0].speeds) >= 2
    by = {(c.value, c.matched.target): c.matched for c in s.comparisons}
    for speed in s.targets[0].speeds:
        assert by[16, speed].diff.value == pytest.approx(-0.02, abs=1e-9)
        assert by[64, speed].diff.value == pytest.approx(0.0, abs=1e-9)
        assert by[16, speed].diff.ci_high < 0.0  # the same 2 pp in every replicate's episodes
    assert [c.value for c in s.contrasts] == [16] * len(s.targets[0].speeds)
    for c in s.contrasts:
        assert c.diff.value == pytest.approx(-0.02, abs=1e-9) and c.diff.ci_high < 0.0


def test_disjoint_values_fall_back_to_pairwise_targets_without_a_contrast():
    rows = _width(16, -0.02, speeds=(6.0, 7.0, 8.0)) + _width(64, 0.0, speeds=(12.0, 13.0, 14.0))
    s = analyse_sweep(rows, [16, 64], resamples=100)
    assert {t.scope for t in s.targets} == {"pairwise"} and s.contrasts == ()
    assert {c.value for c in s.comparisons} == {16, 64}
    assert any("no joint target" in n for n in s.notes)


def test_a_value_without_the_arm_is_named_not_compared():
    rows = _width(16, -0.02) + [r for r in _width(64, 0.0) if r["objective"] != "cf_max@64"]
    s = analyse_sweep(rows, [16, 64], resamples=100)
    assert s.values == (16,) and {c.value for c in s.comparisons} == {16}
    assert any("train.hidden = 64: no frontier rows of cf_max" in n for n in s.notes)
    with pytest.raises(ValueError, match="baseline value 64"):
        analyse_sweep(rows, [16, 64], baseline=64, resamples=100)


def test_config_value_reads_dotted_fields():
    assert config_value({"train": {"hidden": 32}}, "train.hidden") == 32
    assert config_value({"train": {}}, "train.hidden") is None


@pytest.fixture(scope="module")
def width_stores(tmp_path_factory, smoke_store):
    """Two tiny idm grids with a frontier stage (nll and cf_max at 12 m/s and the limit), hidden 8 and 16."""
    root = tmp_path_factory.mktemp("widths")
    out = []
    for hidden in (8, 16):
        store = reuse_caches(smoke_store, root / f"h{hidden}")
        cfg = load_grid_config("smoke", ["baselines=[]", "diagnose.frames=0", f"train.hidden={hidden}",
                                         'frontier.objectives=["nll", "cf_max"]', "frontier.baselines=[]",
                                         "frontier.extra_k_learned=[]", "frontier.extra_k_speeds=[]"])
        summary = run_grid(cfg, store, workers=0, progress=False)
        assert summary.failed == [] and summary.frontier_failed == []
        out.append(store)
    return out


def test_sweep_rows_label_each_cell_by_its_value_and_read_a_repeated_store_once(width_stores):
    rows, values, notes = sweep_rows([*width_stores, width_stores[0]])
    assert values == [8, 16]
    assert {r["objective"] for r in rows} == {"nll@8", "cf_max@8", "nll@16", "cf_max@16"}
    assert len({(r["cell_hash"], r["cruise_speed"], r["k"], r["episode_seed"]) for r in rows}) == len(rows)
    assert any("named twice" in n for n in notes)
    assert not any("differ in more than" in n for n in notes)  # the grids differ in train.hidden only


def test_a_cell_in_two_stores_is_read_once(width_stores, tmp_path):
    copy = copy_store(width_stores[0], tmp_path / "copy")
    once, _, _ = sweep_rows(width_stores)
    rows, _, notes = sweep_rows([*width_stores, copy])
    assert len(rows) == len(once) and any("also in" in n for n in notes)


def test_cli_writes_the_sweep(width_stores, tmp_path, capsys):
    out = tmp_path / "sweep"
    assert main(["frontier-sweep", *map(str, width_stores), "--out", str(out), "--resamples", "50"]) == 0
    printed = capsys.readouterr().out
    assert "train.hidden swept: cf_max − nll at matched speed (idm, K = 1)" in printed
    payload = json.loads((out / "frontier_sweep.json").read_text())
    assert payload["values"] == [8, 16] and payload["baseline"] == 16
    assert {c["arm"] for c in payload["curves"]} == {"nll@8", "cf_max@8", "nll@16", "cf_max@16"}
    assert all(math.isfinite(p["speed"]["value"]) for c in payload["curves"] for p in c["points"])
    assert (out / "frontier_sweep.png").stat().st_size > 0 and (out / "frontier_sweep.md").exists()


def test_cli_refuses_bad_targets_and_missing_stores(width_stores, tmp_path, capsys):
    assert main(["frontier-sweep", str(width_stores[0]), "--out", str(tmp_path), "--targets", "fast"]) == 2
    assert "--targets must be comma-separated speeds" in capsys.readouterr().err
    assert main(["frontier-sweep", str(Path(tmp_path) / "nowhere"), "--out", str(tmp_path)]) == 2
    assert "no store at" in capsys.readouterr().err
