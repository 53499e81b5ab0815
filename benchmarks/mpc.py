"""MPCPlanner per-solve time against casadi.Opti re-solved with set_value, on the same instances.

    python benchmarks/mpc.py [--n 200] [--seed 0] [--repeat 3]

Both solve the same QP (the planner's docstring) with OSQP. Opti gets the problem written
independently here (states kept with dynamics constraints, the planner's default form) and is
re-solved with ``set_value`` per instance: once with our first-pass OSQP settings (one pass, no
refinement: fast but inaccurate) and once with settings that reach our accuracy in one pass.
Printed: ms per solve (ours, ours through osqp's Python wrapper instead of its extension
object, OSQP's own run time inside ours, Opti), ratios, the largest first-control difference
to Opti, and ADMM iterations per solve.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from planners.base import PlannerInput, RoadSpec  # noqa: E402
from planners.mpc import MPCConfig, MPCPlanner  # noqa: E402


def instances(n: int, seed: int, horizon: int = 30) -> PlannerInput:
    """Random scenes: ego speed 0..22 m/s, last accel -8..2, three agents (static or crossing) near the lane."""
    g = np.random.default_rng(seed)
    road = RoadSpec()
    agents_n = 3
    ego = np.stack([np.zeros(n), g.uniform(0, 22, n), g.uniform(-8, 2, n)], 1)
    agents = np.stack([g.uniform(5, 80, (n, agents_n)), g.uniform(-3, 6, (n, agents_n))], -1)
    vy = g.uniform(-2, 2, (n, agents_n)) * (g.random((n, agents_n)) < 0.7)
    t = np.arange(1, horizon + 1) * road.dt
    fut = np.repeat(agents[:, :, None, :], horizon, axis=2).copy()
    fut[..., 1] += vy[:, :, None] * t
    mask = torch.as_tensor(g.random((n, agents_n)) < 0.8)
    return PlannerInput(torch.tensor(ego), torch.tensor(agents), torch.tensor(fut)[:, :, None], mask, road)


def opti_problem(c: MPCConfig, horizon: int, dt: float, speed_limit: float, osqp_opts: dict):
    """The same QP through casadi.Opti (conic, OSQP plugin); parameters v0, a_prev, v_ref, D'_1..D'_H."""
    import casadi as ca

    opti = ca.Opti("conic")
    a = opti.variable(horizon)
    sig = opti.variable(horizon)
    sig_t = opti.variable()
    sig_j = opti.variable()
    p = opti.parameter(horizon + 3)
    v0, a_prev, v_ref, d = p[0], p[1], p[2], p[3:]
    a_prev = ca.fmin(ca.fmax(a_prev, c.a_min), c.a_max)
    v = opti.variable(horizon)  # v_1..v_H, s_1..s_H kept, as in the planner's default form
    s = opti.variable(horizon)
    v_prev = ca.vertcat(v0, v[:-1])
    opti.subject_to(v == v_prev + a * dt)
    opti.subject_to(s == ca.vertcat(0, s[:-1]) + v_prev * dt + 0.5 * a * dt**2)
    slacks = ca.vertcat(sig, sig_t, sig_j)
    jerk = ca.vertcat(a[0] - a_prev, a[1:] - a[:-1]) / dt
    opti.minimize(
        c.w_speed * ca.sumsqr(v - v_ref) + c.w_accel * ca.sumsqr(a) + c.w_jerk * ca.sumsqr(jerk)
        + c.w_slack * ca.sum1(slacks) + c.w_slack_quad * ca.sumsqr(slacks)
    )  # fmt: skip
    jdt = c.j_max * dt
    opti.subject_to(opti.bounded(c.a_min, a, c.a_max))
    opti.subject_to(a[0] - a_prev <= jdt + sig_j)
    opti.subject_to(a[0] - a_prev >= -jdt - sig_j)
    opti.subject_to(opti.bounded(-jdt, a[1:] - a[:-1], jdt))
    opti.subject_to(v >= 0)
    opti.subject_to(v <= ca.fmax(v_ref + c.speed_tolerance, v0))
    opti.subject_to(s - sig <= d - c.min_gap)  # d = 1e30 where there is no conflict
    opti.subject_to(s[-1] + speed_limit / (2 * c.terminal_decel) * v[-1] - sig_t <= d[-1] - c.min_gap)
    opti.subject_to(slacks >= 0)
    opti.solver("osqp", {"error_on_fail": False, "print_time": False}, {"verbose": False, **osqp_opts})
    return opti, a, p


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--repeat", type=int, default=3, help="timings are the best of this many passes")
    args = ap.parse_args()
    inp = instances(args.n, args.seed)
    road = inp.road
    horizon = inp.futures.shape[3]
    scenes = [inp.index(slice(i, i + 1)) for i in range(args.n)]

    def ours(planner: MPCPlanner, batched: bool, wrapper: bool = False) -> tuple[np.ndarray, float, float, float]:
        """Best of ``--repeat`` passes: controls, wall s, OSQP s and iterations per solve of that pass.

        ``wrapper``: call OSQP through its Python wrapper (``osqp.OSQP``'s public methods) instead
        of the extension object it wraps (the planner's default; same solver, same iterates).
        """
        planner.plan(scenes[0])  # build the QP outside the timing
        if wrapper:
            planner.qp(horizon, road.dt, road.speed_limit)._ext = None
        best = (np.inf, 0.0, 0.0)
        for _ in range(args.repeat):
            planner.reset_stats()
            t0 = time.perf_counter()
            u = planner.plan(inp).numpy() if batched else np.array([float(planner.plan(s)[0]) for s in scenes])
            wall = (time.perf_counter() - t0) / args.n
            stats = planner.stats()
            if wall < best[0]:
                best = (wall, stats.solver_s / stats.solves, stats.iterations / stats.solves)
        return (u, *best)

    rows = []  # (label, wall, OSQP, iterations, fallbacks) per solve
    # memo_rows=0: every pass solves every scene (the memo would answer the repeats)
    variants = (("ours (sparse, default), batched plan()", {}, False),
                ("ours, through osqp's Python wrapper", {}, True),
                ("ours, condensed form", {"condensed": True}, False))
    for label, kw, wrapper in variants:
        planner = MPCPlanner(memo_rows=0, **kw)
        u, t, t_o, it = ours(planner, batched=True, wrapper=wrapper)
        rows.append((label, t, t_o, it, planner.stats().internal_fallbacks))
        if not kw and not wrapper:
            u_ours, t_ours, t_osqp = u, t, t_o
            t_one = ours(MPCPlanner(memo_rows=0), batched=False)[1]
        if wrapper:
            assert np.array_equal(u, u_ours), "the wrapper path must give the same controls"
            t_wrapper = t

    c = MPCConfig()
    params = MPCPlanner().parameters(inp)
    opti_settings = {
        f"Opti, our 1st pass only (eps {c.eps_abs:g}, polish)": {"eps_abs": c.eps_abs, "eps_rel": c.eps_rel},
        "Opti, accurate (eps 1e-6, polish)": {"eps_abs": 1e-6, "eps_rel": 1e-6},
    }
    opti_rows = []
    for label, opts in opti_settings.items():
        # CasADi bundles OSQP 1.0.0, whose plugin does not expose check_dualgap (left on there)
        opts = {**opts, "polishing": True, "max_iter": c.max_iter, "adaptive_rho_interval": 25}
        opti, a, p = opti_problem(c, horizon, road.dt, road.speed_limit, opts)
        u_opti = np.empty(args.n)
        opti.set_value(p, params[0])
        opti.solve_limited()  # the first call builds the solver, untimed
        elapsed = np.inf
        for _ in range(args.repeat):
            failed = 0
            t0 = time.perf_counter()
            for i in range(args.n):
                opti.set_value(p, params[i])
                try:
                    u_opti[i] = float(opti.solve().value(a[0]))
                except RuntimeError:  # OSQP did not report 'solved' (e.g. max_iter)
                    u_opti[i] = np.nan
                    failed += 1
            elapsed = min(elapsed, (time.perf_counter() - t0) / args.n)
        ok = np.isfinite(u_opti)
        opti_rows.append((label, elapsed, np.abs(u_opti - u_ours)[ok].max(), failed))

    ms = 1e3
    print(f"MPC, {args.n} random instances, H={horizon}, one thread; ms per solve, best of {args.repeat}")
    for label, t, t_o, it, fb in rows:
        print(f"  {label:44s} {t * ms:7.3f}   OSQP-internal {t_o * ms:6.3f}, {it:5.0f} iterations, fallbacks {fb}")
    print(f"  {'ours, one scene per plan() call':44s} {t_one * ms:7.3f}")
    for label, t, diff, failed in opti_rows:
        print(f"  {label:44s} {t * ms:7.3f}   max |a0 ours - a0 Opti| {diff:.1e}, not solved {failed}")
    print(f"ratio ours / OSQP-internal             {t_ours / t_osqp:5.2f}   (goal <= 2)")
    print(f"ratio wrapper path / ours              {t_wrapper / t_ours:5.2f}   (same controls, bit for bit)")
    for label, t, _, _ in opti_rows:
        print(f"ratio {label + ' / ours':44s} {t / t_ours:5.2f}   (goal >= 5)")


if __name__ == "__main__":
    torch.set_num_threads(1)
    main()
