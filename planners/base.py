"""Planner base class, its input and statistics, and the conflict geometry shared by the built-in planners.

A planner maps predicted futures of the agents around the ego to one longitudinal
acceleration per scene. Shapes: ``B`` scenes, ``N`` agents (padded, ``mask``),
``K`` samples per agent, ``T`` future steps.

A planner subclasses :class:`Planner`, sets ``differentiable`` and implements
``compute_plan``; everything else is optional and declared on the base with a default
(``compute_plan_many``, ``compute_control_gradient``, ``spec``, a ``stats_type``).
A plain object with ``differentiable`` and ``plan`` (the documented minimum of a
plugin) becomes a :class:`Planner` through :func:`as_planner`. See ``docs/planners.md``.
"""

from __future__ import annotations

import abc
import time
from dataclasses import dataclass, fields
from typing import Any, Callable, ClassVar

import torch
from torch import Tensor

__all__ = ["BUILTIN_CONTROL_RANGE", "NO_CONFLICT", "PlanReport", "Planner", "PlannerInput", "PlannerStats",
           "PluginPlanner", "RoadSpec", "as_planner", "closest_conflict", "conflict_gaps", "describe"]

NO_CONFLICT = 1.0e4  # [m] gap reported when nothing is in the ego's path
# [m/s^2] the controls of the built-in planners with their default options lie in this range (idm
# [-6, 2], stopper [-8, 1.5], mpc [-8, 2]); a scenario whose [accel_min, accel_max] cuts it turns
# their controls outside its bounds into fallbacks (capo.evaluate warns when that happens)
BUILTIN_CONTROL_RANGE = (-8.0, 2.0)


@dataclass(frozen=True)
class RoadSpec:
    """What a planner knows about the road and the ego vehicle (a scenario's ``road()`` gives every field).

    The ego drives along ``y = lane_center`` towards +x. An agent is a road-aligned box of
    ``agent_length`` (along x) by ``agent_width`` centred on its position and grown by
    ``agent_radius`` on every side: a pedestrian is a disc (0 x 0, the defaults), a vehicle a
    5 m x 2 m box. It conflicts with the ego when it overlaps the ego's band
    ``lane_center +- ego_width / 2`` (plus the planner's lateral margin: :meth:`band`) ahead of
    the front bumper; its gap is measured to its rear edge, ``x - agent_length / 2``
    (:func:`conflict_gaps`). A scenario's ``road()`` may leave the extent out (:attr:`EXTENT`). ``speed_limit`` is the
    legal limit the simulation enforces; ``cruise_speed`` is the operating point, the speed the
    ego aims for on a free road (``None``: the limit), which the evaluation sets and the scenario
    does not give (:attr:`OPERATING_POINT`); planners read :attr:`target_speed`. ``dt`` is the
    step of the futures they are given. The defaults are the jaywalking scenario's.
    """

    # fields the evaluation sets for a run, not part of a scenario's road()
    OPERATING_POINT: ClassVar[tuple[str, ...]] = ("cruise_speed",)
    # fields a scenario's road() may omit (agents without extent: discs of agent_radius)
    EXTENT: ClassVar[tuple[str, ...]] = ("agent_length", "agent_width")

    lane_center: float = 1.75  # [m] y of the ego lane centre
    ego_length: float = 4.5  # [m] front bumper to rear bumper
    ego_width: float = 1.8  # [m]
    agent_radius: float = 0.3  # [m] radius of an agent's disc
    speed_limit: float = 20.1168  # [m/s] legal limit, enforced by the simulation
    dt: float = 0.1  # [s] step of the predicted futures
    cruise_speed: float | None = None  # [m/s] desired speed on a free road, 0 < cruise_speed <= speed_limit
    agent_length: float = 0.0  # [m] an agent's box along x (before agent_radius); its gap is to x - length / 2
    agent_width: float = 0.0  # [m] an agent's box across the road (before agent_radius)

    def __post_init__(self) -> None:
        for name in self.EXTENT:
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and 0.0 <= float(value) < float("inf")):
                raise ValueError(f"RoadSpec.{name} must be a finite length >= 0 m, got {value!r}")
        c = self.cruise_speed
        if c is not None and not 0.0 < float(c) <= self.speed_limit:  # NaN fails too
            raise ValueError(f"RoadSpec.cruise_speed must be a speed in (0, speed_limit = {self.speed_limit:g}] m/s "
                             f"(or None for the limit), got {c!r}")

    @property
    def target_speed(self) -> float:
        """[m/s] the speed the planners aim for on a free road: ``cruise_speed``, or the limit when unset."""
        return self.speed_limit if self.cruise_speed is None else float(self.cruise_speed)

    def band(self, lateral_margin: float) -> tuple[float, float]:
        """y-interval in which an agent conflicts with the ego path, [m]."""
        # adding a zero width is exact: the pedestrian worlds' bands stay bit for bit what they were
        half = 0.5 * self.ego_width + self.agent_radius + lateral_margin + 0.5 * self.agent_width
        return self.lane_center - half, self.lane_center + half


