"""An MPC closed-loop evaluation with OSQP's extension object (the planner's default) against OSQP's Python wrapper.

    python benchmarks/mpc_closed_loop.py [--checkpoint CKPT] [--episodes 100] [--repeat 1]

Same checkpoint, same test episodes, one process, one thread, the two paths alternating;
prints each wall time, the ratio, and whether the episode rows are identical (they must be:
the same C solver gets the same data). The default checkpoint is the paper store's mpc
``grad_true`` seed-0 model, whose crawling ego runs every episode to its time limit (the
largest evaluation stage of the paper preset).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from typing import Any

import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

import planners.mpc as mpc  # noqa: E402
from capo.evaluate import episode_seeds, road_spec, run_episodes  # noqa: E402
from capo.predictors.build import build_predictor  # noqa: E402
from capo.scenarios import scenario_config  # noqa: E402

DEFAULT_CHECKPOINT = os.path.join(ROOT, "results/paper/checkpoints/mpc-grad_true-s0-d3587ee253afc2a3.safetensors")


def evaluate(checkpoint: str, episodes: int, wrapper: bool) -> tuple[float, list[dict[str, Any]]]:
    """Wall seconds and the rows (without the timing column) of one evaluation."""
    cfg = scenario_config("jaywalk", "test")
    road = road_spec(cfg)
    planner = mpc.MPCPlanner()
    if wrapper:  # build the QP now and send its solves through osqp.OSQP's public methods
        planner.qp(cfg.future_steps, road.dt, road.speed_limit)._ext = None
    predictor = build_predictor(checkpoint, cfg, seed=10)
    start = time.perf_counter()
    rows = run_episodes(cfg, planner, predictor, episode_seeds(10, episodes), 1)
    wall = time.perf_counter() - start
    assert len(planner._qps) == 1, "the evaluation built another QP than the one timed"
    return wall, [{k: v for k, v in r.items() if k != "planner_ms"} for r in rows]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", default=DEFAULT_CHECKPOINT)
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--repeat", type=int, default=1, help="timings are the best of this many runs per path")
    args = ap.parse_args()
    best = {True: float("inf"), False: float("inf")}
    rows: dict[bool, list[dict[str, Any]]] = {}
    for _ in range(args.repeat):
        for wrapper in (True, False):
            wall, rows[wrapper] = evaluate(args.checkpoint, args.episodes, wrapper)
            best[wrapper] = min(best[wrapper], wall)
            print(f"  {'wrapper  ' if wrapper else 'extension'} {wall:7.1f} s", flush=True)
    print(f"{args.episodes} episodes, {os.path.basename(args.checkpoint)}: wrapper {best[True]:.1f} s, "
          f"extension {best[False]:.1f} s, ratio wrapper / extension {best[True] / best[False]:.3f}; "
          f"rows identical: {rows[True] == rows[False]}")


if __name__ == "__main__":
    torch.set_num_threads(1)
    main()
