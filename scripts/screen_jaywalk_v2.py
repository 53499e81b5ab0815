"""Screening of jaywalk version 2's defaults (issue 22): the references' frontiers on the test split.

    python scripts/screen_jaywalk_v2.py --planners idm --cruise 10,13,16 --episodes 200 --seed 0 \
        [--version 2] [--peds '{"cross_rate": 0.004}'] [--intent '{"wait_max": 2.5}'] [--refs cv,oracle1,oracle5]

Per (planner, predictor, cruise speed): mean speed, collisions, timeouts, success, on the same
paired test episodes (``capo.frontier.measure_frontier``). Also prints the premise figures of
the configuration: the share of observed pedestrians that enter the ego's lane within the
horizon, crossings per pedestrian-minute at train and test, and the share announced.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time

import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from capo.frontier import format_frontier, measure_frontier, parse_cruise_speeds  # noqa: E402
from capo.predictors.build import build_predictor  # noqa: E402
from scenarios.jaywalk import sim as jaywalk_sim  # noqa: E402
from scenarios.jaywalk.pedestrians import APPROACH, CROSS  # noqa: E402

REFS = {"cv": ("constant_velocity", 1), "oracle1": ("oracle", 1), "oracle5": ("oracle", 5)}


def config(split: str, version: int, peds: dict, intent: dict):
    cfg = jaywalk_sim.jaywalk_config(split, version=version)
    p = cfg.pedestrians
    if intent:
        p = dataclasses.replace(p, intent=dataclasses.replace(p.intent, **intent))
    if peds:
        mult = cfg.test_cross_multiplier if split == "test" and "cross_rate" in peds else 1.0
        p = dataclasses.replace(p, **{**peds, **({"cross_rate": peds["cross_rate"] * mult} if "cross_rate" in peds
                                                   else {})})
    return dataclasses.replace(cfg, pedestrians=p)


def premise(cfg, episodes: int = 64, steps: int = 400) -> str:
    """Crossings per pedestrian-minute (and announced share); share of observed pedestrians whose realised
    future enters the ego lane band within the horizon, on an ego-free road (the ego parked at x = 0... 200)."""
    sim = cfg.simulation(list(range(10_000, 10_000 + episodes)))
    starts = announced = 0
    enter = observed = 0
    lo, hi = cfg.geometry.ego_band
    r = cfg.geometry.pedestrian_radius
    prev = sim.peds.mode.clone()
    hist = []
    for _ in range(steps):
        sim.step_world()
        mode = sim.peds.mode
        starts += int(((mode == CROSS) & (prev != CROSS)).sum())
        announced += int(((mode == APPROACH) & (prev != APPROACH)).sum())
        prev = mode.clone()
        hist.append(sim.peds.pos[..., 1].clone())
    ys = torch.stack(hist, dim=2)  # [E, M, steps]
    T = cfg.future_steps
    for t in range(0, steps - T, 10):
        in_lane = ((ys[:, :, t + 1:t + 1 + T] > lo - r) & (ys[:, :, t + 1:t + 1 + T] < hi + r)).any(dim=2)
        enter += int(in_lane.sum())
        observed += in_lane.numel()
    minutes = episodes * cfg.pedestrians.n_pedestrians * steps * cfg.dt / 60
    return (f"{cfg.split}: crossings {starts / minutes:.3f} per pedestrian-minute, announcements "
            f"{announced / minutes:.3f}; pedestrians entering the ego lane within {T * cfg.dt:.0f} s: "
            f"{100 * enter / observed:.2f} %")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--planners", default="idm")
    ap.add_argument("--cruise", default="10,13,16")
    ap.add_argument("--episodes", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--version", type=int, default=2)
    ap.add_argument("--peds", default="{}")
    ap.add_argument("--intent", default="{}")
    ap.add_argument("--refs", default="cv,oracle1,oracle5")
    ap.add_argument("--no-premise", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(1)
    peds, intent = json.loads(args.peds), json.loads(args.intent)
    test = config("test", args.version, peds, intent)
    print(f"version {args.version} peds {peds} intent {intent}", flush=True)
    if not args.no_premise:
        print(premise(config("train", args.version, peds, intent)), flush=True)
        print(premise(test), flush=True)
    speeds = parse_cruise_speeds(args.cruise)
    for planner in args.planners.split(","):
        for ref in args.refs.split(","):
            name, k = REFS[ref]
            start = time.perf_counter()
            points = measure_frontier(test, planner, build_predictor(name, test, seed=0), k, speeds,
                                      episodes=args.episodes, seed=args.seed)
            print(f"== {planner} {ref} (K = {k}), {time.perf_counter() - start:.0f} s", flush=True)
            print(format_frontier(points), flush=True)


if __name__ == "__main__":
    main()
