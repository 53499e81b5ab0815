"""The same traffic as highway-env objects: the reference :mod:`.traffic` is validated against.

:func:`build_road` turns one episode of a :class:`~.traffic.TrafficState` into a highway-env
``Road`` on ``RoadNetwork.straight_road_network`` with one ``IDMVehicle`` per vehicle, in the same
order; :func:`read_road` reads the vehicles back as arrays. A trait is set as the vehicle's
instance attribute (``POLITENESS``, ``LANE_CHANGE_MIN_ACC_GAIN``, ``LANE_CHANGE_MAX_BRAKING_IMPOSED``,
``DELTA``), which is how highway-env's own ``randomize_behavior`` varies ``DELTA``. highway-env has no
aggressive merges: the ``aggressive`` flag is not carried over.
"""

from __future__ import annotations

import numpy as np
from highway_env.road.road import Road, RoadNetwork
from highway_env.vehicle.behavior import IDMVehicle

from .traffic import HighwayRoad, TrafficState

NODES = ("0", "1")  # straight_road_network's default node names


def build_road(state: TrafficState, road: HighwayRoad, episode: int, seed: int = 0, traits: bool = True) -> Road:
    """highway-env's road of episode ``episode`` of ``state``; ``road.np_random`` seeded with ``seed``
    (IDMVehicle draws nothing from it on a straight road, but set explicitly all the same).

    traits: set each vehicle's politeness, gain threshold, imposed braking and exponent from ``state``;
    False leaves IDMVehicle's class constants (the target speed is always the state's)."""
    if road.lane_width != 4.0:
        raise ValueError("straight_road_network builds 4 m lanes (StraightLane.DEFAULT_WIDTH)")
    net = RoadNetwork.straight_road_network(lanes=road.n_lanes, length=road.length, speed_limit=road.speed_limit)
    hw = Road(network=net, np_random=np.random.RandomState(seed), record_history=False)
    s = state.select(slice(episode, episode + 1))
    col = {name: t[0].tolist() for name, t in s.__dict__.items() if name != "impact"}
    impact = s.impact[0].tolist()
    for i in range(len(col["x"])):
        veh = IDMVehicle(hw, [col["x"][i], col["y"][i]], heading=col["heading"][i], speed=col["speed"][i],
                         target_lane_index=(*NODES, int(col["target_lane"][i])),
                         target_speed=col["target_speed"][i], timer=col["timer"][i])
        veh.timer = col["timer"][i]  # the constructor replaces a zero timer by its own formula
        if traits:
            veh.POLITENESS = col["politeness"][i]
            veh.LANE_CHANGE_MIN_ACC_GAIN = col["min_acc_gain"][i]
            veh.LANE_CHANGE_MAX_BRAKING_IMPOSED = col["max_braking_imposed"][i]
            veh.DELTA = col["delta"][i]
        veh.crashed = bool(col["crashed"][i])
        veh.impact = np.array(impact[i]) if col["has_impact"][i] else None
        hw.vehicles.append(veh)
    return hw


def read_road(hw: Road) -> dict[str, np.ndarray]:
    """The vehicles of ``hw`` as ``[V]`` arrays: x, y, heading, speed (float64), lane, target_lane (int64),
    timer (float64), crashed (bool)."""
    vs = hw.vehicles
    return {
        "x": np.array([v.position[0] for v in vs]), "y": np.array([v.position[1] for v in vs]),
        "heading": np.array([v.heading for v in vs], dtype=np.float64),
        "speed": np.array([v.speed for v in vs], dtype=np.float64),
        "lane": np.array([v.lane_index[2] for v in vs]), "target_lane": np.array([v.target_lane_index[2] for v in vs]),
        "timer": np.array([v.timer for v in vs], dtype=np.float64), "crashed": np.array([v.crashed for v in vs]),
    }


def step_road(hw: Road, dt: float) -> None:
    """One step as highway-env's environments take it."""
    hw.act()
    hw.step(dt)


__all__ = ["NODES", "build_road", "read_road", "step_road"]
