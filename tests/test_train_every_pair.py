"""Every objective trains against every built-in planner at a tiny budget, then drives in closed loop."""

from __future__ import annotations

import math

import pytest
import torch

from capo.data import CollectConfig, collect
from capo.evaluate import episode_seeds, run_episodes
from capo.objectives import build_objective
from capo.predictors.checkpoint import load_predictor, save_predictor
from capo.registry import OBJECTIVES, PREDICTORS, make_planner
from capo.train import TrainConfig, train
from scenarios.jaywalk import jaywalk_config

TRAIN_CFG = jaywalk_config("train")
TEST_CFG = jaywalk_config("test", max_time=4.0)


@pytest.fixture(scope="module")
def datasets():
    cache = {}

    def get(planner_name: str):
        if planner_name not in cache:
            cache[planner_name] = collect(TRAIN_CFG, make_planner(planner_name),
                                          CollectConfig(episodes=3, oracle_k=2, frame_stride=10, batch_episodes=3))
        return cache[planner_name]
    return get


@pytest.mark.parametrize("planner_name", ["idm", "stopper", "mpc"])
@pytest.mark.parametrize("objective_name", OBJECTIVES.names())
def test_train_then_closed_loop(objective_name, planner_name, datasets, tmp_path):
    planner = make_planner(planner_name)
    objective = build_objective(objective_name, planner)
    model = PREDICTORS.create(objective.predictor, scenario=TRAIN_CFG, seed=0, hidden=8)
    result = train(objective, model, datasets(planner_name),
                   TrainConfig(epochs=1, batch_size=16, k=2, max_frames=36, patience=1, seed=0))
    assert result.log and math.isfinite(result.log[-1].loss)
    path = tmp_path / "model.safetensors"
    save_predictor(result.model, path)
    rows = run_episodes(TEST_CFG, planner, load_predictor(path), episode_seeds(0, 1), k=1)
    assert rows[0]["outcome"] in {"success", "collision", "timeout"}
    assert math.isfinite(rows[0]["control_error"])
    assert torch.isfinite(torch.tensor([rows[0]["speed"], rows[0]["ade"]])).all()
