"""Closed-loop evaluation with a learned checkpoint: the reference sampling path against the fast one.

    python benchmarks/eval.py [--models r2p2,attention] [--planners idm,stopper,mpc] [--k 1,5]
                              [--episodes 50] [--seed 0] [--repeats 1]

Both sides are ``capo.evaluate.run_episodes`` on the same paired test episodes of the jaywalk
scenario, one torch thread as in a grid worker (``capo.grid.cells.CELL_THREADS``), in one process.
Reference: ``fast_sampling = False`` on the predictor (today's path before the compiled kernels: the
scripted R2P2 decoder, torch's GRU modules, the whole noise array). Fast: ``fast_sampling = True``
(``capo.predictors.native``: the same kernels, the arithmetic between them compiled; the noise of
the valid agents only). Prints each side's wall and process CPU time, their ratios and the
predictor's share of the wall time, and asserts that the episode rows are equal float for float
(every field except the wall-time field ``planner_ms``). The machine may be shared: the CPU-time
ratio, measured side by side, is the number to read; ``--repeats`` alternates the two sides.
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
from capo.predictors import native  # noqa: E402
from capo.predictors.checkpoint import load_predictor  # noqa: E402
from capo.registry import make_planner  # noqa: E402
from capo.scenarios import scenario_config  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
CHECKPOINTS = {"r2p2": "idm-nll-s0", "attention": "idm-attention-s0"}  # results/paper/checkpoints


class _TimedSample:
    """Wraps a predictor's ``sample`` and sums its wall time."""

    def __init__(self, model: torch.nn.Module) -> None:
        self.model, self.seconds = model, 0.0
        self._sample = model.sample
        model.sample = self  # type: ignore[method-assign]

    def __call__(self, batch, k: int) -> torch.Tensor:  # noqa: ANN001 - SceneBatch
        start = time.perf_counter()
        out = self._sample(batch, k)
        self.seconds += time.perf_counter() - start
        return out


def same_rows(a: list[dict], b: list[dict]) -> bool:
    """Rows equal float for float (NaN equals NaN), the wall-time field ``planner_ms`` aside."""
    def same(x: object, y: object) -> bool:
        return x == y or (isinstance(x, float) and isinstance(y, float) and math.isnan(x) and math.isnan(y))

    return len(a) == len(b) and all(ra.keys() == rb.keys() and all(same(ra[k], rb[k]) for k in ra if k != "planner_ms")
                                    for ra, rb in zip(a, b))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--models", default="r2p2,attention", help=f"of {', '.join(CHECKPOINTS)}")
    ap.add_argument("--planners", default="idm,stopper,mpc")
    ap.add_argument("--k", default="1,5", help="samples per agent, comma-separated")
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--repeats", type=int, default=1, help="runs of each side, alternated")
    args = ap.parse_args()
    torch.set_num_threads(CELL_THREADS)
    if not native.available():
        raise SystemExit("the compiled kernels are not available here (no C compiler, or CAPO_NATIVE=0)")
    cfg = scenario_config("jaywalk", "test")
    seeds = episode_seeds(args.seed, args.episodes)
    print(f"{args.episodes} episodes, {CELL_THREADS} torch thread(s), load average {os.getloadavg()[0]:.1f}")
    for name in args.models.split(","):
        checkpoint = next((ROOT / "results/paper/checkpoints").glob(f"{CHECKPOINTS[name]}-*.safetensors"))
        model = load_predictor(checkpoint, scenario=cfg)
        timer = _TimedSample(model)
        for k in (int(x) for x in args.k.split(",")):
            for planner in args.planners.split(","):
                label = f"[{name} {checkpoint.stem.rsplit('-', 1)[0]} {planner} K={k}]"
                rows: dict[bool, list[dict]] = {}
                wall, cpu, share = {False: 0.0, True: 0.0}, {False: 0.0, True: 0.0}, {False: 0.0, True: 0.0}
                for _ in range(args.repeats):
                    for fast in (False, True):
                        model.fast_sampling = fast
                        timer.seconds = 0.0
                        start, cpu0 = time.perf_counter(), time.process_time()
                        rows[fast] = run_episodes(cfg, make_planner(planner), model, seeds, k)
                        wall[fast] += time.perf_counter() - start
                        cpu[fast] += time.process_time() - cpu0
                        share[fast] += timer.seconds
                equal = same_rows(rows[False], rows[True])
                steps = sum(r["steps"] for r in rows[True])
                print(f"{label} {steps} episode-steps; rows equal float for float: {equal}")
                for fast, side in ((False, "reference"), (True, "fast     ")):
                    n = args.repeats
                    print(f"{label} {side} wall {wall[fast] / n:7.2f} s  cpu {cpu[fast] / n:7.2f} s"
                          f"  predictor {100 * share[fast] / wall[fast]:4.1f} % of wall")
                print(f"{label} ratio reference / fast: cpu {cpu[False] / cpu[True]:.2f}x, "
                      f"wall {wall[False] / wall[True]:.2f}x", flush=True)
                assert equal, f"{label}: the fast path changed the rows"


if __name__ == "__main__":
    main()
