"""Competence check of the learned predictors: do they beat constant velocity?

    python scripts/competence.py [--train-episodes 128] [--test-episodes 32] [--epochs 10]
        [--lr 1e-3] [--hidden 64] [--drive-episodes 100] [--models r2p2,attention]
        [--out results/competence.md]

On one thread: collects (or reuses, cached under ``--cache``) idm expert data on the
*train* configuration and a few episodes on the *test* configuration (collection seed
``--test-seed``, disjoint from the training lists); trains an ``nll`` R2P2 and an
``attention`` model with :func:`capo.train.train`; reports per epoch the training NLL, the
held-out (train-configuration) NLL and the NLL on the test-configuration frames (the
learning curve), against a constant-velocity Gaussian whose per-horizon-step isotropic
std is fitted by maximum likelihood on the training frames; then drives the idm on the
test configuration with R2P2 (K = 1), the oracle (K = 5) and constant velocity (K = 1) on
the same ``episode_seeds(0, N)``. Writes a markdown report (``--out``) and a JSON dump
beside the cache.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
import warnings
from pathlib import Path
from typing import Any

import torch

from capo.data import CollectConfig, FrameDataset, load_or_collect
from capo.evaluate import episode_seeds, run_episodes
from capo.metrics import summarize
from capo.objectives import build_objective
from capo.predictors.checkpoint import save_predictor
from capo.registry import PREDICTORS, make_planner
from capo.scenarios import scenario_config
from capo.train import EpochRecord, TrainConfig, train

LOG_2PI = math.log(2.0 * math.pi)


def cv_extrapolation(past: torch.Tensor, horizon: int) -> torch.Tensor:
    """Constant velocity from the last two past steps: [..., P, 2] -> [..., T, 2] (as ``constant_velocity``)."""
    step = past[..., -1, :] - past[..., -2, :]
    return past[..., -1:, :] + step[..., None, :] * torch.arange(1, horizon + 1, dtype=past.dtype)[:, None]


def fit_cv_gaussian(data: FrameDataset) -> torch.Tensor:
    """Maximum-likelihood per-step isotropic std [T] (m) of the constant-velocity error on valid agents."""
    m = data.mask
    err = data.agents_future[m] - cv_extrapolation(data.agents_past[m], data.agents_future.shape[2])  # [A, T, 2]
    return err.square().mean(dim=(0, 2)).sqrt()


def cv_gaussian_nll(data: FrameDataset, sigma: torch.Tensor) -> float:
    """Mean NLL (nats per valid agent, whole 2-D trajectory) of the constant-velocity Gaussian."""
    m = data.mask
    err = data.agents_future[m] - cv_extrapolation(data.agents_past[m], data.agents_future.shape[2])
    nll = (0.5 * err.square().sum(-1) / sigma.square() + LOG_2PI + 2.0 * sigma.log()).sum(-1)
    return float(nll.mean())


@torch.no_grad()
def model_nll(model: Any, data: FrameDataset, batch_size: int = 256) -> float:
    """Mean NLL (nats per valid agent) of a likelihood model on a dataset."""
    was = model.training
    model.eval()
    total, agents = 0.0, 0
    for start in range(0, len(data), batch_size):
        batch = data.batch(slice(start, start + batch_size))
        lp = model.log_prob(batch)
        total += float(-lp[batch.mask].sum())
        agents += int(batch.mask.sum())
    model.train(was)
    return total / max(agents, 1)


def drive(cfg: Any, planner: Any, predictor: Any, seeds: list[int], k: int) -> dict[str, float]:
    start = time.perf_counter()
    s = summarize(run_episodes(cfg, planner, predictor, seeds, k))
    out = {c: float(s[c]) for c in ("success_rate", "collisions", "timeouts", "speed", "jerk")}
    out["wall_s"] = time.perf_counter() - start
    return out


def train_model(name: str, objective_name: str, planner: Any, scenario: Any, data: FrameDataset,
                test: FrameDataset, cfg: TrainConfig) -> tuple[Any, list[dict[str, Any]], int, float]:
    objective = build_objective(objective_name, planner)
    model = PREDICTORS.create(objective.predictor, scenario=scenario, seed=cfg.seed, hidden=cfg.hidden)
    curve: list[dict[str, Any]] = [{"epoch": 0, "steps": 0, "nll": float("nan"), "heldout_nll": float("nan"),
                                    "test_nll": model_nll(model, test), "wall_time": 0.0, "cpu_s": 0.0}]
    cpu0, steps = time.process_time(), 0
    train_cpu = [0.0]

    def on_epoch(row: EpochRecord) -> None:
        nonlocal steps
        steps += row.steps
        train_cpu[0] = time.process_time() - cpu0
        curve.append({"epoch": row.epoch, "steps": steps, "nll": float("nan") if row.nll is None else row.nll,
                      "heldout_nll": row.heldout_nll, "test_nll": model_nll(model, test),
                      "wall_time": row.wall_time + row.heldout_time, "cpu_s": train_cpu[0]})
        print(f"  {name} epoch {row.epoch:>2} steps {steps:>4} train {curve[-1]['nll']:8.2f} "
              f"held-out {row.heldout_nll:8.2f} test-config {curve[-1]['test_nll']:8.2f} "
              f"cpu {train_cpu[0]:6.1f} s", flush=True)

    result = train(objective, model, data, cfg, on_epoch=on_epoch)
    # cpu_s includes the per-epoch test-configuration scoring of this script (a few seconds).
    return result.model, curve, result.best_epoch, train_cpu[0]


def fmt(x: float, digits: int = 2) -> str:
    return "-" if x != x else f"{x:.{digits}f}"


def report(args: argparse.Namespace, info: dict[str, Any]) -> str:
    lines = ["# Competence of the learned predictors", "",
             "Measured on today's scenario defaults; another engineer is recalibrating the scenario "
             "concurrently, so these figures will be re-measured after that lands.", "",
             "Command (one thread, 2-core machine shared with other jobs, so wall times are noisy):", "",
             "    " + " ".join(["python", "scripts/competence.py", *sys.argv[1:]]), "",
             "## Data", "",
             f"- train configuration, idm expert on oracle K = 5: {args.train_episodes} episodes, "
             f"frame stride {args.frame_stride}: {info['train_frames']} frames, {info['train_agents']} agents",
             f"- test configuration (collection seed {args.test_seed}, disjoint lists): {args.test_episodes} "
             f"episodes: {info['test_frames']} frames, {info['test_agents']} agents",
             f"- training: `TrainConfig(epochs={args.epochs}, batch_size=64, lr={args.lr}, k=10, "
             f"hidden={args.hidden}, patience={args.patience})`; the held-out split is the trainer's "
             "(20 % of the training episodes)", "",
             "## NLL on held-out test-configuration frames (nats per agent, 3 s x 2-D trajectory)", "",
             "| model | test-config NLL | best epoch | Adam steps to best | training CPU s |",
             "|---|---|---|---|---|",
             f"| constant-velocity Gaussian (per-step ML std on the training frames) | "
             f"{fmt(info['cv_test_nll'])} | - | - | - |"]
    for name, m in info["models"].items():
        best = m["curve"][m["best_epoch"]]
        lines.append(f"| {name} | {fmt(m['test_nll'])} | {m['best_epoch']} | {best['steps']} | {fmt(m['cpu_s'], 0)} |")
    lines += ["", f"Constant-velocity Gaussian NLL on the training frames themselves: {fmt(info['cv_train_nll'])}; "
              f"fitted std at 0.1 / 1 / 3 s: " + " / ".join(f"{s:.3f}" for s in info["cv_sigma_sel"]) + " m.", ""]
    lines += ["## Learning curves", "",
              "Epoch 0 is the initialisation. `train` is the mean training-batch NLL of the epoch, `held-out` "
              "the trainer's held-out train-configuration NLL (model selection), `test-config` the NLL on "
              "the test-configuration frames; CPU seconds are cumulative (training plus this script's "
              "per-epoch scoring).", ""]
    for name, m in info["models"].items():
        lines += [f"### {name}", "", "| epoch | Adam steps | train NLL | held-out NLL | test-config NLL | CPU s |",
                  "|---|---|---|---|---|---|"]
        for r in m["curve"]:
            lines.append(f"| {r['epoch']} | {r['steps']} | {fmt(r['nll'])} | {fmt(r['heldout_nll'])} | "
                         f"{fmt(r['test_nll'])} | {fmt(r['cpu_s'], 1)} |")
        lines.append("")
    if info.get("drive"):
        lines += [f"## Closed loop: idm on the test configuration, {args.drive_episodes} episodes "
                  "(`episode_seeds(0, N)`, the same seeds for every row)", "",
                  "| predictor | K | success % | collisions | timeouts | mean speed m/s | speed / oracle | jerk |",
                  "|---|---|---|---|---|---|---|---|"]
        oracle_speed = info["drive"].get("oracle", {}).get("speed", float("nan"))
        for name, d in info["drive"].items():
            lines.append(f"| {name} | {d['k']} | {fmt(d['success_rate'], 0)} | {d['collisions']:.0f} | "
                         f"{d['timeouts']:.0f} | {fmt(d['speed'])} | {fmt(d['speed'] / oracle_speed)} | "
                         f"{fmt(d['jerk'])} |")
        lines.append("")
    return "\n".join(lines)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--train-episodes", type=int, default=128)
    p.add_argument("--test-episodes", type=int, default=32)
    p.add_argument("--test-seed", type=int, default=999)
    p.add_argument("--frame-stride", type=int, default=2)
    p.add_argument("--epochs", type=int, default=10)
    p.add_argument("--patience", type=int, default=3)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--hidden", type=int, default=64)
    p.add_argument("--max-frames", type=int, default=0)
    p.add_argument("--drive-episodes", type=int, default=100)
    p.add_argument("--models", default="r2p2,attention")
    p.add_argument("--cache", default="/tmp/competence")
    p.add_argument("--out", default="results/competence.md")
    args = p.parse_args()
    warnings.filterwarnings("ignore")
    torch.set_num_threads(1)
    cache = Path(args.cache)
    planner = make_planner("idm")
    train_cfg, test_cfg = scenario_config("jaywalk", "train"), scenario_config("jaywalk", "test")
    spec = planner.spec()
    data, _ = load_or_collect(train_cfg, planner, spec, CollectConfig(episodes=args.train_episodes, seed=0,
                                                                      frame_stride=args.frame_stride), cache)
    test, _ = load_or_collect(test_cfg, planner, spec, CollectConfig(episodes=args.test_episodes, seed=args.test_seed,
                                                                     frame_stride=args.frame_stride), cache)
    sigma = fit_cv_gaussian(data)
    info: dict[str, Any] = {"train_frames": len(data), "train_agents": int(data.mask.sum()),
                            "test_frames": len(test), "test_agents": int(test.mask.sum()),
                            "cv_sigma": sigma.tolist(), "cv_sigma_sel": [float(sigma[i]) for i in (0, 9, 29)],
                            "cv_train_nll": cv_gaussian_nll(data, sigma), "cv_test_nll": cv_gaussian_nll(test, sigma),
                            "models": {}, "drive": {}}
    print(f"data: {len(data)} train frames, {len(test)} test frames; CV Gaussian NLL test {info['cv_test_nll']:.2f}",
          flush=True)
    cfg = TrainConfig(epochs=args.epochs, batch_size=64, lr=args.lr, k=10, hidden=args.hidden,
                      patience=args.patience, max_frames=args.max_frames)
    trained = {}
    objectives = {"r2p2": "nll", "attention": "attention"}
    for name in args.models.split(","):
        model, curve, best, cpu = train_model(name, objectives[name], planner, train_cfg, data, test, cfg)
        trained[name] = model
        save_predictor(model, cache / f"{name}.safetensors")
        info["models"][name] = {"curve": curve, "best_epoch": best, "cpu_s": cpu, "test_nll": model_nll(model, test)}
        print(f"{name}: best epoch {best}, test-config NLL {info['models'][name]['test_nll']:.2f}", flush=True)
    if args.drive_episodes > 0:
        seeds = episode_seeds(0, args.drive_episodes)
        rows: list[tuple[str, Any, int]] = []
        if "r2p2" in trained:
            rows.append(("r2p2 (nll)", trained["r2p2"], 1))
        rows += [("oracle", PREDICTORS.create("oracle", scenario=test_cfg, seed=0), 5),
                 ("constant_velocity", PREDICTORS.create("constant_velocity", scenario=test_cfg, seed=0), 1)]
        for name, predictor, k in rows:
            torch.manual_seed(0)
            info["drive"][name] = {"k": k, **drive(test_cfg, planner, predictor, seeds, k)}
            print(name, info["drive"][name], flush=True)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(report(args, info))
    (cache / "competence.json").write_text(json.dumps(info, indent=1))
    print(f"wrote {out}", flush=True)


if __name__ == "__main__":
    main()
