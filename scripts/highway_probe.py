"""Screening probe for the highway scenario's design (issue 23): collisions of constant velocity and the
oracle at a few cruise speeds, per planner, for one traffic variant.

    python scripts/highway_probe.py --planners idm,stopper,mpc --cruise 22,30 --episodes 300 \
        --aggressive rate=0.3,max_braking_imposed=12 --traits aggressive_share=0.3

``--aggressive`` / ``--traits`` override fields of ``AggressiveMerge`` / ``TraitRanges`` of the test
configuration (a trait range as lo:hi) of scenario version ``--version`` (default 1, the base every
command in results/highway/calibration.md was screened on; 2 is world F of that file as a named world).
Prints one line per (planner, predictor, K, cruise speed).
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace

from capo.frontier import measure_frontier
from capo.predictors.constant_velocity import ConstantVelocityPredictor
from capo.predictors.oracle import OraclePredictor
from scenarios.highway import highway_config


def parse(text: str) -> dict:
    out = {}
    for item in filter(None, text.split(",")):
        key, value = item.split("=")
        out[key] = tuple(float(v) for v in value.split(":")) if ":" in value else float(value)
        if key == "n_vehicles":
            out[key] = int(out[key])
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--planners", default="idm")
    ap.add_argument("--cruise", default="30")
    ap.add_argument("--episodes", type=int, default=300)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--version", type=int, default=1, help="highway scenario version the overrides apply to")
    ap.add_argument("--aggressive", default="")
    ap.add_argument("--traits", default="")
    ap.add_argument("--traffic", default="", help="TrafficConfig fields, e.g. n_vehicles=20")
    ap.add_argument("--refs", default="cv:1,oracle:1,oracle:5")
    ap.add_argument("--options", default="", help="planner options, e.g. moving_obstacles=1 (idm)")
    args = ap.parse_args()
    cfg = highway_config("test", version=args.version)
    traffic = replace(cfg.traffic, aggressive=replace(cfg.traffic.aggressive, **parse(args.aggressive)),
                      traits=replace(cfg.traffic.traits, **parse(args.traits)), **parse(args.traffic))
    cfg = replace(cfg, traffic=traffic)
    print(traffic.aggressive, traffic.traits, flush=True)
    speeds = [float(c) for c in args.cruise.split(",")]
    for planner in args.planners.split(","):
        for ref in args.refs.split(","):
            name, k = ref.split(":")
            predictor = ConstantVelocityPredictor(cfg) if name == "cv" else OraclePredictor(cfg)
            start = time.perf_counter()
            options = {key: bool(value) if key == "moving_obstacles" else value
                       for key, value in parse(args.options).items()}
            spec = {"name": planner, "config": options}
            points = measure_frontier(cfg, spec, predictor, int(k), speeds, args.episodes, args.seed)
            wall = time.perf_counter() - start
            label = planner + ("*" if options else "")  # *: with --options
            for p in points:
                print(f"{label:8s} {name:7s} K={k} cruise {p.cruise_speed:5.1f}  speed {p.speed:5.2f}  "
                      f"collisions {100 * p.collisions / p.episodes:5.1f} %  timeouts {p.timeouts:3d}  "
                      f"({wall / len(points):.0f} s/point)", flush=True)


if __name__ == "__main__":
    main()
