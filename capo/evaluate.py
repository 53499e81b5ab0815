"""Closed-loop evaluation: episodes in lockstep, one predictor and one planner call per step.

Per episode it records the outcome, average speed, average absolute jerk, the
predictor's ADE/FDE against the futures the pedestrians then realise, the control
error ``|pi(y) - pi(yhat)|`` with ``y`` those realised futures, and every fallback
(NaN predictions, a planner that raised, a control that was NaN or out of bounds).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import Any, Callable, Protocol, Sequence

import torch
from torch import Tensor

from capo.batch import SceneBatch
from capo.predictors.base import Predictor, check_futures
from planners.base import Planner, PlannerInput, RoadSpec, as_planner
from scenarios.jaywalk import OUTCOME_NAMES, JaywalkConfig, JaywalkSim, Observation


def road_spec(cfg: JaywalkConfig) -> RoadSpec:
    """The planners' view of the scenario geometry."""
    g = cfg.geometry
    return RoadSpec(lane_center=g.ego_lane_center, ego_length=g.ego_length, ego_width=g.ego_width,
                    agent_radius=g.pedestrian_radius, speed_limit=g.speed_limit, dt=g.dt)


def episode_seeds(seed: int, episodes: int) -> list[int]:
    """Test-episode seeds for an evaluation seed: the same list for every cell (common random numbers)."""
    return [seed * 1_000_003 + i for i in range(episodes)]


def observation_batch(obs: Observation, road: RoadSpec, idx: Tensor) -> SceneBatch:
    """SceneBatch of the episodes ``idx`` of an observation."""
    return SceneBatch(ego=obs.ego[idx], ego_past=obs.ego_past[idx], agents_past=obs.agents_past[idx],
                      mask=obs.mask[idx], road=road, sim_state=obs.pedestrians.select(idx))


@dataclass
class SafePlan:
    """Controls after the safety net, and which scenes needed it."""

    control: Tensor  # [B] m/s^2, as applied
    raw: Tensor  # [B] planner output (NaN where it raised)
    fallback: Tensor  # [B] bool


def safe_plan(planner: Planner, inp: PlannerInput, bounds: tuple[float, float], brake: float) -> SafePlan:
    """Run the planner; an exception, a NaN or a control outside ``bounds`` becomes ``brake``.

    Scenes the planner answered with its own fallback (``Planner.plan_report``, e.g. a
    failed solve) are flagged too; their control is the planner's.
    """
    b = inp.batch_size
    internal = torch.zeros(b, dtype=torch.bool)
    try:
        with torch.no_grad():
            report = as_planner(planner).plan_report(inp)
        raw = report.control.detach().to(torch.float32).reshape(-1)
        internal = report.fallback.reshape(-1)
    except Exception:  # noqa: BLE001 - a planner bug must not end the evaluation; it is counted
        raw = torch.full((b,), float("nan"))
    lo, hi = bounds
    invalid = ~torch.isfinite(raw) | (raw < lo - 1e-6) | (raw > hi + 1e-6)
    control = torch.where(invalid, brake, raw)
    return SafePlan(control=control, raw=raw, fallback=invalid | internal)


@dataclass
class _Pending:
    """A step whose realised futures are not known yet."""

    t: int
    idx: Tensor  # [A] episode indices
    inp: PlannerInput  # with predicted futures
    control: Tensor  # [A] planner control from the predictions


class _Accumulator:
    """Per-episode sums, turned into rows at the end."""

    def __init__(self, n: int) -> None:
        z = lambda: torch.zeros(n, dtype=torch.float64)  # noqa: E731
        self.speed, self.jerk, self.steps = z(), z(), z()
        self.ade, self.fde, self.pred_steps = z(), z(), z()
        self.control_error, self.control_steps = z(), z()
        self.planner_fallbacks, self.prediction_fallbacks = z(), z()


class Recorder(Protocol):
    """Watches a closed-loop run (used to record expert data)."""

    def record(self, sim: JaywalkSim, idx: Tensor, batch: SceneBatch) -> None: ...

    def finish(self, sim: JaywalkSim) -> None: ...


