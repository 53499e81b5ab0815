"""Longitudinal MPC with time-indexed, slackened stop constraints from the predictions.

The parametric QP is built once per (horizon, dt, speed limit) with CasADi; its constant
``P``, ``A`` and the CasADi function ``p -> (q, l, u)`` feed one ``osqp.OSQP`` object that is
set up once and re-solved per scene (``update`` + warm start + polish). Not differentiable in torch;
``MPCPlanner.control_gradient`` gives ``d a_0 / d futures`` from the KKT system of the solution's
active set instead (``docs/planners.md`` says why not from OSQP's own adjoint derivatives).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any, ClassVar

import numpy as np
import torch
from torch import Tensor

from .base import NO_CONFLICT, Planner, PlannerInput, PlannerStats, conflict_gaps

OSQP_INF = 1.0e30  # OSQP treats bounds at or beyond this as infinite
KKT_REG = 1.0e-9  # [-] dual regularisation of the active-set KKT factorisation (then refined away)
KKT_ACTIVE_TOL = 1.0e-6  # [-] a row with a multiplier counts as active within this (relative) distance
VECTOR_CHUNKS = (1, 8, 64)  # [rows] map sizes of the CasADi evaluation of the QP vectors (see _QP.vectors)


@dataclass(frozen=True)
class MPCStats(PlannerStats):
    """:class:`PlannerStats` plus OSQP's own share (``solves`` counts scenes sent to OSQP)."""

    solver_s: float = 0.0  # [s] OSQP's run time, all passes
    iterations: int = 0  # ADMM iterations, all passes
    memo_hits: int = 0  # distinct rows answered from the memo of earlier calls (not sent to OSQP)


@dataclass(frozen=True)
class MPCConfig:
    """Weights, limits and solver settings of the MPC. Costs are summed over the horizon steps."""

    a_min: float = -8.0  # [m/s^2] hardest braking; also the output of a failed solve
    a_max: float = 2.0  # [m/s^2]
    j_max: float = 30.0  # [m/s^3] |a_k - a_{k-1}| <= j_max dt (soft on the first step)
    w_speed: float = 1.0  # [1/(m/s)^2] on (v_k - v_ref)^2
    w_accel: float = 0.2  # [1/(m/s^2)^2] on a_k^2
    w_jerk: float = 0.02  # [1/(m/s^3)^2] on ((a_k - a_{k-1}) / dt)^2
    w_slack: float = 1.0e3  # [1/m] linear price of a violated stop / first-step jerk row (exact penalty)
    w_slack_quad: float = 10.0  # [1/m^2] small quadratic price on the slacks (strict convexity)
    min_gap: float = 2.0  # [m] the ego stays this far behind a predicted conflict
    lateral_margin: float = 0.3  # [m] extra clearance beside the ego footprint
    speed_tolerance: float = 0.1  # [m/s] v_k <= speed_limit + tolerance (or <= v_0 when already above)
    terminal_decel: float = 6.0  # [m/s^2] b of the terminal "can still stop" row
    condensed: bool = False  # True: eliminate s, v (a and slacks only); False: keep them + dynamics rows
    eps_abs: float = 3.0e-3  # [-] OSQP tolerance of the first pass (then polished, see the class)
    eps_rel: float = 3.0e-3  # [-]
    # [-] tightest tolerance of the continued passes when polishing fails. No tighter: on near-degenerate
    # stops, passes below 1e-5 (to 1e-7) take 0.7 % of the solves and a quarter of all ADMM iterations of a
    # closed-loop evaluation, for controls that move by < 1e-4 m/s^2 (CHANGELOG.md, 2026-12-15)
    eps_refine: float = 1.0e-5
    max_iter: int = 4000  # [-] OSQP iteration cap per pass; hitting it counts as a failure
    polish: bool = True  # [-] OSQP solution polishing (active-set refinement)
    polish_tol: float = 1.0e-6  # [-] a polished solution counts only with residuals below this
    warm_start: bool = True  # [-] start each solve from the previous scene's solution (else from 0)
    memo_rows: int = 100_000  # [rows] first controls of solved QP parameter rows kept across calls, so a
    # row seen before (e.g. the control error's realised-future problem equal to the prediction's
    # when neither has a conflict) is not solved again; 0 disables. Cleared when full.


