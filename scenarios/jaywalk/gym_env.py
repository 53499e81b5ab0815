"""The jaywalking scenario as a single-episode gymnasium environment, ``capo/Jaywalk-v0``.

A thin wrapper over :class:`~scenarios.jaywalk.sim.JaywalkSim` with one episode, so the
environment and the batched simulation produce identical observations for one seed.

    import capo                                 # registers every scenario's environments
    env = gymnasium.make("capo/Jaywalk-v0", split="test", render_mode="rgb_array")

gymnasium >= 1.0 no longer loads ``gymnasium.envs`` entry points; like highway-env, importing
the package (``capo``, or this module) registers the id.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces

from ..base import COLLISION, OUTCOME_NAMES, RUNNING, SUCCESS, TIMEOUT
from .scenario import ENV_ID, JaywalkScenario
from .sim import JaywalkConfig, JaywalkSim, jaywalk_config

_SEED_HIGH = 2**31 - 1  # seeds drawn for reset(seed=None)
_X_MARGIN = 50.0  # [m] pedestrians chase goals inside [x_min, x_max]; covers offset + avoidance overshoot
_ACCEL_MARGIN = 1e-3  # [m/s^2] float32 rounding of the realised acceleration (v_new - v) / dt


class JaywalkEnv(gym.Env):
    """One jaywalking episode. Action: ego acceleration [1] (m/s^2).

    Observation (Dict, float32 unless noted):
      ``ego`` [3]: front-bumper x (m), speed (m/s), last realised acceleration (m/s^2);
      ``agents_past`` [M, P, 2]: pedestrian positions, last = current (road frame, m);
      ``mask`` [M] int8 (MultiBinary): pedestrian within the observed range.
    Reward: metres of progress this step, minus ``collision_penalty`` on a collision.
    Terminated on success or collision, truncated on timeout; ``info["outcome"]`` names it.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, split: str = "test", config: JaywalkConfig | None = None, render_mode: str | None = None,
                 collision_penalty: float = 100.0) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be one of {self.metadata['render_modes']} or None, got {render_mode!r}")
        self.cfg = config if config is not None else jaywalk_config(split)
        self.render_mode = render_mode
        self.collision_penalty = collision_penalty  # [m of progress]
        geo, m, p = self.cfg.geometry, self.cfg.pedestrians.n_pedestrians, self.cfg.past_steps
        self.metadata = {**self.metadata, "render_fps": int(round(1.0 / geo.dt))}
        self.action_space = spaces.Box(np.float32(self.cfg.accel_min), np.float32(self.cfg.accel_max), (1,),
                                       dtype=np.float32)
        ego_low = np.array([0.0, 0.0, self.cfg.accel_min - _ACCEL_MARGIN], dtype=np.float32)
        ego_high = np.array([geo.x_max, geo.speed_limit, self.cfg.accel_max + _ACCEL_MARGIN], dtype=np.float32)
        ped_low = np.broadcast_to(np.array([geo.x_min - _X_MARGIN, geo.y_building_right], np.float32), (m, p, 2))
        ped_high = np.broadcast_to(np.array([geo.x_max + _X_MARGIN, geo.y_building_left], np.float32), (m, p, 2))
        self.observation_space = spaces.Dict({
            "ego": spaces.Box(ego_low, ego_high, dtype=np.float32),
            "agents_past": spaces.Box(ped_low.copy(), ped_high.copy(), dtype=np.float32),
            "mask": spaces.MultiBinary(m),
        })
        self.sim: JaywalkSim | None = None
        self.episode_seed: int | None = None
        self.predictions: np.ndarray | None = None  # [M, K, T, 2] drawn by render() if set
        self._renderer = None

    # -- gymnasium API ---------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None
              ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        super().reset(seed=seed)
        # The episode seed is what JaywalkSim's counter-based noise keys on; draw it from
        # np_random when none is given so reset() after reset(seed=s) is reproducible too.
        episode_seed = seed if seed is not None else int(self.np_random.integers(0, _SEED_HIGH))
        self.episode_seed = episode_seed
        self.sim = JaywalkSim(self.cfg, [episode_seed])
        self.predictions = None
        return self._obs(), self._info()

    def step(self, action: np.ndarray) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        if self.sim is None:
            raise RuntimeError("call reset() before step()")
        accel = torch.as_tensor(np.asarray(action, dtype=np.float32).reshape(1))
        x_before = float(self.sim.x[0])
        self.sim.step(accel)
        outcome = int(self.sim.outcome[0])
        reward = float(self.sim.x[0]) - x_before
        if outcome == COLLISION:
            reward -= self.collision_penalty
        terminated = outcome in (SUCCESS, COLLISION)
        truncated = outcome == TIMEOUT
        return self._obs(), reward, terminated, truncated, self._info()

    def render(self) -> np.ndarray | None:
        if self.render_mode is None:
            gym.logger.warn("render() called without a render_mode; pass render_mode='rgb_array'")
            return None
        if self.sim is None:
            raise RuntimeError("call reset() before render()")
        if self._renderer is None:
            from .highway import JaywalkRenderer  # pygame/highway-env only when rendering

            self._renderer = JaywalkRenderer(self.cfg.geometry)
        obs = self.sim.observe()
        x, v = float(obs.ego[0, 0]), float(obs.ego[0, 1])
        text = f"{self.cfg.split}  seed {self.episode_seed}  t = {self.sim.t * self.cfg.geometry.dt:5.1f} s  " \
               f"x = {x:6.1f} m  {OUTCOME_NAMES[int(self.sim.outcome[0])]}"
        return self._renderer.frame(x, v, obs.state.pos[0].numpy(), self.predictions, obs.mask[0].numpy(), text)

    def close(self) -> None:
        self._renderer = None

    # -- helpers ---------------------------------------------------------------------
    def set_predictions(self, predictions: np.ndarray | None) -> None:
        """Predicted futures [M, K, T, 2] (road frame, m) to draw in the next render() calls."""
        self.predictions = None if predictions is None else np.asarray(predictions, dtype=np.float32)

    def _obs(self) -> dict[str, np.ndarray]:
        obs = self.sim.observe()
        return {
            "ego": obs.ego[0].numpy().astype(np.float32, copy=True),
            "agents_past": obs.agents_past[0].numpy().astype(np.float32, copy=True),
            "mask": obs.mask[0].numpy().astype(np.int8),
        }

    def _info(self) -> dict[str, Any]:
        outcome = int(self.sim.outcome[0])
        return {"outcome": OUTCOME_NAMES[outcome], "running": outcome == RUNNING, "t": self.sim.t,
                "episode_seed": self.episode_seed}


def register_envs() -> None:
    """Register ``capo/Jaywalk-v0`` with gymnasium; a no-op when already registered."""
    JaywalkScenario().register_envs()


register_envs()

__all__ = ["JaywalkEnv", "register_envs", "ENV_ID"]
