"""How many smoothed-estimator directions the gradient weights need (results/budget.md).

Computes the stopper's ``grad_true`` / ``grad_pred`` raw weights of one training batch with all
2T antithetic directions and with fewer, and prints time, zero share and the correlation of
each reduced set with the full one.

    python scripts/smooth_directions.py --dataset DIR/datasets/stopper-*.safetensors \
        --model DIR/pretrained/stopper-r2p2-*.safetensors [--frames 64] [--seed 0]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch
from scipy.stats import pearsonr, spearmanr

from capo.data import FrameDataset
from capo.objectives import build_objective
from capo.predictors.checkpoint import load_predictor
from capo.registry import make_planner
from capo.train import trimmed


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dataset", type=Path, required=True)
    ap.add_argument("--model", type=Path, required=True)
    ap.add_argument("--planner", default="stopper")
    ap.add_argument("--frames", type=int, default=64)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--directions", type=int, nargs="+", default=[32, 16, 8])
    args = ap.parse_args()
    torch.set_num_threads(1)
    data = FrameDataset.load(args.dataset)
    model = load_predictor(args.model)
    planner = make_planner(args.planner)
    idx = torch.randperm(len(data), generator=torch.Generator().manual_seed(args.seed))[: args.frames]
    batch = trimmed(data.batch(idx))
    print(f"{len(data)} frames; batch of {len(idx)} frames, {int(batch.mask.sum())} valid agents")
    for name in ("grad_true", "grad_pred"):
        weights = {}
        for m in (0, *args.directions):
            objective = build_objective(name, planner, smooth_directions=m)
            torch.manual_seed(args.seed + 1)  # grad_pred's samples: the same for every m
            start = time.perf_counter()
            w = objective.sensitivities(model, batch)[batch.mask]
            weights[m] = w
            print(f"{name} directions={m or 'all'}: {time.perf_counter() - start:.2f} s, "
                  f"zero {float((w == 0).double().mean()):.3f}, mean {float(w.mean()):.3f}")
        full = weights[0]
        for m in args.directions:
            agree = float(((full > 0) == (weights[m] > 0)).double().mean())
            print(f"  {m} vs all: pearson {pearsonr(full, weights[m]).statistic:.3f}, "
                  f"spearman {spearmanr(full, weights[m]).statistic:.3f}, non-zero agreement {agree:.3f}")


if __name__ == "__main__":
    main()
