"""Training protocol: an exact step budget, the selection rules, the split by episode, shared pretraining."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from scenes import SCENARIO, P, T, make_batch
from stores import reuse_caches

from capo.data import FrameDataset
from capo.grid import cell_configs, load_grid_config
from capo.grid.cells import pretrain_path, pretrain_task, train_cell
from capo.objectives import build_objective
from capo.predictors.r2p2 import R2P2Predictor
from capo.registry import make_planner
from capo.train import TRAIN_COLUMNS, EpochRecord, TrainConfig, epoch_records, format_epoch, train


def dataset(frames: int, episodes: int) -> FrameDataset:
    b = make_batch(b=frames, n=3, t=T, p=P, seed=3)
    return FrameDataset(ego=b.ego, ego_past=b.ego_past, ego_future=b.ego_future, agents_past=b.agents_past,
                        agents_future=b.agents_future, mask=b.mask, episode=torch.arange(frames) % episodes,
                        road=b.road)


def test_split_is_by_episode():
    data = dataset(30, episodes=6)
    train_set, held = data.split(0.34, seed=1)
    assert set(train_set.episode.tolist()).isdisjoint(held.episode.tolist())
    assert len(held.episodes) == 2 and len(train_set) + len(held) == 30
    with pytest.raises(ValueError, match=">= 2 episodes"):
        dataset(4, episodes=1).split(0.5, seed=0)


@pytest.mark.parametrize("objective", ["nll", "cf_max"])
def test_step_budget_is_exact_and_last_state_is_kept(objective):
    data = dataset(24, episodes=6)
    cfg = TrainConfig(steps=7, eval_every=3, batch_size=4, holdout=0.34, k=2, select_on="last", seed=2)
    result = train(build_objective(objective, make_planner("idm")), R2P2Predictor(SCENARIO, seed=0, hidden=8),
                   data, cfg)
    assert [row.step for row in result.log] == [3, 6, 7]  # scorings every 3 steps and at the end
    assert sum(row.steps + row.skipped_steps for row in result.log) == 7
    assert result.best_epoch == len(result.log)  # "last": the final state, whatever the held-out scores


def test_best_state_rules_keep_a_scored_state():
    data = dataset(24, episodes=6)
    cfg = TrainConfig(steps=6, eval_every=2, batch_size=4, holdout=0.34, select_on="nll", patience=5, seed=2)
    result = train(build_objective("nll", make_planner("idm")), R2P2Predictor(SCENARIO, seed=0, hidden=8), data, cfg)
    best = min(result.log, key=lambda r: r.heldout_nll)
    assert result.best_epoch == best.epoch


@pytest.mark.parametrize("bad, field", [({"init": "pretrained"}, "pretrain_steps"), ({"steps": -1}, "steps"),
                                        ({"select_on": "best"}, "select_on")])
def test_bad_train_configs_name_the_field(bad, field):
    with pytest.raises(ValueError, match=field):
        TrainConfig(**bad)


def test_arms_share_one_pretraining_and_seeds_get_their_own_data(tmp_path):
    cfg = load_grid_config("smoke", ["train.init=pretrained", "train.pretrain_steps=2", "seeds=[0,1]",
                                     "collect.episodes=3"])
    cells = [c for c in cell_configs(cfg) if c.kind == "trained"]
    by_seed = {c.seed: c for c in cells}
    assert by_seed[0].collect.seed == 0 and by_seed[1].collect.seed == 1  # independent data per training seed
    nll, cf = (c for c in cells if c.seed == 0)
    assert pretrain_path(nll, tmp_path) == pretrain_path(cf, tmp_path)  # one start for both arms
    assert pretrain_path(by_seed[0], tmp_path) != pretrain_path(by_seed[1], tmp_path)
    path = Path(pretrain_task(nll, str(tmp_path)))
    stamp = path.stat().st_mtime_ns
    trained = train_cell(cf, tmp_path)
    assert path.stat().st_mtime_ns == stamp  # reused, not retrained
    assert any("pretraining" in row.get("note", "") for row in trained.log)
    assert [row["step"] for row in trained.log if "step" in row][-1] == cfg.train.steps


# --- the training log's record ----------------------------------------------------------------------


def test_epoch_records_of_a_run_hold_the_objectives_terms_and_round_trip():
    data = dataset(24, episodes=6)
    cfg = TrainConfig(steps=4, eval_every=2, batch_size=4, holdout=0.34, k=2, select_on="last", seed=2)
    logs = {name: train(build_objective(name, make_planner("idm")), R2P2Predictor(SCENARIO, seed=0, hidden=8),
                        data, cfg).log for name in ("nll", "cf_max")}
    nll, cf = logs["nll"][-1], logs["cf_max"][-1]
    assert nll.w_ess is None and nll.event_lift is None and "w_ess" not in nll.as_dict()  # no weights: no terms
    assert cf.w_ess is not None and cf.degenerate in (0.0, 1.0) and cf.unique_frac is not None
    for record in logs["nll"] + logs["cf_max"]:
        stored = json.loads(json.dumps(record.as_dict()))  # as the store keeps it
        assert EpochRecord.from_dict(stored) == record
        assert record.as_dict()["epoch"] == record.epoch and isinstance(stored["stats"], dict)


def test_epoch_records_read_every_committed_training_log():
    """The stored form is the record's: every row of the committed stores reads back to the same JSON."""
    import sqlite3

    for name in ("paper", "paper-cached", "sweep"):
        store = Path(__file__).parent.parent / "results" / name / "results.sqlite"
        conn = sqlite3.connect(f"file:{store}?mode=ro", uri=True)
        rows = [json.loads(r[0]) for r in conn.execute("SELECT metrics_json FROM train_logs")]
        conn.close()
        records = epoch_records(rows)
        assert len(records) == sum("note" not in r for r in rows) > 0
        for row, record in zip((r for r in rows if "note" not in r), records):
            assert json.dumps(record.as_dict(), sort_keys=True) == json.dumps(row, sort_keys=True)


