"""The options that buy time (issue 10): each is explicit, off by default, and does what it says."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
import torch

import capo.train as train_module
from capo.grid.cells import cell_configs
from capo.grid.config import ConfigError, load_grid_config
from capo.objectives import build_objective
from capo.objectives.gradient import control_gradient
from capo.predictors.r2p2 import R2P2Predictor
from capo.registry import make_planner
from capo.train import TrainConfig, train
from planners.base import PlannerInput
from planners.mpc import MPCPlanner

sys.path.insert(0, str(Path(__file__).parent))  # pytest's importlib mode does not put tests/ on the path
from test_objectives import SCENARIO, T, approaching_batch, tiny_dataset  # noqa: E402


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

    def spy(objective, model, data, batch_size, seed):
        seen.append(len(data))
        return real(objective, model, data, batch_size, seed)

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
