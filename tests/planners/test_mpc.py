"""MPC planner: first control against an independent QP solve, closed loop, fallbacks, pickling, batching."""

from __future__ import annotations

import math
import pickle

import numpy as np
import torch
from scipy.linalg import lu_factor, lu_solve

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
    fields = ("ego", "agents", "futures", "mask")
    return PlannerInput(*(torch.cat([getattr(s, f) for s in scenes]) for f in fields), ROAD)


def static_agent(x: float, v: float, a: float = 0.0, t: int = 30, y: float = 1.75) -> PlannerInput:
    return scene([0.0, v, a], np.array([[x, y]]), np.tile([[x, y]], (1, t, 1)))


def random_scene(rng: np.random.Generator, t: int = 30) -> PlannerInput:
    """Two agents around the lane, each static or walking; random ego speed and last acceleration."""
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
# Independent reference: closed-form (condensed) states, dense QP, own primal-dual interior point.
# ----------------------------------------------------------------------------------------------


def interior_point(q: np.ndarray, c: np.ndarray, g: np.ndarray, h: np.ndarray) -> np.ndarray:
    """``min 0.5 z'Qz + c'z  s.t.  G z + h >= 0`` (Q positive definite): Mehrotra predictor-corrector.

    Degenerate stops make ``z`` move like ``sqrt(mu)`` near the end, so it runs ``mu`` down to 1e-14
    (on unit-size multipliers) and returns the last iterate that was still feasible to 1e-8.
    """
    n, m = c.size, h.size
    cost = 1.0 / (1.0 + np.abs(c).max())  # unit-size multipliers
    q, c = q * cost, c * cost
    z, w, lam = np.zeros(n), np.ones(m), np.ones(m)
    best, best_mu = None, np.inf
    for _ in range(150):
        r_d = q @ z + c - g.T @ lam
        r_p = g @ z + h - w
        mu = w @ lam / m
        if max(np.abs(r_d).max(), np.abs(r_p).max()) < 1e-8 and mu < best_mu:
            best, best_mu = z.copy(), mu
        if best_mu < 1e-14:
            break
        lu = lu_factor(q + g.T @ (g * (lam / w)[:, None]))

        def direction(target: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
            # Newton step of (r_d, r_p, W lam) with  Lambda dw + W dlam = target
            dz = lu_solve(lu, -r_d + g.T @ ((lam / w) * (-r_p) + target / w))
            dw = g @ dz + r_p
            return dz, dw, (target - lam * dw) / w

        def step(dw: np.ndarray, dl: np.ndarray) -> float:
            ratios = np.r_[-w[dw < 0] / dw[dw < 0], -lam[dl < 0] / dl[dl < 0], 1.0]
            return min(1.0, 0.99 * ratios.min())

        dz, dw, dl = direction(-w * lam)
        alpha = step(dw, dl)
        sigma = ((w + alpha * dw) @ (lam + alpha * dl) / m / mu) ** 3
        dz, dw, dl = direction(-w * lam - dw * dl + sigma * mu)
        alpha = step(dw, dl)
        if alpha < 1e-12:  # stalled at machine precision
            break
        z, w, lam = z + alpha * dz, w + alpha * dw, lam + alpha * dl
    assert best is not None and best_mu < 1e-12, f"interior point stopped at mu = {best_mu:.1e}"
    return best


def reference(inp: PlannerInput, c: MPCConfig) -> tuple[float, float]:
    """First control and largest slack of the MPC problem, re-derived here from the docstring."""
    h, dt, vl = inp.futures.shape[3], inp.road.dt, inp.road.speed_limit
    v0 = max(float(inp.ego[0, 1]), 0.0)
    a_prev = min(max(float(inp.ego[0, 2]), c.a_min), c.a_max)
    gaps = conflict_gaps(inp, c.lateral_margin)[0].reshape(-1, h + 1).numpy()
    dmin = np.minimum.accumulate(gaps.min(axis=0))[1:] if gaps.size else np.full(h, NO_CONFLICT)
    k = np.arange(1, h + 1)
    lower = (np.arange(h)[None, :] < k[:, None]).astype(float)
    mv = dt * lower  # v_k = v0 + (mv a)_k
    ms = dt**2 * (k[:, None] - np.arange(h)[None, :] - 0.5) * lower  # s_k = k dt v0 + (ms a)_k
    jm = (np.eye(h) - np.eye(h, k=-1)) / dt  # jerk = jm a - a_prev e_0 / dt
    e0 = np.eye(h)[0]
    nz, ns = 2 * h + 2, h + 2  # z = (a, sigma_1..H, sigma_T, sigma_j)
    q = np.zeros((nz, nz))
    lin = np.zeros(nz)
    q[:h, :h] = 2 * c.w_speed * mv.T @ mv + 2 * c.w_accel * np.eye(h) + 2 * c.w_jerk * jm.T @ jm
    lin[:h] = 2 * c.w_speed * mv.T @ np.full(h, v0 - vl) - 2 * c.w_jerk * jm.T @ (a_prev * e0 / dt)
    q[h:, h:] = 2 * c.w_slack_quad * np.eye(ns)
    lin[h:] = c.w_slack

    rows: list[np.ndarray] = []
    offs: list[np.ndarray] = []

    def geq(a_coef: np.ndarray, s_coef: np.ndarray, off: np.ndarray | float) -> None:
        """a_coef a + s_coef sigma + off >= 0, row-wise."""
        a_coef = np.atleast_2d(a_coef)
        rows.append(np.hstack([a_coef, np.broadcast_to(s_coef, (a_coef.shape[0], ns))]))
        offs.append(np.broadcast_to(off, (a_coef.shape[0],)).astype(float))

    eye, none = np.eye(h), np.zeros(ns)
    only = lambda i: np.eye(ns)[i]  # noqa: E731
    jdt = c.j_max * dt
    geq(eye, none, -c.a_min)  # a >= a_min
    geq(-eye, none, c.a_max)  # a <= a_max
    geq(e0, only(h + 1), jdt - a_prev)  # a_0 - a_prev >= -jdt - sigma_j
    geq(-e0, only(h + 1), jdt + a_prev)  # a_0 - a_prev <= jdt + sigma_j
    diff = jm[1:] * dt
    geq(diff, none, jdt)  # interior jerk, both sides
    geq(-diff, none, jdt)
    geq(mv, none, v0)  # v >= 0
    geq(-mv, none, max(vl + c.speed_tolerance, v0) - v0)  # v <= max(v_limit + tol, v0)
    for t in np.flatnonzero(dmin < NO_CONFLICT):  # s_t - sigma_t <= D'_t - min_gap
        geq(-ms[t], only(t), dmin[t] - c.min_gap - (t + 1) * dt * v0)
    if dmin[-1] < NO_CONFLICT:  # s_H + t_stop v_H - sigma_T <= D'_H - min_gap
        t_stop = vl / (2.0 * c.terminal_decel)
        geq(-(ms[-1] + t_stop * mv[-1]), only(h), dmin[-1] - c.min_gap - h * dt * v0 - t_stop * v0)
    geq(np.zeros((ns, h)), np.eye(ns), 0.0)  # sigma >= 0
    gmat, goff = np.vstack(rows), np.concatenate(offs)
    z = interior_point(q, lin, gmat, goff)
    assert np.min(gmat @ z + goff) > -1e-8
    return float(z[0]), float(z[h:].max())


def test_first_control_matches_an_independent_qp_solve() -> None:
    """40 random scenes and 3 fixed ones through one warm-started planner, each against the reference."""
    rng = np.random.default_rng(7)
    planner = MPCPlanner()
    scenes = [random_scene(rng) for _ in range(40)]
    scenes += [static_agent(40.0, 20.0), static_agent(12.0, 18.0, -2.0), static_agent(1e3, 15.0, 9.0, y=9.0)]
    slacks = []
    for s in scenes:
        a_ref, slack = reference(s, planner.config)
        slacks.append(slack)
        assert abs(float(planner.plan(s)[0]) - a_ref) < 1e-3
    assert min(slacks) < 1e-6 < max(slacks)  # both met and violated stop rows are covered
    assert planner.stats().internal_fallbacks == 0


def rollout(planner: MPCPlanner, x_agent: float, v: float, steps: int, y: float = 1.75) -> tuple[list[float], ...]:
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
    assert planner.stats().internal_fallbacks == 0


def test_stops_before_a_static_agent() -> None:
    planner = MPCPlanner()
    gaps, speeds, accels = rollout(planner, 40.0, 20.0, 120)
    c = planner.config
    assert min(gaps) >= 1.0
    assert speeds[-1] < 0.05
    assert all(c.a_min - 1e-9 <= a <= c.a_max + 1e-9 for a in accels)
    assert planner.stats().internal_fallbacks == 0


def test_failed_solve_falls_back_to_max_braking() -> None:
    planner = MPCPlanner(max_iter=1, eps_abs=1e-12, eps_rel=1e-12, polish=False)
    out = planner.plan(cat([static_agent(40.0, 20.0), static_agent(1e3, 10.0, y=9.0)]))
    assert torch.equal(out, torch.full((2,), planner.config.a_min, dtype=out.dtype))
    assert planner.stats().internal_fallbacks == 2 and planner.stats().solves == 2

    planner = MPCPlanner()
    bad = static_agent(40.0, math.nan)
    healthy = static_agent(1e3, 20.0, y=9.0)
    out = planner.plan(cat([bad, healthy]))
    assert float(out[0]) == planner.config.a_min and planner.stats().internal_fallbacks == 1
    assert abs(float(out[1]) - float(MPCPlanner().plan(healthy)[0])) < 1e-6  # the healthy scene is unaffected


def test_pickle_round_trip_gives_the_same_controls() -> None:
    rng = np.random.default_rng(3)
    batch = cat([random_scene(rng) for _ in range(6)])
    planner = MPCPlanner(w_jerk=0.05)
    before = planner.plan(batch)
    clone = pickle.loads(pickle.dumps(planner))
    assert clone.config == planner.config and clone.spec() == planner.spec()
    assert planner.spec()["name"] == "mpc"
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


def test_osqp_extension_path_is_the_public_api_bit_for_bit() -> None:
    """The direct calls on OSQP's extension object give the wrapper's controls, gradients and iterations."""
    rng = np.random.default_rng(5)
    batch = cat([random_scene(rng) for _ in range(40)])
    direct, public = MPCPlanner(memo_rows=0), MPCPlanner(memo_rows=0)
    assert direct.qp(30, ROAD.dt, ROAD.speed_limit)._ext is not None  # osqp 1.x: the fast path is taken
    public.qp(30, ROAD.dt, ROAD.speed_limit)._ext = None
    for _ in range(2):  # the second pass starts warm from the first's last solution
        assert torch.equal(direct.plan(batch), public.plan(batch))
    assert torch.equal(direct.control_gradient(batch), public.control_gradient(batch))
    fast, slow = direct.stats(), public.stats()
    assert fast.iterations == slow.iterations > 0 and fast.solves == slow.solves


def test_qp_vectors_from_buffers_equal_casadis_own_evaluation() -> None:
    rng = np.random.default_rng(8)
    planner = MPCPlanner()
    qp = planner.qp(30, ROAD.dt, ROAD.speed_limit)
    params = planner.parameters(cat([random_scene(rng) for _ in range(150)]))
    params[::3, 1] = 25.0  # a_prev out of bounds: the clip inside the function
    expected = [[np.asarray(z).ravel() for z in qp.qlu(row)] for row in params]  # one row at a time
    for b in (1, 5, 8, 9, 64, 150, 5):  # whole, padded and several chunks; a size again
        got = qp.vectors(params[:b])
        for which, g in enumerate(got):
            assert g.flags.c_contiguous and g.shape[0] == b
            assert np.array_equal(g, np.stack([e[which] for e in expected[:b]]))


def test_horizons_out_of_bounds_history_no_agents_and_dtype() -> None:
    planner = MPCPlanner()
    outs = [planner.plan(static_agent(25.0, 12.0, t=t)) for t in (30, 12, 30)]
    assert all(o.shape == (1,) and planner.config.a_min <= float(o) <= planner.config.a_max for o in outs)
    assert float(outs[0]) < 0.0 and abs(float(outs[0]) - float(outs[2])) < 1e-6
    assert len(planner._qps) == 2  # one solver per horizon
    for a_prev in (-25.0, 12.0):  # far outside the bounds: clipped, still feasible
        out = float(planner.plan(static_agent(1e3, 10.0, a_prev, y=9.0))[0])
        assert planner.config.a_min <= out <= planner.config.a_max
    empty = PlannerInput(
        torch.tensor([[0.0, 15.0, 0.0]]), torch.zeros(1, 0, 2), torch.zeros(1, 0, 1, 30, 2),
        torch.zeros(1, 0, dtype=torch.bool), ROAD,
    )  # fmt: skip
    assert float(planner.plan(empty)[0]) > 1.0
    f32 = static_agent(30.0, 15.0)
    f32 = PlannerInput(f32.ego.float(), f32.agents.float(), f32.futures.float(), f32.mask, ROAD)
    assert planner.plan(f32).dtype == torch.float32
    assert planner.stats().internal_fallbacks == 0 and not MPCPlanner.differentiable


def test_condensed_form_agrees() -> None:
    rng = np.random.default_rng(5)
    batch = cat([random_scene(rng) for _ in range(6)])
    torch.testing.assert_close(MPCPlanner(condensed=True).plan(batch), MPCPlanner().plan(batch), atol=1e-4, rtol=0)