@dataclass(frozen=True)
class PlannerInput:
    """One batch of planning problems."""

    ego: Tensor  # [B, 3] front-bumper x (m), speed (m/s), last acceleration (m/s^2)
    agents: Tensor  # [B, N, 2] current agent positions (m)
    futures: Tensor  # [B, N, K, T, 2] predicted futures (K = 1 for ground truth), K >= 1
    mask: Tensor  # [B, N] bool, valid agents
    road: RoadSpec

    def validate(self) -> None:
        """Raise ``ValueError`` naming the first malformed field (type, shape, dtype or device).

        Only shapes and dtypes are checked, never values: NaN or inf in masked agents is
        padding, and a non-finite ego state is the planner's to handle (e.g. a fallback).
        """
        for name in ("ego", "agents", "futures", "mask"):
            if not isinstance(getattr(self, name), Tensor):
                raise ValueError(f"{name} must be a torch.Tensor, got {type(getattr(self, name)).__name__}")
        if not isinstance(self.road, RoadSpec):
            raise ValueError(f"road must be a RoadSpec, got {type(self.road).__name__}")
        if self.ego.dim() != 2 or self.ego.shape[1] != 3:
            raise ValueError(f"ego must be [B, 3] (x, v, a), got {tuple(self.ego.shape)}")
        b = self.ego.shape[0]
        if self.agents.dim() != 3 or self.agents.shape[0] != b or self.agents.shape[2] != 2:
            raise ValueError(f"agents must be [B, N, 2] with B={b}, got {tuple(self.agents.shape)}")
        n = self.agents.shape[1]
        if self.futures.dim() != 5 or self.futures.shape[:2] != (b, n) or self.futures.shape[-1] != 2:
            raise ValueError(f"futures must be [B, N, K, T, 2] with B={b}, N={n}, got {tuple(self.futures.shape)}")
        if self.futures.shape[2] < 1:
            raise ValueError(f"futures must have K >= 1 samples, got {tuple(self.futures.shape)}")
        if self.mask.shape != (b, n):
            raise ValueError(f"mask must be [B, N] = [{b}, {n}], got {tuple(self.mask.shape)}")
        if self.mask.dtype != torch.bool:
            raise ValueError(f"mask must be torch.bool, got {self.mask.dtype}")
        for name in ("ego", "agents", "futures"):
            dtype = getattr(self, name).dtype
            if not dtype.is_floating_point:
                raise ValueError(f"{name} must be a floating-point tensor, got {dtype}")
        devices = {getattr(self, name).device for name in ("ego", "agents", "futures", "mask")}
        if len(devices) > 1:
            raise ValueError(f"ego, agents, futures and mask must be on one device, got {sorted(map(str, devices))}")

    @property
    def batch_size(self) -> int:
        return self.ego.shape[0]

    def index(self, idx: Tensor | slice) -> PlannerInput:
        """Sub-batch along ``B``."""
        return PlannerInput(self.ego[idx], self.agents[idx], self.futures[idx], self.mask[idx], self.road)


@dataclass(frozen=True)
class PlannerStats:
    """What a planner did since it was built (or since ``reset_stats``).

    A planner with more to report subclasses this (every field with a default) and names
    it in ``Planner.stats_type``; ``Planner.record`` adds to its fields.
    """

    calls: int = 0  # public plan / plan_many calls
    problems: int = 0  # scenes planned (sum of B over those calls)
    solves: int = 0  # solver invocations (0 for a closed-form planner)
    internal_fallbacks: int = 0  # problems the planner answered with its own fallback (e.g. failed solve)
    gradient_fallbacks: int = 0  # scenes whose control_gradient the planner could not compute (left at 0)
    wall_s: float = 0.0  # [s] inside plan / plan_many

    @property
    def ms_per_call(self) -> float:
        """[ms] mean wall time of a plan / plan_many call (0 before the first)."""
        return 1e3 * self.wall_s / self.calls if self.calls else 0.0


