"""Wall time of one training epoch: cf_max against nll on the same frames, per planner.

    python benchmarks/train.py [--frames 256] [--planners idm,stopper,mpc] [--k 10] [--batch-size 64]

Frames are recorded from the jaywalk scenario (``capo.data.collect``, IDM expert); the
model is a default R2P2. Each measurement is ``capo.train.train`` for one epoch
(``wall_time`` of the log row: the training pass only, held-out scoring excluded) from
the same initial weights. For cf_max the time spent inside the planner (the counterfactual
engine's planner calls) and in drawing the weight samples is reported separately, to say
what dominates.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from typing import Any

import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from benchmarks.counterfactual import frames  # noqa: E402
from capo.objectives import build_objective  # noqa: E402
from capo.predictors.r2p2 import R2P2Predictor  # noqa: E402
from capo.registry import make_planner  # noqa: E402
from capo.train import TrainConfig, train  # noqa: E402
from scenarios.jaywalk import JaywalkConfig  # noqa: E402


class Timed:
    """Wraps a callable and sums its wall time while ``active()`` (the model is in training mode)."""

    def __init__(self, fn: Any, active: Any) -> None:
        self.fn, self.active, self.seconds = fn, active, 0.0

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        t0, on = time.perf_counter(), self.active()
        try:
            return self.fn(*args, **kwargs)
        finally:
            self.seconds += (time.perf_counter() - t0) if on else 0.0


def epoch(name: str, planner_name: str, data, cfg: TrainConfig) -> tuple[float, float, float, int]:
    """-> (epoch wall time, planner time, sampling time, planner calls) of one epoch."""
    planner = make_planner(planner_name)
    model = R2P2Predictor(JaywalkConfig(), seed=0)
    training = lambda: model.training  # noqa: E731 - held-out scoring runs in eval mode
    timer = Timed(planner.plan_many, training)  # the counterfactual engine's entry
    planner.plan_many = timer
    model.sample = sampler = Timed(model.sample, training)
    result = train(build_objective(name, planner), model, data, cfg)
    record = result.log[0]
    return record.wall_time, timer.seconds, sampler.seconds, record.planner_calls


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=256)
    ap.add_argument("--planners", default="idm,stopper,mpc")
    ap.add_argument("--k", type=int, default=10)
    ap.add_argument("--batch-size", type=int, default=64)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    torch.set_num_threads(1)
    data = frames(args.frames, args.seed)
    cfg = TrainConfig(epochs=1, batch_size=args.batch_size, holdout=0.1, k=args.k, seed=args.seed)
    print(f"{len(data)} frames ({int(round(len(data) * 0.9))} trained), batch {args.batch_size}, K = {args.k}, "
          f"{float(data.mask.sum(1).double().mean()):.1f} valid agents per frame")
    for planner_name in args.planners.split(","):
        nll, _, _, _ = epoch("nll", planner_name, data, cfg)
        cf, in_planner, sampling, calls = epoch("cf_max", planner_name, data, cfg)
        verdict = "meets" if cf <= 2 * nll else f"misses by {cf / (2 * nll):.1f}x"
        print(f"[{planner_name:7s}] nll {nll:7.2f} s | cf_max {cf:7.2f} s = {cf / nll:5.1f}x nll ({verdict} the 2x "
              f"goal); in cf_max: planner {in_planner:6.2f} s ({calls} calls), weight samples {sampling:5.2f} s")


if __name__ == "__main__":
    main()
