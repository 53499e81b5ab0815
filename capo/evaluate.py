"""Closed-loop evaluation: episodes in lockstep, one predictor and one planner call per step.

(With ``run_episodes(predict_every=p)``, p > 1, the predictor runs for an episode on one step in ``p``
and whenever an agent came into view; in between its last predictions are replayed, shifted.)

Per episode it records the outcome, average speed, average absolute jerk, the
predictor's ADE/FDE against the futures the pedestrians then realise, the control
error ``|pi(y) - pi(yhat)|`` with ``y`` those realised futures, every fallback
(NaN predictions, a planner that raised, a control that was NaN or out of bounds)
and the planner's wall time per step. The row's metric fields are those of
:data:`capo.metrics.METRICS`, each computed from the episode's
:class:`capo.metrics.EpisodeRecord`.
"""

from __future__ import annotations

import logging
import time
from collections import deque
from dataclasses import dataclass, fields, replace
from typing import Any, Callable, Protocol, Sequence

import torch
from torch import Tensor

from capo.batch import SceneBatch
from capo.metrics import EpisodeRecord, episode_row
from capo.predictors.base import Predictor, check_futures
from planners.base import BUILTIN_CONTROL_RANGE, Planner, PlannerInput, RoadSpec, as_planner
from scenarios.base import OUTCOME_NAMES, Observation, ScenarioConfig, Simulation

log = logging.getLogger("capo")


def road_spec(cfg: ScenarioConfig) -> RoadSpec:
    """The planners' view of the scenario's road: ``cfg.road()`` must give every ``RoadSpec`` field, no other
    (the operating point, ``RoadSpec.OPERATING_POINT``, is the evaluation's: ``run_episodes(cruise_speed=...)``;
    the agents' extent, ``RoadSpec.EXTENT``, may be left out: discs)."""
    road = dict(cfg.road())
    known = [f.name for f in fields(RoadSpec) if f.name not in RoadSpec.OPERATING_POINT]
    missing = [k for k in known if k not in road and k not in RoadSpec.EXTENT]
    unknown = sorted(set(road) - set(known))
    if missing or unknown:
        parts = ([f"lacks {', '.join(missing)}"] if missing else []) + ([f"has unknown {', '.join(unknown)}"]
                                                                       if unknown else [])
        raise ValueError(f"{type(cfg).__name__}.road() {' and '.join(parts)}; it gives the planners.base.RoadSpec "
                         f"fields {', '.join(known)}")
    return RoadSpec(**road)


def episode_seeds(seed: int, episodes: int) -> list[int]:
    """Test-episode seeds for an evaluation seed: the same list for every cell (common random numbers).

    They lie in the ``test`` space of :mod:`capo.seeds`, disjoint from every collection seed.
    """
    from capo.seeds import episode_list

    return episode_list("test", seed, episodes)


def observation_batch(obs: Observation, road: RoadSpec, idx: Tensor, seeds: Tensor | None = None,
                      step: int = 0) -> SceneBatch:
    """SceneBatch of the episodes ``idx`` of an observation; ``seeds [E]`` (episode seeds) and
    ``step`` key the predictors' sampling noise (common random numbers across cells)."""
    return SceneBatch(ego=obs.ego[idx], ego_past=obs.ego_past[idx], agents_past=obs.agents_past[idx],
                      mask=obs.mask[idx], road=road, sim_state=obs.state.select(idx),
                      noise_seed=None if seeds is None else seeds[idx], noise_step=step)


@dataclass
class SafePlan:
    """Controls after the safety net, and which scenes needed it."""

    control: Tensor  # [B] m/s^2, as applied
    raw: Tensor  # [B] planner output (NaN where it raised)
    fallback: Tensor  # [B] bool
    out_of_bounds: Tensor  # [B] bool, a finite control outside the bounds


@dataclass
class BoundsTally:
    """Finite planner controls that fell outside the scenario's control bounds, over a run."""

    outside: int = 0  # controls outside the bounds
    total: int = 0  # controls planned
    lowest: float = float("inf")  # [m/s^2] of those outside
    highest: float = float("-inf")  # [m/s^2]

    def add(self, plan: SafePlan) -> None:
        self.total += int(plan.raw.numel())
        if plan.out_of_bounds.any():
            outside = plan.raw[plan.out_of_bounds]
            self.outside += int(outside.numel())
            self.lowest = min(self.lowest, float(outside.min()))
            self.highest = max(self.highest, float(outside.max()))

    def warning(self, planner: Planner, bounds: tuple[float, float]) -> str | None:
        """The message telling a scenario author that the bounds cut the planner's range (None if they did not)."""
        if not self.outside:
            return None
        try:
            name = as_planner(planner).spec()["name"]
        except NotImplementedError:
            name = type(planner).__name__
        lo, hi = BUILTIN_CONTROL_RANGE
        return (f"planner {name!r}: {self.outside} of {self.total} controls ({self.lowest:.2f} to "
                f"{self.highest:.2f} m/s^2) lay outside the scenario's control bounds [accel_min, accel_max] = "
                f"[{bounds[0]:g}, {bounds[1]:g}] m/s^2 and were replaced by accel_min and counted as planner "
                f"fallbacks; the built-in planners output within [{lo:g}, {hi:g}] m/s^2, so a scenario for them "
                f"needs accel_min <= {lo:g} and accel_max >= {hi:g} (docs/scenarios.md)")


