"""The highway scenario (issue 23): the plugin, its simulation, the oracle, the gym env and the renderer."""

from __future__ import annotations

from dataclasses import fields, replace

import gymnasium
import numpy as np
import pytest
import torch

import capo  # noqa: F401  (registers capo/Highway-v0)
from capo.evaluate import road_spec, run_episodes
from capo.predictors.constant_velocity import ConstantVelocityPredictor
from capo.predictors.oracle import OraclePredictor
from capo.registry import PLANNERS, make_planner
from capo.scenarios import get_scenario, scenario_config
from scenarios.base import COLLISION, RUNNING, ScenarioConfig, Simulation
from scenarios.highway import HighwayConfig, HighwaySim, HighwayV2Config, highway_config
from scenarios.highway.traffic import AggressiveMerge, TraitRanges


def calm(split: str = "train"):
    """No aggressive merges: the traffic is deterministic given the ego's motion."""
    cfg = highway_config(split)
    return replace(cfg, traffic=replace(cfg.traffic, aggressive=AggressiveMerge(rate=0.0)))


def test_registered_with_both_splits_and_more_aggressive_test_traffic():
    scenario = get_scenario("highway")
    train, test = scenario.config("train"), scenario_config("highway", "test")
    assert isinstance(train, ScenarioConfig) and (train.split, test.split) == ("train", "test")
    assert test.traffic.traits.aggressive_share > train.traffic.traits.aggressive_share
    road = road_spec(train)
    assert (road.agent_length, road.agent_width, road.agent_radius) == (5.0, 2.0, 0.0)
    assert road.lane_center == -train.ego_lane * train.road_geometry.lane_width
    with pytest.raises(ValueError, match="ego_lane"):
        highway_config(ego_lane=7)


def test_version_2_is_the_default_and_pins_the_slow_mergers_world():
    """highway@2 is results/highway/calibration.md's world F, its training traffic half as aggressive."""
    from capo.scenarios import canonical_scenario, stored_scenario_name

    assert canonical_scenario("highway") == "highway@2" and stored_scenario_name("highway@1") == "highway"
    train, test = highway_config("train"), highway_config("test")
    assert type(train) is HighwayV2Config and HighwayV2Config.scenario_version == 2
    assert type(highway_config("test", version=1)) is HighwayConfig and HighwayConfig.scenario_version == 1
    assert test.traffic == replace(train.traffic, traits=replace(train.traffic.traits, aggressive_share=0.5))
    assert train.traffic.n_vehicles == 40 and train.traffic.traits == TraitRanges(
        target_speed=(18.0, 28.0), politeness=(0.0, 0.5), min_acc_gain=(0.1, 0.3), max_braking_imposed=(1.5, 3.0),
        delta=(4.0, 4.0), aggressive_share=0.25, lane_speed_offset=(-6.0, 4.0, -6.0, -10.0))
    assert train.traffic.aggressive == AggressiveMerge(
        rate=3.0, min_acc_gain=-1e9, min_front_gap=8.0, commit_gap=0.5, ahead_of_controlled_only=True,
        announce_share=1.0, announce_time=2.5, announce_offset=1.0)
    v1 = highway_config("test", version=1)  # everything but the traffic is version 1's
    assert HighwayConfig(**{f.name: getattr(test, f.name) for f in fields(test)}) == replace(v1, traffic=test.traffic)
    with pytest.raises(ValueError, match="versions 1, 2"):
        highway_config("test", version=3)


def test_simulation_protocol_shapes_and_the_ego_keeps_its_lane():
    cfg = highway_config("test")
    sim = cfg.simulation([1, 2, 3])
    assert isinstance(sim, Simulation) and len(sim.ego_history) == cfg.past_steps
    obs = sim.observe()
    start_speed = sim.v.clone()
    e, m, p = 3, cfg.traffic.n_vehicles, cfg.past_steps
    assert obs.agents_past.shape == (e, m, p, 2) and obs.mask.shape == (e, m) and obs.ego.shape == (e, 3)
    assert obs.mask.any(dim=1).all()  # traffic around every ego
    for _ in range(40):
        sim.step(torch.zeros(3))
    ego = sim.traffic
    assert torch.equal(ego.y[:, 0], torch.full((3,), cfg.ego_lane * cfg.road_geometry.lane_width,
                                               dtype=torch.float64))
    assert sim.t == 40 and len(sim.ego_history) == p + 40
    running = sim.outcome == RUNNING
    torch.testing.assert_close(sim.v[running], start_speed[running])  # accel 0: the speed it started at


