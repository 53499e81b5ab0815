"""The ported traffic (scenarios/highway/traffic.py) against highway-env's own IDMVehicles.

Each scene is built twice: batched in the port, and scene by scene as a highway-env ``Road`` on
``RoadNetwork.straight_road_network`` with ``IDMVehicle``s (scenarios/highway/reference.py), then
both are stepped (``road.act(); road.step(dt)``) and compared at every step.

highway-env is ill-conditioned once a vehicle that has not crashed slows below about 1 m/s
(typically behind a crash): ``steering_control`` divides by the speed, and a 1e-15 m change of
one vehicle's position then grows to 1e-3 m within about ten steps in highway-env itself
(:func:`test_highway_env_diverges_from_itself_near_a_stop`), so no port that is not bit-identical
can follow it there. A scene is therefore compared up to the first step at which such a slow
vehicle appears, and at least 100 scenes must be compared over all their 100 steps.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from scenarios.highway.reference import build_road, read_road, step_road
from scenarios.highway.traffic import (
    AggressiveMerge,
    HighwayRoad,
    IDMParams,
    TrafficConfig,
    TrafficState,
    TraitRanges,
    Traits,
    _neighbours,
    make_state,
    sample_futures,
    spawn,
    step,
)
from scenarios.noise import CounterNoise, GeneratorNoise

CFG = TrafficConfig()
STEPS = 100
POS_TOL, SPEED_TOL = 1e-3, 1e-3  # [m], [m/s]
SLOW = 1.0  # [m/s] below it (not crashed) highway-env's steering control is ill-conditioned


def scenes(road: HighwayRoad, n_scenes: int, n_vehicles: int, seed: int, random_traits: bool = False) -> TrafficState:
    """Random scenes, ``[n_scenes, n_vehicles]``: vehicles strewn over ~30 m per vehicle and lane, off
    their lane centres by up to 0.5 m and 0.05 rad, a fifth of them already changing lane, speeds
    15-30 m/s and target speeds 20-35 m/s, random MOBIL timers. Dense enough that some vehicles
    collide, as in highway-env. ``random_traits``: politeness, gain threshold, imposed braking and
    IDM exponent drawn per vehicle instead of IDMVehicle's class defaults."""
    g = torch.Generator().manual_seed(seed)
    shape = (n_scenes, n_vehicles)

    def u() -> torch.Tensor:
        return torch.rand(shape, generator=g, dtype=torch.float64)

    lane = (u() * road.n_lanes).long()
    x = u() * 30.0 * n_vehicles / road.n_lanes
    y = lane * road.lane_width + (u() - 0.5)
    heading = (u() - 0.5) * 0.1
    speed = 15.0 + 15.0 * u()
    side = (lane + torch.where(u() < 0.5, -1, 1)).clamp(0, road.n_lanes - 1)
    target_lane = torch.where(u() < 0.2, side, lane)
    traits = {}
    if random_traits:
        traits = {"politeness": u(), "min_acc_gain": 0.5 * u(), "max_braking_imposed": 1.0 + 3.0 * u(),
                  "delta": 3.5 + u()}
    return make_state(x, lane, speed, road, y=y, heading=heading, target_lane=target_lane, timer=u(),
                      target_speed=20.0 + 15.0 * u(), **traits)


def run_both(state: TrafficState, road: HighwayRoad, cfg: TrafficConfig, steps: int,
             traits: bool = True) -> tuple[dict, dict]:
    """Step the port (batched) and highway-env (scene by scene). Returns two dicts of ``[T, E, V]`` arrays.

    traits: give highway-env's vehicles the state's traits; False leaves them IDMVehicle's class constants."""
    keys = ("x", "y", "speed", "lane", "target_lane", "crashed")
    port = {k: [] for k in keys}
    s = state
    for _ in range(steps):
        s = step(s, road, cfg)
        for k in keys:
            port[k].append(getattr(s, k).numpy())
    ref = {k: np.empty((steps, *state.x.shape), dtype=port[k][0].dtype) for k in keys}
    for e in range(state.x.shape[0]):
        hw = build_road(state, road, e, seed=e, traits=traits)
        for t in range(steps):
            step_road(hw, road.dt)
            r = read_road(hw)
            for k in keys:
                ref[k][t, e] = r[k]
    return {k: np.stack(v) for k, v in port.items()}, ref


