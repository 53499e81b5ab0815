"""The scenario protocol: what a world must offer so that capo can collect, train, evaluate and render on it.

A *scenario* (the plugin registered under ``capo.scenarios``) names a world and builds its
configurations; a *configuration* (a frozen dataclass, one per split) builds batched
simulations, describes the road to the planners (:meth:`ScenarioConfig.road`) and to the
learned predictors (:meth:`ScenarioConfig.road_layout`) and samples the oracle; a
*simulation* runs ``E`` episodes in lockstep. Nothing here imports ``capo`` or ``planners``:
the planners' road is described by the keyword arguments of ``planners.base.RoadSpec``,
which capo builds.

Shapes: ``E`` episodes, ``M`` agents, ``P`` past steps (last = current), ``T`` future
steps, ``K`` samples per agent. Road frame: x along the ego's travel, y to the left, m, s.

A minimal scenario::

    class MyScenario(Scenario):
        name = "my_world"
        def config(self, split: str = "train") -> MyConfig: ...

    # pyproject.toml of your package
    [project.entry-points."capo.scenarios"]
    my_world = "my_package.world:MyScenario"

``docs/scenarios.md`` is the full contract (every member, when capo calls it, what it may
assume); ``tests/plugins/capo_crossing_scenario`` is a complete third-party scenario written
against this protocol alone.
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


@dataclass(frozen=True)
class RoadLayout:
    """The road as the learned predictors see it: its two curbs and a row of landmarks along it.

    The predictors' road features (``capo.predictors.r2p2.road_features``) are each agent's
    signed distances to both curbs, its proximity to the nearer one, whether it is on the
    road, and its signed x offset to the nearest landmark (a place agents come from or stop
    at: a shop door, a gap between parked cars, a bus stop) with its proximity. Landmarks are
    periodic along x; a road without them (``landmark_spacing=None``) gives zero landmark
    features. Road frame: x along the ego's travel, y to the left, metres.
    """

    y_curb_right: float  # [m] y of the road's right edge
    y_curb_left: float  # [m] y of the road's left edge, > y_curb_right
    landmark_spacing: float | None = None  # [m] distance between consecutive landmarks along x; None: none
    landmark_x: float = 0.0  # [m] x of one landmark (the others at landmark_x + n * landmark_spacing)

    def __post_init__(self) -> None:
        values = {"y_curb_right": self.y_curb_right, "y_curb_left": self.y_curb_left, "landmark_x": self.landmark_x}
        for name, value in values.items():
            if not np.isfinite(value):
                raise ValueError(f"RoadLayout.{name} must be finite, got {value}")
        if not self.y_curb_left > self.y_curb_right:
            raise ValueError(f"RoadLayout.y_curb_left ({self.y_curb_left}) must be > y_curb_right "
                             f"({self.y_curb_right})")
        if self.landmark_spacing is not None and not (np.isfinite(self.landmark_spacing) and self.landmark_spacing > 0):
            raise ValueError(f"RoadLayout.landmark_spacing must be > 0 m or None, got {self.landmark_spacing}")

    @property
    def width(self) -> float:
        """[m] curb to curb."""
        return self.y_curb_left - self.y_curb_right


@dataclass
class Observation:
    """What the ego sees at one step. Leading axis ``E`` = episodes (all of them, finished ones included)."""

    ego: Tensor  # [E, 3] front-bumper x (m), speed (m/s), last acceleration (m/s^2)
    ego_past: Tensor  # [E, P, 2] ego front-bumper positions, last = current
    agents_past: Tensor  # [E, M, P, 2] agent positions, last = current; the same M slots at every step
    mask: Tensor  # [E, M] bool, agent within the observed range
    # Hidden world state for the oracle. ``state.select(idx)`` gets ``idx``, a 1-D int64 tensor of
    # episode indices (the running episodes, ascending, a subset of 0..E-1) and returns the state of
    # those episodes in that order, leading axis len(idx): what ScenarioConfig.oracle_sample receives.
    state: Any
    active: Tensor  # [E] bool, episode still running


@runtime_checkable
class Simulation(Protocol):
    """``E`` episodes in lockstep under an external ego acceleration.

    ``outcome`` holds ``RUNNING`` until an episode ends in ``SUCCESS``, ``COLLISION`` or
    ``TIMEOUT``; a finished episode's ego stands still while the others run on.

    Time: ``t`` counts world steps since the ego started (0 at construction). ``step(accel)``
    moves the running episodes' egos by one step and the world by one step (``t += 1``);
    ``step_world()`` moves the agents only, also ``t += 1`` (capo calls it ``T`` times after the
    last episode ends, so the last predictions' futures happen).

    ``realised_futures(t)`` [E, M, T, 2]: the positions the agents of the observation at step
    ``t`` took at steps ``t + 1, ..., t + T``, in the same ``M`` slots as ``observe().agents_past``;
    capo asks for it once ``self.t >= t + T``.

    ``ego_history``: the ego's front-bumper x, one [E] tensor per step, for every episode. The
    constructor pre-fills exactly ``P`` entries (the past before the start, the last one the
    start position: entry ``P - 1 + s`` is the ego after ``s`` steps), and ``step`` appends one;
    the training data cut the ego's futures from it.

    Agents may react to the ego's *position* (jaywalk's pedestrians keep clear of its
    footprint) but never to its plan or to the predictions, so ``realised_futures`` are what the
    agents did while the ego drove as it did; the oracle may ignore the ego.
    """

    t: int  # [steps] world steps since the ego started
    outcome: Tensor  # [E] int64 outcome codes
    x: Tensor  # [E] ego front-bumper x, m
    v: Tensor  # [E] ego speed, m/s
    a: Tensor  # [E] last realised ego acceleration, m/s^2
    steps_taken: Tensor  # [E] int64 steps driven by each episode
    ego_history: list[Tensor]  # ego x per step, [E] each; P pre-filled entries, one more per step

    @property
    def active(self) -> Tensor: ...  # [E] bool

    def observe(self) -> Observation: ...

    def step(self, accel: Tensor) -> None: ...  # accel [E] m/s^2; running egos and the world, t += 1

    def step_world(self) -> None: ...  # the agents only, t += 1

    def realised_futures(self, t: int) -> Tensor: ...  # [E, M, T, 2] agent positions at steps t+1..t+T


@runtime_checkable
class ScenarioConfig(Protocol):
    """One configuration (split) of a scenario: a frozen dataclass with these members.

    ``scenario`` and ``scenario_version`` (class attributes) name the world: a checkpoint records
    them with ``split``, ``past_steps``, ``future_steps`` and ``geometry`` (when it is a
    dataclass) and reloads against that scenario; bump the version when the world changes
    so that models trained on the old one are refused.

    Controls: ``[accel_min, accel_max]`` bounds the ego's acceleration. A planner's control
    outside it is replaced by ``accel_min`` and counted as a planner fallback, with a warning
    naming the planner; the built-in planners (default options) output within [-8, 2] m/s^2,
    so a scenario for them needs ``accel_min <= -8`` and ``accel_max >= 2``.

    ``road()`` gives all six keyword arguments of ``planners.base.RoadSpec``:
    ``lane_center`` [m] (y of the ego's path), ``ego_length`` [m] (front to rear bumper),
    ``ego_width`` [m], ``agent_radius`` [m] (an agent's disc), ``speed_limit`` [m/s] (the
    planners' cruise speed) and ``dt`` [s] (the step of the futures, = ``dt``).
    """

    scenario: ClassVar[str]  # the registered name of the scenario this configuration belongs to
    scenario_version: ClassVar[int]  # [-] >= 1
    split: str
    past_steps: int  # [steps] P, history given to predictors
    future_steps: int  # [steps] T, prediction horizon
    accel_min: float  # [m/s^2] physical braking limit; also the safe fallback control
    accel_max: float  # [m/s^2]

    @property
    def dt(self) -> float: ...  # [s] simulation and prediction step

    @property
    def lane_center(self) -> float: ...  # [m] y of the ego's path (the ego drives along it)

    def simulation(self, seeds: Sequence[int]) -> Simulation: ...  # one episode per seed, deterministic

    def road(self) -> dict[str, float]: ...  # the six keyword arguments of planners.base.RoadSpec

    def road_layout(self) -> RoadLayout: ...  # the road features of the learned predictors

    def oracle_sample(self, state: Any, mask: Tensor, k: int, generator: torch.Generator) -> Tensor: ...
    # state: Observation.state.select(idx) of B scenes, mask [B, N] -> [B, N, K, T, 2]; unobserved agents
    # stand still; draws from ``generator`` only (never the world's noise)


class Renderer(Protocol):
    """Draws one frame of an episode as an RGB array [H, W, 3] uint8."""

    def frame(self, ego_x: float, ego_v: float, agents: np.ndarray, predictions: np.ndarray | None,
              mask: np.ndarray | None, text: str = "") -> np.ndarray: ...
    # agents [M, 2], predictions [M, K, T, 2], mask [M]


class Scenario(ABC):
    """A registered world. Subclasses set ``name`` and implement :meth:`config`.

    Optional capabilities, with defaults: :meth:`renderer` (raises ``NotImplementedError``,
    which ``capo render`` reports as a one-line error), :meth:`register_envs` (no gymnasium
    environment) and ``env_id``.
    """

    name: ClassVar[str] = ""
    env_id: ClassVar[str | None] = None  # gymnasium id registered by register_envs, if any
    # Selectable versions of the world, oldest first (empty: one version). A scenario with several
    # takes ``config(split, version=...)``; ``default_version`` is what a bare name gives. capo
    # stores a cell of the first version under the bare name (the hashes from before versions).
    versions: ClassVar[tuple[int, ...]] = ()
    default_version: ClassVar[int | None] = None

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


__all__ = ["RUNNING", "SUCCESS", "COLLISION", "TIMEOUT", "OUTCOME_NAMES", "SPLITS", "RoadLayout", "Observation",
           "Simulation", "ScenarioConfig", "Renderer", "Scenario", "check_split", "save_gif"]
