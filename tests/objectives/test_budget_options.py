"""The options that buy time: each is explicit, off by default, and does what it says."""

from __future__ import annotations

import math

import pytest
import torch
from scenes import SCENARIO, T, approaching_batch, tiny_dataset

import capo.train as train_module
from capo.grid.cells import cell_configs
from capo.grid.config import ConfigError, load_grid_config
from capo.objectives import RawWeights, WeightCache, build_objective
from capo.objectives.gradient import control_gradient
from capo.predictors.r2p2 import R2P2Predictor
from capo.registry import make_planner
from capo.train import TrainConfig, train
from planners.base import PlannerInput
from planners.mpc import MPCPlanner


class _Linear:
    """u = sum of c * (every future coordinate of every agent): the gradient is c everywhere."""

    differentiable = False

    def __init__(self, c: torch.Tensor) -> None:
        self.c = c  # [T, 2]

    def plan(self, inp: PlannerInput) -> torch.Tensor:
        return (inp.futures[:, :, 0] * self.c.to(inp.futures.dtype)).sum(dim=(1, 2, 3))


def test_smooth_directions_all_equals_default_and_fewer_are_unbiased() -> None:
    inp = approaching_batch((25.0, 30.0, 40.0)).true_planner_input()
    c = torch.linspace(-1.0, 1.0, 2 * T, dtype=torch.float64).view(T, 2)
    planner = _Linear(c)
    full, _, rows_full = control_gradient(planner, inp, "smoothed", smooth_seed=3)
    same, _, _ = control_gradient(planner, inp, "smoothed", smooth_seed=3, smooth_directions=2 * T)
    torch.testing.assert_close(same, full)
    expected = c.expand_as(full[:, 0])
    torch.testing.assert_close(full[:, 0], expected, atol=1e-9, rtol=1e-9)  # an orthogonal basis: exact
    m = 4
    draws = [control_gradient(planner, inp, "smoothed", smooth_seed=s, smooth_directions=m)[0] for s in range(400)]
    one, _, rows_few = control_gradient(planner, inp, "smoothed", smooth_seed=0, smooth_directions=m)
    assert not torch.allclose(one[:, 0], expected, atol=1e-3)  # one draw of 4 of 16 directions is noisy...
    mean = torch.stack(draws).mean(dim=0)[:, 0]
    assert float((mean - expected).abs().max()) < 0.25 * float(c.abs().max())  # ...their average is not
    assert rows_few < rows_full


def test_smooth_directions_option_is_checked_and_reaches_the_estimator() -> None:
    with pytest.raises(ValueError, match="smooth_directions"):
        build_objective("grad_true", make_planner("stopper"), smooth_directions=-1)
    batch = approaching_batch((6.0, 8.0, 10.0))
    model = R2P2Predictor(SCENARIO, seed=0, hidden=8)
    rows = {}
    for m in (0, 4):
        objective = build_objective("grad_true", make_planner("stopper"), smooth_directions=m)
        assert objective.estimator == "smoothed"
        objective.loss(model, batch)
        rows[m] = objective.stats["planner_rows"]
    assert 0 < rows[4] < rows[0]


def test_heldout_frames_caps_the_scored_frames(monkeypatch: pytest.MonkeyPatch) -> None:
    seen: list[int] = []
    real = train_module.evaluate

    def spy(objective, model, data, batch_size, seed, *cache):
        seen.append(len(data))
        return real(objective, model, data, batch_size, seed, *cache)

    monkeypatch.setattr(train_module, "evaluate", spy)
    data = tiny_dataset(frames=24)
    for cap in (0, 3):
        cfg = TrainConfig(steps=2, eval_every=1, batch_size=4, holdout=0.5, seed=1, heldout_frames=cap,
                          select_on="last")
        train(build_objective("nll", make_planner("idm")), R2P2Predictor(SCENARIO, seed=1, hidden=8), data, cfg)
    uncapped, capped = seen[:2], seen[2:]
    assert uncapped == [12, 12] and capped == [3, 3]
    with pytest.raises(ValueError, match="heldout_frames"):
        TrainConfig(heldout_frames=-1)


def test_objective_options_reach_their_cells_only() -> None:
    narrowed = ['objectives=["nll", "grad_true"]']
    base = load_grid_config("smoke", narrowed)
    cfg = load_grid_config("smoke", [*narrowed, "objective_options.grad_true.smooth_directions=8"])
    assert load_grid_config("smoke", ["objective_options.grad_true.smooth_directions=8"])  # not run: ignored
    before = {c.label: c for c in cell_configs(base)}
    after = {c.label: c for c in cell_configs(cfg)}
    for label, cell in after.items():
        if cell.objective == "grad_true":
            assert cell.objective_options == {"smooth_directions": 8}
            assert cell.to_dict()["objective_options"] == {"smooth_directions": 8}
            assert cell.hash != before[label].hash
        else:  # no options: the cell (and its hash) is what it was before the field existed
            assert "objective_options" not in cell.to_dict() and cell.hash == before[label].hash