def compared_steps(ref: dict) -> np.ndarray:
    """[E] int: the leading steps of each scene with no vehicle under :data:`SLOW` that has not crashed."""
    slow = ((np.abs(ref["speed"]) < SLOW) & ~ref["crashed"]).any(axis=2)  # [T, E]
    return np.where(slow.any(axis=0), slow.argmax(axis=0), slow.shape[0])


def assert_same(port: dict, ref: dict) -> dict[str, float]:
    """Within each scene's compared steps: positions and speeds within tolerance; lanes, lane decisions and
    crashes identical at every step. Returns the largest errors and the number of fully compared scenes."""
    n = compared_steps(ref)
    window = np.arange(port["x"].shape[0])[:, None, None] < n[None, :, None]  # [T, E, 1]
    err = {k: float(np.where(window, np.abs(port[k] - ref[k]), 0.0).max()) for k in ("x", "y", "speed")}
    assert err["x"] <= POS_TOL and err["y"] <= POS_TOL, err
    assert err["speed"] <= SPEED_TOL, err
    for k in ("target_lane", "lane", "crashed"):
        bad = np.argwhere((port[k] != ref[k]) & window)
        assert len(bad) == 0, f"{k} differs at (step, scene, vehicle) {bad[:5].tolist()}"
    err["full_scenes"] = int((n == port["x"].shape[0]).sum())
    return err


def decisions(run: dict) -> tuple[int, int]:
    """(lane-change decisions, aborted lane changes) in a run: target-lane changes away from / back to the lane."""
    target, lane = run["target_lane"], run["lane"]
    changed = target[1:] != target[:-1]
    aborted = changed & (target[1:] == lane[:-1])
    return int((changed & ~aborted).sum()), int(aborted.sum())


@pytest.mark.parametrize("n_lanes, seed", [(3, 0), (4, 1)])
def test_port_follows_highway_env_with_default_traits(n_lanes: int, seed: int) -> None:
    """60 scenes per road of 6 vehicles with IDMVehicle's class defaults, 100 steps: >= 50 fully compared
    per road, >= 100 in all."""
    road = HighwayRoad(n_lanes=n_lanes)
    port, ref = run_both(scenes(road, 60, 6, seed), road, CFG, STEPS, traits=False)
    err = assert_same(port, ref)
    assert err["full_scenes"] >= 50, err
    changes, aborts = decisions(ref)
    # The scenes exercise every branch: MOBIL lane changes, aborts, collisions.
    assert changes >= 50 and aborts >= 1 and ref["crashed"][-1].sum() >= 1, (changes, aborts)


def test_highway_env_diverges_from_itself_near_a_stop() -> None:
    """Why scenes are compared only while every moving vehicle is above 1 m/s: a vehicle braking to a stop
    behind a crash, moved by 1e-15 m in highway-env while still above 1 m/s, ends up centimetres away."""
    road = HighwayRoad(n_lanes=3)
    state = scenes(road, 50, 6, seed=5).select(slice(21, 22))  # a scene with a crash ahead of vehicle 5

    def run(nudge: float) -> tuple[np.ndarray, np.ndarray]:
        hw = build_road(state, road, 0)
        pos, speeds = [], []
        for t in range(STEPS):
            if t == 40:
                hw.vehicles[5].position[1] += nudge
            step_road(hw, road.dt)
            r = read_road(hw)
            pos.append(np.stack([r["x"], r["y"]]))
            speeds.append(r["speed"][5])
        return np.array(pos), np.array(speeds)

    p0, speed = run(0.0)
    p1, _ = run(1e-15)
    assert speed[40] > SLOW and abs(speed[-1]) < SLOW  # from moving to (nearly) stopped, not crashed
    diff = np.abs(p1 - p0).max(axis=(1, 2))
    assert diff[:45].max() < 1e-13 and diff.max() > 10 * POS_TOL, diff.max()


def test_port_follows_highway_env_with_per_vehicle_traits() -> None:
    """Politeness, gain threshold, imposed braking and exponent set per vehicle (instance attributes in highway-env)."""
    road = HighwayRoad(n_lanes=3)
    port, ref = run_both(scenes(road, 16, 6, seed=2, random_traits=True), road, CFG, STEPS)
    assert_same(port, ref)
    assert decisions(ref)[0] >= 10