def test_an_episode_does_not_depend_on_its_batch():
    cfg = highway_config("test")
    alone, batch = cfg.simulation([7]), cfg.simulation([3, 7, 11])
    for step in range(30):
        accel = torch.full((3,), 1.0 if step < 10 else -2.0)
        alone.step(accel[:1])
        batch.step(accel)
    assert torch.equal(alone.observe().agents_past[0], batch.observe().agents_past[1])
    assert torch.equal(alone.x[0], batch.x[1])


def test_realised_futures_are_the_later_observations():
    cfg = highway_config("test")
    sim = cfg.simulation([5, 6])
    for _ in range(cfg.future_steps + 3):
        sim.step(torch.zeros(2))
    fut = sim.realised_futures(2)
    assert fut.shape == (2, cfg.traffic.n_vehicles, cfg.future_steps, 2)
    assert torch.equal(fut[:, :, -1], sim.positions[cfg.warmup_steps + 2 + cfg.future_steps - 1])


def test_flooring_it_into_traffic_ends_in_collisions():
    cfg = highway_config("test", version=1)
    sim = cfg.simulation(list(range(20)))
    for _ in range(cfg.max_steps):
        if not bool(sim.active.any()):
            break
        sim.step(torch.full((20,), cfg.accel_max))
    assert int((sim.outcome == COLLISION).sum()) >= 5  # 9 of these 20: the others find their lane free


def test_the_oracle_without_random_merges_predicts_a_constant_speed_ego_exactly():
    cfg = calm("test")
    sim: HighwaySim = cfg.simulation([4, 9])
    obs = sim.observe()
    futures = cfg.oracle_sample(obs.state, obs.mask, 2, torch.Generator().manual_seed(0))  # [2, M, 2, T, 2]
    for _ in range(cfg.future_steps):
        sim.step(torch.zeros(2))  # the oracle rolls the ego out at constant speed
    real = sim.realised_futures(0)
    mask = obs.mask[:, :, None, None]
    for k in range(2):
        err = torch.where(mask, (futures[:, :, k] - real).abs(), torch.zeros_like(real))
        assert float(err.max()) < 1e-3  # float64 traffic, float32 observations
    unobserved = ~obs.mask
    assert torch.equal(futures[unobserved][:, 0, 0], obs.agents_past[:, :, -1][unobserved])


@pytest.mark.parametrize("planner", PLANNERS.names())
def test_every_planner_drives_it_with_constant_velocity_and_the_oracle(planner):
    cfg = highway_config("test", route_length=120.0, max_time=10.0)  # short: the oracle rolls out all the traffic
    for predictor, k in ((ConstantVelocityPredictor(cfg), 1), (OraclePredictor(cfg), 2)):
        rows = run_episodes(cfg, make_planner(planner), predictor, [0, 1], k)
        assert len(rows) == 2
        assert all(r["planner_fallbacks"] == 0 and r["prediction_fallbacks"] == 0 for r in rows)
        assert all(r["outcome"] in ("success", "collision", "timeout") for r in rows)
        assert all(np.isfinite(r["ade"]) and r["speed"] > 5.0 for r in rows)


def test_the_gym_environment_passes_check_env_and_matches_the_simulation():
    from gymnasium.utils.env_checker import check_env

    env = gymnasium.make("capo/Highway-v0", render_mode="rgb_array")
    check_env(env.unwrapped, skip_render_check=True)
    obs, info = env.reset(seed=12)
    sim = highway_config("test").simulation([12])
    for _ in range(5):
        obs, reward, terminated, truncated, info = env.step(np.array([0.5], np.float32))
        sim.step(torch.tensor([0.5]))
    np.testing.assert_array_equal(obs["agents_past"], sim.observe().agents_past[0].numpy())
    frame = env.render()
    assert frame.shape == (200, 1000, 3) and frame.dtype == np.uint8
    assert len(np.unique(frame.reshape(-1, 3), axis=0)) > 5  # lanes, vehicles, text: not a blank frame


def test_the_renderer_draws_vehicles_and_predictions():
    cfg = highway_config("test")
    renderer = get_scenario("highway").renderer(cfg)
    sim = cfg.simulation([3])
    obs = sim.observe()
    agents = obs.agents_past[0, :, -1].numpy()
    plain = renderer.frame(float(sim.x[0]), float(sim.v[0]), agents, None, obs.mask[0].numpy())
    futures = cfg.oracle_sample(obs.state, obs.mask, 2, torch.Generator().manual_seed(1))[0].numpy()
    drawn = renderer.frame(float(sim.x[0]), float(sim.v[0]), agents, futures, obs.mask[0].numpy())
    orange = np.all(drawn == np.array([255, 150, 0]), axis=-1) | (np.abs(drawn.astype(int) - [255, 150, 0]).sum(-1)
                                                                  < 120)
    assert orange.sum() > orange.size * 1e-4 and not np.array_equal(plain, drawn)
    with pytest.raises(ValueError, match="predictions"):
        renderer.frame(0.0, 0.0, agents, futures[:2], obs.mask[0].numpy())


