"""Scenario calibration sweep: oracle (K=5) against constant velocity, per planner, on test episodes.

    python scripts/calibrate.py EPISODES '{"cross_curb_gain": 8.0}' TEST_MULTIPLIER [planners]

The JSON overrides fields of PedestrianConfig; the multiplier is JaywalkConfig's
test_cross_multiplier. Prints the paper's outcome columns for each pair.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import warnings

import torch

from capo.evaluate import episode_seeds, run_episodes
from capo.metrics import summarize
from capo.registry import PREDICTORS, make_planner
from scenarios.jaywalk import PedestrianConfig, jaywalk_config


def main() -> None:
    warnings.filterwarnings("ignore")
    torch.set_num_threads(1)
    episodes, overrides, multiplier = int(sys.argv[1]), json.loads(sys.argv[2]), float(sys.argv[3])
    planners = sys.argv[4].split(",") if len(sys.argv) > 4 else ["idm", "stopper"]
    cfg = jaywalk_config("test", pedestrians=dataclasses.replace(PedestrianConfig(), **overrides),
                         test_cross_multiplier=multiplier)
    for planner in planners:
        for predictor, k in (("constant_velocity", 1), ("oracle", 5)):
            rows = run_episodes(cfg, make_planner(planner), PREDICTORS.create(predictor, scenario=cfg, seed=0),
                                episode_seeds(0, episodes), k)
            s = summarize(rows)
            cols = {c: round(float(s[c]), 1) for c in ("success_rate", "collisions", "timeouts", "speed", "jerk")}
            print(json.dumps(overrides), multiplier, planner, predictor, cols, flush=True)


if __name__ == "__main__":
    main()
