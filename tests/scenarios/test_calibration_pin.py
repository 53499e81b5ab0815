"""Pins the calibrated scenario and planner defaults.

These values are the ones results/calibration.md was measured with (500 paired test
episodes on evaluation seeds 0 and 1, oracle K = 5 against constant velocity, for
idm, stopper and mpc). Changing any of them changes every closed-loop figure of the
project: it requires re-running the calibration (results/calibration/run_final.sh,
i.e. scripts/calibrate.py) and updating results/calibration.md, then this test.
"""

from __future__ import annotations

from dataclasses import asdict

from planners.idm import IDMConfig
from planners.mpc import MPCConfig
from planners.stopper import StopperConfig
from scenarios.jaywalk import (
    JaywalkConfig,
    JaywalkScenario,
    PedestrianConfig,
    PedestrianType,
    RoadGeometry,
    jaywalk_config,
)
from scenarios.jaywalk.pedestrians import CrossingIntent, IntentPedestrianConfig
from scenarios.jaywalk.sim import JaywalkV2Config

JAYWALK = {
    "split": "train", "past_steps": 10, "future_steps": 30, "warmup_steps": 20, "max_time": 60.0,
    "observe_behind": 10.0, "observe_ahead": 80.0, "accel_min": -9.0, "accel_max": 4.0,
    "test_cross_multiplier": 3.0, "pedestrian_clearance": 0.8,
}
PEDESTRIANS = {
    "n_pedestrians": 40, "speed_mean": 2.0, "speed_std": 0.2, "lookahead": 4.0, "max_offset": 2.0,
    "goal_radius": 1.0, "avoid_radius": 1.0, "avoid_gain": 1.5, "shop_radius": 1.0, "pause_min": 2.0,
    "pause_max": 6.0, "pause_cooldown": 4.0, "cross_rate": 0.003, "cross_heading_gain": 4.0,
    "cross_curb_gain": 3.0, "curb_scale": 0.5, "cross_speed": 2.0,
}
TYPES = (
    PedestrianType(sigma=0.10, commitment=0.20, stop_chance=0.10, cross_propensity=0.05, share=0.45),
    PedestrianType(sigma=0.20, commitment=0.10, stop_chance=0.35, cross_propensity=0.2, share=0.45),
    PedestrianType(sigma=0.40, commitment=0.04, stop_chance=0.15, cross_propensity=6.0, share=0.10),
)
IDM = {"max_accel": 2.0, "comfort_decel": 3.0, "time_headway": 1.0, "min_gap": 2.0, "delta": 4.0,
       "max_brake": 6.0, "lateral_margin": 0.3, "moving_obstacles": False}
STOPPER = {"cruise_accel": 1.5, "speed_tolerance": 0.3, "brake_decel": 5.0, "max_brake": 8.0, "stop_gap": 3.0,
           "reaction_time": 0.5, "hold_margin": 10.0, "lateral_margin": 0.3}
MPC = {"a_min": -8.0, "a_max": 2.0, "j_max": 30.0, "w_speed": 1.0, "w_accel": 0.2, "w_jerk": 0.02,
       "w_slack": 1000.0, "w_slack_quad": 10.0, "min_gap": 2.0, "lateral_margin": 0.3, "speed_tolerance": 0.1,
       "terminal_decel": 6.0}


def test_jaywalk_defaults_are_pinned():
    cfg = asdict(JaywalkConfig())
    assert cfg.pop("geometry") == asdict(RoadGeometry())
    cfg.pop("pedestrians")
    assert cfg == JAYWALK


def test_road_geometry_is_pinned():
    g = RoadGeometry()
    assert (g.route_length, g.speed_limit, g.dt, g.lane_width, g.sidewalk_width) == (200.0, 20.1168, 0.1, 3.5, 4.0)
    assert (g.ego_length, g.ego_width, g.pedestrian_radius) == (4.5, 1.8, 0.3)


def test_pedestrian_defaults_and_types_are_pinned():
    cfg = PedestrianConfig()
    fields = asdict(cfg)
    fields.pop("types")
    assert fields == PEDESTRIANS
    assert cfg.types == TYPES


def test_test_split_multiplies_the_crossing_rate():
    test = jaywalk_config("test", version=1)
    assert test.test_cross_multiplier == 3.0
    assert test.pedestrians.cross_rate == PEDESTRIANS["cross_rate"] * 3.0
    assert jaywalk_config("train", version=1).pedestrians.cross_rate == PEDESTRIANS["cross_rate"]
    assert jaywalk_config("test").pedestrians.cross_rate == V2_PEDESTRIANS["cross_rate"] * 3.0


# Version 2 (issue 22): version 1's fields except these, and the announced crossings. Screened on the
# test split (results/calibration.md, "Version 2"); the defaults of new grids.
V2_PEDESTRIANS = {**PEDESTRIANS, "cross_rate": 0.0045, "cross_curb_gain": 0.0}
INTENT = {"announce_share": 0.9, "approach_ahead": 2.0, "wait_min": 1.0, "wait_max": 3.0, "balk_chance": 0.2}


def test_version_2_defaults_are_pinned():
    assert JaywalkScenario.default_version == 2 and JaywalkScenario.versions == (1, 2)
    cfg = jaywalk_config("train")
    assert type(cfg) is JaywalkV2Config and cfg.scenario_version == 2
    fields = asdict(cfg)
    assert fields.pop("geometry") == asdict(RoadGeometry())
    peds = fields.pop("pedestrians")
    assert fields == JAYWALK  # the world around the pedestrians is version 1's
    assert type(cfg.pedestrians) is IntentPedestrianConfig and cfg.pedestrians.types == TYPES
    assert peds.pop("intent") == INTENT == asdict(CrossingIntent())
    peds.pop("types")
    assert peds == V2_PEDESTRIANS


def test_planner_defaults_are_pinned():
    assert asdict(IDMConfig()) == IDM
    assert asdict(StopperConfig()) == STOPPER
    mpc = asdict(MPCConfig())
    assert {k: mpc[k] for k in MPC} == MPC