@dataclass(frozen=True)
class PlanReport:
    """The answer of one ``plan`` call with the rows the planner answered with its own fallback."""

    control: Tensor  # [B] m/s^2
    fallback: Tensor  # [B] bool, e.g. a failed solve answered with full braking


class Planner(abc.ABC):
    """A longitudinal planner: ``plan(inp)`` returns ``[B]`` accelerations in m/s^2, dtype of ``inp.futures``.

    The public methods validate the input (``ValueError`` naming the field), answer an
    empty batch (``B = 0``) without calling the planner, time the call and keep
    :class:`PlannerStats`; subclasses implement the hooks:

    - ``compute_plan(inp)`` (abstract): the controls ``[B]``, ``B >= 1``;
    - ``compute_plan_many(inp)``: a fast path for large batches of ``K = 1`` problems
      (the counterfactual engine's), same answer as ``compute_plan`` (the default);
    - ``compute_control_gradient(inp)``: ``d plan / d futures`` ``[B, N, K, T, 2]`` for a
      planner that is not torch-differentiable but knows its sensitivity; declaring it
      makes ``has_control_gradient`` true;
    - ``spec()``: a picklable ``{"name", "config"}`` that rebuilds the planner through
      ``capo.registry.planner_from_spec`` (default: the name and options
      ``capo.registry.make_planner`` built it with).

    Inside a hook, ``record_fallbacks(rows)`` marks the problems answered with the
    planner's own fallback (reported by ``plan_report`` and counted in
    ``internal_fallbacks``) and ``record(solves=..., ...)`` adds to the statistics.

    ``differentiable`` says whether ``plan`` is torch-differentiable in ``futures``;
    ``honours_cruise_speed`` whether it aims for ``inp.road.target_speed`` on a free road.
    Planners are pure functions of their input and configuration; an optimiser may keep
    a warm start, but its answer must not depend on call order beyond solver tolerance.

    Example:
        >>> class Brake(Planner):
        ...     differentiable = False
        ...     def compute_plan(self, inp):
        ...         return torch.full((inp.batch_size,), -1.0, dtype=inp.futures.dtype)
        >>> Brake().plan(inp)  # [B]
    """

    differentiable: ClassVar[bool] = False
    # whether the planner aims for road.target_speed (the cruise speed) rather than the limit
    honours_cruise_speed: ClassVar[bool] = False
    stats_type: ClassVar[type[PlannerStats]] = PlannerStats

    def __new__(cls, *args: Any, **kwargs: Any) -> Planner:
        # Set up here so that a subclass's __init__ need not call super().__init__().
        self = super().__new__(cls)
        self._counters = {f.name: f.default for f in fields(cls.stats_type)}
        self._fallback_rows: Tensor | None = None
        self._built_from: dict[str, Any] | None = None
        return self

    # --- hooks ----------------------------------------------------------------------------------

    @abc.abstractmethod
    def compute_plan(self, inp: PlannerInput) -> Tensor:
        """Controls ``[B]`` (m/s^2) of a validated, non-empty batch."""

    def compute_plan_many(self, inp: PlannerInput) -> Tensor:
        """Fast path for many ``K = 1`` problems; defaults to ``compute_plan``."""
        return self.compute_plan(inp)

    def compute_control_gradient(self, inp: PlannerInput) -> Tensor:
        """``d plan / d futures`` ``[B, N, K, T, 2]`` of a validated, non-empty batch (optional)."""
        raise NotImplementedError(f"planner {type(self).__name__} does not implement compute_control_gradient")

    # --- public entry points --------------------------------------------------------------------

    def plan(self, inp: PlannerInput) -> Tensor:
        """inp -> ``[B]`` acceleration (m/s^2), dtype of ``inp.futures``."""
        return self._run(inp, self.compute_plan).control

    def plan_report(self, inp: PlannerInput) -> PlanReport:
        """``plan`` plus the ``[B]`` bool of problems the planner answered with its own fallback."""
        return self._run(inp, self.compute_plan)

    def plan_many(self, inp: PlannerInput) -> Tensor:
        """``plan`` through the planner's fast path for large batches of ``K = 1`` problems."""
        return self._run(inp, self.compute_plan_many).control

    @property
    def has_control_gradient(self) -> bool:
        """Whether ``control_gradient`` is implemented (the planner declares its sensitivity)."""
        return type(self).compute_control_gradient is not Planner.compute_control_gradient

    def control_gradient(self, inp: PlannerInput) -> Tensor:
        """``d plan / d futures``: ``[B, N, K, T, 2]``, dtype of ``inp.futures``, no graph.

        Raises ``NotImplementedError`` when the planner does not declare it
        (``has_control_gradient`` is false).
        """
        if not self.has_control_gradient:
            raise NotImplementedError(f"planner {type(self).__name__} has no control_gradient; use autograd "
                                      "(differentiable planners) or finite differences of plan")
        inp.validate()
        if inp.batch_size == 0:
            return torch.zeros_like(inp.futures).detach()
        with torch.no_grad():
            grad = self.compute_control_gradient(inp)
        if not isinstance(grad, Tensor) or grad.shape != inp.futures.shape:
            got = tuple(grad.shape) if isinstance(grad, Tensor) else type(grad).__name__
            raise ValueError(f"planner {type(self).__name__} returned a control gradient of shape {got}, "
                             f"expected futures' {tuple(inp.futures.shape)}")
        return grad.detach().to(inp.futures.dtype)

    def spec(self) -> dict[str, Any]:
        """Picklable ``{"name": ..., "config": {...}}`` that rebuilds this planner through the registry."""
        if self._built_from is None:
            raise NotImplementedError(f"planner {type(self).__name__} has no spec(): define one, or build it "
                                      "with capo.registry.make_planner, which records its name and options")
        return {"name": self._built_from["name"], "config": dict(self._built_from["config"])}

    def stats(self) -> PlannerStats:
        """Cumulative statistics (``stats_type``)."""
        return self.stats_type(**self._counters)

    def reset_stats(self) -> None:
        self._counters = {f.name: f.default for f in fields(self.stats_type)}

    # --- for the hooks --------------------------------------------------------------------------

    def record(self, **counts: float) -> None:
        """Add to statistics fields, e.g. ``record(solves=1)``; an unknown field raises ``KeyError``."""
        for key, value in counts.items():
            if key not in self._counters:
                raise KeyError(f"{self.stats_type.__name__} has no field {key!r}; fields: {', '.join(self._counters)}")
            self._counters[key] += value

    def record_fallbacks(self, rows: Any) -> None:
        """Mark problems of the current ``plan`` call (indices or a ``[B]`` bool) as answered by a fallback."""
        if self._fallback_rows is None:
            raise RuntimeError("record_fallbacks is only valid inside compute_plan / compute_plan_many")
        rows = torch.as_tensor(rows, device=self._fallback_rows.device)
        if rows.dtype != torch.bool:
            rows = rows.to(torch.long)
        before = int(self._fallback_rows.sum())
        self._fallback_rows[rows] = True
        self._counters["internal_fallbacks"] += int(self._fallback_rows.sum()) - before

    def _run(self, inp: PlannerInput, hook: Callable[[PlannerInput], Tensor]) -> PlanReport:
        inp.validate()
        b = inp.batch_size
        fallback = torch.zeros(b, dtype=torch.bool, device=inp.futures.device)
        start = time.perf_counter()
        if b == 0:
            control = torch.zeros(0, dtype=inp.futures.dtype, device=inp.futures.device)
        else:
            outer, self._fallback_rows = self._fallback_rows, fallback
            try:
                control = hook(inp)
            finally:
                self._fallback_rows = outer
            if not isinstance(control, Tensor) or control.shape != (b,):
                got = tuple(control.shape) if isinstance(control, Tensor) else type(control).__name__
                raise ValueError(f"planner {type(self).__name__} returned controls of shape {got}, expected ({b},)")
            if control.dtype != inp.futures.dtype:
                control = control.to(inp.futures.dtype)
        self._counters["calls"] += 1
        self._counters["problems"] += b
        self._counters["wall_s"] += time.perf_counter() - start
        return PlanReport(control=control, fallback=fallback)