class _QP:
    """One horizon's parametric QP ``min 0.5 x'Px + q(p)'x  s.t.  l(p) <= A x <= u(p)``, one OSQP object.

    Parameters ``p = (v0, a_prev, v_ref, D'_1..D'_H)`` (OSQP_INF where there is no conflict);
    variables ``x = (a_0..a_{H-1}, [v_1..v_H, s_1..s_H,] sigma_1..sigma_H, sigma_T, sigma_j)``.
    """

    def __init__(self, c: MPCConfig, horizon: int, dt: float, speed_limit: float) -> None:
        import casadi as ca
        import osqp
        from scipy import sparse

        h = horizon
        p = ca.SX.sym("p", h + 3)
        v0, a_prev, v_ref, d = p[0], p[1], p[2], p[3:]
        a_prev = ca.fmin(ca.fmax(a_prev, c.a_min), c.a_max)  # an out-of-bounds a_{-1} is clipped
        a = ca.SX.sym("a", h)
        sig = ca.SX.sym("sig", h)
        sig_t = ca.SX.sym("sig_T")
        sig_j = ca.SX.sym("sig_j")
        rows: list[tuple[Any, Any, Any]] = []  # (g(x, p), lower, upper): lower <= g <= upper, g linear in x
        if c.condensed:
            v_list, s_list = [], []
            vk, sk = v0, 0
            for k in range(h):  # exact double-integrator steps; states become affine maps of a
                sk = sk + vk * dt + 0.5 * a[k] * dt**2
                vk = vk + a[k] * dt
                v_list.append(vk)
                s_list.append(sk)
            v, s = ca.vertcat(*v_list), ca.vertcat(*s_list)
            x = ca.vertcat(a, sig, sig_t, sig_j)
        else:
            v = ca.SX.sym("v", h)
            s = ca.SX.sym("s", h)
            x = ca.vertcat(a, v, s, sig, sig_t, sig_j)
            for k in range(h):
                vp, sp = (v0, 0) if k == 0 else (v[k - 1], s[k - 1])
                rows.append((v[k] - vp - a[k] * dt, 0, 0))
                rows.append((s[k] - sp - vp * dt - 0.5 * a[k] * dt**2, 0, 0))
        t_stop = speed_limit / (2.0 * c.terminal_decel)  # v^2 / (2b) <= v t_stop for 0 <= v <= speed_limit
        for k in range(h):
            rows.append((a[k], c.a_min, c.a_max))
        rows.append((a[0] - sig_j, -OSQP_INF, a_prev + c.j_max * dt))
        rows.append((a[0] + sig_j, a_prev - c.j_max * dt, OSQP_INF))
        for k in range(1, h):
            rows.append((a[k] - a[k - 1], -c.j_max * dt, c.j_max * dt))
        # the hard bound is the legal limit, which t_stop is valid for; the cruise speed enters as v_ref only
        v_cap = ca.fmax(speed_limit + c.speed_tolerance, v0)  # a = 0 is always feasible
        for k in range(h):
            rows.append((v[k], 0, v_cap))
        for k in range(h):
            rows.append((s[k] - sig[k], -OSQP_INF, d[k] - c.min_gap))
        rows.append((s[h - 1] + t_stop * v[h - 1] - sig_t, -OSQP_INF, d[h - 1] - c.min_gap))
        slacks = ca.vertcat(sig, sig_t, sig_j)
        for k in range(slacks.shape[0]):
            rows.append((slacks[k], 0, OSQP_INF))

        jerk = ca.vertcat(a[0] - a_prev, a[1:] - a[:-1]) / dt
        cost = (
            c.w_speed * ca.sumsqr(v - v_ref)
            + c.w_accel * ca.sumsqr(a)
            + c.w_jerk * ca.sumsqr(jerk)
            + c.w_slack * ca.sum1(slacks)
            + c.w_slack_quad * ca.sumsqr(slacks)
        )
        g = ca.vertcat(*[r[0] for r in rows])
        lo = ca.vertcat(*[r[1] for r in rows])
        hi = ca.vertcat(*[r[2] for r in rows])
        hess, grad = ca.hessian(cost, x)
        jac = ca.jacobian(g, x)
        if any(ca.depends_on(m, z) for m in (hess, jac) for z in (x, p)):
            raise AssertionError("the MPC problem is not a QP with constant P and A")
        zero = ca.DM.zeros(x.shape[0])
        g0 = ca.substitute(g, x, zero)
        # dense outputs: vectors() evaluates into numpy buffers of every entry
        self.qlu = ca.Function("qlu", [p], [ca.densify(z) for z in (ca.substitute(grad, x, zero), lo - g0, hi - g0)])
        # d(q, l, u) / d(D'_1..D'_H): constant, as D' enters the stop bounds additively. Kept as
        # (entries that depend on D', their Jacobian rows [r, H]) for each of q, l, u.
        jacs = [ca.jacobian(z, d) for z in self.qlu(p)]
        if any(ca.depends_on(j, p) for j in jacs):
            raise AssertionError("the QP data is not affine in the conflict distances D'")
        jacs = [np.asarray(j) for j in ca.Function("dqlu", [p], jacs)(ca.DM.zeros(p.shape[0]))]
        self.d_qlu = [(np.flatnonzero(j.any(axis=1)), j[j.any(axis=1)]) for j in jacs]
        hess_dm, jac_dm = ca.Function("mats", [p], [hess, jac])(ca.DM.zeros(p.shape[0]))
        self.P = sparse.triu(sparse.csc_matrix(hess_dm.sparse()), format="csc")
        self.A = sparse.csc_matrix(jac_dm.sparse())
        self._p_full = sparse.csc_matrix(hess_dm.sparse())  # both triangles, for the KKT system
        self._a_rows = self.A.tocsr()
        self.n, self.m, self.n_param = self.A.shape[1], self.A.shape[0], p.shape[0]
        self._evaluators: dict[int, tuple[Any, ...]] = {}  # map size -> (args, results, evaluate, buffer)
        q0, l0, u0 = (np.asarray(z).ravel() for z in self.qlu(ca.DM.zeros(p.shape[0])))
        self.solver = osqp.OSQP()
        self.solver.setup(
            self.P, q0, self.A, l0, u0,
            eps_abs=c.eps_abs, eps_rel=c.eps_rel, max_iter=c.max_iter, polishing=c.polish,
            warm_starting=True,  # cold starts are explicit (reset), so a refine pass can continue
            adaptive_rho_interval=25,  # fixed, so the iterates do not depend on timing
            check_dualgap=False,  # the duality-gap test stalls near-degenerate stops (max_iter)
            verbose=False,
        )  # fmt: skip
        self.solved = int(osqp.SolverStatus.OSQP_SOLVED)
        # The wrapper's solve / update / update_settings spend ~20-30 us a call building result
        # namespaces and re-reading constants (5 % of a solve, BENCHMARKS.md); its extension
        # object answers the same calls on the same C solver, so iterates are bit-identical. Used
        # when this osqp exposes it (1.x), else the public API.
        ext = getattr(self.solver, "_solver", None)
        needed = ("solve", "update_data_vec", "update_settings", "info", "solution")
        self._ext = ext if ext is not None and all(hasattr(ext, a) for a in needed) else None
        self._infty = float(self.solver.constant("OSQP_INFTY"))
        self._x0, self._y0 = np.zeros(self.n), np.zeros(self.m)
        # tolerances of the continued passes when polishing fails: sqrt(10) apart, down to eps_refine
        start = max(c.eps_abs, c.eps_rel)
        steps = max(int(math.ceil(2 * math.log10(start / c.eps_refine) - 1e-9)), 0) if start > c.eps_refine else 0
        self.ladder = [max(start * 10 ** (-0.5 * (i + 1)), c.eps_refine) for i in range(steps)]

    def vectors(self, params: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``params [B, n_param]`` -> ``q [B, n]``, ``l, u [B, m]`` (C-contiguous rows, as OSQP reads them).

        CasADi evaluates chunks of ``VECTOR_CHUNKS`` rows (the last one padded) straight into numpy
        buffers (``Function.buffer``): no DM is built, and the few map sizes are built once (a map
        per batch size, which closed loop changes every step, costs more than the padding).
        """
        b, largest = params.shape[0], VECTOR_CHUNKS[-1]
        out = (np.empty((b, self.n)), np.empty((b, self.m)), np.empty((b, self.m)))
        for start in range(0, b, largest):
            rows = params[start : start + largest]
            r = rows.shape[0]
            args, results, evaluate = self._evaluator(next(size for size in VECTOR_CHUNKS if size >= r))
            args[:r] = rows
            args[r:] = rows[0]  # padding: any valid row, its outputs are dropped
            evaluate()
            for z, res in zip(out, results):
                z[start : start + r] = res[:r]
        return out

    def _evaluator(self, size: int) -> tuple[np.ndarray, tuple[np.ndarray, ...], Any]:
        """(argument buffer ``[size, n_param]``, result buffers ``[size, n | m]``, evaluate) of one map size."""
        evaluator = self._evaluators.get(size)
        if evaluator is None:
            # CasADi's column-major [k, size] is the row-major [size, k] of these arrays
            buffer, evaluate = (self.qlu if size == 1 else self.qlu.map(size)).buffer()
            args = np.zeros((size, self.n_param))
            results = (np.zeros((size, self.n)), np.zeros((size, self.m)), np.zeros((size, self.m)))
            buffer.set_arg(0, memoryview(args))
            for i, z in enumerate(results):
                buffer.set_res(i, memoryview(z))
            evaluator = self._evaluators[size] = (args, results, evaluate, buffer)  # the buffer lives on
        return evaluator[:3]

    def sensitivity(
        self, x: np.ndarray, y: np.ndarray, lo: np.ndarray, hi: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``d x[0] / d (q, l, u)`` at the solution ``(x, y)`` of the QP with bounds ``lo, hi``.

        Active set: the equality rows and every row whose multiplier is nonzero (``y > 0``: upper,
        ``y < 0``: lower) and whose bound is met within ``KKT_ACTIVE_TOL``. With ``A_a`` its rows and
        ``b_a`` their bounds, ``x`` solves ``[P A_a'; A_a 0] [x; y_a] = [-q; b_a]``, so one solve of
        that symmetric system with right-hand side ``[e_0; 0]`` gives ``[w; z]``: ``d x_0 / d q = -w``,
        ``d x_0 / d b_a = z`` (an equality row's ``z`` goes to ``u``, its ``l`` gets 0). The system
        is factorised with ``-KKT_REG`` on the dual diagonal (it is singular when the active rows are
        dependent, e.g. once the ego is stopped) and refined against the exact one; dependent rows
        then share their sensitivity (exact for bound changes that keep them consistent).
        """
        from scipy import sparse
        from scipy.sparse.linalg import splu

        ax = self._a_rows @ x
        scale = KKT_ACTIVE_TOL * np.maximum(1.0, np.abs(np.where(y > 0, hi, lo)))
        eq = lo == hi
        upper = ~eq & (y > 0) & (hi < OSQP_INF) & (hi - ax <= scale)
        lower = ~eq & (y < 0) & (lo > -OSQP_INF) & (ax - lo <= scale)
        act = np.flatnonzero(eq | upper | lower)
        rows = self._a_rows[act]
        k = act.size
        kkt = sparse.bmat([[self._p_full, rows.T], [rows, None]], format="csc")
        reg = sparse.diags(np.r_[np.zeros(self.n), np.full(k, KKT_REG)], format="csc")
        lu = splu((kkt - reg).tocsc())
        rhs = np.zeros(self.n + k)
        rhs[0] = 1.0
        sol = lu.solve(rhs)
        for _ in range(20):  # iterative refinement: removes the regularisation
            res = rhs - kkt @ sol
            if np.abs(res).max() <= 1e-14 * (1.0 + np.abs(sol).max()):
                break
            sol += lu.solve(res)
        w, z = sol[: self.n], sol[self.n :]
        dl, du = np.zeros(self.m), np.zeros(self.m)
        du[act] = np.where(lower[act], 0.0, z)
        dl[act] = np.where(lower[act], z, 0.0)
        return -w, dl, du

    def reset(self) -> None:
        """Next solve starts from x = 0, y = 0."""
        self.solver.warm_start(x=self._x0, y=self._y0)

    def set_vectors(self, q: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> None:
        """The next solve's ``q [n]``, ``l, u [m]`` (bounds clipped to OSQP's infinity, as ``OSQP.update`` does)."""
        if self._ext is None:
            self.solver.update(q=q, l=lo, u=hi)
            return
        lo, hi = np.maximum(lo, -self._infty), np.minimum(hi, self._infty)
        if self._ext.update_data_vec(q=q, l=lo, u=hi) != 0:
            raise RuntimeError("OSQP rejected the new problem data")

    def set_tolerance(self, eps_abs: float, eps_rel: float) -> None:
        """ADMM tolerances of the next solves."""
        if self._ext is None:
            self.solver.update_settings(eps_abs=eps_abs, eps_rel=eps_rel)
            return
        settings = self.solver.settings
        settings.eps_abs, settings.eps_rel = eps_abs, eps_rel
        if self._ext.update_settings(settings) != 0:
            raise RuntimeError("OSQP rejected the new tolerances")

    def run(self) -> _Result:
        """One OSQP solve from the current iterate."""
        if self._ext is None:
            res = self.solver.solve(raise_error=False)
            info, x, y = res.info, res.x, res.y
        else:
            self._ext.solve()
            info, solution = self._ext.info, self._ext.solution
            x, y = solution.x, solution.y  # copies (the extension returns owned arrays)
        return _Result(x=x, y=y, status=int(info.status_val), polish_status=int(info.status_polish),
                       prim_res=float(info.prim_res), dual_res=float(info.dual_res),
                       run_time=float(info.run_time), iterations=int(info.iter))


@dataclass(frozen=True)
class _Result:
    """What the MPC reads of one OSQP solve."""

    x: np.ndarray  # [n] primal solution
    y: np.ndarray  # [m] multipliers
    status: int  # OSQP status_val
    polish_status: int  # 1: polishing succeeded
    prim_res: float
    dual_res: float
    run_time: float  # [s]
    iterations: int


class MPCPlanner(Planner):
    """Longitudinal MPC: track the cruise speed, stay behind every predicted conflict (time-indexed, soft).

    State ``(s, v)``: ego front-bumper displacement from now (m) and speed; input ``a_k``; exact
    double-integrator steps of ``dt = road.dt`` over ``H = T`` steps (the prediction length):
    ``s_{k+1} = s_k + v_k dt + a_k dt^2 / 2``, ``v_{k+1} = v_k + a_k dt``. Minimise

    ``sum_k w_v (v_k - v_ref)^2 + w_a a_k^2 + w_j ((a_k - a_{k-1}) / dt)^2 + sum_i w_s sigma_i + w_s2 sigma_i^2``

    subject to ``a_min <= a_k <= a_max``, ``|a_k - a_{k-1}| <= j_max dt`` (the first step soft with
    ``sigma_j``, ``a_{-1}`` = ego's last acceleration clipped into bounds), ``0 <= v_k <= max(v_limit +
    tol, v_0)`` and, with ``D_t`` the closest conflict over agents and samples at step ``t`` (0 = now)
    and ``D'_t = min_{t' <= t} D_{t'}`` (sticky: once predicted in the path, a point blocks the rest of
    the horizon), ``s_t <= D'_t - min_gap + sigma_t`` for ``t = 1..H`` and the linear terminal row
    ``s_H + t_stop v_H <= D'_H - min_gap + sigma_T``, ``t_stop = v_limit / (2 b)``: since
    ``v^2 / (2b) <= v t_stop`` for ``0 <= v <= v_limit`` the ego can still stop before the conflict
    braking at ``b``. Rows with ``D'_t`` = NO_CONFLICT are inactive (infinite bound). Returns ``a_0``.
    ``v_ref = road.target_speed`` (the cruise speed, by default the limit) is a parameter of the cost
    only: the speed bound and ``t_stop`` stay at the legal limit, so one QP per limit serves every
    cruise speed and the terminal row stays valid for every speed the bound admits.

    Solver: the states are kept with dynamics rows (sparse KKT; on the condensed, dense form OSQP
    needs more iterations and more time, see ``benchmarks/mpc.py``). Each scene is solved
    at ``eps_abs``/``eps_rel`` and polished; the polished solution is taken when its residuals are
    below ``polish_tol`` (OSQP's own "success" only means it beat the ADMM residuals, which a wrong
    active set can do at a loose tolerance). Otherwise the solve continues from its iterate with
    tolerances ``sqrt(10)`` tighter per pass, polishing after each; the ``eps_refine`` pass is final.
    A failed solve (not ``solved``, or NaN), a non-finite ego state or ``T = 0`` returns ``a_min``,
    reported as an internal fallback (``plan_report``, ``stats().internal_fallbacks``). Identical
    QP parameter rows in a batch are solved once, and a row solved in an earlier call is answered
    from a memo (``memo_rows``). ``stats()`` is an :class:`MPCStats`.

    ``control_gradient(inp)`` gives ``d a_0 / d futures`` ``[B, N, K, T, 2]`` from the KKT system of
    the solution's active set (one solve and one sparse KKT solve per scene);
    ``stats().gradient_fallbacks`` counts the scenes whose gradient is zero because the solve or
    the sensitivity failed.

    Example:
        >>> planner = MPCPlanner(w_jerk=0.05)
        >>> accel = planner.plan(inp)  # [B] m/s^2
    """

    differentiable: ClassVar[bool] = False
    honours_cruise_speed: ClassVar[bool] = True
    stats_type: ClassVar[type[PlannerStats]] = MPCStats

    def __init__(self, config: MPCConfig | None = None, **overrides: Any) -> None:
        self.config = MPCConfig(**{**asdict(config or MPCConfig()), **overrides})
        self._qps: dict[tuple[int, float, float], _QP] = {}
        self._memo: dict[tuple[tuple[int, float, float], bytes], float] = {}

    def spec(self) -> dict[str, Any]:
        return {"name": "mpc", "config": asdict(self.config)}

    def __reduce__(self) -> tuple[Any, ...]:
        # CasADi and OSQP objects do not pickle: a copy is rebuilt from the config (statistics start at 0)
        return type(self), (self.config,)

    def qp(self, horizon: int, dt: float, speed_limit: float) -> _QP:
        """The cached QP of one (horizon, dt, speed limit), built on first use."""
        key = (int(horizon), float(dt), float(speed_limit))
        qp = self._qps.get(key)
        if qp is None:
            qp = self._qps[key] = _QP(self.config, *key)
        return qp

    def parameters(self, inp: PlannerInput) -> np.ndarray:
        """QP parameters ``[B, H + 3]`` float64: ``v0, a_prev, v_ref, D'_1..D'_H`` (see ``_QP``)."""
        with torch.no_grad():
            b, horizon = inp.batch_size, inp.futures.shape[3]
            gaps = conflict_gaps(inp, self.config.lateral_margin).to(torch.float64)
            if gaps.numel():
                d = gaps.flatten(1, 2).amin(dim=1)  # [B, T+1] closest conflict per step
            else:
                d = torch.full((b, horizon + 1), NO_CONFLICT, dtype=torch.float64)
            d = torch.cummin(d, dim=1).values[:, 1:]  # sticky D'_1..D'_H
            d = torch.where(d >= NO_CONFLICT, torch.full_like(d, OSQP_INF), d)
            ego = inp.ego.detach().to(torch.float64)
            v_ref = torch.full_like(ego[:, 1], inp.road.target_speed)
            head = torch.stack([ego[:, 1].clamp_min(0.0), ego[:, 2], v_ref], 1)
            return torch.cat([head, d], dim=1).cpu().numpy()

    @torch.no_grad()
    def compute_plan(self, inp: PlannerInput) -> Tensor:
        """inp -> ``[B]`` acceleration (m/s^2), dtype of ``inp.futures``; a failed solve gives ``a_min``."""
        c = self.config
        b, horizon = inp.batch_size, inp.futures.shape[3]
        out = np.full(b, c.a_min)
        ok = self._solvable(inp)
        self.record_fallbacks(np.flatnonzero(~ok))
        idx = np.flatnonzero(ok)
        if idx.size:
            qp = self.qp(horizon, inp.road.dt, inp.road.speed_limit)
            # Scenes with identical QP parameters (v0, a_prev, v_ref, D') have one answer: solve each
            # distinct row once. Counterfactual batches collapse ~25x (most agents change no D').
            params, inverse = np.unique(self.parameters(inp.index(torch.as_tensor(idx))), axis=0,
                                        return_inverse=True)
            inverse = inverse.reshape(-1)
            a0, failed = self._first_controls(qp, params, (horizon, float(inp.road.dt), float(inp.road.speed_limit)))
            out[idx] = a0[inverse]
            self.record_fallbacks(idx[failed[inverse]])
        return torch.as_tensor(out, dtype=inp.futures.dtype)

    def _first_controls(self, qp: _QP, params: np.ndarray,
                        key: tuple[int, float, float]) -> tuple[np.ndarray, np.ndarray]:
        """Distinct parameter rows ``[R, H + 3]`` -> (first controls ``[R]``, failed ``[R]`` bool).

        Rows answered before come from the memo (failed solves are never kept); the rest are solved.
        """
        limit = self.config.memo_rows
        a0 = np.empty(len(params))
        failed = np.zeros(len(params), dtype=bool)
        keys = [(key, row.tobytes()) for row in params] if limit else []
        todo = [j for j in range(len(params)) if not limit or keys[j] not in self._memo]
        for j in set(range(len(params))) - set(todo):
            a0[j] = self._memo[keys[j]]
        self.record(memo_hits=len(params) - len(todo))
        if todo:
            q, lo, hi = qp.vectors(params[todo])
            for i, j in enumerate(todo):
                a0[j], res = self._solve(qp, q[i], lo[i], hi[i])
                failed[j] = res is None
                if limit and not failed[j]:
                    if len(self._memo) >= limit:
                        self._memo.clear()
                    self._memo[keys[j]] = a0[j]
        return a0, failed

    def compute_control_gradient(self, inp: PlannerInput) -> Tensor:
        """``d a_0 / d futures``: ``[B, N, K, T, 2]``, dtype of ``inp.futures`` (the adjoint of ``plan``).

        Each scene is solved as in ``plan`` (counted in ``solves``), then differentiated once:
        ``_QP.sensitivity`` solves the KKT system of the solution's active set for ``d a_0 / d (q,
        l, u)``, which the constant Jacobian ``d (q, l, u) / d D'`` of the QP data turns into ``d a_0
        / d D'_t`` (``t = 1..H``; ``D'_t`` is the bound of stop row ``t`` and, for ``t = H``, of the
        terminal row too). ``D'_t = min_{t' <= t} min_{n, k} gap[n, k, t']`` has derivative 1 in the
        x coordinate of the point attaining it (the first argmin at ties: earliest ``t'``, then
        lowest ``n``, then ``k``) and 0 in every other coordinate, so each future point collects
        ``d a_0 / d D'_t`` of every ``t`` it attains. The y coordinates only move a point in or out
        of the lateral band: 0 almost everywhere. A ``D'_t`` attained by a current position (step 0,
        not a future) gives nothing; masked agents, non-conflicting points and ``D'_t`` = NO_CONFLICT
        get 0. This is the gradient of the piecewise-smooth ``plan`` wherever ``plan`` is
        differentiable (unique argmins, strict complementarity), a one-sided derivative at its kinks
        (e.g. a tie, a static agent whose current position attains every ``D'_t``). The clip of
        ``a_0`` into ``[a_min, a_max]`` is not differentiated (the QP's own bounds keep it inside).

        Cost: ``plan`` plus one sparse LU of the active-set KKT system (``n + |active|`` ~ 250 at
        T = 30, ~1 ms) per scene. A scene whose solve fails (see ``plan``), whose ego state is not
        finite or whose sensitivity fails or is not finite gets a zero gradient, counted in
        ``gradient_fallbacks`` (not ``internal_fallbacks``, which counts ``plan``'s).
        """
        b, n, k, horizon = inp.futures.shape[:4]
        grad = np.zeros((b, n, k, horizon, 2))
        ok = self._solvable(inp)
        self.record(gradient_fallbacks=int((~ok).sum()))
        idx = np.flatnonzero(ok)
        if idx.size:
            sub = inp.index(torch.as_tensor(idx))
            qp = self.qp(horizon, inp.road.dt, inp.road.speed_limit)
            q, lo, hi = qp.vectors(self.parameters(sub))
            src_nk, src_t = self._conflict_sources(sub)  # [b', H]: the point attaining each D'_t
            for j, i in enumerate(idx):
                _, res = self._solve(qp, q[j], lo[j], hi[j])
                d_bound = None if res is None else self._bound_sensitivity(qp, res, lo[j], hi[j])
                if d_bound is None:
                    self.record(gradient_fallbacks=1)
                    continue
                use = src_t[j] >= 1  # a D'_t attained by a future point (step 0 = now is no future)
                flat = grad[i, ..., 0].reshape(n * k, horizon)  # view
                np.add.at(flat, (src_nk[j, use], src_t[j, use] - 1), d_bound[use])
        return torch.as_tensor(grad, dtype=inp.futures.dtype)

    def _solvable(self, inp: PlannerInput) -> np.ndarray:
        """``[B]`` bool: the scene can be sent to OSQP (finite ego state, a horizon of at least one step)."""
        ok = np.isfinite(inp.ego.detach().to(torch.float64).cpu().numpy()).all(axis=1)
        return ok & (inp.futures.shape[3] > 0)

    def _conflict_sources(self, inp: PlannerInput) -> tuple[np.ndarray, np.ndarray]:
        """For each ``D'_t`` (``t = 1..H``): flat agent-sample index and step of the point attaining it.

        ``[B, H]`` int each; the step is -1 where ``D'_t`` is NO_CONFLICT (no point attains it).
        """
        with torch.no_grad():
            gaps = conflict_gaps(inp, self.config.lateral_margin).to(torch.float64).cpu().numpy()
        b, horizon = inp.batch_size, inp.futures.shape[3]
        nk_src = np.zeros((b, horizon), dtype=np.int64)
        t_src = np.full((b, horizon), -1, dtype=np.int64)
        if gaps.size == 0:
            return nk_src, t_src
        gaps = gaps.reshape(b, -1, horizon + 1)
        step_min = gaps.min(axis=1)  # [B, T+1] D_t
        step_arg = gaps.argmin(axis=1)  # first (n, k) at ties
        rows = np.arange(b)
        best, best_t = step_min[:, 0].copy(), np.zeros(b, dtype=np.int64)
        for t in range(1, horizon + 1):
            closer = step_min[:, t] < best  # strict: the earliest step wins a tie
            best = np.where(closer, step_min[:, t], best)
            best_t = np.where(closer, t, best_t)
            hit = best < NO_CONFLICT
            t_src[:, t - 1] = np.where(hit, best_t, -1)
            nk_src[:, t - 1] = step_arg[rows, best_t]
        return nk_src, t_src

    def _bound_sensitivity(self, qp: _QP, res: _Result, lo: np.ndarray, hi: np.ndarray) -> np.ndarray | None:
        """``d a_0 / d D'_1..D'_H`` ``[H]`` at the solution ``res``, ``None`` when it fails."""
        try:
            x, y = np.array(res.x, dtype=np.float64), np.array(res.y, dtype=np.float64)
            d_qlu = qp.sensitivity(x, y, lo, hi)
            # chain rule through the entries of (q, l, u) that depend on D'
            d_bound = sum(dv[rows] @ jac for dv, (rows, jac) in zip(d_qlu, qp.d_qlu))
        except Exception:  # noqa: BLE001 - a failed sensitivity is a zero gradient, never an exception
            return None
        return d_bound if np.isfinite(d_bound).all() else None

    def _solve(self, qp: _QP, q: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> tuple[float, _Result | None]:
        """One scene: (first control, OSQP result); a failed solve gives ``(a_min, None)``."""
        c = self.config
        self.record(solves=1)
        try:
            if not c.warm_start:
                qp.reset()
            qp.set_vectors(q, lo, hi)
            res = self._pass(qp)
            if c.polish and res.status == qp.solved and not self._polished(res):
                try:  # continue from the iterate with tighter tolerances, polishing after each pass
                    for eps in qp.ladder:
                        qp.set_tolerance(eps, eps)
                        res = self._pass(qp)
                        if res.status != qp.solved or self._polished(res):
                            break
                finally:
                    qp.set_tolerance(c.eps_abs, c.eps_rel)
            a0 = float(res.x[0])
            if res.status == qp.solved and math.isfinite(a0):
                return min(max(a0, c.a_min), c.a_max), res
        except Exception:  # noqa: BLE001 - a solver error is a failed solve, never an exception
            pass
        qp.reset()  # a failed iterate must not seed the next scene
        return c.a_min, None

    def _pass(self, qp: _QP) -> _Result:
        res = qp.run()
        self.record(solver_s=res.run_time, iterations=res.iterations)
        return res

    def _polished(self, res: _Result) -> bool:
        # OSQP calls polishing successful when it beats the ADMM residuals, which at a loose
        # tolerance a wrong active set can do; a right one leaves residuals at round-off.
        tol = self.config.polish_tol
        return res.polish_status == 1 and res.prim_res <= tol and res.dual_res <= tol
