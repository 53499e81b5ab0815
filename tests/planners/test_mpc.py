"""MPC planner: first control against an independent scipy solve, fallbacks, pickling, batching, warm start."""

from __future__ import annotations

import math
import pickle

import numpy as np
import pytest
import torch
from scipy.optimize import minimize

from planners.base import NO_CONFLICT, PlannerInput, RoadSpec, conflict_gaps
from planners.mpc import MPCConfig, MPCPlanner

ROAD = RoadSpec()


def scene(ego: list[float], agents: np.ndarray, futures: np.ndarray, mask: list[bool] | None = None) -> PlannerInput:
    """One scene: ``agents [N, 2]``, ``futures [N, T, 2]`` (K = 1)."""
    n = agents.shape[0]
    return PlannerInput(
        torch.tensor([ego], dtype=torch.float64),
        torch.as_tensor(agents, dtype=torch.float64)[None],
        torch.as_tensor(futures, dtype=torch.float64)[None, :, None],
        torch.tensor([mask if mask is not None else [True] * n]),
        ROAD,
    )


def cat(scenes: list[PlannerInput]) -> PlannerInput:
    return PlannerInput(*(torch.cat([getattr(s, f) for s in scenes]) for f in ("ego", "agents", "futures", "mask")), ROAD)


def static_agent(x: float, v: float, a: float = 0.0, t: int = 30, y: float = 1.75) -> PlannerInput:
    return scene([0.0, v, a], np.array([[x, y]]), np.tile([[x, y]], (1, t, 1)))


def random_scene(rng: np.random.Generator, t: int = 30) -> PlannerInput:
    """Two agents: one static or crossing pedestrian near the lane, one random; random ego speed and last accel."""
    n = 2
    steps = np.arange(1, t + 1)[:, None] * ROAD.dt
    agents = np.zeros((n, 2))
    futures = np.zeros((n, t, 2))
    for j in range(n):
        x0, y0 = rng.uniform(8.0, 70.0), rng.uniform(-4.0, 7.0)
        vel = np.array([rng.uniform(-0.5, 0.5), rng.uniform(-2.0, 2.0)]) * (rng.random() < 0.7)
        agents[j] = [x0, y0]
        futures[j] = agents[j] + steps * vel
    ego = [rng.uniform(-2.0, 2.0), rng.uniform(0.0, 22.0), rng.uniform(-10.0, 4.0)]
    return scene(ego, agents, futures, list(rng.random(n) < 0.9))


# ----------------------------------------------------------------------------------------------
# Independent reference: condensed closed-form states, dense QP, scipy SLSQP.
# ----------------------------------------------------------------------------------------------