def test_spawned_traffic_follows_highway_env() -> None:
    """``spawn``'s create_random placement, 4 lanes, 10 vehicles: free-flowing traffic, no collision."""
    road = HighwayRoad(n_lanes=4)
    state = spawn(road, replace(CFG, n_vehicles=10), CounterNoise(torch.arange(6)))
    port, ref = run_both(state, road, CFG, STEPS, traits=False)
    assert_same(port, ref)
    assert decisions(ref)[0] >= 5 and not ref["crashed"].any()


def test_neighbours_with_equal_positions_are_highway_envs() -> None:
    """Front / rear vehicles of every vehicle on every lane where vehicles share an x (a grid of starts) and
    straddle lanes: highway-env's loop keeps the last of equal front candidates and the first of equal rear ones."""
    road = HighwayRoad(n_lanes=4)
    g = torch.Generator().manual_seed(4)
    e, v = 20, 12
    x = (torch.randint(0, 4, (e, v), generator=g) * 15.0).double()
    y = torch.randint(0, 4, (e, v), generator=g) * 4.0 + (torch.rand(e, v, generator=g, dtype=torch.float64) - 0.5) * 5
    x[0, :] = -7.0  # off the road's start: on no lane
    state = make_state(x, torch.zeros(e, v, dtype=torch.long), torch.full((e, v), 20.0), road, y=y)
    front, rear = _neighbours(state, road, CFG.idm)
    for ep in range(e):
        hw = build_road(state, road, ep)
        for i, veh in enumerate(hw.vehicles):
            for lane in range(road.n_lanes):
                f, r = hw.neighbour_vehicles(veh, ("0", "1", lane))
                got = (int(front[ep, i, lane]), int(rear[ep, i, lane]))
                want = tuple(v if o is None else hw.vehicles.index(o) for o in (f, r))
                assert got == want, (ep, i, lane)
    assert (front[0] == v).all() and (rear[0] == v).all()


def test_defaults_are_highway_envs_class_constants() -> None:
    from highway_env.road.lane import StraightLane
    from highway_env.vehicle.behavior import IDMVehicle

    p, t = IDMParams(), Traits()
    pairs = [  # (ours, highway-env's)
        (p.acc_max, IDMVehicle.ACC_MAX), (p.comfort_acc_max, IDMVehicle.COMFORT_ACC_MAX),
        (p.comfort_acc_min, IDMVehicle.COMFORT_ACC_MIN), (p.distance_wanted, IDMVehicle.DISTANCE_WANTED),
        (p.time_wanted, IDMVehicle.TIME_WANTED), (p.lane_change_delay, IDMVehicle.LANE_CHANGE_DELAY),
        (p.tau_heading, IDMVehicle.TAU_HEADING), (p.tau_lateral, IDMVehicle.TAU_LATERAL),
        (p.max_steering, IDMVehicle.MAX_STEERING_ANGLE), (p.length, IDMVehicle.LENGTH), (p.width, IDMVehicle.WIDTH),
        (p.max_speed, IDMVehicle.MAX_SPEED), (p.min_speed, IDMVehicle.MIN_SPEED),
        (t.politeness, IDMVehicle.POLITENESS), (t.min_acc_gain, IDMVehicle.LANE_CHANGE_MIN_ACC_GAIN),
        (t.max_braking_imposed, IDMVehicle.LANE_CHANGE_MAX_BRAKING_IMPOSED), (t.delta, IDMVehicle.DELTA),
        (HighwayRoad().lane_width, StraightLane.DEFAULT_WIDTH),
    ]
    for i, (ours, theirs) in enumerate(pairs):
        assert ours == theirs, i


def test_default_timer_is_highway_envs() -> None:
    """Without a timer, ``make_state`` starts each vehicle's MOBIL clock as IDMVehicle's constructor does."""
    road = HighwayRoad(n_lanes=3)
    s = scenes(road, 2, 5, seed=3)
    s = make_state(s.x, s.lane, s.speed, road, y=s.y)
    from highway_env.road.road import Road, RoadNetwork
    from highway_env.vehicle.behavior import IDMVehicle

    hw = Road(network=RoadNetwork.straight_road_network(lanes=3))
    timers = [[IDMVehicle(hw, [float(s.x[e, i]), float(s.y[e, i])]).timer for i in range(5)] for e in range(2)]
    np.testing.assert_allclose(s.timer.numpy(), np.array(timers), rtol=0, atol=1e-12)