@pytest.mark.parametrize(("override", "message"), [
    ("objective_options.grad_true.smooth_steps=8", "unknown field 'objective_options.grad_true.smooth_steps'"),
    ("objective_options.grad_true.smooth_directions=-2", "objective_options.grad_true"),
    ("objective_options.nonsense.k=2", "unknown objective 'nonsense'"),
])
def test_objective_options_errors_name_the_field(override: str, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        load_grid_config("smoke", [override])


def test_mpc_memo_answers_repeated_rows_and_can_be_off() -> None:
    inp = approaching_batch((12.0, 16.0, 20.0)).true_planner_input()
    memo = MPCPlanner()
    first = memo.plan(inp)
    again = memo.plan(inp)
    assert torch.equal(first, again)
    stats = memo.stats()
    assert stats.memo_hits == inp.batch_size and stats.solves == inp.batch_size
    off = MPCPlanner(memo_rows=0)
    torch.testing.assert_close(off.plan(inp), first, atol=1e-6, rtol=0)
    off.plan(inp)
    assert off.stats().memo_hits == 0 and off.stats().solves == 2 * inp.batch_size
    tiny = MPCPlanner(memo_rows=1)  # full after one row: cleared, never larger than its limit
    tiny.plan(inp)
    assert len(tiny._memo) <= 1


# --- weight_refresh: planner-derived weights reused from a per-frame cache -------------------------


def _train_log(objective: str, refresh: int, planner: str = "idm", steps: int = 20) -> tuple[list, R2P2Predictor]:
    data = tiny_dataset(frames=24)  # 18 training frames: 5 batches of 4 per pass
    cfg = TrainConfig(steps=steps, eval_every=5, batch_size=4, holdout=0.25, seed=1, k=3, select_on="last",
                      weight_refresh=refresh)
    result = train(build_objective(objective, make_planner(planner)), R2P2Predictor(SCENARIO, seed=0, hidden=8),
                   data, cfg)
    return result.log, result.model


def test_model_independent_weights_reused_train_the_same_model_with_fewer_planner_calls() -> None:
    # grad_true with IDM (autograd) is a deterministic function of the true futures: reusing it is exact
    exact_log, exact = _train_log("grad_true", 1)
    cached_log, cached = _train_log("grad_true", 0)
    for a, b in zip(exact.state_dict().values(), cached.state_dict().values()):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    assert [r.loss for r in exact_log] == pytest.approx([r.loss for r in cached_log], rel=1e-12)
    calls = lambda log: sum(r.planner_calls + r.heldout_planner_calls for r in log)  # noqa: E731
    assert 0 < calls(cached_log) < calls(exact_log) / 2
    assert exact_log[0].weights_reused is None and cached_log[0].weights_reused == 0.0
    assert [r.weights_reused for r in cached_log[1:]] == [1.0, 1.0, 1.0]


@pytest.mark.parametrize(("refresh", "computing_passes"), [(0, [0]), (2, [0, 2]), (3, [0, 3])])
def test_weights_are_computed_only_in_refresh_passes(refresh: int, computing_passes: list[int]) -> None:
    log, _ = _train_log("cf_max", refresh)  # one log row per pass (eval_every = 5 = batches per pass)
    assert len(log) == 4
    for p, row in enumerate(log):
        computed = p in computing_passes
        assert (row.planner_calls > 0) == computed, (p, row.planner_calls)
        assert (row.heldout_planner_calls > 0) == computed, (p, row.heldout_planner_calls)
        assert row.weights_reused == (0.0 if computed else 1.0)
        assert (row.unique_frac is not None) == computed  # a term of the planner calls only


def test_refresh_one_is_the_exact_path_and_unweighted_objectives_ignore_the_option() -> None:
    exact_log, exact = _train_log("cf_max", 1)
    default_log, default = _train_log("cf_max", 1)
    assert [r.loss for r in exact_log] == [r.loss for r in default_log]
    nll_log, nll = _train_log("nll", 1)
    nll0_log, nll0 = _train_log("nll", 0)
    assert [r.loss for r in nll_log] == [r.loss for r in nll0_log] and nll0_log[0].weights_reused is None
    with pytest.raises(ValueError, match="weight_refresh"):
        TrainConfig(weight_refresh=-1)
    with pytest.raises(TypeError, match="no planner-derived weights"):
        build_objective("nll", make_planner("idm")).loss(nll, tiny_dataset().batch(slice(0, 4)),
                                                         weights=RawWeights(torch.zeros(4, 3)))


def test_weight_cache_maps_trimmed_slots_back_to_frames() -> None:
    cache = WeightCache(frames=5, slots=4, refresh=2)
    frames, slots = torch.tensor([3, 1]), torch.tensor([0, 2])
    assert cache.get(frames, slots, 0) is None  # never computed
    cache.put(frames, slots, RawWeights(torch.tensor([[1.0, 2.0], [3.0, float("nan")]]), nan=True), 0)
    got = cache.get(torch.tensor([1, 3]), torch.tensor([2]), 1)  # another batch order and slot set
    assert got is not None and got.nan
    torch.testing.assert_close(got.w, torch.tensor([[float("nan")], [2.0]], dtype=torch.float64), equal_nan=True)
    assert cache.get(frames, slots, 2) is None  # pass 2 starts a refresh: due again
    assert cache.get(torch.tensor([0]), slots, 1) is None  # a frame never computed is always due
    assert (cache.hits, cache.misses) == (1, 3)


def test_loss_result_carries_the_weights_and_the_cache_reuses_them() -> None:
    data = tiny_dataset(frames=8)
    idx = torch.arange(4)
    batch = data.batch(idx)
    model = R2P2Predictor(SCENARIO, seed=0, hidden=8)
    objective = build_objective("cf_max", make_planner("idm"), k=3)
    torch.manual_seed(0)
    first = objective.loss(model, batch)
    assert first.weights is not None and first.weights.w.shape == batch.mask.shape
    assert first.terms["planner_calls"] > 0 and first.terms["loss"] == float(first.loss.detach())
    again = objective.loss(model, batch, weights=first.weights)  # the given weights: no planner call
    assert again.terms["planner_calls"] == 0 and again.weights is first.weights
    torch.testing.assert_close(again.loss, first.loss, rtol=0, atol=0)
    assert build_objective("nll", make_planner("idm")).loss(model, batch).weights is None
    # the cache belongs to the planner-weighted objectives
    assert build_objective("nll", make_planner("idm")).weight_cache(8, 3, refresh=0) is None
    assert objective.weight_cache(8, 3, refresh=1) is None  # every batch recomputed: nothing to keep
    cache = objective.weight_cache(len(data), data.mask.shape[1], refresh=0)
    assert isinstance(cache, WeightCache)
    slots = torch.arange(data.mask.shape[1])
    torch.manual_seed(0)
    computed = cache.loss(objective, model, batch, idx, slots, current_pass=0)
    reused = cache.loss(objective, model, batch, idx, slots, current_pass=1)
    assert (computed.terms["weights_reused"], reused.terms["weights_reused"]) == (0.0, 1.0)
    assert computed.terms["planner_calls"] > 0 and reused.terms["planner_calls"] == 0
    assert (cache.hits, cache.misses) == (1, 1)
    torch.testing.assert_close(reused.loss, computed.loss, rtol=0, atol=0)


# --- eval.control_error_every: the control error on a subsample of steps ---------------------------


def test_control_error_every_leaves_the_driving_and_subsamples_the_control_error() -> None:
    from capo.evaluate import episode_seeds, run_episodes
    from capo.predictors.constant_velocity import ConstantVelocityPredictor
    from scenarios.jaywalk import jaywalk_config

    cfg = jaywalk_config("test")
    seeds = episode_seeds(0, 6)
    every = {m: run_episodes(cfg, make_planner("idm"), ConstantVelocityPredictor(), seeds, 1, control_error_every=m)
             for m in (1, 3)}
    default = run_episodes(cfg, make_planner("idm"), ConstantVelocityPredictor(), seeds, 1)
    drop = lambda row: {k: v for k, v in row.items() if k not in ("control_error", "planner_ms")}  # noqa: E731
    assert [drop(r) for r in default] == [drop(r) for r in every[1]] == [drop(r) for r in every[3]]
    assert [r["control_error"] for r in default] == [r["control_error"] for r in every[1]]
    assert [r["control_error"] for r in every[3]] != [r["control_error"] for r in every[1]]
    assert all(math.isfinite(r["control_error"]) and r["control_error"] >= 0 for r in every[3])
    with pytest.raises(ValueError, match="control_error_every"):
        run_episodes(cfg, make_planner("idm"), ConstantVelocityPredictor(), seeds[:1], 1, control_error_every=0)


def test_new_options_keep_default_cells_hashes_and_enter_them_otherwise() -> None:
    base = {c.label: c for c in cell_configs(load_grid_config("smoke"))}
    changed = {c.label: c for c in cell_configs(load_grid_config("smoke", ["train.weight_refresh=0",
                                                                           "eval.control_error_every=2"]))}
    for label, cell in base.items():
        d = cell.to_dict()
        assert "control_error_every" not in d["eval"] and "weight_refresh" not in d.get("train", {})
        new = changed[label].to_dict()
        assert new["eval"]["control_error_every"] == 2 and changed[label].hash != cell.hash
        if cell.kind == "trained":
            assert new["train"]["weight_refresh"] == 0
    with pytest.raises(ConfigError, match="control_error_every"):
        load_grid_config("smoke", ["eval.control_error_every=0"])
    with pytest.raises(ConfigError, match="weight_refresh"):
        load_grid_config("smoke", ["train.weight_refresh=-1"])
