"""Scenario calibration sweep: oracle (K=5) against constant velocity, per planner, on test episodes.

    python scripts/calibrate.py --episodes 500 --seed 0 --planners idm,stopper,mpc \
        [--peds '{"cross_curb_gain": 8.0}'] [--scenario '{"test_cross_multiplier": 3.0}'] \
        [--planner-config '{"idm": {"time_headway": 1.2}}'] [--predictors constant_velocity,oracle] \
        [--json-out rows.json]

``--peds`` overrides fields of PedestrianConfig, ``--scenario`` fields of JaywalkConfig
(before the test split raises the crossing hazard), ``--planner-config`` per-planner
config fields. ``--seed`` is the evaluation seed: it picks the episode seeds
(``capo.evaluate.episode_seeds``; seeds 0 and 1 do not overlap below 1,000,003
episodes) and seeds the oracle's own generator. Prints, per planner and predictor,
the outcome counts and percentages with Wilson 95 % intervals, mean speed and jerk,
and per planner the constant-velocity / oracle collision ratio.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import time
import warnings

import torch

from capo.evaluate import episode_seeds, run_episodes
from capo.metrics import summarize
from capo.registry import PREDICTORS, make_planner
from scenarios.jaywalk import JaywalkScenario, PedestrianConfig, PedestrianType

K = {"constant_velocity": 1, "oracle": 5}


def wilson(hits: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """Wilson score 95 % interval of a binomial proportion, in percent."""
    if n == 0:
        return float("nan"), float("nan")
    p = hits / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return 100.0 * max(0.0, centre - half), 100.0 * min(1.0, centre + half)


def pedestrian_config(overrides: dict, version: int = 1) -> PedestrianConfig:
    """The training split's pedestrians of jaywalk ``version`` with ``overrides`` (the test split scales cross_rate)."""
    overrides = dict(overrides)
    if "types" in overrides:
        overrides["types"] = tuple(PedestrianType(**t) for t in overrides["types"])
    return dataclasses.replace(JaywalkScenario().config("train", version=version).pedestrians, **overrides)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0, help="evaluation seed")
    ap.add_argument("--planners", default="idm,stopper")
    ap.add_argument("--predictors", default="constant_velocity,oracle")
    ap.add_argument("--peds", default="{}", help="JSON overrides of PedestrianConfig")
    ap.add_argument("--scenario", default="{}", help="JSON overrides of JaywalkConfig")
    ap.add_argument("--planner-config", default="{}", help='JSON {"planner": {field: value}}')
    ap.add_argument("--version", type=int, default=1, help="jaywalk version (1: the calibration below was of it)")
    ap.add_argument("--json-out", default=None, help="write the summaries (and outcomes per episode) here")
    args = ap.parse_args()
    warnings.filterwarnings("ignore")
    torch.set_num_threads(1)
    peds, scen, pcfg = json.loads(args.peds), json.loads(args.scenario), json.loads(args.planner_config)
    cfg = JaywalkScenario().config("test", version=args.version, pedestrians=pedestrian_config(peds, args.version),
                                   **scen)
    seeds = episode_seeds(args.seed, args.episodes)
    label = json.dumps({"peds": peds, "scenario": scen, "planner_config": pcfg, "seed": args.seed,
                        "episodes": args.episodes})
    print(label, flush=True)
    results = []
    for planner in args.planners.split(","):
        collisions = {}
        for predictor in args.predictors.split(","):
            t0 = time.time()
            rows = run_episodes(cfg, make_planner(planner, **pcfg.get(planner, {})),
                                PREDICTORS.create(predictor, scenario=cfg, seed=args.seed), seeds, K[predictor])
            s = summarize(rows)
            n = len(rows)
            counts = {o: sum(r["outcome"] == o for r in rows) for o in ("success", "collision", "timeout")}
            collisions[predictor] = counts["collision"]
            parts = []
            for o, c in counts.items():
                lo, hi = wilson(c, n)
                parts.append(f"{o} {c}/{n} = {100.0 * c / n:.1f}% [{lo:.1f}, {hi:.1f}]")
            print(f"{planner:8s} {predictor:17s} " + "; ".join(parts)
                  + f"; speed {s['speed']:.2f} m/s; jerk {s['jerk']:.2f}; fallbacks {s['planner_fallbacks']}"
                  + f" ({time.time() - t0:.0f} s)", flush=True)
            results.append({"planner": planner, "predictor": predictor, "episodes": n, "seed": args.seed,
                            "counts": counts, "speed": s["speed"], "jerk": s["jerk"],
                            "outcomes": {r["episode_seed"]: r["outcome"] for r in rows}})
        if "oracle" in collisions and "constant_velocity" in collisions:
            o, c = collisions["oracle"], collisions["constant_velocity"]
            ratio = f"{c / o:.1f}" if o else "inf"
            print(f"{planner:8s} CV/oracle collision ratio {c}/{o} = {ratio}", flush=True)
    if args.json_out:
        with open(args.json_out, "w") as f:
            json.dump({"label": json.loads(label), "results": results}, f, indent=1)


if __name__ == "__main__":
    main()
