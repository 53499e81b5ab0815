"""Weight statistics of the weighted objectives on expert frames (zero share, ESS, event lift).

    python scripts/weights_report.py [--episodes 6] [--frames 128] [--steps 100] [--root /tmp/weights]
                                     [--planners idm,stopper,mpc] [--objectives grad_true,...] [--json out.json]

For each planner: collect (or load) its expert frames of the jaywalk training split,
build an untrained predictor and one trained briefly with ``nll`` (R2P2; ``attention``
for the attention predictor), both with ``select_on="last"``, then run every weighted
objective's ``loss`` over the first ``--frames`` frames in batches of 64 and pool its
weight terms: share of zero weights (mean over batches), ``w_ess`` (Kish ESS as a
fraction of the valid agents, mean over batches), max / mean (mean over the batches where
it is defined), the share of batches whose weights are all zero, and the pooled event
lift (mean weight of agents whose true future enters the ego's path over that of the
others, pooled over the frames). The gradient objectives run with the estimator
``auto`` picks, with ``finite_difference`` for the stopper (where ``auto`` picks
``smoothed``), and with ``smoothed`` where ``auto`` picks an exact gradient.
"""

from __future__ import annotations

import argparse
import json
import math
import time
import warnings

import torch

from capo.data import CollectConfig, load_or_collect
from capo.objectives import build_objective
from capo.objectives.base import pooled_event_lift
from capo.registry import make_planner
from capo.scenarios import scenario_config
from capo.train import TrainConfig, train, trimmed

OBJECTIVES = ("grad_pred", "grad_true", "cf_mean", "cf_max", "attention_weight")
BATCH = 64


def predictor(kind: str, scenario, seed: int = 0):
    if kind == "attention":
        from capo.predictors.attention import AttentionPredictor

        return AttentionPredictor(scenario, seed=seed)
    from capo.predictors.r2p2 import R2P2Predictor

    return R2P2Predictor(scenario, seed=seed)


def weight_row(objective, model, data, frames: int) -> dict[str, float]:
    """Pooled weight statistics of ``objective`` over the first ``frames`` frames of ``data``."""
    torch.manual_seed(0)
    rows = []
    with torch.no_grad():
        for start in range(0, min(frames, len(data)), BATCH):
            idx = torch.arange(start, min(start + BATCH, frames, len(data)))
            batch = trimmed(data.batch(idx))
            if not bool(batch.mask.any()):
                continue
            rows.append(objective.loss(model, batch).terms)
    if not rows:
        return {}
    mean = {k: sum(r[k] for r in rows) / len(rows) for k in rows[0] if k != "event_lift"}
    finite = [r["w_max_over_mean"] for r in rows if math.isfinite(r["w_max_over_mean"])]
    return {"zero": mean["w_zero_frac"], "ess": mean["w_ess"],
            "max_mean": sum(finite) / len(finite) if finite else math.nan,
            "all_zero_batches": mean["w_all_zero"], "lift": pooled_event_lift(mean),
            "event_share": mean["w_event_n"] / max(mean["w_event_n"] + mean["w_other_n"], 1e-9),
            "batches": len(rows)}


def variants(name: str, planner_name: str) -> list[tuple[str, dict]]:
    """(label, options) of the estimators to compare for objective ``name``."""
    if not name.startswith("grad"):
        return [("-", {})]
    small = {"k": 2} if name == "grad_pred" else {}
    if planner_name == "stopper":
        return [("finite_difference", {**small, "method": "finite_difference"}),
                ("smoothed (auto)", small),
                ("smoothed, sigma 1 m (option)", {**small, "smooth_sigma": 1.0})]
    exact = "autograd" if planner_name == "idm" else "sensitivity"
    return [(f"{exact} (auto)", small), ("smoothed (option)", {**small, "method": "smoothed"})]


def main() -> None:
    warnings.filterwarnings("ignore")
    torch.set_num_threads(1)
    ap = argparse.ArgumentParser()
    ap.add_argument("--episodes", type=int, default=6)
    ap.add_argument("--frames", type=int, default=128)
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--root", default="/tmp/weights")
    ap.add_argument("--planners", default="idm,stopper,mpc")
    ap.add_argument("--mpc-frames", type=int, default=64, help="frames for the MPC (its solves are slow)")
    ap.add_argument("--objectives", default=",".join(OBJECTIVES))
    ap.add_argument("--json", default="")
    args = ap.parse_args()
    cfg = scenario_config("jaywalk", "train")
    names = args.objectives.split(",")
    out = []
    print("| planner | model | objective | estimator | zero share | ESS / n | max / mean | all-zero batches "
          "| event lift | event share |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for planner_name in args.planners.split(","):
        planner = make_planner(planner_name)
        data, _ = load_or_collect(cfg, planner, planner.spec(), CollectConfig(episodes=args.episodes, seed=0,
                                                                             batch_episodes=args.episodes), args.root)
        frames = args.mpc_frames if planner_name == "mpc" else args.frames
        models = {}
        kinds = [("r2p2", "nll")] * any(not n.startswith("attention") for n in names)
        kinds += [("attention", "attention")] * any(n.startswith("attention") for n in names)
        for kind, base in kinds:
            untrained = predictor(kind, cfg)
            trained = predictor(kind, cfg)
            t0 = time.time()
            train(build_objective(base, planner), trained, data, TrainConfig(steps=args.steps, select_on="last",
                                                                             seed=0))
            models[kind] = {"untrained": untrained, f"{base} {args.steps} steps": trained}
            print(f"<!-- {planner_name} {kind}: {args.steps} {base} steps in {time.time() - t0:.0f}s -->", flush=True)
        for name in names:
            kind = "attention" if name.startswith("attention") else "r2p2"
            for model_label, model in models[kind].items():
                for label, options in variants(name, planner_name):
                    objective = build_objective(name, planner, **options)
                    t0 = time.time()
                    row = weight_row(objective, model, data, frames)
                    row.update(planner=planner_name, model=model_label, objective=name,
                               estimator=objective.estimator if label == "-" else label,
                               seconds=round(time.time() - t0, 1), frames=min(frames, len(data)))
                    out.append(row)
                    f = lambda v, p=2: f"{v:.{p}f}" if math.isfinite(v) else str(v)  # noqa: E731 (inf, nan)
                    print(f"| {planner_name} | {model_label} | {name} | {row['estimator']} | {f(row['zero'])} | "
                          f"{f(row['ess'])} | {f(row['max_mean'], 1)} | {f(row['all_zero_batches'])} | "
                          f"{f(row['lift'])} | {f(row['event_share'])} |", flush=True)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(out, fh, indent=1)


if __name__ == "__main__":
    main()