def test_the_smoke_preset_runs_on_the_highway(tmp_path):
    """`capo grid --preset smoke scenario="highway"`: R2P2 trained on vehicles, evaluated, diagnosed, tabled."""
    import sqlite3

    from capo.cli import main

    out = tmp_path / "store"
    args = ["grid", "--preset", "smoke", "--out", str(out), "--workers", "1", "--quiet", 'scenario="highway"',
            "frontier.cruise_speeds=[]", "collect.oracle_k=1", "diagnose.frames=8"]  # the oracle rollouts cost
    assert main(args) == 0
    with sqlite3.connect(out / "results.sqlite") as db:
        cells = db.execute("select count(*) from runs where status = 'done'").fetchone()[0]
    assert cells == 3  # nll, cf_max, constant velocity on idm
    table = (out / "table.md").read_text()
    assert "highway" in table and "R2P2" in table


def test_lane_speed_offsets_shift_the_target_speeds_of_each_lane():
    from scenarios.highway.traffic import HighwayRoad, TrafficConfig, TraitRanges, spawn
    from scenarios.noise import CounterNoise

    road, noise = HighwayRoad(), CounterNoise(torch.arange(50))
    plain = TrafficConfig(traits=TraitRanges(target_speed=(20.0, 26.0)))
    shifted = replace(plain, traits=replace(plain.traits, lane_speed_offset=(4.0, 2.0, -4.0, -8.0)))
    a, b = spawn(road, plain, noise), spawn(road, shifted, noise)
    offset = torch.tensor([4.0, 2.0, -4.0, -8.0], dtype=torch.float64)[a.lane]
    torch.testing.assert_close(b.target_speed, a.target_speed + offset)
    assert torch.equal(a.x, b.x) and torch.equal(a.lane, b.lane)
    with pytest.raises(ValueError, match="one entry per lane"):
        spawn(road, replace(plain, traits=replace(plain.traits, lane_speed_offset=(1.0,))), noise)


def test_an_announced_merge_holds_the_lane_edge_then_changes_lane():
    from scenarios.highway.traffic import HighwayRoad, TrafficConfig, make_state, step
    from scenarios.noise import CounterNoise

    road = HighwayRoad()
    eager = AggressiveMerge(rate=1000.0, max_braking_imposed=1000.0, min_acc_gain=-10.0)  # fires at once
    announced = replace(eager, announce_share=1.0, announce_time=1.5, announce_offset=1.0)
    x, lane = torch.tensor([[100.0, 300.0]]), torch.tensor([[1, 3]])
    start = make_state(x, lane, torch.full((1, 2), 20.0), road, aggressive=torch.tensor([[True, False]]))
    now = step(start, road, TrafficConfig(n_vehicles=2, aggressive=eager), CounterNoise(torch.tensor([0])))
    assert int(now.target_lane[0, 0]) != 1 and int(now.merge_lane[0, 0]) == -1  # highway-env's: at once
    cfg = TrafficConfig(n_vehicles=2, aggressive=announced)
    noise, s = CounterNoise(torch.tensor([0])), start
    s = step(s, road, cfg, noise)
    wanted = int(s.merge_lane[0, 0])
    assert wanted in (0, 2) and int(s.target_lane[0, 0]) == 1
    side = 1.0 if wanted == 2 else -1.0
    for t in range(1, 15):  # announced for 1.5 s: edging to 1 m off the centre, in its lane
        noise.step = t
        s = step(s, road, cfg, noise)
        assert int(s.lane[0, 0]) == 1 and int(s.target_lane[0, 0]) == 1
    assert abs(float(s.y[0, 0]) - (4.0 + side * 1.0)) < 0.1
    noise.step = 15
    s = step(s, road, cfg, noise)  # 1.5 s: the merge is checked again and goes
    assert int(s.target_lane[0, 0]) == wanted and int(s.merge_lane[0, 0]) == -1
    for t in range(16, 40):
        noise.step = t
        s = step(s, road, cfg, noise)
        if int(s.lane[0, 0]) == wanted:
            break
    assert int(s.lane[0, 0]) == wanted  # (and, aggressive at 1000 /s, it announces its next merge at once)


