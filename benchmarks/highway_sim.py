"""Episode-steps per second: the batched traffic port vs highway-env's own IDMVehicles on the same scenes.

    python benchmarks/highway_sim.py [--episodes 256] [--steps 100] [--hw-episodes 8] [--vehicles 20] [--lanes 4]

(a) ``scenarios.highway.traffic.step`` with E episodes in lockstep (torch, float64, vectorised over
    episodes x vehicles).
(b) highway-env: each episode's scene as a ``Road`` on ``RoadNetwork.straight_road_network`` with
    one ``IDMVehicle`` per vehicle (``scenarios.highway.reference.build_road``), stepped by
    ``road.act(); road.step(dt)``, one episode at a time; a few episodes, extrapolated per
    episode-step (its cost is linear in episodes).

Both sides start from the same scenes (``traffic.spawn``: highway-env's ``create_random``
placement, target speeds 20-30 m/s). Only the stepping loops are timed, on one torch thread by
default, as a grid worker runs. Each side is measured
``--repeats`` times (highway-env: per episode); the best and the median are printed, since a shared
CPU makes single timings noisy. A sanity line gives the largest position gap between the two on the
highway-env episodes.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # runnable from a plain checkout

from scenarios.highway.reference import build_road, read_road, step_road  # noqa: E402
from scenarios.highway.traffic import HighwayRoad, TrafficConfig, TrafficState, spawn, step  # noqa: E402
from scenarios.noise import CounterNoise  # noqa: E402


def ours(state: TrafficState, road: HighwayRoad, cfg: TrafficConfig, steps: int) -> tuple[float, np.ndarray]:
    """Batched port. Returns (stepping seconds, [T, E, V, 2] positions)."""
    s, out = state, []
    t0 = time.perf_counter()
    for _ in range(steps):
        s = step(s, road, cfg)
        out.append(s.position)
    elapsed = time.perf_counter() - t0
    return elapsed, torch.stack(out).numpy()


def highway_episode(state: TrafficState, road: HighwayRoad, episode: int, steps: int) -> tuple[float, np.ndarray]:
    """One highway-env episode. Returns (stepping seconds, [T, V, 2] positions); reading positions is not timed."""
    hw = build_road(state, road, episode, seed=episode)
    out, elapsed = [], 0.0
    for _ in range(steps):
        t0 = time.perf_counter()
        step_road(hw, road.dt)
        elapsed += time.perf_counter() - t0
        r = read_road(hw)
        out.append(np.stack([r["x"], r["y"]], axis=-1))
    return elapsed, np.stack(out)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=256)
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--hw-episodes", type=int, default=8)
    ap.add_argument("--vehicles", type=int, default=20)
    ap.add_argument("--lanes", type=int, default=4)
    ap.add_argument("--repeats", type=int, default=3, help="timed runs of (a); (b) times each episode")
    ap.add_argument("--threads", type=int, default=1,
                    help="torch threads (1, the default: as in a grid worker; 0: torch's default)")
    args = ap.parse_args(argv)
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    road = HighwayRoad(n_lanes=args.lanes)
    cfg = TrafficConfig(n_vehicles=args.vehicles)
    state = spawn(road, cfg, CounterNoise(torch.arange(args.episodes)))
    print(f"highway traffic: {args.lanes} lanes, {args.vehicles} IDM/MOBIL vehicles, dt={road.dt}s, "
          f"torch {torch.__version__} ({torch.get_num_threads()} threads)")

    ours(state.select(slice(0, 8)), road, cfg, 5)  # warm torch up
    runs = [ours(state, road, cfg, args.steps) for _ in range(args.repeats)]
    rates_ours = sorted(args.episodes * args.steps / s for s, _ in runs)
    print(f"(a) port         E={args.episodes} x {args.steps} steps, {args.repeats} runs: "
          f"best {rates_ours[-1]:10,.0f}  median {float(np.median(rates_ours)):10,.0f} episode-steps/s")

    hw = [highway_episode(state, road, e, args.steps) for e in range(args.hw_episodes)]
    rates_hw = sorted(args.steps / s for s, _ in hw)
    print(f"(b) highway-env  {args.hw_episodes} episodes x {args.steps} steps, one at a time:"
          f"{'':>3} best {rates_hw[-1]:10,.0f}  median {float(np.median(rates_hw)):10,.0f} episode-steps/s")
    print(f"speed-up (a)/(b): best/best {rates_ours[-1] / rates_hw[-1]:,.0f}x, "
          f"median/median {float(np.median(rates_ours)) / float(np.median(rates_hw)):,.0f}x")
    gap = max(float(np.abs(runs[0][1][:, e] - pos).max()) for e, (_, pos) in enumerate(hw))
    print(f"sanity: largest position gap port vs highway-env over the {args.hw_episodes} episodes: {gap:.1e} m")


if __name__ == "__main__":
    main()
