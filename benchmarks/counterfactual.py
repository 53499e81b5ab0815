"""cf_max weights of one batch: the counterfactual engine against one planner call per counterfactual.

    python benchmarks/counterfactual.py [--frames 256] [--k 10] [--planners idm,mpc] [--loop-rows 300]

Frames are recorded from the jaywalk scenario (IDM expert on oracle predictions,
``capo.data.collect``); samples are constant-velocity extrapolations plus a random walk
(0.5 m at the horizon), so no two samples coincide and de-duplication cannot collapse
them trivially. The plain loop calls ``planner.plan`` on one scene per counterfactual
(and per true scene); for slow planners it is timed on ``--loop-rows`` random rows and
extrapolated to all rows (printed as "extrapolated"). Its controls are checked against
the engine's on the rows it ran.

For the MPC it also counts the distinct QP parameter rows (``MPCPlanner.parameters``): what
a planner-side ``plan_many`` that de-duplicates its own problems would have to solve. Each
planner's own statistics (``Planner.stats``) of the engine run are printed too.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from capo.batch import SceneBatch  # noqa: E402
from capo.counterfactual import counterfactual_controls  # noqa: E402
from capo.data import CollectConfig, FrameDataset, collect  # noqa: E402
from capo.predictors.constant_velocity import ConstantVelocityPredictor  # noqa: E402
from capo.registry import make_planner  # noqa: E402
from planners.base import PlannerInput  # noqa: E402
from planners.idm import IDMPlanner  # noqa: E402
from planners.mpc import MPCPlanner  # noqa: E402
from scenarios.jaywalk import JaywalkConfig  # noqa: E402


def frames(n: int, seed: int) -> FrameDataset:
    """At least ``n`` recorded frames (more episodes until there are enough), cut to ``n``."""
    episodes = 3
    while True:
        data = collect(JaywalkConfig(), IDMPlanner(), CollectConfig(episodes=episodes, seed=seed,
                                                                     batch_episodes=episodes))
        if len(data) >= n:
            return data.subset(torch.arange(n))
        episodes *= 2


def noisy_cv_samples(batch: SceneBatch, k: int, seed: int, scale: float = 0.5) -> torch.Tensor:
    """Constant velocity plus a random walk reaching ``scale`` metres std at the horizon: [B, N, K, T, 2]."""
    cv = ConstantVelocityPredictor(JaywalkConfig()).sample(batch, k)
    g = torch.Generator().manual_seed(seed)
    t = cv.shape[3]
    return cv + torch.randn(cv.shape, generator=g).cumsum(dim=3) * scale / t**0.5


def row_input(batch: SceneBatch, b: int, n: int, future: torch.Tensor | None) -> PlannerInput:
    """Scene ``b`` with agent ``n``'s true future := ``future`` (None: the true scene)."""
    fut = batch.agents_future[b].clone()
    if future is not None:
        fut[n] = future
    return PlannerInput(batch.ego[b:b + 1], batch.agents_now[b:b + 1], fut[None, :, None], batch.mask[b:b + 1],
                        batch.road)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=256)
    ap.add_argument("--k", type=int, default=10)
    ap.add_argument("--planners", default="idm,mpc")
    ap.add_argument("--loop-rows", type=int, default=300, help="rows timed in the plain loop of slow planners")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    torch.set_num_threads(1)

    data = frames(args.frames, args.seed)
    batch = data.batch(slice(None))
    samples = noisy_cv_samples(batch, args.k, args.seed)
    valid = batch.mask.nonzero().tolist()
    rows = [(b, -1, -1) for b in range(batch.batch_size)] + [(b, n, k) for b, n in valid for k in range(args.k)]
    print(f"{batch.batch_size} frames, N = {batch.n_agents} slots, {len(valid)} valid agents "
          f"({len(valid) / batch.batch_size:.1f} per frame), K = {args.k}: {len(rows)} planning problems")

    for name in args.planners.split(","):
        planner = make_planner(name)
        planner.plan(row_input(batch, 0, 0, None))  # build solvers outside the timings
        planner.reset_stats()
        t0 = time.perf_counter()
        res = counterfactual_controls(planner, batch, samples)
        engine = time.perf_counter() - t0
        stats = planner.stats()

        full = name == "idm" or len(rows) <= args.loop_rows
        pick = range(len(rows)) if full else np.random.default_rng(args.seed).choice(len(rows), args.loop_rows,
                                                                                     replace=False)
        loop_planner = make_planner(name)
        loop_planner.plan(row_input(batch, 0, 0, None))
        err = 0.0
        t0 = time.perf_counter()
        for i in pick:
            b, n, k = rows[i]
            u = float(loop_planner.plan(row_input(batch, b, n, None if n < 0 else samples[b, n, k]))[0])
            ref = res.u[b] if n < 0 else res.u_cf[b, n, k]
            err = max(err, abs(u - float(ref)))
        loop = (time.perf_counter() - t0) * len(rows) / len(pick)
        how = "measured" if full else f"extrapolated from {len(pick)} rows"
        print(f"\n[{name}] engine {engine:8.3f} s  ({res.planner_calls} calls, {res.unique_rows} unique of "
              f"{res.total_rows} rows)")
        print(f"[{name}] loop   {loop:8.3f} s  ({how}; {1e3 * loop / len(rows):.3f} ms per call)")
        print(f"[{name}] ratio  {loop / engine:8.1f}x   max |u_loop - u_engine| = {err:.2e} m/s^2")
        print(f"[{name}] planner: {stats.calls} calls, {stats.problems} problems, {stats.solves} solves, "
              f"{stats.internal_fallbacks} fallbacks, {stats.ms_per_call:.1f} ms per call")
        if isinstance(planner, MPCPlanner):
            keys = []
            for start in range(0, len(rows), 4096):
                chunk = [row_input(batch, b, n, None if n < 0 else samples[b, n, k])
                         for b, n, k in rows[start:start + 4096]]
                inp = PlannerInput(*(torch.cat([getattr(c, f) for c in chunk]) for f in
                                     ("ego", "agents", "futures", "mask")), batch.road)
                keys.append(planner.parameters(inp))
            distinct = np.unique(np.concatenate(keys), axis=0).shape[0]
            print(f"[{name}] distinct QP parameter rows: {distinct} of {len(rows)} (the MPC solves each distinct "
                  f"row of a call once; the engine's chunks bound how many repeats one call sees)")


if __name__ == "__main__":
    main()
