"""Closed-loop evaluation with a learned checkpoint: the reference sampling path, the fast one, and the fast one
with a prediction refresh period.

    python benchmarks/eval.py [--models r2p2,attention] [--planners idm,stopper,mpc] [--k 1,5]
                              [--episodes 50] [--seed 0] [--repeats 1] [--predict-every 2[,3...]]
                              [--own-checkpoints] [--control-error-every 1]

Every side is ``capo.evaluate.run_episodes`` on the same paired test episodes of the jaywalk scenario
(version 1, the world of the committed checkpoints),
one torch thread as in a grid worker (``capo.grid.cells.CELL_THREADS``), in one process.
Reference: ``fast_sampling = False`` on the predictor (the path before the compiled kernels: the
scripted R2P2 decoder, torch's GRU modules, the whole noise array). Fast: ``fast_sampling = True``
(``capo.predictors.native``: the same kernels, the arithmetic between them compiled; the noise of
the valid agents only); the benchmark asserts that its episode rows equal the reference's float for
float (every field except the wall-time field ``planner_ms``). Fast + option: the fast path with
``run_episodes(predict_every=P)`` (an explicit option that changes the rows), one side per P given:
its paired effect on the rows against the fast path is printed (collisions, success, mean speed, ADE, FDE,
control error:
the option's mean minus the fast path's, with a 95 % episode-bootstrap interval, ``capo.stats``).
Prints each side's wall and process CPU time, their ratios and the predictor's share of the wall time.
The machine may be shared: the CPU-time ratio, measured side by side, is the number to read;
``--repeats`` alternates the sides. Checkpoints: ``idm-nll-s0`` (R2P2) and ``idm-attention-s0`` for
every planner, or with ``--own-checkpoints`` the planner's own (``<planner>-nll-s0``, ...).
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from capo.evaluate import episode_seeds, run_episodes  # noqa: E402
from capo.grid.cells import CELL_THREADS  # noqa: E402
from capo.predictors import native  # noqa: E402
from capo.predictors.checkpoint import load_predictor  # noqa: E402
from capo.registry import make_planner  # noqa: E402
from capo.scenarios import scenario_config  # noqa: E402
from capo.stats import paired_test  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
CHECKPOINTS = {"r2p2": "nll-s0", "attention": "attention-s0"}  # results/paper/checkpoints/<planner>-<this>-*
# (row field, label, scale, unit) of what the option changes in the rows, printed as scale x value
EFFECTS = (("collision", "collisions", 100.0, "pp"), ("success", "success", 100.0, "pp"),
           ("speed", "speed", 1.0, "m/s"), ("ade", "ADE", 1.0, "m"), ("fde", "FDE", 1.0, "m"),
           ("control_error", "control error", 1.0, "m/s^2"))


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


def effect_lines(option: list[dict], base: list[dict], label: str) -> list[str]:
    """The option's rows minus the base's, paired by episode: one line per quantity of :data:`EFFECTS`."""
    lines = []
    for field, name, scale, unit in EFFECTS:
        if field in ("collision", "success"):
            x = np.array([r["outcome"] == field for r in option], dtype=float)
            y = np.array([r["outcome"] == field for r in base], dtype=float)
        else:
            x, y = np.array([r[field] for r in option], dtype=float), np.array([r[field] for r in base], dtype=float)
        both = np.isfinite(x) & np.isfinite(y)  # ADE/FDE are NaN in an episode without an observed pedestrian
        t = paired_test(name, x[both], y[both], binary=field in ("collision", "success"), dropped=int((~both).sum()))
        lines.append(f"{label} {name:13s} {scale * t.reference_mean:8.3f} -> {scale * t.mean:8.3f} {unit:5s} "
                     f"diff {scale * t.diff:+.3f} [{scale * t.ci_low:+.3f}, {scale * t.ci_high:+.3f}] "
                     f"p={t.p_value:.3f} ({t.episodes} episodes)")
    return lines


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--models", default="r2p2,attention", help=f"of {', '.join(CHECKPOINTS)}")
    ap.add_argument("--planners", default="idm,stopper,mpc")
    ap.add_argument("--k", default="1,5", help="samples per agent, comma-separated")
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--repeats", type=int, default=1, help="runs of each side, alternated")
    ap.add_argument("--predict-every", default="2", help="refresh periods of the option's sides (each >= 2 steps)")
    ap.add_argument("--own-checkpoints", action="store_true",
                    help="each planner's own checkpoint (default: idm's for every planner)")
    ap.add_argument("--control-error-every", type=int, default=1, help="as eval.control_error_every, every side")
    args = ap.parse_args()
    periods = [int(x) for x in args.predict_every.split(",")]
    if min(periods) < 2:
        raise SystemExit("--predict-every must be >= 2 (1 is the fast side)")
    torch.set_num_threads(CELL_THREADS)
    if not native.available():
        raise SystemExit("the compiled kernels are not available here (no C compiler, or CAPO_NATIVE=0)")
    cfg = scenario_config("jaywalk@1", "test")  # the world of the committed checkpoints
    seeds = episode_seeds(args.seed, args.episodes)
    options = [f"fast+predict_every={p}" for p in periods]
    sides = (("reference", False, 1), ("fast", True, 1), *((o, True, p) for o, p in zip(options, periods)))
    print(f"{args.episodes} episodes, {CELL_THREADS} torch thread(s), control_error_every "
          f"{args.control_error_every}, load average {os.getloadavg()[0]:.1f}")
    for name in args.models.split(","):
        for k in (int(x) for x in args.k.split(",")):
            for planner in args.planners.split(","):
                owner = planner if args.own_checkpoints else "idm"
                pattern = f"{owner}-{CHECKPOINTS[name]}-*.safetensors"
                checkpoint = next((ROOT / "results/paper/checkpoints").glob(pattern))
                model = load_predictor(checkpoint, scenario=cfg)
                timer = _TimedSample(model)
                label = f"[{name} {checkpoint.stem.rsplit('-', 1)[0]} {planner} K={k}]"
                rows: dict[str, list[dict]] = {}
                wall, cpu, share = ({side: 0.0 for side, _, _ in sides} for _ in range(3))
                for _ in range(args.repeats):
                    for side, fast, every in sides:
                        model.fast_sampling = fast
                        timer.seconds = 0.0
                        start, cpu0 = time.perf_counter(), time.process_time()
                        rows[side] = run_episodes(cfg, make_planner(planner), model, seeds, k, predict_every=every,
                                                  control_error_every=args.control_error_every)
                        wall[side] += time.perf_counter() - start
                        cpu[side] += time.process_time() - cpu0
                        share[side] += timer.seconds
                equal = same_rows(rows["reference"], rows["fast"])
                steps = sum(r["steps"] for r in rows["fast"])
                print(f"{label} {steps} episode-steps; reference and fast rows equal float for float: {equal}")
                for side, _, _ in sides:
                    n, side_steps = args.repeats, sum(r["steps"] for r in rows[side])  # the option changes them
                    print(f"{label} {side:22s} wall {wall[side] / n:7.2f} s  cpu {cpu[side] / n:7.2f} s"
                          f"  predictor {100 * share[side] / wall[side]:4.1f} % of wall  {side_steps} episode-steps, "
                          f"{1e3 * cpu[side] / n / side_steps:.2f} ms cpu each")
                pairs = [("reference", "fast"), *((num, o) for o in options for num in ("reference", "fast"))]
                for num, den in pairs:
                    print(f"{label} ratio {num} / {den}: cpu {cpu[num] / cpu[den]:.2f}x, "
                          f"wall {wall[num] / wall[den]:.2f}x")
                for option in options:
                    print("\n".join(effect_lines(rows[option], rows["fast"], f"{label} {option} - fast:")), flush=True)
                assert equal, f"{label}: the fast path changed the rows"


if __name__ == "__main__":
    main()
