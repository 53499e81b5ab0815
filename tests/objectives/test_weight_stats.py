"""Weight statistics of the weighted objectives: zeros, ESS, max / mean, event lift; the stopper's weights."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest
import torch
from scenes import ROAD, SCENARIO, P, T, make_batch

from capo.batch import SceneBatch
from capo.objectives import build_objective
from capo.objectives.base import (
    enters_path,
    epoch_weight_terms,
    lateral_margin_of,
    pooled_event_lift,
    weight_stats,
)
from capo.objectives.gradient import control_gradient
from capo.predictors.r2p2 import R2P2Predictor
from capo.registry import make_planner


def test_weight_stats_by_hand() -> None:
    valid = torch.tensor([[True, True, True, False], [True, False, False, False]])
    w = torch.tensor([[1.0, 0.0, 3.0, 9.0], [0.0, 0.0, 0.0, 0.0]])  # the masked 9 never counts
    event = torch.tensor([[True, False, False, False], [False, False, False, False]])
    s = weight_stats(torch.where(valid, w, torch.zeros_like(w)), valid, event)
    assert s["w_zero_frac"] == pytest.approx(0.5) and s["w_all_zero"] == 0.0
    assert s["w_ess"] == pytest.approx(16.0 / (4 * 10.0))  # (sum w)^2 / (n sum w^2)
    assert s["w_max_over_mean"] == pytest.approx(3.0 / 1.0)
    assert (s["w_event_sum"], s["w_event_n"], s["w_other_sum"], s["w_other_n"]) == (1.0, 1.0, 3.0, 3.0)
    assert s["event_lift"] == pytest.approx(1.0 / 1.0)
    uniform = weight_stats(torch.ones(2, 3), torch.ones(2, 3, dtype=torch.bool))
    assert uniform["w_ess"] == pytest.approx(1.0) and uniform["w_max_over_mean"] == pytest.approx(1.0)
    assert "event_lift" not in uniform
    zero = weight_stats(torch.zeros(2, 3), torch.ones(2, 3, dtype=torch.bool), torch.zeros(2, 3, dtype=torch.bool))
    assert zero["w_all_zero"] == 1.0 and zero["w_ess"] == 0.0 and zero["w_zero_frac"] == 1.0
    assert math.isnan(zero["w_max_over_mean"]) and math.isnan(zero["event_lift"])  # no event agent either


def test_pooled_event_lift_is_the_ratio_of_epoch_means() -> None:
    """Averaging the batch sums over batches (the training log's plain mean) and taking the ratio pools them."""
    batches = [{"w_event_sum": 6.0, "w_event_n": 2.0, "w_other_sum": 1.0, "w_other_n": 4.0},
               {"w_event_sum": 0.0, "w_event_n": 0.0, "w_other_sum": 3.0, "w_other_n": 4.0}]  # no event agent
    mean = {k: sum(b[k] for b in batches) / len(batches) for k in batches[0]}
    assert pooled_event_lift(mean) == pytest.approx((6.0 / 2.0) / (4.0 / 8.0))
    assert math.isnan(pooled_event_lift(batches[1])) and math.isnan(pooled_event_lift({}))
    only_events = {"w_event_sum": 2.0, "w_event_n": 1.0, "w_other_sum": 0.0, "w_other_n": 5.0}
    assert pooled_event_lift(only_events) == math.inf  # every weight on the agents entering the path
    assert math.isnan(pooled_event_lift({**only_events, "w_event_sum": 0.0}))
    assert epoch_weight_terms({**mean, "w_all_zero": 0.5}) == {"event_lift": pooled_event_lift(mean), "degenerate": 0.0}
    assert epoch_weight_terms({"w_all_zero": 1.0})["degenerate"] == 1.0 and epoch_weight_terms({"nll": 1.0}) == {}


def test_enters_path_uses_the_true_future_and_the_planner_margin() -> None:
    batch = make_batch(b=4, n=4, t=T, p=P)
    ev = enters_path(batch, 0.3)
    assert ev[:, 0].all()  # agent 0 crosses the lane ahead
    assert not (ev & ~batch.mask).any()
    lo, _ = ROAD.band(0.3)
    assert ROAD.band(1.0)[0] < 0.0 < lo  # agent 1 stands at y = 0, outside the 0.3 m band, inside a 1 m one
    assert not ev[:, 1].any() and enters_path(batch, 1.0)[:, 1][batch.mask[:, 1]].all()
    behind = replace(batch, agents_future=batch.agents_future - torch.tensor([200.0, 0.0]))
    assert not enters_path(behind, 0.3).any()  # behind the front bumper: not the ego's path
    assert lateral_margin_of(make_planner("stopper")) == 0.3 and lateral_margin_of(object()) == 0.3


def edge_scene() -> SceneBatch:
    """One agent standing still 0.2 m outside the stopper's conflict band, 20 m ahead of a 10 m/s ego."""
    batch = make_batch(b=1, n=2, t=T, p=P)
    lo, _ = ROAD.band(make_planner("stopper").config.lateral_margin)
    at = torch.tensor([float(batch.ego[0, 0]) + 20.0, lo - 0.2])
    far = torch.tensor([float(batch.ego[0, 0]) + 30.0, -8.0])
    where = torch.stack([at, far])[None, :, None]  # [1, 2, 1, 2]
    ego = batch.ego.clone()
    ego[0, 1] = 10.0
    return replace(batch, ego=ego, agents_past=where.expand(1, 2, P, 2).clone(),
                   agents_future=where.expand(1, 2, T, 2).clone(), mask=torch.ones(1, 2, dtype=torch.bool))


@pytest.mark.parametrize("name", ["grad_true", "grad_pred"])
def test_stopper_weights_at_the_band_edge_are_not_zero(name: str) -> None:
    stopper = make_planner("stopper")
    batch = edge_scene()
    fd, _, _ = control_gradient(stopper, batch.true_planner_input(), "finite_difference")
    assert float(fd.abs().sum()) == 0.0  # 5 cm never flips the decision: the old degeneracy
    objective = build_objective(name, stopper, **({"k": 2} if name == "grad_pred" else {}))
    assert objective.estimator == "smoothed"
    torch.manual_seed(0)
    result = objective.loss(R2P2Predictor(SCENARIO, seed=0, hidden=8), batch)
    loss, terms = result.loss, result.terms
    assert terms["w_all_zero"] == 0.0 and terms["w_max"] > 0.0
    assert torch.isfinite(loss) and loss.requires_grad
    if name == "grad_true":  # the edge agent carries the weight, the far one none
        w, _, _ = control_gradient(stopper, batch.true_planner_input(), "smoothed")
        assert float(w[0, 0].abs().sum()) > 0.0 and float(w[0, 1].abs().sum()) == 0.0


def test_smoothed_estimator_is_reproducible_and_its_options_checked() -> None:
    inp = edge_scene().true_planner_input()
    stopper = make_planner("stopper")
    a, _, _ = control_gradient(stopper, inp, "smoothed", smooth_seed=3)
    b, _, _ = control_gradient(stopper, inp, "smoothed", smooth_seed=3)
    torch.testing.assert_close(a, b, rtol=0, atol=0)
    with pytest.raises(ValueError, match="smooth_sigma"):
        build_objective("grad_true", stopper, smooth_sigma=0.0)


def test_training_log_carries_the_weight_statistics_and_the_degenerate_flag() -> None:
    """With the stopper, finite differences train nothing (degenerate); the smoothed estimator does not."""
    from capo.data import FrameDataset
    from capo.train import TrainConfig, train

    scenes = [edge_scene() for _ in range(8)]
    cat = lambda name: torch.cat([getattr(s, name) for s in scenes])  # noqa: E731
    data = FrameDataset(ego=cat("ego"), ego_past=cat("ego_past"), ego_future=cat("ego_future"),
                        agents_past=cat("agents_past"), agents_future=cat("agents_future"), mask=cat("mask"),
                        episode=torch.arange(8), road=ROAD)
    cfg = TrainConfig(steps=2, batch_size=3, holdout=0.25, select_on="last", seed=0)
    rows = {}
    for method in ("finite_difference", "auto"):
        objective = build_objective("grad_true", make_planner("stopper"), method=method)
        row = train(objective, R2P2Predictor(SCENARIO, seed=0, hidden=8), data, cfg).log[-1].as_dict()
        logged = {"w_ess", "w_all_zero", "w_zero_frac", "w_event_sum", "w_event_n", "w_other_sum", "w_other_n"}
        assert logged <= set(row)
        rows[method] = {**row, **epoch_weight_terms(row)}
    assert rows["finite_difference"]["degenerate"] == 1.0 and rows["finite_difference"]["w_ess"] == 0.0
    assert rows["auto"]["degenerate"] == 0.0 and rows["auto"]["w_ess"] > 0.0
    assert math.isnan(rows["auto"]["event_lift"])  # no agent of these scenes enters the path
