"""Name registries for planners, predictors, objectives and scenarios.

Built-ins and third-party plugins are found the same way, through the entry-point
groups ``capo.planners``, ``capo.predictors``, ``capo.objectives`` and
``capo.scenarios``; ``register_*`` adds one in-process (for notebooks and tests).
A registry refuses a duplicate name and, for an unknown one, lists the known names.
"""

from __future__ import annotations

from importlib.metadata import entry_points
from typing import Any, Callable, Generic, TypeVar

from planners.base import Planner, as_planner

T = TypeVar("T")


class UnknownNameError(KeyError):
    """An unknown plugin name; the message lists the known ones."""

    def __str__(self) -> str:  # KeyError quotes its message; we want it plain
        return str(self.args[0])


class Registry(Generic[T]):
    """Lazy name -> factory map backed by an entry-point group."""

    def __init__(self, kind: str, group: str) -> None:
        self.kind = kind
        self.group = group
        self._entries: dict[str, Any] = {}  # name -> EntryPoint or loaded object
        self._loaded_entry_points = False

    def _discover(self) -> None:
        if self._loaded_entry_points:
            return
        self._loaded_entry_points = True
        for ep in entry_points(group=self.group):
            self._entries.setdefault(ep.name, ep)

    def register(self, name: str, factory: T) -> T:
        """Add ``factory`` under ``name``; a name already taken is refused."""
        self._discover()
        if name in self._entries:
            raise ValueError(f"{self.kind} {name!r} is already registered; known: {', '.join(self.names())}")
        self._entries[name] = factory
        return factory

    def unregister(self, name: str) -> None:
        self._entries.pop(name, None)

    def names(self) -> list[str]:
        self._discover()
        return sorted(self._entries)

    def get(self, name: str) -> T:
        """The factory registered under ``name``."""
        self._discover()
        if name not in self._entries:
            raise UnknownNameError(f"unknown {self.kind} {name!r}; known {self.kind}s: {', '.join(self.names())}")
        entry = self._entries[name]
        if hasattr(entry, "load") and hasattr(entry, "group"):
            entry = entry.load()
            self._entries[name] = entry
        return entry

    def create(self, name: str, **options: Any) -> Any:
        return self.get(name)(**options)


PLANNERS: Registry[Callable[..., Any]] = Registry("planner", "capo.planners")
PREDICTORS: Registry[Callable[..., Any]] = Registry("predictor", "capo.predictors")
OBJECTIVES: Registry[Callable[..., Any]] = Registry("objective", "capo.objectives")
SCENARIOS: Registry[Callable[..., Any]] = Registry("scenario", "capo.scenarios")


def register_planner(name: str, cls: Callable[..., Any]) -> Callable[..., Any]:
    """Register a planner factory in-process: a :class:`planners.base.Planner` subclass, or any
    callable returning an object with ``differentiable`` and ``plan`` (wrapped by ``make_planner``)."""
    if not callable(cls):
        raise TypeError(f"planner {name!r}: expected a class or factory, got {type(cls).__name__}")
    return PLANNERS.register(name, cls)


def register_predictor(name: str, cls: Callable[..., Any]) -> Callable[..., Any]:
    return PREDICTORS.register(name, cls)


def register_objective(name: str, cls: Callable[..., Any]) -> Callable[..., Any]:
    return OBJECTIVES.register(name, cls)


def make_planner(name: str, **options: Any) -> Planner:
    """The planner registered as ``name``, built with ``options``, as a :class:`planners.base.Planner`.

    A plain plugin object is wrapped (:func:`planners.base.as_planner`); a planner without its
    own ``spec()`` reports ``{"name": name, "config": options}``.
    """
    return as_planner(PLANNERS.create(name, **options), name=name, config=options)


def planner_from_spec(spec: dict[str, Any]) -> Planner:
    """Rebuild a planner in a worker from a picklable ``{"name", "config"}`` spec (``Planner.spec()``)."""
    if not isinstance(spec, dict) or "name" not in spec:
        raise ValueError(f"a planner spec is a dict with 'name' and 'config', got {spec!r}")
    return make_planner(spec["name"], **spec.get("config", {}))