@pytest.mark.parametrize("commit_gap, merges", [(None, False), (1.0, True), (6.0, False)])
def test_a_committed_announced_merge_takes_the_gap_left_at_its_end(commit_gap, merges):
    """Announced with 8 m free ahead of the ego; the ego closes in at 5 m/s for 1.5 s (3 m bumper gap left at the
    end). The announcement's own check (8 m) refuses it then; a commit gap of 1 m lets it go, one of 6 m not."""
    from scenarios.highway.traffic import HighwayRoad, TrafficConfig, make_state, step
    from scenarios.noise import CounterNoise

    road = HighwayRoad()
    rule = AggressiveMerge(rate=1000.0, min_acc_gain=-1e9, min_front_gap=8.0, announce_share=1.0, announce_time=1.5,
                           commit_gap=commit_gap)
    # vehicle 0 (aggressive, the rightmost lane) 5 + 10.5 m ahead of vehicle 1 (the ego's role, the lane to its
    # left, 5 m/s faster, driven from outside at constant speed)
    x = torch.tensor([[115.5, 100.0]])
    start = make_state(x, torch.tensor([[3, 2]]), torch.tensor([[15.0, 20.0]]), road,
                       aggressive=torch.tensor([[True, False]]))
    cfg = TrafficConfig(n_vehicles=2, aggressive=rule)
    controlled, accel = torch.tensor([[False, True]]), torch.zeros(1, 2, dtype=torch.float64)
    noise, s = CounterNoise(torch.tensor([0])), start
    s = step(s, road, cfg, noise, controlled, accel)
    assert int(s.merge_lane[0, 0]) == 2  # announced towards the ego's lane (10.5 m >= 8 m)
    for t in range(1, 16):
        noise.step = t
        s = step(s, road, cfg, noise, controlled, accel)
    gap = float(s.x[0, 0] - s.x[0, 1]) - 5.0
    assert 1.0 < gap < 6.0
    assert (int(s.target_lane[0, 0]) == 2) is merges and int(s.merge_lane[0, 0]) == -1


@pytest.mark.parametrize("follower_controlled", [True, False])
def test_merges_ahead_of_controlled_only_cut_in_in_front_of_the_ego_alone(follower_controlled):
    from scenarios.highway.traffic import HighwayRoad, TrafficConfig, make_state, step
    from scenarios.noise import CounterNoise

    road = HighwayRoad()
    rule = AggressiveMerge(rate=1000.0, min_acc_gain=-1e9, min_front_gap=5.0, ahead_of_controlled_only=True)
    x = torch.tensor([[115.0, 100.0]])  # vehicle 0 in the rightmost lane, 10 m bumper gap ahead of vehicle 1
    start = make_state(x, torch.tensor([[3, 2]]), torch.tensor([[20.0, 20.0]]), road,
                       aggressive=torch.tensor([[True, False]]))
    controlled = torch.tensor([[False, follower_controlled]])
    s = step(start, road, TrafficConfig(n_vehicles=2, aggressive=rule), CounterNoise(torch.tensor([0])), controlled,
             torch.zeros(1, 2, dtype=torch.float64))
    assert (int(s.target_lane[0, 0]) == 2) is follower_controlled


@pytest.mark.parametrize("bumper_gap, merges", [(2.0, False), (4.0, True)])
def test_an_aggressive_merge_with_a_front_gap_rule_takes_any_gap_that_fits(bumper_gap, merges):
    from scenarios.highway.traffic import HighwayRoad, TrafficConfig, make_state, step
    from scenarios.noise import CounterNoise

    road = HighwayRoad()
    rule = AggressiveMerge(rate=1000.0, min_acc_gain=-1e9, min_front_gap=3.0)  # fires at once, any gain
    x = torch.tensor([[100.0, 100.0 + 5.0 + bumper_gap]])  # the other one just ahead in the lane to the right
    start = make_state(x, torch.tensor([[0, 1]]), torch.full((1, 2), 20.0), road,
                       aggressive=torch.tensor([[True, False]]))
    s = step(start, road, TrafficConfig(n_vehicles=2, aggressive=rule), CounterNoise(torch.tensor([0])))
    assert (int(s.target_lane[0, 0]) == 1) is merges
    # MOBIL's braking rule guards only the new follower (none here): it takes even the 2 m gap ahead
    braking = replace(rule, min_front_gap=None)
    s = step(start, road, TrafficConfig(n_vehicles=2, aggressive=braking), CounterNoise(torch.tensor([0])))
    assert int(s.target_lane[0, 0]) == 1