def run_episodes(cfg: JaywalkConfig, planner: Any, predictor: Predictor, seeds: Sequence[int], k: int,
                 on_episode_done: Callable[[int], None] | None = None,
                 recorder: Recorder | None = None) -> list[dict[str, Any]]:
    """Run ``len(seeds)`` episodes in lockstep. Returns one row per episode.

    Row keys: ``episode_seed, outcome, steps, distance, speed, jerk, ade, fde,
    control_error, planner_fallbacks, prediction_fallbacks`` (ADE/FDE NaN when no
    pedestrian was ever observed).
    """
    sim = JaywalkSim(cfg, seeds)
    road = road_spec(cfg)
    n, horizon, dt = len(seeds), cfg.future_steps, cfg.geometry.dt
    acc = _Accumulator(n)
    bounds, brake = (cfg.accel_min, cfg.accel_max), cfg.accel_min
    pending: deque[_Pending] = deque()
    prev_a = torch.zeros(n)

    def flush(ready_before: int) -> None:
        while pending and pending[0].t + horizon <= ready_before:
            item = pending.popleft()
            _score(item, sim.realised_futures(item.t)[item.idx], planner, bounds, brake, acc)

    while sim.active.any():
        idx = sim.active.nonzero().squeeze(1)
        obs = sim.observe()
        batch = observation_batch(obs, road, idx)
        if recorder is not None:
            recorder.record(sim, idx, batch)
        try:
            with torch.no_grad():
                futures = predictor.sample(batch, k).detach().to(torch.float32)
            if futures.shape[:2] != (len(idx), batch.n_agents) or futures.shape[3:] != (horizon, 2):
                raise ValueError(f"predictor returned {tuple(futures.shape)}")
        except Exception:  # noqa: BLE001 - counted as a prediction fallback for every observed agent
            futures = torch.full((len(idx), batch.n_agents, k, horizon, 2), float("nan"))
        futures, n_bad = check_futures(futures, batch)
        acc.prediction_fallbacks[idx] += n_bad.double()
        inp = batch.planner_input(futures)
        plan = safe_plan(planner, inp, bounds, brake)
        acc.planner_fallbacks[idx] += plan.fallback.double()
        pending.append(_Pending(t=sim.t, idx=idx, inp=inp, control=plan.control))
        control = torch.zeros(n)
        control[idx] = plan.control
        v_before = sim.v.clone()
        sim.step(control)
        acc.speed[idx] += 0.5 * (v_before[idx] + sim.v[idx]).double()
        acc.jerk[idx] += ((sim.a[idx] - prev_a[idx]).abs() / dt).double()
        acc.steps[idx] += 1
        prev_a = sim.a.clone()
        flush(sim.t)
        if on_episode_done is not None:
            finished = len(idx) - int(sim.active.sum())
            if finished:
                on_episode_done(finished)
    for _ in range(horizon):  # let the pedestrians realise the last predictions
        sim.step_world()
    flush(sim.t)
    if recorder is not None:
        recorder.finish(sim)

    rows = []
    for e in range(n):
        steps = max(acc.steps[e].item(), 1.0)
        pred_steps = acc.pred_steps[e].item()
        rows.append({
            "episode_seed": int(seeds[e]),
            "outcome": OUTCOME_NAMES[int(sim.outcome[e])],
            "steps": int(acc.steps[e].item()),
            "distance": float(sim.x[e]),
            "speed": acc.speed[e].item() / steps,
            "jerk": acc.jerk[e].item() / steps,
            "ade": acc.ade[e].item() / pred_steps if pred_steps else float("nan"),
            "fde": acc.fde[e].item() / pred_steps if pred_steps else float("nan"),
            "control_error": acc.control_error[e].item() / max(acc.control_steps[e].item(), 1.0),
            "planner_fallbacks": int(acc.planner_fallbacks[e].item()),
            "prediction_fallbacks": int(acc.prediction_fallbacks[e].item()),
        })
    return rows


def _score(item: _Pending, realised: Tensor, planner: Any, bounds: tuple[float, float], brake: float,
           acc: _Accumulator) -> None:
    """ADE/FDE of the predictions of one step and the control error against the realised futures."""
    inp, mask = item.inp, item.inp.mask
    err = (inp.futures - realised[:, :, None]).norm(dim=-1)  # [A, N, K, T]
    per_agent_ade = err.mean(dim=(2, 3))
    per_agent_fde = err[..., -1].mean(dim=2)
    count = mask.sum(dim=1)
    has = count > 0
    m = mask.to(err.dtype)
    ade = (per_agent_ade * m).sum(dim=1) / count.clamp_min(1)
    fde = (per_agent_fde * m).sum(dim=1) / count.clamp_min(1)
    acc.ade[item.idx] += torch.where(has, ade, 0.0).double()
    acc.fde[item.idx] += torch.where(has, fde, 0.0).double()
    acc.pred_steps[item.idx] += has.double()
    true_inp = PlannerInput(ego=inp.ego, agents=inp.agents, futures=realised[:, :, None], mask=mask, road=inp.road)
    u_true = safe_plan(planner, true_inp, bounds, brake).control
    acc.control_error[item.idx] += (item.control - u_true).abs().double()
    acc.control_steps[item.idx] += 1
