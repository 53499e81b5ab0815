"""What the scenarios' single-episode gymnasium environments share: one episode of a batched simulation.

A scenario's environment subclasses :class:`SimulationEnv`, builds its configuration, action and
observation spaces in ``__init__`` and says how to draw a frame (:meth:`SimulationEnv.frame`); the
episode, the reward and the outcomes are the simulation's, so the environment and the batched
simulation produce identical observations for one seed.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import torch

from .base import COLLISION, OUTCOME_NAMES, RUNNING, SUCCESS, TIMEOUT, ScenarioConfig, Simulation

SEED_HIGH = 2**31 - 1  # seeds drawn for reset(seed=None)


class SimulationEnv(gym.Env):
    """One episode of ``cfg.simulation([seed])``. Action: ego acceleration [1] (m/s^2).

    Observation (Dict, float32 unless noted): ``ego`` [3] front-bumper x (m), speed (m/s), last
    realised acceleration (m/s^2); ``agents_past`` [M, P, 2] agent positions, last = current (road
    frame, m); ``mask`` [M] int8 (MultiBinary): agent within the observed range.
    Reward: metres of progress this step, minus ``collision_penalty`` on a collision.
    Terminated on success or collision, truncated on timeout; ``info["outcome"]`` names it.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, cfg: ScenarioConfig, render_mode: str | None, collision_penalty: float) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be one of {self.metadata['render_modes']} or None, got {render_mode!r}")
        self.cfg = cfg
        self.render_mode = render_mode
        self.collision_penalty = collision_penalty  # [m of progress]
        self.metadata = {**self.metadata, "render_fps": int(round(1.0 / cfg.dt))}
        self.action_space = gym.spaces.Box(np.float32(cfg.accel_min), np.float32(cfg.accel_max), (1,),
                                           dtype=np.float32)
        self.sim: Simulation | None = None
        self.episode_seed: int | None = None
        self.predictions: np.ndarray | None = None  # [M, K, T, 2] drawn by render() if set
        self._renderer = None

    # -- for subclasses ----------------------------------------------------------------
    def make_renderer(self) -> Any:
        """The scenario's renderer (``scenarios.base.Renderer``), built on the first render()."""
        raise NotImplementedError

    def agents_now(self) -> np.ndarray:
        """[M, 2] current agent positions to draw (road frame, m)."""
        return self.sim.observe().agents_past[0, :, -1].numpy()

    # -- gymnasium API ---------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None
              ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        super().reset(seed=seed)
        # The episode seed is what the simulation's counter-based noise keys on; draw it from
        # np_random when none is given so reset() after reset(seed=s) is reproducible too.
        self.episode_seed = seed if seed is not None else int(self.np_random.integers(0, SEED_HIGH))
        self.sim = self.cfg.simulation([self.episode_seed])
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
        return self._obs(), reward, outcome in (SUCCESS, COLLISION), outcome == TIMEOUT, self._info()

    def render(self) -> np.ndarray | None:
        if self.render_mode is None:
            gym.logger.warn("render() called without a render_mode; pass render_mode='rgb_array'")
            return None
        if self.sim is None:
            raise RuntimeError("call reset() before render()")
        if self._renderer is None:
            self._renderer = self.make_renderer()
        obs = self.sim.observe()
        x, v = float(obs.ego[0, 0]), float(obs.ego[0, 1])
        text = f"{self.cfg.split}  seed {self.episode_seed}  t = {self.sim.t * self.cfg.dt:5.1f} s  " \
               f"x = {x:6.1f} m  {OUTCOME_NAMES[int(self.sim.outcome[0])]}"
        return self._renderer.frame(x, v, self.agents_now(), self.predictions, obs.mask[0].numpy(), text)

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


__all__ = ["SimulationEnv", "SEED_HIGH"]