def reference(inp: PlannerInput, c: MPCConfig) -> tuple[float, float]:
    """First control and largest slack of the MPC problem, re-derived here from the docstring."""
    h, dt, vl = inp.futures.shape[3], inp.road.dt, inp.road.speed_limit
    v0 = max(float(inp.ego[0, 1]), 0.0)
    a_prev = min(max(float(inp.ego[0, 2]), c.a_min), c.a_max)
    gaps = conflict_gaps(inp, c.lateral_margin)[0].reshape(-1, h + 1).numpy()
    dmin = np.minimum.accumulate(gaps.min(axis=0))[1:] if gaps.size else np.full(h, NO_CONFLICT)
    k = np.arange(1, h + 1)
    j = np.arange(h)
    lower = (j[None, :] < k[:, None]).astype(float)
    mv = dt * lower  # v_k = v0 + (mv a)_k
    ms = dt**2 * (k[:, None] - j[None, :] - 0.5) * lower  # s_k = k dt v0 + (ms a)_k
    t_stop = vl / (2.0 * c.terminal_decel)
    nz = 2 * h + 2  # a, sigma_1..H, sigma_T, sigma_j
    ia, isg, it, ij = slice(0, h), slice(h, 2 * h), 2 * h, 2 * h + 1
    diff = np.eye(h) - np.eye(h, k=-1)  # (diff a)_k = a_k - a_{k-1}, a_{-1} handled by e0
    e0 = np.zeros(h)
    e0[0] = 1.0

    def parts(z: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        a = z[ia]
        return a, v0 + mv @ a, k * dt * v0 + ms @ a, z[h:]

    def cost(z: np.ndarray) -> tuple[float, np.ndarray]:
        a, v, _, sl = parts(z)
        jerk = (diff @ a - a_prev * e0) / dt
        f = c.w_speed * np.sum((v - vl) ** 2) + c.w_accel * a @ a + c.w_jerk * jerk @ jerk
        f += c.w_slack * sl.sum() + c.w_slack_quad * sl @ sl
        g = np.zeros(nz)
        g[ia] = 2 * c.w_speed * mv.T @ (v - vl) + 2 * c.w_accel * a + 2 * c.w_jerk * diff.T @ jerk / dt
        g[h:] = c.w_slack + 2 * c.w_slack_quad * sl
        return f / 1e3, g / 1e3

    # inequality rows G z + g0 >= 0
    rows, offs = [], []

    def add(coef: np.ndarray, off: np.ndarray) -> None:
        rows.append(np.atleast_2d(coef))
        offs.append(np.atleast_1d(off))

    za = np.zeros((h, nz))
    za[:, ia] = np.eye(h)
    add(za, -c.a_min * np.ones(h))  # a >= a_min
    add(-za, c.a_max * np.ones(h))  # a <= a_max
    dz = np.zeros((h, nz))
    dz[:, ia] = diff
    jdt = c.j_max * dt
    first = np.zeros((1, nz))
    first[0, ij] = 1.0
    add(dz[:1] + first, jdt - a_prev)  # a_0 - a_prev >= -jdt - sigma_j
    add(-dz[:1] + first, jdt + a_prev)  # a_0 - a_prev <= jdt + sigma_j
    add(dz[1:], jdt * np.ones(h - 1))
    add(-dz[1:], jdt * np.ones(h - 1))
    vz = np.zeros((h, nz))
    vz[:, ia] = mv
    add(vz, v0 * np.ones(h))  # v >= 0
    add(-vz, (max(vl + c.speed_tolerance, v0) - v0) * np.ones(h))
    live = dmin < NO_CONFLICT
    sz = np.zeros((h, nz))
    sz[:, ia] = -ms
    sz[:, isg] = np.eye(h)
    add(sz[live], (dmin - c.min_gap - k * dt * v0)[live])  # s_t - sigma_t <= D'_t - min_gap
    if live[-1]:
        tz = np.zeros((1, nz))
        tz[0, ia] = -(ms[-1] + t_stop * mv[-1])
        tz[0, it] = 1.0
        add(tz, dmin[-1] - c.min_gap - h * dt * v0 - t_stop * v0)
    sl = np.zeros((h + 2, nz))
    sl[:, h:] = np.eye(h + 2)
    add(sl, np.zeros(h + 2))
    gmat, goff = np.vstack(rows), np.concatenate(offs)
    cons = {"type": "ineq", "fun": lambda z: gmat @ z + goff, "jac": lambda z: gmat}
    best = None
    for start in (np.zeros(nz), np.r_[np.full(h, c.a_min), np.full(h + 2, 50.0)]):  # two starts, keep the best
        res = minimize(cost, start, jac=True, constraints=[cons], method="SLSQP", options={"ftol": 1e-15, "maxiter": 2000})
        if best is None or (res.fun < best.fun and np.min(gmat @ res.x + goff) > -1e-7):
            best = res
    assert np.min(gmat @ best.x + goff) > -1e-6, best.message
    return float(best.x[0]), float(best.x[h:].max())


def test_first_control_matches_independent_scipy_qp() -> None:
    rng = np.random.default_rng(7)
    planner = MPCPlanner()
    scenes = [random_scene(rng) for _ in range(10)]
    scenes += [static_agent(40.0, 20.0), static_agent(12.0, 18.0, -2.0), static_agent(1e3, 15.0, 9.0, y=9.0)]
    slacks = []
    for s in scenes:
        a_ref, slack = reference(s, planner.config)
        slacks.append(slack)
        assert abs(float(planner.plan(s)[0]) - a_ref) < 1e-3
    assert min(slacks) < 1e-6 < max(slacks)  # both met and violated stop rows are covered
    assert planner.fallbacks == 0


def rollout(planner: MPCPlanner, x_agent: float, v: float, steps: int, y: float = 1.75) -> tuple[list[float], list[float], list[float]]:
    """Closed loop with a static agent; integrate s, v with the first control at dt = 0.1."""
    x, a = 0.0, 0.0
    gaps, speeds, accels = [], [], []
    for _ in range(steps):
        inp = static_agent(x_agent - x, v, a, y=y)  # ego frame: the ego front bumper at x = 0
        a = float(planner.plan(inp)[0])
        x += v * ROAD.dt + 0.5 * a * ROAD.dt**2
        v = max(v + a * ROAD.dt, 0.0)
        gaps.append(x_agent - x)
        speeds.append(v)
        accels.append(a)
    return gaps, speeds, accels


def test_empty_road_accelerates_to_the_speed_limit_and_holds() -> None:
    planner = MPCPlanner()
    _, speeds, accels = rollout(planner, 1e3, 15.0, 100, y=9.0)
    assert accels[0] > 1.0
    assert max(speeds) <= ROAD.speed_limit + planner.config.speed_tolerance
    assert all(abs(v - ROAD.speed_limit) < 0.02 for v in speeds[60:])
    assert planner.fallbacks == 0


def test_stops_before_a_static_agent() -> None:
    planner = MPCPlanner()
    gaps, speeds, accels = rollout(planner, 40.0, 20.0, 120)
    c = planner.config
    assert min(gaps) >= 1.0
    assert speeds[-1] < 0.05
    assert all(c.a_min - 1e-9 <= a <= c.a_max + 1e-9 for a in accels)
    assert planner.fallbacks == 0


def test_failed_solve_falls_back_to_max_braking() -> None:
    planner = MPCPlanner(max_iter=1, eps_abs=1e-12, eps_rel=1e-12, polish=False)
    out = planner.plan(cat([static_agent(40.0, 20.0), static_agent(1e3, 10.0, y=9.0)]))
    assert torch.equal(out, torch.full((2,), planner.config.a_min, dtype=out.dtype))
    assert planner.fallbacks == 2 and planner.solves == 2

    planner = MPCPlanner()
    bad = static_agent(40.0, math.nan)
    healthy = static_agent(1e3, 20.0, y=9.0)
    out = planner.plan(cat([bad, healthy]))
    assert float(out[0]) == planner.config.a_min and planner.fallbacks == 1
    assert abs(float(out[1]) - float(MPCPlanner().plan(healthy)[0])) < 1e-6  # the healthy scene is unaffected


def test_pickle_round_trip_gives_the_same_controls() -> None:
    rng = np.random.default_rng(3)
    batch = cat([random_scene(rng) for _ in range(6)])
    planner = MPCPlanner(w_jerk=0.05)
    before = planner.plan(batch)
    clone = pickle.loads(pickle.dumps(planner))
    assert clone.config == planner.config and clone.spec() == planner.spec() == {"name": "mpc", "config": clone.spec()["config"]}
    assert pickle.loads(pickle.dumps(planner.spec()))["config"]["w_jerk"] == 0.05
    torch.testing.assert_close(clone.plan(batch), before, atol=1e-6, rtol=0)


def test_batch_equals_scenes_alone_and_warm_start_is_harmless() -> None:
    rng = np.random.default_rng(11)
    scenes = [random_scene(rng) for _ in range(8)]
    alone = torch.stack([MPCPlanner().plan(s)[0] for s in scenes])
    torch.testing.assert_close(MPCPlanner().plan(cat(scenes)), alone, atol=1e-5, rtol=0)
    planner = MPCPlanner()
    for a, b in zip(scenes, scenes[1:] + scenes[:1]):
        planner.plan(a)
        assert abs(float(planner.plan(b)[0]) - float(MPCPlanner().plan(b)[0])) < 1e-4
    cold = MPCPlanner(warm_start=False)
    torch.testing.assert_close(cold.plan(cat(scenes)), alone, atol=1e-5, rtol=0)


def test_horizons_out_of_bounds_history_no_agents_and_dtype() -> None:
    planner = MPCPlanner()
    outs = [planner.plan(static_agent(25.0, 12.0, t=t)) for t in (30, 12, 30)]
    assert all(o.shape == (1,) and planner.config.a_min <= float(o) <= planner.config.a_max for o in outs)
    assert float(outs[0]) < 0.0 and abs(float(outs[0]) - float(outs[2])) < 1e-6
    assert len(planner._qps) == 2  # one solver per horizon
    for a_prev in (-25.0, 12.0):  # far outside the bounds: clipped, still feasible
        out = float(planner.plan(static_agent(1e3, 10.0, a_prev, y=9.0))[0])
        assert planner.config.a_min <= out <= planner.config.a_max
    empty = PlannerInput(torch.tensor([[0.0, 15.0, 0.0]]), torch.zeros(1, 0, 2), torch.zeros(1, 0, 1, 30, 2), torch.zeros(1, 0, dtype=torch.bool), ROAD)
    assert float(planner.plan(empty)[0]) > 1.0
    f32 = static_agent(30.0, 15.0)
    f32 = PlannerInput(f32.ego.float(), f32.agents.float(), f32.futures.float(), f32.mask, ROAD)
    assert planner.plan(f32).dtype == torch.float32
    assert planner.fallbacks == 0 and not MPCPlanner.differentiable


@pytest.mark.parametrize("condensed", [True])
def test_condensed_form_agrees(condensed: bool) -> None:
    rng = np.random.default_rng(5)
    batch = cat([random_scene(rng) for _ in range(6)])
    torch.testing.assert_close(MPCPlanner(condensed=condensed).plan(batch), MPCPlanner().plan(batch), atol=1e-4, rtol=0)
