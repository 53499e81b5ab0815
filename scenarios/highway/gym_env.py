"""The highway scenario as a single-episode gymnasium environment, ``capo/Highway-v0``.

A thin wrapper over :class:`~scenarios.highway.sim.HighwaySim` with one episode, so the
environment and the batched simulation produce identical observations for one seed.

    import capo                                 # registers every scenario's environments
    env = gymnasium.make("capo/Highway-v0", split="test", render_mode="rgb_array")
"""

from __future__ import annotations

import numpy as np
from gymnasium import spaces

from ..gym_base import SimulationEnv
from .scenario import ENV_ID, HighwayScenario
from .sim import PARKED_X, HighwayConfig, highway_config

_ACCEL_MARGIN = 1e-3  # [m/s^2] float32 rounding of the realised acceleration
_PARKING = 10.0 * 1000  # [m] room for the parked slots behind PARKED_X (10 m apart)


class HighwayEnv(SimulationEnv):
    """One highway episode (:class:`scenarios.gym_base.SimulationEnv`: action, reward, outcomes).

    Observation: ``ego`` [3]; ``agents_past`` [M, P, 2] vehicle centres (road frame, m; a vehicle
    off the road waits far behind, unobserved); ``mask`` [M] int8.
    """

    def __init__(self, split: str = "test", config: HighwayConfig | None = None, render_mode: str | None = None,
                 collision_penalty: float = 100.0) -> None:
        super().__init__(config if config is not None else highway_config(split), render_mode, collision_penalty)
        g, m, p = self.cfg.road_geometry, self.cfg.traffic.n_vehicles, self.cfg.past_steps
        ego_low = np.array([0.0, 0.0, self.cfg.accel_min - _ACCEL_MARGIN], dtype=np.float32)
        ego_high = np.array([g.length, self.cfg.speed_limit, self.cfg.accel_max + _ACCEL_MARGIN], dtype=np.float32)
        # vehicles may drive off the lanes' end, or be pushed beyond the outer lanes by a crash
        low = np.broadcast_to(np.array([PARKED_X - _PARKING, -g.n_lanes * g.lane_width - 50.0], np.float32), (m, p, 2))
        high = np.broadcast_to(np.array([g.length + 2000.0, g.lane_width + 50.0], np.float32), (m, p, 2))
        self.observation_space = spaces.Dict({
            "ego": spaces.Box(ego_low, ego_high, dtype=np.float32),
            "agents_past": spaces.Box(low.copy(), high.copy(), dtype=np.float32),
            "mask": spaces.MultiBinary(m),
        })

    def make_renderer(self):
        from .render import HighwayRenderer  # pygame/highway-env only when rendering

        return HighwayRenderer(self.cfg)


def register_envs() -> None:
    """Register ``capo/Highway-v0`` with gymnasium; a no-op when already registered."""
    HighwayScenario().register_envs()


register_envs()

__all__ = ["HighwayEnv", "register_envs", "ENV_ID"]
