"""The jaywalking scenario as a single-episode gymnasium environment, ``capo/Jaywalk-v0``.

A thin wrapper over :class:`~scenarios.jaywalk.sim.JaywalkSim` with one episode, so the
environment and the batched simulation produce identical observations for one seed.

    import capo                                 # registers every scenario's environments
    env = gymnasium.make("capo/Jaywalk-v0", split="test", render_mode="rgb_array")

gymnasium >= 1.0 no longer loads ``gymnasium.envs`` entry points; like highway-env, importing
the package (``capo``, or this module) registers the id.
"""

from __future__ import annotations

import numpy as np
from gymnasium import spaces

from ..gym_base import SimulationEnv
from .scenario import ENV_ID, JaywalkScenario
from .sim import JaywalkConfig, jaywalk_config

_X_MARGIN = 50.0  # [m] pedestrians chase goals inside [x_min, x_max]; covers offset + avoidance overshoot
_ACCEL_MARGIN = 1e-3  # [m/s^2] float32 rounding of the realised acceleration (v_new - v) / dt


class JaywalkEnv(SimulationEnv):
    """One jaywalking episode (:class:`scenarios.gym_base.SimulationEnv`: action, reward, outcomes).

    Observation: ``ego`` [3], ``agents_past`` [M, P, 2] pedestrian positions, ``mask`` [M] int8.
    """

    def __init__(self, split: str = "test", config: JaywalkConfig | None = None, render_mode: str | None = None,
                 collision_penalty: float = 100.0) -> None:
        super().__init__(config if config is not None else jaywalk_config(split), render_mode, collision_penalty)
        geo, m, p = self.cfg.geometry, self.cfg.pedestrians.n_pedestrians, self.cfg.past_steps
        ego_low = np.array([0.0, 0.0, self.cfg.accel_min - _ACCEL_MARGIN], dtype=np.float32)
        ego_high = np.array([geo.x_max, geo.speed_limit, self.cfg.accel_max + _ACCEL_MARGIN], dtype=np.float32)
        ped_low = np.broadcast_to(np.array([geo.x_min - _X_MARGIN, geo.y_building_right], np.float32), (m, p, 2))
        ped_high = np.broadcast_to(np.array([geo.x_max + _X_MARGIN, geo.y_building_left], np.float32), (m, p, 2))
        self.observation_space = spaces.Dict({
            "ego": spaces.Box(ego_low, ego_high, dtype=np.float32),
            "agents_past": spaces.Box(ped_low.copy(), ped_high.copy(), dtype=np.float32),
            "mask": spaces.MultiBinary(m),
        })

    def make_renderer(self):
        from .highway import JaywalkRenderer  # pygame/highway-env only when rendering

        return JaywalkRenderer(self.cfg.geometry)

    def agents_now(self) -> np.ndarray:
        return self.sim.observe().state.pos[0].numpy()


def register_envs() -> None:
    """Register ``capo/Jaywalk-v0`` with gymnasium; a no-op when already registered."""
    JaywalkScenario().register_envs()


register_envs()

__all__ = ["JaywalkEnv", "register_envs", "ENV_ID"]