class PluginPlanner(Planner):
    """A plain plugin object (``differentiable`` and ``plan``) as a :class:`Planner`.

    Its optional abilities are looked up once, here: ``plan_many``, ``control_gradient``
    and ``spec`` are used when the object has them.
    """

    def __init__(self, inner: Any) -> None:
        missing = [a for a in ("differentiable", "plan") if not hasattr(inner, a)]
        if missing or not callable(inner.plan):
            raise TypeError(f"a planner needs differentiable (bool) and plan(inp) -> [B]; "
                            f"{type(inner).__name__} lacks {', '.join(missing) or 'a callable plan'}")
        self.inner = inner
        self.differentiable = bool(inner.differentiable)  # type: ignore[misc]  (per instance here)
        self.honours_cruise_speed = bool(getattr(inner, "honours_cruise_speed", False))  # type: ignore[misc]
        self._plan_many = getattr(inner, "plan_many", None)
        self._gradient = getattr(inner, "control_gradient", None)
        self._inner_spec = getattr(inner, "spec", None)

    def compute_plan(self, inp: PlannerInput) -> Tensor:
        return self.inner.plan(inp)

    def compute_plan_many(self, inp: PlannerInput) -> Tensor:
        return (self._plan_many or self.inner.plan)(inp)

    @property
    def has_control_gradient(self) -> bool:
        return callable(self._gradient)

    def compute_control_gradient(self, inp: PlannerInput) -> Tensor:
        return self._gradient(inp)  # type: ignore[misc]

    def spec(self) -> dict[str, Any]:
        return self._inner_spec() if callable(self._inner_spec) else super().spec()


