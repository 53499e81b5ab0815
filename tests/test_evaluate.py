"""Closed-loop evaluation: rows, common random numbers, fallbacks, metrics."""

from __future__ import annotations

import math

import pytest
import torch

from capo.batch import SceneBatch
from capo.evaluate import episode_seeds, run_episodes
from capo.metrics import METRICS, episode_fields, summarize
from capo.predictors.constant_velocity import ConstantVelocityPredictor
from capo.predictors.oracle import OraclePredictor
from planners.base import RoadSpec
from planners.idm import IDMPlanner
from planners.stopper import StopperPlanner
from scenarios.jaywalk import jaywalk_config

CFG = jaywalk_config("test", max_time=8.0)  # short episodes keep the tests quick
KEYS = {"episode_seed", "outcome", "steps", "distance", "speed", "jerk", "ade", "fde", "control_error",
        "planner_fallbacks", "prediction_fallbacks", "planner_ms"}


def _results(row: dict) -> dict:
    """A row without its wall-time fields (they vary from run to run)."""
    return {k: v for k, v in row.items() if not k.endswith("_ms")}


def test_rows_have_the_paper_columns():
    rows = run_episodes(CFG, IDMPlanner(), ConstantVelocityPredictor(CFG), episode_seeds(0, 3), k=1)
    assert len(rows) == 3
    assert {name for name, _ in episode_fields()} == KEYS
    for r in rows:
        assert set(r) == KEYS
        assert 0 < r["planner_ms"] < 10_000  # ms per planning step: a wall time, positive
        assert r["outcome"] in {"success", "collision", "timeout"}
        assert 0 <= r["speed"] <= CFG.geometry.speed_limit + 1e-4
        assert math.isfinite(r["ade"]) and r["ade"] >= 0 and r["control_error"] >= 0
    s = summarize(rows)
    for key in ("success_rate", "collisions", "timeouts", "speed", "jerk", "ade", "control_error", "planner_ms"):
        assert key in s
    assert tuple(s) == METRICS.summary_keys()
    assert "speed_se" in s and "success_rate_se" in s and s["episodes"] == 3


def test_common_random_numbers_and_batch_independence():
    seeds = episode_seeds(1, 3)
    together = run_episodes(CFG, StopperPlanner(), ConstantVelocityPredictor(CFG), seeds, k=1)
    alone = run_episodes(CFG, StopperPlanner(), ConstantVelocityPredictor(CFG), seeds[2:], k=1)
    assert _results(together[2]) == _results(alone[0])


def test_oracle_control_error_is_small_against_itself():
    """With futures the planner would see anyway (K = 1 oracle), the control error is finite and ADE small."""
    rows = run_episodes(CFG, IDMPlanner(), OraclePredictor(CFG, seed=0), episode_seeds(0, 2), k=2)
    assert all(math.isfinite(r["control_error"]) for r in rows)
    assert all(r["ade"] < 3.0 for r in rows)


class RaisingPlanner:
    differentiable = False

    def plan(self, inp):
        raise RuntimeError("planner bug")


class NaNPlanner:
    differentiable = False

    def plan(self, inp):
        return torch.full((inp.batch_size,), float("nan"))


class NaNPredictor(ConstantVelocityPredictor):
    def sample(self, batch: SceneBatch, k: int):
        out = super().sample(batch, k)
        out[:, ::2] = float("nan")
        return out


@pytest.mark.parametrize("planner", [RaisingPlanner(), NaNPlanner()])
def test_bad_planner_is_counted_and_replaced_by_braking(planner):
    rows = run_episodes(CFG, planner, ConstantVelocityPredictor(CFG), episode_seeds(0, 2), k=1)
    for r in rows:
        assert r["planner_fallbacks"] == r["steps"]  # every step braked
        assert r["distance"] < 30.0  # full braking from 20 m/s stops within ~25 m


def test_nan_predictions_are_counted_not_fatal():
    rows = run_episodes(CFG, IDMPlanner(), NaNPredictor(CFG), episode_seeds(0, 2), k=1)
    assert sum(r["prediction_fallbacks"] for r in rows) > 0
    assert all(math.isfinite(r["control_error"]) for r in rows)


