"""Episode-steps per second: batched JaywalkSim vs the same scene as highway-env road objects.

    python benchmarks/sim.py [--episodes 256] [--steps 100] [--hw-episodes 4]

(a) ``JaywalkSim`` with E episodes in lockstep (torch, vectorised over episodes x
    pedestrians), ``steps`` steps of a constant ego acceleration.
(b) what a highway-env user would write: a ``Road`` on :func:`build_road_network`, the
    ego a highway-env ``Vehicle`` on the right lane, each pedestrian a ``Vehicle``
    subclass whose ``act()``/``step(dt)`` run the same pedestrian model per object in
    plain python/numpy (short-range goal with beta noise, long-range goal, neighbour
    avoidance, shop pauses, crossing hazard; parameters from ``PedestrianConfig``),
    stepped by ``road.act(); road.step(dt)``. A few episodes, extrapolated per
    episode-step (its cost is linear in episodes).

Only the stepping loops are timed; construction and the pedestrians' warm-up are not.
Each side is measured ``--repeats`` times (highway-env: per episode); the best and the
median are printed, since a shared CPU makes single timings noisy.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # runnable from a plain checkout

from highway_env.road.road import Road  # noqa: E402
from highway_env.vehicle.kinematics import Vehicle  # noqa: E402

from scenarios.jaywalk.geometry import RoadGeometry  # noqa: E402
from scenarios.jaywalk.highway import build_road_network, ego_center, ego_vehicle_class, to_highway  # noqa: E402
from scenarios.jaywalk.pedestrians import CROSS, PAUSE, WALK, PedestrianConfig  # noqa: E402
from scenarios.jaywalk.scenario import JaywalkScenario  # noqa: E402
from scenarios.jaywalk.sim import JaywalkConfig, JaywalkSim  # noqa: E402


class HighwayPedestrian(Vehicle):
    """One pedestrian as a highway-env road vehicle, the model of ``pedestrians.step`` per object.

    State is kept in our road frame (``xy``); ``position`` is the highway-env frame copy
    highway-env's collision and lane code read.
    """

    def __init__(self, road: Road, geo: RoadGeometry, cfg: PedestrianConfig, rng: np.random.Generator) -> None:
        self.geo, self.cfg, self.rng = geo, cfg, rng
        self.side = int(rng.random() < 0.5)
        self.xy = self._sample_on_sidewalk(self.side)
        self.goal = self._sample_on_sidewalk(self.side)
        shares = np.array([t.share for t in cfg.types])
        self.ptype = cfg.types[int(rng.choice(len(shares), p=shares / shares.sum()))]
        self.walk_speed = float(np.clip(cfg.speed_mean + cfg.speed_std * rng.standard_normal(), 1.2, 2.8))
        self.vel = np.zeros(2)
        self.beta = 0.0
        self.mode = WALK
        self.timer = 0.0
        self.doors = geo.shop_doors().numpy().astype(np.float64)
        super().__init__(road, to_highway(self.xy), 0.0, 0.0)
        # The ego checks against pedestrians; pedestrians touching each other is no crash.
        self.check_collisions = False
        self._plan: tuple | None = None

    LENGTH = 0.6  # [m] square footprint for highway-env's collision test (2 x pedestrian radius)
    WIDTH = 0.6

    def _bounds(self, side: int) -> tuple[float, float]:
        g, r = self.geo, self.geo.pedestrian_radius
        return (g.y_building_right + r, g.y_curb_right - r) if side == 0 else (g.y_curb_left + r, g.y_building_left - r)

    def _sample_on_sidewalk(self, side: int) -> np.ndarray:
        lo, hi = self._bounds(side)
        u = self.rng.random(2)
        return np.array([self.geo.x_min + u[0] * (self.geo.x_max - self.geo.x_min), lo + u[1] * (hi - lo)])

    def _avoidance(self) -> np.ndarray:
        push = np.zeros(2)
        r = self.cfg.avoid_radius
        for other in self.road.close_vehicles_to(self, r, sort=False):
            if not isinstance(other, HighwayPedestrian):
                continue
            diff = self.xy - other.xy
            dist = math.hypot(diff[0], diff[1])
            if dist > 1e-6:
                push += (r - dist) / r * diff / dist
        return push

    def act(self, action: dict | str | None = None) -> None:
        """Decide this step's velocity and mode change from the state at the start of the step."""
        cfg, geo, dt, t = self.cfg, self.geo, self.geo.dt, self.ptype
        u = self.rng.random(6)
        start_cross = start_pause = False
        v_walk, beta = np.zeros(2), self.beta
        to_road = 1.0 if self.side == 0 else -1.0
        if self.mode == WALK:
            to_goal = self.goal - self.xy
            dist = math.hypot(to_goal[0], to_goal[1])
            heading = to_goal / max(dist, 1e-6)
            normal = np.array([-heading[1], heading[0]])
            beta = min(max((1.0 - t.commitment) * self.beta + t.sigma * self.rng.standard_normal(), -cfg.max_offset),
                       cfg.max_offset)
            short = min(dist, cfg.lookahead) * heading + beta * normal
            v_walk = self.walk_speed * short / max(math.hypot(short[0], short[1]), 1e-6)
            v_walk = v_walk + cfg.avoid_gain * self._avoidance()
            speed = max(math.hypot(v_walk[0], v_walk[1]), 1e-6)
            cos_road = max(v_walk[1] * to_road / speed, 0.0)
            curb_y = geo.y_curb_right if self.side == 0 else geo.y_curb_left
            hazard = (cfg.cross_rate * t.cross_propensity * (1.0 + cfg.cross_heading_gain * cos_road)
                      * (1.0 + cfg.cross_curb_gain * math.exp(-abs(self.xy[1] - curb_y) / cfg.curb_scale)))
            start_cross = u[0] < -math.expm1(-hazard * dt)
            near_door = np.abs(self.xy[0] - self.doors).min() < cfg.shop_radius
            steps_at_door = 2.0 * cfg.shop_radius / (self.walk_speed * dt)
            p_stop = 1.0 - (1.0 - t.stop_chance) ** (1.0 / steps_at_door)
            start_pause = (not start_cross) and near_door and self.timer >= 0.0 and u[1] < p_stop
        keep_walking = self.mode == WALK and not start_cross and not start_pause
        if self.mode == CROSS or start_cross:
            cross_dir = (1.0 if self.side == 1 else -1.0) if self.mode == CROSS else to_road
            vel = np.array([0.0, cross_dir * cfg.cross_speed])
        elif keep_walking:
            vel = v_walk
        else:
            vel = np.zeros(2)
        self._plan = (vel, beta, start_cross, start_pause, keep_walking, u)

    def step(self, dt: float) -> None:
        """Apply the decision of :meth:`act`: move, then the mode / timer / goal transitions."""
        cfg = self.cfg
        vel, beta, start_cross, start_pause, keep_walking, u = self._plan
        paused = self.mode == PAUSE
        self.vel = vel
        self.xy = self.xy + vel * dt
        if keep_walking:
            lo, hi = self._bounds(self.side)
            self.xy[1] = min(max(self.xy[1], lo), hi)
        if start_pause:
            self.timer = cfg.pause_min + u[2] * (cfg.pause_max - cfg.pause_min)
            self.mode = PAUSE
        elif paused:
            self.timer -= dt
            if self.timer <= 0.0:
                self.timer, self.mode = -cfg.pause_cooldown, WALK
        elif keep_walking and self.timer < 0.0:
            self.timer = min(self.timer + dt, 0.0)
        if start_cross:
            self.side, self.mode = 1 - self.side, CROSS
        arrived = False
        if self.mode == CROSS:
            lo, hi = self._bounds(self.side)
            arrived = lo <= self.xy[1] <= hi
            if arrived:
                self.mode = WALK
        reached = keep_walking and math.hypot(*(self.goal - self.xy)) < cfg.goal_radius
        if reached or arrived:
            lo, hi = self._bounds(self.side)
            self.goal = np.array([self.geo.x_min + u[3] * (self.geo.x_max - self.geo.x_min), lo + u[4] * (hi - lo)])
        if keep_walking:
            self.beta = beta
        elif arrived:
            self.beta = 0.0
        # highway-env bookkeeping every Vehicle does: frame copy, heading/speed, lane index.
        self.position = to_highway(self.xy)
        self.speed = math.hypot(vel[0], vel[1])
        self.heading = -math.atan2(vel[1], vel[0]) if self.speed > 0 else 0.0
        self.on_state_update()