def as_planner(obj: Any, name: str | None = None, config: dict[str, Any] | None = None) -> Planner:
    """``obj`` as a :class:`Planner`: a Planner as is, a plain plugin object wrapped in :class:`PluginPlanner`.

    ``name`` and ``config`` (the registry name and options it was built with) become the
    default ``spec()`` of a planner that does not define its own.
    """
    planner = obj if isinstance(obj, Planner) else PluginPlanner(obj)
    if name is not None and planner._built_from is None:
        planner._built_from = {"name": name, "config": dict(config or {})}
    return planner


def conflict_gaps(inp: PlannerInput, lateral_margin: float) -> Tensor:
    """Gap from the ego front bumper to every point of every agent that lies in its path.

    The current position is step 0, the predicted futures steps 1..T. A point
    conflicts when it is inside the lateral band and ahead of the front bumper; a
    point beside or behind the ego is no reason to brake (braking cannot avoid it). The gap is
    to the agent's rear edge, ``x - road.agent_length / 2`` (an agent with length: a vehicle;
    0 for a disc), clamped at 0 for an agent whose centre is ahead of the bumper but whose rear
    overlaps it. Masked agents and non-conflicting points get ``NO_CONFLICT``. Differentiable in
    the x coordinates of the points.

    Returns ``[B, N, K, T + 1]`` metres.
    """
    k = inp.futures.shape[2]
    now = inp.agents[:, :, None, None, :].expand(-1, -1, k, 1, 2)
    points = torch.cat([now.to(inp.futures.dtype), inp.futures], dim=3)  # [B, N, K, T+1, 2]
    lo, hi = inp.road.band(lateral_margin)
    ego_x = inp.ego[:, 0].to(points.dtype)[:, None, None, None]
    gap = points[..., 0] - ego_x
    in_band = (points[..., 1] >= lo) & (points[..., 1] <= hi)
    valid = in_band & (gap >= 0.0) & inp.mask[:, :, None, None] & torch.isfinite(gap)
    if inp.road.agent_length > 0.0:  # a branch, not a subtraction of 0: disc worlds keep their exact graph
        gap = (gap - 0.5 * inp.road.agent_length).clamp_min(0.0)
    safe_gap = torch.where(valid, gap, torch.zeros_like(gap))  # keep NaN/inf out of the graph
    return torch.where(valid, safe_gap, torch.full_like(gap, NO_CONFLICT))


def closest_conflict(inp: PlannerInput, lateral_margin: float) -> Tensor:
    """Smallest conflict gap over agents, samples and time: ``[B]`` metres."""
    gaps = conflict_gaps(inp, lateral_margin)
    return gaps.flatten(1).min(dim=1).values if gaps.numel() else torch.full((inp.batch_size,), NO_CONFLICT)


def describe(planner: Any) -> str:
    """One-line description used by ``capo planners`` (of the plugin object for a wrapped one)."""
    target = planner.inner if isinstance(planner, PluginPlanner) else planner
    doc = (type(target).__doc__ or "").strip().splitlines()
    return doc[0] if doc else type(target).__name__