def safe_plan(planner: Planner, inp: PlannerInput, bounds: tuple[float, float], brake: float) -> SafePlan:
    """Run the planner; an exception, a NaN or a control outside ``bounds`` becomes ``brake``.

    Scenes the planner answered with its own fallback (``Planner.plan_report``, e.g. a
    failed solve) are flagged too; their control is the planner's. ``out_of_bounds`` marks
    the finite controls outside ``bounds`` (a scenario whose bounds cut the planner's range).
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
    finite = torch.isfinite(raw)
    outside = finite & ((raw < lo - 1e-6) | (raw > hi + 1e-6))
    invalid = ~finite | outside
    control = torch.where(invalid, brake, raw)
    return SafePlan(control=control, raw=raw, fallback=invalid | internal, out_of_bounds=outside)


@dataclass
class _Pending:
    """A step whose realised futures are not known yet."""

    t: int
    idx: Tensor  # [A] episode indices
    inp: PlannerInput  # with predicted futures
    control: Tensor  # [A] planner control from the predictions


class _Accumulator:
    """Per-episode sums (an :class:`EpisodeRecord`'s ``totals``) and per-step traces."""

    def __init__(self, n: int) -> None:
        z = lambda: torch.zeros(n, dtype=torch.float64)  # noqa: E731
        self.speed, self.jerk, self.steps = z(), z(), z()
        self.ade, self.fde, self.pred_steps = z(), z(), z()
        self.control_error, self.control_steps = z(), z()
        self.planner_fallbacks, self.prediction_fallbacks = z(), z()
        self.planner_s = z()  # this episode's share of the driving planner calls' wall time
        self._n = n
        self._steps: list[tuple[Tensor, dict[str, Tensor]]] = []  # (idx, values [A]) per step
        self._traces: dict[str, Tensor] | None = None

    def trace_step(self, idx: Tensor, **values: Tensor) -> None:
        """Record one step's values [A] (``speed``, ``accel``, ``planner_s``) of the episodes ``idx``."""
        self._steps.append((idx.clone(), {k: v.detach().double() for k, v in values.items()}))

    def _stacked(self) -> dict[str, Tensor]:
        """[steps, n] per traced value, NaN where an episode was not running; built once."""
        if self._traces is None:
            active = torch.zeros(len(self._steps), self._n, dtype=torch.bool)
            traces: dict[str, Tensor] = {}
            for t, (idx, values) in enumerate(self._steps):
                active[t, idx] = True
                for k, v in values.items():
                    traces.setdefault(k, torch.full((len(self._steps), self._n), float("nan"), dtype=torch.float64))
                    traces[k][t, idx] = v
            traces["_active"] = active
            self._traces = traces
        return self._traces

    def record(self, e: int, seed: int, outcome: str, distance: float) -> EpisodeRecord:
        """Episode ``e``'s totals and the trace of the steps it ran."""
        totals = {k: float(v[e].item()) for k, v in vars(self).items()
                  if not k.startswith("_") and isinstance(v, Tensor)}
        stacked = self._stacked()
        ran = stacked["_active"][:, e]
        trace = {k: v[:, e][ran] for k, v in stacked.items() if k != "_active"}
        return EpisodeRecord(seed=seed, outcome=outcome, steps=int(totals["steps"]), distance=distance,
                             totals=totals, trace=trace)


class Recorder(Protocol):
    """Watches a closed-loop run (used to record expert data)."""

    def record(self, sim: Simulation, idx: Tensor, batch: SceneBatch) -> None: ...

    def finish(self, sim: Simulation) -> None: ...


def run_episodes(cfg: ScenarioConfig, planner: Planner, predictor: Predictor, seeds: Sequence[int], k: int,
                 on_episode_done: Callable[[int], None] | None = None,
                 recorder: Recorder | None = None, control_error_every: int = 1,
                 cruise_speed: float | None = None, predict_every: int = 1) -> list[dict[str, Any]]:
    """Run ``len(seeds)`` episodes in lockstep. Returns one row per episode.

    Row keys: :func:`capo.metrics.episode_fields` (``episode_seed, outcome, steps,
    distance, speed, jerk, ade, fde, control_error, planner_fallbacks,
    prediction_fallbacks, planner_ms`` with the built-in metrics; ADE/FDE NaN when no
    pedestrian was ever observed). ``planner_ms`` times the planner call that
    produced the applied control (not the counterfactual calls of the control
    error); all active episodes share one batched call, whose time is divided evenly
    among them.

    ``control_error_every``: the control error is scored on the steps ``t`` with
    ``t % control_error_every == 0`` only (1: every step). It costs a second planner call per
    scored step; a subsample is an unbiased estimate of the episode's mean over steps, and
    the driving is unchanged (for a planner without state between calls; the MPC's warm start
    then chains fewer solves, so its controls differ at round-off).

    ``cruise_speed`` [m/s]: the ego's desired speed (``RoadSpec.cruise_speed``, at most the road's
    limit), given to the planners in their road; None: the limit (the road as the scenario gives it).

    ``predict_every`` [steps]: the prediction's refresh period (1: a prediction every step, the
    rows of every store). With ``p`` > 1 an episode's agents are predicted afresh (noise keyed by
    that step) when ``p`` steps have passed since its last refresh, on its first step, and on any
    step at which one of its agents came into view (its mask turned true), so that no agent is
    planned against without a prediction of its own; on the other steps the planner gets the last
    refresh's futures shifted by the steps since, the tail extended at their mean velocity over the
    horizon (:func:`held_futures`), as a stack whose prediction runs slower than its planner would.
    ADE/FDE and the control error score the futures the planner got; ``prediction_fallbacks``
    counts the refreshes' replaced predictions.
    """
    sim = cfg.simulation(seeds)
    road = road_spec(cfg) if cruise_speed is None else replace(road_spec(cfg), cruise_speed=cruise_speed)
    episode_keys = torch.as_tensor(list(seeds), dtype=torch.int64)  # [E] keys of the prediction noise
    n, horizon, dt = len(seeds), cfg.future_steps, cfg.dt
    acc = _Accumulator(n)
    if control_error_every < 1:
        raise ValueError(f"control_error_every must be >= 1 step, got {control_error_every}")
    if predict_every < 1:
        raise ValueError(f"predict_every must be >= 1 step, got {predict_every}")
    held = _HeldPredictions(n, predict_every) if predict_every > 1 else None
    bounds, brake = (cfg.accel_min, cfg.accel_max), cfg.accel_min
    tally = BoundsTally()
    pending: deque[_Pending] = deque()
    prev_a = torch.zeros(n)

    def flush(ready_before: int) -> None:
        while pending and pending[0].t + horizon <= ready_before:
            item = pending.popleft()
            _score(item, sim.realised_futures(item.t)[item.idx], planner, bounds, brake, acc,
                   control=item.t % control_error_every == 0, tally=tally)

    while sim.active.any():
        idx = sim.active.nonzero().squeeze(1)
        obs = sim.observe()
        batch = observation_batch(obs, road, idx, episode_keys, sim.t)
        if recorder is not None:
            recorder.record(sim, idx, batch)
        if held is None:
            futures, n_bad = predict(predictor, batch, k, horizon)
            acc.prediction_fallbacks[idx] += n_bad.double()
        else:
            due = held.due(idx, batch.mask)
            fresh = idx[due]
            if len(fresh):
                fresh_batch = batch if bool(due.all()) else observation_batch(obs, road, fresh, episode_keys, sim.t)
                fresh_futures, n_bad = predict(predictor, fresh_batch, k, horizon)
                acc.prediction_fallbacks[fresh] += n_bad.double()
                held.refresh(fresh, fresh_futures)
            futures = held.futures_now(idx, batch.mask)
        inp = batch.planner_input(futures)
        t0 = time.perf_counter()
        plan = safe_plan(planner, inp, bounds, brake)
        planner_s = (time.perf_counter() - t0) / len(idx)
        tally.add(plan)
        acc.planner_s[idx] += planner_s
        acc.planner_fallbacks[idx] += plan.fallback.double()
        pending.append(_Pending(t=sim.t, idx=idx, inp=inp, control=plan.control))
        control = torch.zeros(n)
        control[idx] = plan.control
        v_before = sim.v.clone()
        sim.step(control)
        acc.speed[idx] += 0.5 * (v_before[idx] + sim.v[idx]).double()
        acc.jerk[idx] += ((sim.a[idx] - prev_a[idx]).abs() / dt).double()
        acc.steps[idx] += 1
        acc.trace_step(idx, speed=sim.v[idx], accel=sim.a[idx],
                       planner_s=torch.full((len(idx),), planner_s, dtype=torch.float64))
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
    message = tally.warning(planner, bounds)
    if message is not None:
        log.warning(message)

    return [episode_row(acc.record(e, int(seeds[e]), OUTCOME_NAMES[int(sim.outcome[e])], float(sim.x[e])))
            for e in range(n)]


def predict(predictor: Predictor, batch: SceneBatch, k: int, horizon: int) -> tuple[Tensor, Tensor]:
    """The predictor's futures [B, N, K, T, 2] (float32) for ``batch``, through the safety net: a predictor
    that raised or returned another shape stands for NaN everywhere, and NaN/inf futures become the agent
    standing still (:func:`capo.predictors.base.check_futures`). Returns (futures, per-scene count [B] of
    observed agents whose prediction was replaced)."""
    try:
        with torch.no_grad():
            futures = predictor.sample(batch, k).detach().to(torch.float32)
        if futures.shape[:2] != (batch.batch_size, batch.n_agents) or futures.shape[3:] != (horizon, 2):
            raise ValueError(f"predictor returned {tuple(futures.shape)}")
    except Exception:  # noqa: BLE001 - counted as a prediction fallback for every observed agent
        futures = torch.full((batch.batch_size, batch.n_agents, k, horizon, 2), float("nan"))
    return check_futures(futures, batch)


def held_futures(futures: Tensor, steps: int) -> Tensor:
    """Futures [..., T, 2] predicted ``steps`` steps ago, as seen now: the positions from ``steps`` steps
    on, the last ``steps`` of the horizon continued from the last predicted position at the prediction's
    mean velocity over its horizon, ``(S_T - S_1) / (T - 1)`` (standing still for T = 1). Not the last
    step's: a model whose samples are drawn step by step (the attention decoder's) gives jagged paths
    whose last step is mostly noise. ``steps`` = 0 returns ``futures`` itself."""
    if steps == 0:
        return futures
    horizon = futures.shape[-2]
    last = futures[..., -1:, :]  # [..., 1, 2]
    velocity = (last - futures[..., :1, :]) / max(horizon - 1, 1)  # [..., 1, 2] m per step
    beyond = torch.arange(max(steps - horizon, 0) + 1, steps + 1, dtype=futures.dtype)[:, None]  # [steps] past T
    return torch.cat([futures[..., steps:, :], last + beyond * velocity], dim=-2)


class _HeldPredictions:
    """Each episode's last refreshed prediction and its age (``run_episodes(predict_every=p)``, p > 1)."""

    def __init__(self, n: int, every: int) -> None:
        self.every = every  # [steps] refresh period
        self.futures: Tensor | None = None  # [n, N, K, T, 2] as predicted at each episode's last refresh
        self.age = torch.full((n,), every, dtype=torch.int64)  # [steps] since that refresh (due at first)
        self.seen: Tensor | None = None  # [n, N] bool, the agents in view at each episode's previous step

    def due(self, idx: Tensor, mask: Tensor) -> Tensor:
        """[A] bool: the episodes ``idx`` to predict afresh now, given their agents in view ``mask`` [A, N]."""
        due = self.age[idx] >= self.every
        if self.seen is not None:
            due |= (mask & ~self.seen[idx]).any(dim=1)  # an agent came into view since the last step
        return due

    def refresh(self, idx: Tensor, futures: Tensor) -> None:
        """Keep the fresh futures [A, N, K, T, 2] of the episodes ``idx``."""
        if self.futures is None:
            self.futures = torch.zeros(len(self.age), *futures.shape[1:], dtype=futures.dtype)
        self.futures[idx] = futures
        self.age[idx] = 0

    def futures_now(self, idx: Tensor, mask: Tensor) -> Tensor:
        """The futures [A, N, K, T, 2] the planner gets at this step; ages the episodes ``idx`` by a step."""
        assert self.futures is not None
        age = self.age[idx]
        out = self.futures[idx]
        for steps in age.unique().tolist():
            if steps:
                rows = age == steps
                out[rows] = held_futures(out[rows], steps)
        if self.seen is None:
            self.seen = torch.zeros(len(self.age), mask.shape[1], dtype=torch.bool)
        self.seen[idx] = mask
        self.age[idx] += 1
        return out


def _score(item: _Pending, realised: Tensor, planner: Planner, bounds: tuple[float, float], brake: float,
           acc: _Accumulator, control: bool = True, tally: BoundsTally | None = None) -> None:
    """ADE/FDE of the predictions of one step and (``control``) the control error against the realised futures."""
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
    if not control:
        return
    true_inp = PlannerInput(ego=inp.ego, agents=inp.agents, futures=realised[:, :, None], mask=mask, road=inp.road)
    plan = safe_plan(planner, true_inp, bounds, brake)
    if tally is not None:
        tally.add(plan)
    u_true = plan.control
    acc.control_error[item.idx] += (item.control - u_true).abs().double()
    acc.control_steps[item.idx] += 1
