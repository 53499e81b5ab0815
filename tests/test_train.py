"""Training protocol: an exact step budget, the selection rules, the split by episode, shared pretraining."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
import torch

from capo.data import FrameDataset
from capo.grid import cell_configs, load_grid_config
from capo.grid.cells import pretrain_path, pretrain_task, train_cell
from capo.objectives import build_objective
from capo.predictors.r2p2 import R2P2Predictor
from capo.registry import make_planner
from capo.train import TrainConfig, train

sys.path.insert(0, str(Path(__file__).parent))
from test_counterfactual import make_batch  # noqa: E402
from test_objectives import SCENARIO, P, T  # noqa: E402  (shared tiny scenario)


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
    assert [row["step"] for row in result.log] == [3, 6, 7]  # scorings every 3 steps and at the end
    assert sum(row["steps"] + row["skipped_steps"] for row in result.log) == 7
    assert result.best_epoch == len(result.log)  # "last": the final state, whatever the held-out scores


def test_best_state_rules_keep_a_scored_state():
    data = dataset(24, episodes=6)
    cfg = TrainConfig(steps=6, eval_every=2, batch_size=4, holdout=0.34, select_on="nll", patience=5, seed=2)
    result = train(build_objective("nll", make_planner("idm")), R2P2Predictor(SCENARIO, seed=0, hidden=8), data, cfg)
    best = min(result.log, key=lambda r: r["heldout_nll"])
    assert result.best_epoch == best["epoch"]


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
