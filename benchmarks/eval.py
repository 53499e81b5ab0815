"""Closed-loop evaluation wall time with a learned R2P2 checkpoint: eager decoder against the scripted one.

    python benchmarks/eval.py [--planners idm,stopper] [--episodes 50] [--checkpoint PATH] [--seed 0]

Both sides are ``capo.evaluate.run_episodes`` on the same paired test episodes of the jaywalk
scenario, one torch thread as in a grid worker (``capo.grid.cells.CELL_THREADS``), in one process.
Old path: ``R2P2Predictor.scripted = False``, the eager ``decode_steps`` loop (per step the same
operations, in the same order, as the sampler before the scripted copy); new path: the TorchScript
copy. Prints each side's wall time and the process's CPU time (which other processes on a shared
machine inflate far less than the wall time), their ratios, the share of the wall time spent in the
predictor's ``sample``, and whether the episode rows are equal float for float (all fields except
the wall-time field ``planner_ms``). The machine may be shared: the ratios, measured side by side,
are the numbers to read, the CPU-time one first.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from capo.evaluate import episode_seeds, run_episodes  # noqa: E402
from capo.grid.cells import CELL_THREADS  # noqa: E402
from capo.predictors.checkpoint import load_predictor  # noqa: E402
from capo.predictors.r2p2 import R2P2Predictor  # noqa: E402
from capo.registry import make_planner  # noqa: E402
from capo.scenarios import scenario_config  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


class _TimedSample:
    """Wraps a predictor's ``sample`` and sums its wall time."""

    def __init__(self, model: R2P2Predictor) -> None:
        self.model, self.seconds = model, 0.0
        self._sample = model.sample
        model.sample = self  # type: ignore[method-assign]

    def __call__(self, batch, k: int) -> torch.Tensor:  # noqa: ANN001 - SceneBatch
        start = time.perf_counter()
        out = self._sample(batch, k)
        self.seconds += time.perf_counter() - start
        return out


def _same_rows(a: list[dict], b: list[dict]) -> bool:
    def same(x: object, y: object) -> bool:
        return x == y or (isinstance(x, float) and isinstance(y, float) and math.isnan(x) and math.isnan(y))

    return len(a) == len(b) and all(ra.keys() == rb.keys() and all(same(ra[k], rb[k]) for k in ra if k != "planner_ms")
                                    for ra, rb in zip(a, b))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--planners", default="idm,stopper")
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--checkpoint", default="")
    args = ap.parse_args()
    torch.set_num_threads(CELL_THREADS)
    checkpoint = args.checkpoint or str(next((ROOT / "results/paper/checkpoints").glob("idm-nll-s0-*.safetensors")))
    cfg = scenario_config("jaywalk", "test")
    model = load_predictor(checkpoint, scenario=cfg)
    if not isinstance(model, R2P2Predictor):
        raise SystemExit(f"{checkpoint} is not an R2P2 checkpoint")
    timer = _TimedSample(model)
    seeds = episode_seeds(args.seed, args.episodes)
    print(f"checkpoint {Path(checkpoint).name}, {args.episodes} episodes, {CELL_THREADS} torch thread(s)")
    for planner in args.planners.split(","):
        rows, walls, cpus, shares = {}, {}, {}, {}
        for scripted in (False, True):
            model.scripted = scripted
            timer.seconds = 0.0
            start, cpu = time.perf_counter(), time.process_time()
            rows[scripted] = run_episodes(cfg, make_planner(planner), model, seeds, 1)
            walls[scripted], cpus[scripted] = time.perf_counter() - start, time.process_time() - cpu
            shares[scripted] = timer.seconds / walls[scripted]
        steps = sum(r["steps"] for r in rows[True])
        print(f"[{planner}] {steps} episode-steps; rows equal float for float: {_same_rows(rows[False], rows[True])}")
        for scripted, name in ((False, "old (eager decoder)   "), (True, "new (scripted decoder)")):
            print(f"[{planner}] {name} wall {walls[scripted]:7.2f} s  cpu {cpus[scripted]:7.2f} s  "
                  f"predictor {100 * shares[scripted]:4.1f} % of wall")
        cpu_ratio, wall_ratio = cpus[False] / cpus[True], walls[False] / walls[True]
        print(f"[{planner}] ratio old / new: cpu {cpu_ratio:.2f}x, wall {wall_ratio:.2f}x")


if __name__ == "__main__":
    main()
