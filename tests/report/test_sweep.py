"""The training-set size sweep (``capo sweep``, capo.report.sweep) on two tiny smoke stores.

One store holds the full-size cells (``max_frames = 0``, the paper store's role), the other
the sweep's ``max_frames = 16`` cells, built from the command ``capo sweep run`` prints,
with the datasets linked from the first. Checks that the shared NLL pretraining of a size
trains on that size's frames and is cached per size, and that the report's differences,
intervals and p-values are those of :mod:`capo.stats` computed directly.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
from stores import reuse_caches

import capo.train
from capo.cli import main
from capo.data import FrameDataset
from capo.grid import cell_configs, load_grid_config, run_grid
from capo.grid.cells import dataset_path, pretrain_path
from capo.report import paired_columns
from capo.report.sweep import dataset_frames
from capo.report.sweep_run import base_overrides, grid_command, reuse_datasets
from capo.stats import pair_arms, paired_test
from capo.store import ResultStore

SMALL = 16  # [frames] the sweep's size; the smoke datasets hold 33 and 45 frames
EXTRA = ["seeds=[0,1]", "train.init=pretrained", "train.pretrain_steps=2", "eval.episodes=2"]
# The full store has seed 0 only (a one-seed pairing; keeps the test short), the sweep store seeds 0 and 1.


def _base(max_frames: int) -> list[str]:
    return [*base_overrides("cf_max", "nll"), *EXTRA, f"train.max_frames={max_frames}"]


@pytest.fixture(scope="module")
def stores(tmp_path_factory, smoke_store):
    root = tmp_path_factory.mktemp("sweep")
    full, small = root / "full", root / "small"
    reuse_caches(smoke_store, full)  # seed 0's expert data (the smoke grid's); the sweep grid collects seed 1
    calls: list[dict] = []  # one per capo.train.train call: its config and the frames it split
    real_train, real_split = capo.train.train, FrameDataset.split

    def spy_train(objective, model, dataset, cfg=None, on_epoch=None):
        calls.append({"cfg": cfg, "frames": None})
        return real_train(objective, model, dataset, cfg, on_epoch)

    def spy_split(self, holdout, seed):
        if calls and calls[-1]["frames"] is None:
            calls[-1]["frames"] = len(self)  # the (subset of the) dataset train() splits
        return real_split(self, holdout, seed)

    mp = pytest.MonkeyPatch()
    mp.setattr(capo.train, "train", spy_train)
    mp.setattr(FrameDataset, "split", spy_split)
    try:
        cfg_full = load_grid_config("smoke", [*_base(0), 'planners=["idm"]', "seeds=[0]"])
        run_grid(cfg_full, full, workers=0, progress=False)  # in this process: the spies see the training calls
        full_calls = list(calls)
        calls.clear()
        # What `capo sweep run` does: link the full store's datasets, then run the printed grid command.
        cfg_small = load_grid_config("smoke", _base(SMALL)[:-1] + ['planners=["idm"]'])
        linked = reuse_datasets(cfg_small, small, full)  # seed 0 linked; seed 1 collected by the grid
        command = grid_command("smoke", small, 1, "idm", SMALL, _base(SMALL)[:-1])
        overrides = command[command.index("--workers") + 2:]
        cfg_run = load_grid_config("smoke", overrides)
        assert cfg_run.train.max_frames == SMALL
        run_grid(cfg_run, small, workers=0, progress=False)
        small_calls = list(calls)
        frames = {seed: dataset_frames(dataset_path(c, small)) for c in cell_configs(cfg_run)
                  for seed in [c.seed]}
    finally:
        mp.undo()
    return {"full": full, "small": small, "cfg_full": cfg_full, "cfg_small": cfg_run, "frames": frames,
            "linked": linked,
            "full_calls": full_calls, "small_calls": small_calls, "root": root}


def _pretrain_calls(calls, cfg):
    return [c for c in calls if c["cfg"].init == "scratch" and c["cfg"].steps == cfg.train.pretrain_steps]


def test_pretraining_uses_the_sizes_frames_and_is_cached_per_size(stores):
    cfg_full, cfg_small = stores["cfg_full"], stores["cfg_small"]
    counts = stores["frames"]
    assert sorted(counts) == [0, 1] and all(n > SMALL for n in counts.values())
    # Seed 0's dataset was linked from the full store (same key, same file), not collected again.
    assert stores["linked"] == {("idm", 0): counts[0], ("idm", 1): None}
    c0 = next(c for c in cell_configs(cfg_small) if c.seed == 0)
    assert dataset_path(c0, stores["small"]).stat().st_ino == dataset_path(c0, stores["full"]).stat().st_ino
    pre_small = _pretrain_calls(stores["small_calls"], cfg_small)
    pre_full = _pretrain_calls(stores["full_calls"], cfg_full)
    assert len(pre_small) == 2 and len(pre_full) == 1  # one per seed (r2p2), shared by nll and cf_max
    assert {c["cfg"].max_frames for c in pre_small} == {SMALL} and {c["frames"] for c in pre_small} == {SMALL}
    assert {c["cfg"].max_frames for c in pre_full} == {0}
    assert [c["frames"] for c in pre_full] == [counts[0]]
    # The arms train on the same number of frames as their pretraining.
    arms = [c for c in stores["small_calls"] if c["cfg"].init == "pretrained"]
    assert len(arms) == 4 and {c["frames"] for c in arms} == {SMALL}
    # Cached per size: different files for the same (planner, seed, family), under one root too.
    for c_small, c_full in zip(cell_configs(cfg_small), cell_configs(cfg_full)):  # the seed-0 cells
        assert (c_small.objective, c_small.seed) == (c_full.objective, c_full.seed)
        assert c_small.hash != c_full.hash
        p_small, p_full = pretrain_path(c_small, stores["root"]), pretrain_path(c_full, stores["root"])
        assert p_small != p_full
        assert pretrain_path(c_small, stores["small"]).exists() and pretrain_path(c_full, stores["full"]).exists()


def _direct(store: Path, max_frames: int, q) -> object:
    """capo.stats on the store's cf_max and nll cells of one size, computed without the sweep's code."""
    with ResultStore(store / "results.sqlite") as s:
        keep = {r["cell_hash"] for r in s.runs(status="done") if r["config"]["train"]["max_frames"] == max_frames}
        arms = {}
        for obj in ("cf_max", "nll"):
            arms[obj] = {(r["seed"], r["episode_seed"]): q.episode_value(r) for r in s.episodes(objective=obj)
                         if r["cell_hash"] in keep}
    pairing = pair_arms(arms["cf_max"], arms["nll"])
    return paired_test(q.key, pairing.x, pairing.y, binary=q.binary, dropped=pairing.dropped)


def test_report_matches_capo_stats_and_lists_what_is_missing(stores, tmp_path):
    out = tmp_path / "report"
    assert main(["sweep", "report", str(stores["small"]), str(stores["full"]), "--out", str(out),
                 "--planners", "idm", "stopper"]) == 0
    for name in ("sweep.md", "sweep.csv", "sweep.json", "sweep.png"):
        assert (out / name).stat().st_size > 0
    data = json.loads((out / "sweep.json").read_text())
    rows = {(r["planner"], r["size"]): r for r in data["rows"]}
    assert set(rows) == {("idm", str(SMALL)), ("idm", "full"), ("stopper", "full")}
    assert rows[("stopper", "full")]["status"].startswith("missing")
    n0 = stores["frames"][0]
    assert (rows[("idm", "full")]["frames"], rows[("idm", "full")]["frames_min"]) == (n0, n0)
    assert rows[("idm", "full")]["fraction_of_full"] == 1.0
    assert rows[("idm", str(SMALL))]["frames"] == SMALL
    assert rows[("idm", str(SMALL))]["fraction_of_full"] == pytest.approx(SMALL / n0)
    for (size, store, max_frames, seeds) in ((str(SMALL), stores["small"], SMALL, 2), ("full", stores["full"], 0, 1)):
        row = rows[("idm", size)]
        assert row["status"] == "ok" and row["paired_seeds"] == seeds and row["paired_episodes"] == 2
        for q in paired_columns():
            t = _direct(store, max_frames, q)
            for key in ("diff", "ci_low", "ci_high"):
                got = row[f"{q.key}_{key}"]
                want = q.scale * getattr(t, key)
                assert (got is None and not math.isfinite(want)) or got == pytest.approx(want, abs=1e-9), (q.key, key)
            if math.isfinite(t.p_value):
                assert row[f"{q.key}_p_value"] == pytest.approx(t.p_value)
            assert row[f"{q.key}_test"] == t.test
    md = (out / "sweep.md").read_text()
    assert "missing" in md and "stopper" in md and "| idm | full |" in md
    csv_lines = (out / "sweep.csv").read_text().splitlines()
    assert len(csv_lines) == 1 + 3 and "collision_diff" in csv_lines[0]


def test_report_without_the_full_store_says_so(stores, tmp_path):
    out = tmp_path / "report"
    main(["sweep", "report", str(stores["small"]), "--out", str(out), "--planners", "idm"])
    data = json.loads((out / "sweep.json").read_text())
    full = [r for r in data["rows"] if r["size"] == "full"]
    assert len(full) == 1 and full[0]["status"].startswith("missing")
    assert any("no full-size" in n for n in data["notes"])
    # A store given twice counts its cells once.
    main(["sweep", "report", str(stores["small"]), str(stores["small"] / "results.sqlite"), "--out", str(out),
          "--planners", "idm"])
    again = json.loads((out / "sweep.json").read_text())
    assert [r["paired_seeds"] for r in again["rows"]] == [r["paired_seeds"] for r in data["rows"]]


def test_run_dry_run_prints_the_commands(stores, capsys):
    small = stores["small"]
    assert main(["sweep", "run", "--dry-run", "--preset", "smoke", "--out", str(small / "dry"), "--paper",
                 str(small), "--planners", "idm", "--fractions", "0.25", "0.5", "--workers", "1",
                 "--set", *EXTRA]) == 0
    text = capsys.readouterr().out
    low = min(stores["frames"].values())
    for f in (0.25, 0.5):
        assert f"train.max_frames={math.floor(f * low)}" in text
    assert "grid --preset smoke" in text and "reuse" in text and "capo sweep report" in text
    assert not (small / "dry").exists()  # a dry run links and runs nothing
