"""Episode-seed spaces and common prediction noise."""

from __future__ import annotations

import pytest
import torch

from capo.batch import SceneBatch
from capo.evaluate import episode_seeds
from capo.predictors.base import standard_normal
from capo.seeds import MAX_SEED, STRIDE, assert_disjoint, episode_list, space_of
from planners.base import RoadSpec


def test_spaces_are_disjoint_even_at_their_extremes():
    test = episode_list("test", MAX_SEED - 1, 5) + episode_list("test", 0, 5)
    collect = episode_list("collect", 0, 5) + episode_list("collect", MAX_SEED - 1, 5)
    assert_disjoint(test, collect, episode_list("diagnose", 3, 5))
    assert {space_of(s) for s in test} == {"test"} and {space_of(s) for s in collect} == {"collect"}
    assert episode_seeds(2, 4) == episode_list("test", 2, 4) == [2 * STRIDE + i for i in range(4)]
    with pytest.raises(AssertionError, match="also training"):
        assert_disjoint([5, 6], [6, 7])
    with pytest.raises(ValueError, match="seed must be in"):
        episode_list("collect", MAX_SEED, 1)
    with pytest.raises(ValueError, match="unknown seed space"):
        episode_list("validation", 0, 1)


def _batch(seeds: list[int], n: int, step: int) -> SceneBatch:
    b = len(seeds)
    return SceneBatch(ego=torch.zeros(b, 3), ego_past=torch.zeros(b, 2, 2), agents_past=torch.zeros(b, n, 2, 2),
                      mask=torch.ones(b, n, dtype=torch.bool), road=RoadSpec(),
                      noise_seed=torch.tensor(seeds), noise_step=step)


def test_prediction_noise_depends_only_on_episode_step_and_agent():
    together = standard_normal(_batch([11, 12], n=4, step=7), k=3, horizon=5)
    alone = standard_normal(_batch([12], n=4, step=7), k=3, horizon=5)
    assert together.shape == (2, 4, 3, 5, 2)
    torch.testing.assert_close(together[1], alone[0])  # the batch around an episode does not matter
    other_step = standard_normal(_batch([12], n=4, step=8), k=3, horizon=5)
    assert not torch.allclose(other_step, alone)
    z = standard_normal(_batch(list(range(200)), n=8, step=0), k=4, horizon=30)
    assert abs(float(z.mean())) < 0.02 and abs(float(z.std()) - 1.0) < 0.02  # standard normal
    free = standard_normal(SceneBatch(ego=torch.zeros(1, 3), ego_past=torch.zeros(1, 2, 2),
                                      agents_past=torch.zeros(1, 2, 2, 2), mask=torch.ones(1, 2, dtype=torch.bool),
                                      road=RoadSpec()), k=2, horizon=3)
    assert free.shape == (1, 2, 2, 3, 2)  # without a noise seed: torch's RNG


def test_identical_checkpoints_in_two_cells_give_identical_rows(tmp_path):
    """Common random numbers for prediction: the same model evaluated twice, after different amounts of
    global-RNG use, drives every test episode identically."""
    from dataclasses import replace

    from capo.evaluate import run_episodes
    from capo.predictors.checkpoint import load_predictor, save_predictor
    from capo.predictors.r2p2 import R2P2Predictor
    from capo.registry import make_planner
    from capo.scenarios import scenario_config

    cfg = replace(scenario_config("jaywalk", "test"), max_time=6.0)  # [s] short episodes keep the test quick
    model = R2P2Predictor(scenario_config("jaywalk", "train"), seed=4, hidden=16)
    path = save_predictor(model, tmp_path / "m.safetensors")
    rows = []
    for burn in (0, 37):
        torch.manual_seed(burn)
        torch.randn(burn * 100)  # a different global RNG state, as after a different training run
        model = load_predictor(path)
        rows.append(run_episodes(cfg, make_planner("idm"), model, episode_seeds(0, 3), 1))
    strip = [[{k: v for k, v in r.items() if not k.endswith("_ms")} for r in run] for run in rows]
    assert strip[0] == strip[1]