def test_aggressive_merges_change_lanes_more_and_only_when_enabled() -> None:
    road = HighwayRoad(n_lanes=3)
    base = spawn(road, replace(CFG, n_vehicles=12), CounterNoise(torch.arange(32)))
    agg = AggressiveMerge(rate=0.5)

    def run(state: TrafficState, cfg: TrafficConfig) -> tuple[int, TrafficState]:
        noise, s, n = CounterNoise(torch.arange(32)), state, 0
        for t in range(STEPS):
            noise.step = t
            nxt = step(s, road, cfg, noise)
            n += int((nxt.target_lane != s.target_lane).sum())
            s = nxt
        return n, s

    plain, s_plain = run(base, CFG)
    # Aggressive merges enabled but no aggressive vehicle: the plain traffic, bit for bit.
    same, s_same = run(base, replace(CFG, aggressive=agg))
    assert same == plain
    torch.testing.assert_close(s_same.x, s_plain.x, rtol=0, atol=0)
    everyone = replace(base, aggressive=torch.ones_like(base.aggressive))
    merges, _ = run(everyone, replace(CFG, aggressive=agg))
    assert merges > plain + 20, (merges, plain)
    with pytest.raises(ValueError, match="noise"):
        step(everyone, road, replace(CFG, aggressive=agg))


def test_spawn_draws_traits_and_is_batch_independent() -> None:
    road = HighwayRoad(n_lanes=4)
    cfg = replace(CFG, traits=TraitRanges(politeness=(0.0, 0.5), aggressive_share=0.3))
    a = spawn(road, cfg, CounterNoise(torch.tensor([3, 4, 5])))
    b = spawn(road, cfg, CounterNoise(torch.tensor([4])))
    for name, t in a.__dict__.items():
        torch.testing.assert_close(t[1], getattr(b, name)[0], msg=name)
    assert (a.politeness >= 0).all() and (a.politeness <= 0.5).all() and a.politeness.std() > 0.05
    assert a.aggressive.any() and not a.aggressive.all()
    assert (a.x[:, 1:] > a.x[:, :-1]).all() and (a.lane == a.target_lane).all()
    assert ((20.0 <= a.target_speed) & (a.target_speed <= 30.0)).all()


def test_oracle_is_the_simulation_step() -> None:
    """K = 1, one step of the oracle equals ``step`` with the same generator stream; with aggressive vehicles
    the K futures differ, and each is a possible world."""
    road = HighwayRoad(n_lanes=3)
    cfg = replace(CFG, n_vehicles=12, aggressive=AggressiveMerge(rate=1.0),
                  traits=TraitRanges(aggressive_share=1.0))
    state = spawn(road, cfg, CounterNoise(torch.arange(4)))
    g1, g2 = torch.Generator().manual_seed(7), torch.Generator().manual_seed(7)
    oracle = sample_futures(state, road, cfg, k=1, horizon=1, generator=g1)
    direct = step(state, road, cfg, GeneratorNoise(4, g2))
    torch.testing.assert_close(oracle[:, :, 0, 0], direct.position)
    futures = sample_futures(state, road, cfg, k=8, horizon=30, generator=torch.Generator().manual_seed(1))
    assert futures.shape == (4, 12, 8, 30, 2) and futures.dtype == torch.float64
    spread = futures[..., -1, 1].std(dim=2)  # lateral spread of the final positions over K
    assert (spread > 0.5).any()
    # Without aggressive vehicles the traffic is deterministic: every future is the same.
    calm = replace(state, aggressive=torch.zeros_like(state.aggressive))
    same = sample_futures(calm, road, cfg, k=3, horizon=10, generator=torch.Generator().manual_seed(1))
    torch.testing.assert_close(same[:, :, 0], same[:, :, 2], rtol=0, atol=0)


def test_fewer_than_three_lanes_is_refused() -> None:
    with pytest.raises(ValueError, match="3 lanes"):
        HighwayRoad(n_lanes=2)