def test_epoch_record_display_info_and_bad_rows():
    info = {f.key: f for f in EpochRecord.fields_info()}
    assert all(f.label for f in info.values()) and info["w_zero_frac"].unit == "%"
    assert info["w_zero_frac"].scale == 100.0 and info["heldout_nll"].unit == "nats"
    assert info["wall_time"].unit == "s" and info["wall_time"].header == "wall_s"
    with pytest.raises(KeyError, match="unknown training-log field 'nope'"):
        EpochRecord.info("nope")
    with pytest.raises(ValueError, match="unknown field 'note'"):
        EpochRecord.from_dict({"note": "started from a pretraining"})
    with pytest.raises(ValueError, match="no 'epoch'"):
        EpochRecord.from_dict({"loss": 1.0})
    header, line = format_epoch(None), format_epoch(EpochRecord(epoch=3, loss=0.5, steps=4, planner_calls=12))
    assert header.split() == [EpochRecord.info(k).header for k in TRAIN_COLUMNS]
    assert len(line) == len(header)  # fixed-width columns; a blank where the objective has no such term
    assert line.split() == ["3", "0.5", "4", "12"]


# --- TensorBoard scalars --------------------------------------------------------------------------------


def _scalars(run: Path) -> dict[str, list[tuple[int, float]]]:
    """``tag -> [(step, value)]`` of the TensorBoard event files in ``run``."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(run))
    acc.Reload()
    return {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


def test_tensorboard_scalars_of_capo_train_and_of_a_grid_cell(smoke_store, tmp_path, capsys):
    pytest.importorskip("tensorboard")
    reuse_caches(smoke_store, tmp_path)  # the smoke preset's expert data: both trainings start at once
    from capo.cli import main
    from capo.grid.cells import run_cell, tensorboard_run

    tb = tmp_path / "tb"
    assert main(["train", "--planner", "idm", "--objective", "cf_max", "--preset", "smoke", "--out",
                 str(tmp_path), "--tensorboard", str(tb)]) == 0
    printed = [line.split() for line in capsys.readouterr().out.splitlines() if line.split()[:1] in (["1"], ["2"])]
    written = _scalars(tb / "idm" / "cf_max" / "s0")
    assert {"train/loss", "heldout/heldout_nll", "weights/w_ess", "budget/planner_calls"} <= set(written)
    # one record per pass of the smoke preset's tiny training split: steps 1 and 2, the printed losses
    assert [step for step, _ in written["train/loss"]] == [1, 2]
    assert [v for _, v in written["train/loss"]] == pytest.approx([float(p[1]) for p in printed], rel=1e-3)

    # the grid option: every trained cell writes its records under <out>/tensorboard; no hash changes
    off, on = (cell_configs(load_grid_config("smoke", flag)) for flag in ([], ["tensorboard=true"]))
    assert [c.hash for c in off] == [c.hash for c in on] and all(c.tensorboard for c in on if c.kind == "trained")
    cell = next(c for c in on if c.objective == "nll")
    result = run_cell(cell, str(tmp_path))
    assert result.error is None, result.error
    written = _scalars(tensorboard_run(cell, tmp_path / "tensorboard"))
    records = epoch_records(result.train_log)
    expected = {tag: [(r.step, r.scalars()[tag]) for r in records if tag in r.scalars()]
                for tag in records[-1].scalars()}
    assert set(written) == set(expected) and "weights/w_ess" not in written
    for tag, points in expected.items():
        assert [s for s, _ in written[tag]] == [s for s, _ in points]
        assert [v for _, v in written[tag]] == pytest.approx([v for _, v in points], rel=1e-6, nan_ok=True), tag
