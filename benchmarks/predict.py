"""Closed-loop prediction cost of the learned predictors' ``sample`` against the general path.

    python benchmarks/predict.py [--models attention,r2p2] [--episodes 32] [--k 1] [--repeats 3] [--checkpoint PATH]

The batches are those a closed-loop evaluation feeds a predictor: recorded at every planning
step of ``--episodes`` test episodes of the jaywalk scenario (IDM, constant-velocity
predictions, common-random-number keys set), so most agent slots are padding.

attention: (a) ``AttentionPredictor.sample``, the agent encoder and decoder on the valid
agents only, against (b) the natural alternative, the full ``forward`` (every slot, ego
encoder, attention, ego decoder) and a draw from its ``agent_dist`` with the same keyed noise.

r2p2: (a) ``R2P2Predictor.sample``, one-step features (``step_features``) and no log q,
against (b) the general path sampler, ``road_features`` of a length-1 path at every step and
the path log q, which a closed loop does not use.

Both sides draw the same numbers (checked bitwise on valid agents and printed). Default
models are timed unless ``--checkpoint`` names a trained one of that kind (the cost does
not depend on the weights). Best and median of ``--repeats`` passes over all batches.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from capo.batch import SceneBatch  # noqa: E402
from capo.evaluate import episode_seeds, run_episodes  # noqa: E402
from capo.predictors.attention import AttentionPredictor, rsample_mixture  # noqa: E402
from capo.predictors.build import build_predictor  # noqa: E402
from capo.predictors.r2p2 import R2P2Predictor  # noqa: E402
from capo.registry import make_planner  # noqa: E402
from capo.scenarios import scenario_config  # noqa: E402


class _Batches:
    """Recorder of every closed-loop batch."""

    def __init__(self) -> None:
        self.batches: list[SceneBatch] = []

    def record(self, sim, idx, batch: SceneBatch) -> None:  # noqa: ANN001 - evaluate's Recorder protocol
        self.batches.append(batch)

    def finish(self, sim) -> None:  # noqa: ANN001
        pass


def full_forward_sample(model: AttentionPredictor, batch: SceneBatch, k: int) -> torch.Tensor:
    """The full forward pass (every slot, the ego branch) and a draw from its agent mixture: [B, N, K, T, 2]."""
    out = model(batch)
    return rsample_mixture(out.agent_dist, k, batch) + out.agent_origin[:, :, None, None]


def r2p2_path_sample(model: R2P2Predictor, batch: SceneBatch, k: int) -> torch.Tensor:
    """R2P2's general path rollout: road_features per step and the path log q: [B, N, K, T, 2]."""
    return model._rollout(batch, k, with_log_prob=True, step_wise=False)[0]


def timed(fn, batches: list[SceneBatch], k: int, repeats: int) -> list[float]:  # noqa: ANN001
    walls = []
    for _ in range(repeats):
        start = time.perf_counter()
        with torch.no_grad():
            for batch in batches:
                fn(batch, k)
        walls.append(time.perf_counter() - start)
    return walls


def compare(name: str, ours, alternative, batches: list[SceneBatch], k: int, repeats: int) -> None:  # noqa: ANN001
    """Check that both sides draw the same futures on valid agents, then time them; print the ratio."""
    with torch.no_grad():
        same = all(torch.equal(ours(b, k)[b.mask], alternative(b, k)[b.mask]) for b in batches)
    mine, alt = timed(ours, batches, k, repeats), timed(alternative, batches, k, repeats)
    print(f"[{name}] same samples on valid agents: {same}")
    print(f"[{name}] sample      best {min(mine):6.2f} s  median {statistics.median(mine):6.2f} s")
    print(f"[{name}] alternative best {min(alt):6.2f} s  median {statistics.median(alt):6.2f} s")
    print(f"[{name}] ratio (alternative / sample, best): {min(alt) / min(mine):.2f}x")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--models", default="attention,r2p2")
    ap.add_argument("--episodes", type=int, default=32)
    ap.add_argument("--k", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--checkpoint", default="")
    args = ap.parse_args()
    torch.set_num_threads(1)  # as in a grid worker

    cfg = scenario_config("jaywalk", "test")
    recorder = _Batches()
    run_episodes(cfg, make_planner("idm"), build_predictor("constant_velocity", cfg), episode_seeds(10, args.episodes),
                 1, recorder=recorder)
    batches = recorder.batches
    slots = sum(b.mask.numel() for b in batches)
    valid = sum(int(b.mask.sum()) for b in batches)
    print(f"{len(batches)} closed-loop batches of {args.episodes} episodes: {valid} valid agents in {slots} slots "
          f"({100 * valid / slots:.0f} %), K = {args.k}")
    trained = build_predictor(args.checkpoint, cfg) if args.checkpoint else None
    for name in args.models.split(","):
        if name == "attention":
            model = trained if isinstance(trained, AttentionPredictor) else AttentionPredictor(cfg, seed=0)
            model.eval()
            compare(name, model.sample, lambda b, k, m=model: full_forward_sample(m, b, k), batches, args.k,
                    args.repeats)
        elif name == "r2p2":
            model = trained if isinstance(trained, R2P2Predictor) else R2P2Predictor(cfg, seed=0, hidden=64)
            model.eval()
            compare(name, model.sample, lambda b, k, m=model: r2p2_path_sample(m, b, k), batches, args.k, args.repeats)
        else:
            raise SystemExit(f"unknown model {name!r}; known: attention, r2p2")


if __name__ == "__main__":
    main()