def highway_episode(cfg: JaywalkConfig, seed: int, steps: int, accel: float) -> tuple[float, int, float]:
    """One highway-env episode. Returns (stepping seconds, steps run, fraction of pedestrian-steps crossing)."""
    geo = cfg.geometry
    road = Road(network=build_road_network(geo), np_random=np.random.RandomState(seed))
    rng = np.random.default_rng(seed)
    ego = ego_vehicle_class(geo)(road, to_highway(ego_center(geo, 0.0)), 0.0, geo.speed_limit)
    road.vehicles.append(ego)
    peds = [HighwayPedestrian(road, geo, cfg.pedestrians, rng) for _ in range(cfg.pedestrians.n_pedestrians)]
    road.vehicles.extend(peds)
    for _ in range(cfg.warmup_steps):
        for p in peds:
            p.act()
        for p in peds:
            p.step(geo.dt)
    ego.act({"acceleration": accel, "steering": 0.0})
    crossing = 0
    t0 = time.perf_counter()
    for _ in range(steps):
        road.act()
        road.step(geo.dt)
        crossing += sum(p.mode == CROSS for p in peds)
    return time.perf_counter() - t0, steps, crossing / (steps * len(peds))


def ours(cfg: JaywalkConfig, episodes: int, steps: int, accel: float) -> tuple[float, float, float]:
    """Batched JaywalkSim. Returns (construction seconds, stepping seconds, fraction crossing)."""
    t0 = time.perf_counter()
    sim = JaywalkSim(cfg, list(range(episodes)))
    t1 = time.perf_counter()
    a = torch.full((episodes,), accel)
    crossing = 0.0
    for _ in range(steps):
        sim.step(a)
        crossing += float((sim.peds.mode == CROSS).float().mean())
    return t1 - t0, time.perf_counter() - t1, crossing / steps


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=256)
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--hw-episodes", type=int, default=4)
    ap.add_argument("--accel", type=float, default=0.0, help="constant ego acceleration, m/s^2")
    ap.add_argument("--split", default="test")
    ap.add_argument("--repeats", type=int, default=3, help="timed runs of (a); (b) times each episode")
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    args = ap.parse_args(argv)
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    cfg = JaywalkScenario().config(args.split)
    m = cfg.pedestrians.n_pedestrians
    print(f"jaywalk {args.split}: {m} pedestrians, dt={cfg.geometry.dt}s, torch {torch.__version__} "
          f"({torch.get_num_threads()} threads)")

    ours(cfg, 8, 5, args.accel)  # warm torch up
    runs = [ours(cfg, args.episodes, args.steps, args.accel) for _ in range(args.repeats)]
    rates_ours = sorted(args.episodes * args.steps / step_s for _, step_s, _ in runs)
    build_s, cross_ours = runs[0][0], float(np.mean([c for *_, c in runs]))
    print(f"(a) JaywalkSim   E={args.episodes} x {args.steps} steps, {args.repeats} runs "
          f"(construction {build_s:.2f} s, not timed): best {rates_ours[-1]:10,.0f}  "
          f"median {float(np.median(rates_ours)):10,.0f} episode-steps/s")

    hw = [highway_episode(cfg, e, args.steps, args.accel) for e in range(args.hw_episodes)]
    rates_hw = sorted(n / s for s, n, _ in hw)
    cross_hw = float(np.mean([c for *_, c in hw]))
    print(f"(b) highway-env  {args.hw_episodes} episodes x {args.steps} steps, one at a time:"
          f"{'':>19} best {rates_hw[-1]:10,.0f}  median {float(np.median(rates_hw)):10,.0f} episode-steps/s")
    print(f"speed-up (a)/(b): best/best {rates_ours[-1] / rates_hw[-1]:,.0f}x, "
          f"median/median {float(np.median(rates_ours)) / float(np.median(rates_hw)):,.0f}x  "
          f"(goal >= 300x at 256 episodes)")
    print(f"sanity: fraction of pedestrian-steps crossing: ours {cross_ours:.4f}, highway-env {cross_hw:.4f}")


if __name__ == "__main__":
    main()