def test_builtin_control_range_is_the_union_of_the_builtin_planners_ranges():
    from planners.base import BUILTIN_CONTROL_RANGE
    from planners.idm import IDMConfig
    from planners.mpc import MPCConfig
    from planners.stopper import StopperConfig

    idm, stopper, mpc = IDMConfig(), StopperConfig(), MPCConfig()
    ranges = [(-idm.max_brake, idm.max_accel), (-stopper.max_brake, stopper.cruise_accel), (mpc.a_min, mpc.a_max)]
    assert BUILTIN_CONTROL_RANGE == (min(lo for lo, _ in ranges), max(hi for _, hi in ranges))
    assert CFG.accel_min <= BUILTIN_CONTROL_RANGE[0] and CFG.accel_max >= BUILTIN_CONTROL_RANGE[1]


def test_control_bounds_that_cut_the_planners_range_are_reported(caplog):
    """jaywalk with accel_min = -6: the stopper's -8 m/s^2 stops become fallbacks, and a warning says so."""
    seeds = episode_seeds(0, 3)
    with caplog.at_level("WARNING", logger="capo"):
        run_episodes(CFG, StopperPlanner(), ConstantVelocityPredictor(CFG), seeds[:1], k=1)
    assert not caplog.records
    cut = jaywalk_config("test", max_time=8.0, accel_min=-6.0)
    with caplog.at_level("WARNING", logger="capo"):
        rows = run_episodes(cut, StopperPlanner(), ConstantVelocityPredictor(cut), seeds, k=1)
    assert sum(r["planner_fallbacks"] for r in rows) > 0
    (record,) = caplog.records
    message = record.getMessage()
    assert "planner 'stopper'" in message and "[-6, 4]" in message and "-8.00 to -8.00" in message
    assert "accel_min <= -8" in message and "accel_max >= 2" in message


def test_road_must_give_every_roadspec_field():
    from dataclasses import dataclass

    from capo.evaluate import road_spec

    assert road_spec(CFG) == RoadSpec(**CFG.road())

    @dataclass(frozen=True)
    class Partial:
        def road(self) -> dict[str, float]:
            return {"lane_center": 0.0, "width": 3.0}

    with pytest.raises(ValueError, match=r"lacks ego_length, ego_width, agent_radius, speed_limit, dt and has "
                                         r"unknown width"):
        road_spec(Partial())


@pytest.mark.parametrize("kind,planner,k", [("nll", "idm", 1), ("nll", "stopper", 5), ("nll", "mpc", 1),
                                            ("attention", "idm", 1), ("attention", "stopper", 5)])
def test_fast_sampling_leaves_every_row_bit_identical(kind, planner, k):
    """Closed-loop rows of a committed checkpoint through the compiled kernels (``fast_sampling``, the
    default) equal the reference path's float for float: stores computed before them stay valid."""
    from pathlib import Path

    from capo.predictors.checkpoint import load_predictor
    from capo.registry import make_planner

    torch.set_num_threads(1)
    checkpoint = next((Path(__file__).resolve().parents[1] / "results/paper/checkpoints").glob(
        f"idm-{kind}-s0-*.safetensors"))
    cfg = jaywalk_config("test", version=1, max_time=8.0)  # the committed checkpoints' world
    model = load_predictor(checkpoint, scenario=cfg)
    seeds = episode_seeds(4, 4)
    model.fast_sampling = False
    reference = [_results(r) for r in run_episodes(cfg, make_planner(planner), model, seeds, k)]
    model.fast_sampling = True
    fast = [_results(r) for r in run_episodes(cfg, make_planner(planner), model, seeds, k)]
    assert all(math.isfinite(r["ade"]) for r in reference)  # the model's samples were scored
    for want, got in zip(reference, fast, strict=True):
        for key in want:
            same = want[key] == got[key] or (isinstance(want[key], float) and math.isnan(want[key])
                                             and math.isnan(got[key]))
            assert same, f"episode {want['episode_seed']} {key}: {want[key]!r} != {got[key]!r}"
