"""The scenario protocol: what a world must offer so that capo can collect, train, evaluate and render on it.

A *scenario* (the plugin registered under ``capo.scenarios``) names a world and builds its
configurations; a *configuration* (a frozen dataclass, one per split) builds batched
simulations, describes the road to the planners and samples the oracle; a *simulation*
runs ``E`` episodes in lockstep. Nothing here imports ``capo`` or ``planners``: the road is
described by the keyword arguments of ``planners.base.RoadSpec``, which capo builds.

Shapes: ``E`` episodes, ``M`` agents, ``P`` past steps (last = current), ``T`` future
steps, ``K`` samples per agent. Road frame: x along the ego's travel, y to the left, m, s.

A minimal scenario (see ``docs/ARCHITECTURE.md`` for a complete one)::

    class MyScenario(Scenario):
        name = "my_world"
        def config(self, split: str = "train") -> MyConfig: ...

    # pyproject.toml of your package
    [project.entry-points."capo.scenarios"]
    my_world = "my_package.world:MyScenario"
"""

from __future__ import annotations

import os
from abc import ABC, abstractmethod
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar, Protocol, Sequence, runtime_checkable

import numpy as np
import torch
from torch import Tensor

RUNNING, SUCCESS, COLLISION, TIMEOUT = 0, 1, 2, 3
OUTCOME_NAMES = {RUNNING: "running", SUCCESS: "success", COLLISION: "collision", TIMEOUT: "timeout"}
SPLITS = ("train", "test")


@dataclass
class Observation:
    """What the ego sees at one step. Leading axis ``E`` = episodes."""

    ego: Tensor  # [E, 3] front-bumper x (m), speed (m/s), last acceleration (m/s^2)
    ego_past: Tensor  # [E, P, 2] ego front-bumper positions, last = current
    agents_past: Tensor  # [E, M, P, 2] agent positions, last = current
    mask: Tensor  # [E, M] bool, agent within the observed range
    state: Any  # hidden world state for the oracle; must support ``state.select(idx)`` along E
    active: Tensor  # [E] bool, episode still running


@runtime_checkable
class Simulation(Protocol):
    """``E`` episodes in lockstep under an external ego acceleration.

    ``outcome`` holds ``RUNNING`` until an episode ends in ``SUCCESS``, ``COLLISION`` or
    ``TIMEOUT``. Agents never react to the ego's *plan*, so ``realised_futures(t)`` after
    ``t + T`` further steps are the true futures of the agents observed at step ``t``.
    """

    t: int  # [steps] since the ego started
    outcome: Tensor  # [E] int64 outcome codes
    x: Tensor  # [E] ego front-bumper x, m
    v: Tensor  # [E] ego speed, m/s
    a: Tensor  # [E] last realised ego acceleration, m/s^2
    steps_taken: Tensor  # [E] int64 steps driven by each episode
    ego_history: list[Tensor]  # ego x per step, [E] each; the last ``P`` entries are the observed past

    @property
    def active(self) -> Tensor: ...  # [E] bool

    def observe(self) -> Observation: ...

    def step(self, accel: Tensor) -> None: ...  # accel [E] m/s^2; advances ego and world by one step

    def step_world(self) -> None: ...  # advances the agents only (to realise the last futures)

    def realised_futures(self, t: int) -> Tensor: ...  # [E, M, T, 2] agent positions after step t


@runtime_checkable
class ScenarioConfig(Protocol):
    """One configuration (split) of a scenario: a frozen dataclass with these members.

    ``geometry`` carries at least ``dt`` [s], ``y_curb_left`` [m] (far road edge, a feature of the
    learned predictors) and what ``road()`` reports.
    """

    split: str
    past_steps: int  # [steps] history given to predictors
    future_steps: int  # [steps] prediction horizon
    accel_min: float  # [m/s^2] physical braking limit; also the safe fallback control
    accel_max: float  # [m/s^2]
    geometry: Any

    @property
    def dt(self) -> float: ...  # [s] simulation and prediction step

    @property
    def lane_center(self) -> float: ...  # [m] y of the ego's path

    def simulation(self, seeds: Sequence[int]) -> Simulation: ...

    def road(self) -> dict[str, float]: ...  # keyword arguments of planners.base.RoadSpec

    def oracle_sample(self, state: Any, mask: Tensor, k: int, generator: torch.Generator) -> Tensor: ...
    # state: Observation.state of B scenes, mask [B, N] -> [B, N, K, T, 2]; unobserved agents stand still


class Renderer(Protocol):
    """Draws one frame of an episode as an RGB array [H, W, 3] uint8."""

    def frame(self, ego_x: float, ego_v: float, agents: np.ndarray, predictions: np.ndarray | None,
              mask: np.ndarray | None, text: str = "") -> np.ndarray: ...
    # agents [M, 2], predictions [M, K, T, 2], mask [M]


class Scenario(ABC):
    """A registered world. Subclasses set ``name`` and implement :meth:`config`.

    Optional capabilities, with defaults: :meth:`renderer` (raises ``NotImplementedError``),
    :meth:`register_envs` (no gymnasium environment) and ``env_id``.
    """

    name: ClassVar[str] = ""
    env_id: ClassVar[str | None] = None  # gymnasium id registered by register_envs, if any

    @abstractmethod
    def config(self, split: str = "train") -> ScenarioConfig:
        """The ``"train"`` or ``"test"`` configuration (the test one makes the task harder)."""

    def renderer(self, config: ScenarioConfig) -> Renderer:
        raise NotImplementedError(f"scenario {self.name!r} has no renderer")

    def register_envs(self) -> None:
        """Register this scenario's gymnasium environments (idempotent). Default: none."""
        return None

    def describe(self) -> str:
        doc = (type(self).__doc__ or "").strip().splitlines()
        return doc[0] if doc else type(self).__name__


def save_gif(frames: list[np.ndarray], path: str | os.PathLike[str], fps: float = 10) -> Path:
    """Write ``frames`` (each [H, W, 3] uint8) as a looping GIF at ``fps``; returns the path."""
    from PIL import Image

    if not frames:
        raise ValueError("save_gif needs at least one frame")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    images = [Image.fromarray(np.asarray(f, dtype=np.uint8)) for f in frames]
    images[0].save(path, save_all=True, append_images=images[1:], duration=int(round(1000 / fps)), loop=0)
    return path


def check_split(split: str) -> str:
    """``split`` if it is a known split, else a ``ValueError`` listing them."""
    if split not in SPLITS:
        raise ValueError(f"split must be one of {', '.join(SPLITS)}, got {split!r}")
    return split


__all__ = ["RUNNING", "SUCCESS", "COLLISION", "TIMEOUT", "OUTCOME_NAMES", "SPLITS", "Observation", "Simulation",
           "ScenarioConfig", "Renderer", "Scenario", "check_split", "save_gif"]
