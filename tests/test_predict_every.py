"""``run_episodes(predict_every=p)``: the prediction refreshed on one step in ``p`` and whenever an agent
came into view, replayed shifted in between; the grid's ``eval.predict_every`` and ``capo eval --predict-every``."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import torch
from torch import Tensor

from capo.batch import SceneBatch
from capo.evaluate import episode_seeds, held_futures, run_episodes
from capo.grid.cells import cell_configs
from capo.grid.config import ConfigError, load_grid_config
from capo.predictors.constant_velocity import ConstantVelocityPredictor
from planners.idm import IDMPlanner
from scenarios.jaywalk import jaywalk_config

CFG = jaywalk_config("test", version=1, max_time=8.0)  # the committed checkpoints' world; short episodes


def _results(row: dict) -> dict:
    """A row without its wall-time fields."""
    return {k: v for k, v in row.items() if not k.endswith("_ms")}


def _same(a: list[dict], b: list[dict]) -> bool:
    """Rows equal float for float (NaN equals NaN)."""
    def same(x: object, y: object) -> bool:
        return x == y or (isinstance(x, float) and isinstance(y, float) and math.isnan(x) and math.isnan(y))

    return len(a) == len(b) and all(ra.keys() == rb.keys() and all(same(ra[k], rb[k]) for k in ra)
                                    for ra, rb in zip(map(_results, a), map(_results, b)))


class CountingPredictor(ConstantVelocityPredictor):
    """Constant velocity that logs, per call, the episode seeds and step it predicted and what it returned."""

    def __init__(self, cfg) -> None:  # noqa: ANN001 - a ScenarioConfig
        super().__init__(cfg)
        self.calls: list[tuple[list[int], int, Tensor]] = []

    def sample(self, batch: SceneBatch, k: int) -> torch.Tensor:
        out = super().sample(batch, k)
        self.calls.append((batch.noise_seed.tolist(), batch.noise_step, out.clone()))
        return out



class MaskLog:
    """A Recorder: the agents in view of every running episode at every step."""

    def __init__(self) -> None:
        self.masks: dict[tuple[int, int], Tensor] = {}  # (episode index, step) -> [N] bool

    def record(self, sim, idx: Tensor, batch: SceneBatch) -> None:  # noqa: ANN001 - a Simulation
        for row, e in enumerate(idx.tolist()):
            self.masks[e, sim.t] = batch.mask[row].clone()

    def finish(self, sim) -> None:  # noqa: ANN001
        pass


class FuturesLog(IDMPlanner):
    """IDM that keeps the futures of each driving call (K > 1; the control error's calls have K = 1)."""

    def __init__(self) -> None:
        super().__init__()
        self.driving: list[Tensor] = []

    def plan_report(self, inp):  # noqa: ANN001 - a PlannerInput
        if inp.futures.shape[2] > 1:
            self.driving.append(inp.futures.clone())
        return super().plan_report(inp)


def test_held_futures_shift_and_extend_at_the_mean_velocity():
    f = torch.tensor([[0.0, 0.0], [1.0, 0.5], [3.0, 1.0], [6.0, 1.5]])  # [T = 4, 2]: mean velocity (2, 0.5) m/step
    assert held_futures(f, 0) is f
    assert torch.equal(held_futures(f, 1), torch.tensor([[1.0, 0.5], [3.0, 1.0], [6.0, 1.5], [8.0, 2.0]]))
    assert torch.equal(held_futures(f, 2), torch.tensor([[3.0, 1.0], [6.0, 1.5], [8.0, 2.0], [10.0, 2.5]]))
    # older than the horizon: all of it extrapolated from the last predicted position
    assert torch.equal(held_futures(f, 6), torch.tensor([[12.0, 3.0], [14.0, 3.5], [16.0, 4.0], [18.0, 4.5]]))
    assert torch.equal(held_futures(f[None, None, :1], 2), f[None, None, :1])  # T = 1: standing still


def test_default_is_predict_every_one():
    """The default path is the one of every store: equal, float for float, to ``predict_every=1`` given."""
    from capo.predictors.checkpoint import load_predictor

    torch.set_num_threads(1)
    checkpoint = next((Path(__file__).resolve().parents[1] / "results/paper/checkpoints").glob(
        "idm-nll-s0-*.safetensors"))
    model = load_predictor(checkpoint, scenario=CFG)
    seeds = episode_seeds(2, 3)
    default = run_episodes(CFG, IDMPlanner(), model, seeds, 1)
    explicit = run_episodes(CFG, IDMPlanner(), model, seeds, 1, predict_every=1)
    assert all(math.isfinite(r["ade"]) for r in default)
    assert _same(default, explicit)
    assert not _same(default, run_episodes(CFG, IDMPlanner(), model, seeds, 1, predict_every=2))


def test_predict_every_two_refreshes_half_the_steps_and_on_every_new_agent():
    seeds = episode_seeds(0, 6)
    predictor, masks, planner = CountingPredictor(CFG), MaskLog(), FuturesLog()
    rows = run_episodes(CFG, planner, predictor, seeds, 2, recorder=masks, predict_every=2)
    episode = {s: e for e, s in enumerate(seeds)}
    refreshed = {(episode[s], t) for keys, t, _ in predictor.calls for s in keys}
    steps = len(masks.masks)
    assert steps == sum(r["steps"] for r in rows)
    # the rule, replayed from the masks: first step, 2 steps since the last refresh, or an agent came into view
    expected, forced = set(), 0
    for e in range(len(seeds)):
        last, seen = None, None
        for t in range(int(rows[e]["steps"])):
            mask = masks.masks[e, t]
            new = seen is not None and bool((mask & ~seen).any())
            if last is None or t - last >= 2 or new:
                expected.add((e, t))
                forced += last is not None and t - last < 2
                last = t
            seen = mask
    assert refreshed == expected
    assert forced > 0  # agents came into view between regular refreshes, and each forced one
    assert 0.5 * steps <= len(refreshed) <= 0.5 * steps + forced + len(seeds)
    assert len(refreshed) < 0.75 * steps

    # what the planner got: the refresh's futures, shifted by one step on the others
    predicted = {(episode[s], t): out[row] for keys, t, out in predictor.calls for row, s in enumerate(keys)}
    assert len(planner.driving) == max(int(r["steps"]) for r in rows)
    for t, futures in enumerate(planner.driving):
        running = [e for e in range(len(seeds)) if (e, t) in masks.masks]
        for row, e in enumerate(running):
            want = predicted[e, t] if (e, t) in predicted else held_futures(predicted[e, t - 1], 1)
            assert torch.equal(futures[row], want), (e, t)


def test_a_newly_observed_agent_forces_a_refresh():
    """An episode refreshed at step t whose agent comes into view at t + 1 is refreshed again at t + 1."""
    seeds = episode_seeds(0, 6)
    predictor, masks = CountingPredictor(CFG), MaskLog()
    run_episodes(CFG, IDMPlanner(), predictor, seeds, 1, recorder=masks, predict_every=4)
    episode = {s: e for e, s in enumerate(seeds)}
    refreshed = {(episode[s], t) for keys, t, _ in predictor.calls for s in keys}
    arrivals = [(e, t) for (e, t), mask in masks.masks.items()
                if (e, t - 1) in masks.masks and bool((mask & ~masks.masks[e, t - 1]).any())]
    assert arrivals and all(key in refreshed for key in arrivals)
    quiet = [(e, t) for (e, t) in masks.masks if (e, t - 1) in masks.masks and (e, t) not in arrivals]
    assert any(key not in refreshed for key in quiet)  # without an arrival, a refresh waits its 4 steps


def test_predict_every_must_be_positive():
    with pytest.raises(ValueError, match="predict_every must be >= 1"):
        run_episodes(CFG, IDMPlanner(), ConstantVelocityPredictor(CFG), episode_seeds(0, 1), 1, predict_every=0)


def test_grid_field_enters_the_hash_only_when_not_one():
    no_frontier = ["frontier.cruise_speeds=[]"]
    base = {c.label: c for c in cell_configs(load_grid_config("smoke", no_frontier))}
    one = {c.label: c for c in cell_configs(load_grid_config("smoke", [*no_frontier, "eval.predict_every=1"]))}
    two = {c.label: c for c in cell_configs(load_grid_config("smoke", [*no_frontier, "eval.predict_every=2"]))}
    for label, cell in base.items():
        assert "predict_every" not in cell.to_dict()["eval"] and one[label].hash == cell.hash
        assert two[label].to_dict()["eval"]["predict_every"] == 2 and two[label].hash != cell.hash
    with pytest.raises(ConfigError, match="predict_every"):
        load_grid_config("smoke", [*no_frontier, "eval.predict_every=0"])
    load_grid_config("smoke", ["eval.predict_every=2"]).validate()  # with a frontier stage: its points follow


def test_frontier_points_use_the_cells_refresh_period():
    """A frontier point of a cell with predict_every = 2 runs at that period (so the curve's limit point,
    the cell's own rows, and its other points share it), as capo frontier --predict-every does."""
    from capo.frontier import measure_frontier
    from capo.grid.frontier_stage import FrontierTask, frontier_task
    from capo.scenarios import scenario_config

    cfg = load_grid_config("smoke", ["eval.predict_every=2", "eval.episodes=3", "planners=[\"idm\"]"])
    cell = next(c for c in cell_configs(cfg) if c.objective == "constant_velocity")
    test_cfg = scenario_config(cell.scenario, "test")
    seeds = episode_seeds(cell.eval.seed, 3)
    result = frontier_task(FrontierTask(cell, 12.0, 1, 3, False), None)
    assert result.error is None, result.error
    want = run_episodes(test_cfg, IDMPlanner(), ConstantVelocityPredictor(test_cfg), seeds, 1, cruise_speed=12.0,
                        predict_every=2)
    every = run_episodes(test_cfg, IDMPlanner(), ConstantVelocityPredictor(test_cfg), seeds, 1, cruise_speed=12.0)
    strip = lambda rows: [{k: v for k, v in r.items() if k != "planner_ms"} for r in rows]  # noqa: E731
    assert strip(result.rows) == strip(want) and strip(want) != strip(every)
    (point,) = measure_frontier(test_cfg, "idm", ConstantVelocityPredictor(test_cfg), 1, [12.0], 3, cell.eval.seed,
                                predict_every=2)
    assert point.speed == pytest.approx(sum(r["speed"] for r in want) / 3)


def test_capo_eval_predict_every(capsys):
    from capo.cli import main

    args = ["eval", "--planner", "idm", "--predictor", "constant_velocity", "--episodes", "2", "--json"]
    results = lambda: {k: v for k, v in json.loads(capsys.readouterr().out).items() if "planner_ms" not in k}  # noqa: E731
    assert main(args) == 0
    every = results()
    assert main([*args, "--predict-every", "1"]) == 0
    assert results() == every
    assert main([*args, "--predict-every", "3"]) == 0
    assert results()["episodes"] == 2
    assert main([*args, "--predict-every", "0"]) == 2
    assert "--predict-every must be >= 1" in capsys.readouterr().err
