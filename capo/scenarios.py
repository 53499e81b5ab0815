"""Scenario plugins as capo uses them: resolve a name, build a split's config, describe the road.

Every scenario comes through the ``capo.scenarios`` entry points (the built-in ``jaywalk``
included) or :func:`register_scenario`; see :mod:`scenarios.base` and ``docs/scenarios.md``
for the protocol a scenario implements. Code under ``capo/`` knows no scenario by its module:
where it needs one without being told, it takes :data:`DEFAULT_SCENARIO` from the registry.
"""

from __future__ import annotations

import logging

from capo.registry import SCENARIOS
from scenarios.base import Scenario, ScenarioConfig

DEFAULT_SCENARIO = "jaywalk"
log = logging.getLogger("capo")


def parse_scenario_ref(ref: str) -> tuple[str, int | None]:
    """``"name"`` or ``"name@version"`` -> (name, version or None for the scenario's default)."""
    name, sep, version = str(ref).partition("@")
    if not sep:
        return name, None
    try:
        number = int(version)
    except ValueError:
        raise ValueError(f"scenario {ref!r}: the version after '@' must be an integer, e.g. 'jaywalk@1'") from None
    return name, number


def _versions(scenario: Scenario) -> tuple[int, ...]:
    return tuple(getattr(scenario, "versions", ()) or ())


def canonical_scenario(ref: str) -> str:
    """The explicit form of a scenario reference: ``"name@version"`` for a scenario with several
    versions (the default one filled in), the bare name otherwise. An unknown name or version is
    a ``ValueError``/``KeyError`` that lists the known ones."""
    name, version = parse_scenario_ref(ref)
    scenario = get_scenario(name)
    versions = _versions(scenario)
    if not versions:
        own = scenario.config("train").scenario_version if version is not None else None
        if version is not None and version != own:
            raise ValueError(f"scenario {name!r} has one version, {own}; got {ref!r}")
        return name
    if version is None:
        version = int(scenario.default_version)
    if version not in versions:
        raise ValueError(f"scenario {name!r} has versions {', '.join(map(str, versions))}; got {ref!r}")
    return f"{name}@{version}"


def stored_scenario_name(ref: str) -> str:
    """How a cell's scenario enters its hash and the store: the bare name for a scenario's first
    version (what every store held before scenarios had versions, so those hashes stand),
    ``"name@version"`` for a later one."""
    canonical = canonical_scenario(ref)
    name, version = parse_scenario_ref(canonical)
    versions = _versions(get_scenario(name))
    return name if version is None or version == versions[0] else canonical


def scenario_from_store(name: str) -> str:
    """The reference a stored scenario name stands for (the inverse of :func:`stored_scenario_name`):
    a bare name of a scenario with several versions is its first version."""
    bare, version = parse_scenario_ref(name)
    if version is not None:
        return name
    versions = _versions(get_scenario(bare))
    return f"{bare}@{versions[0]}" if versions else bare


def get_scenario(name: str = DEFAULT_SCENARIO) -> Scenario:
    """The registered scenario ``name`` (an unknown name lists the known ones; a ``@version`` suffix is ignored)."""
    name = parse_scenario_ref(name)[0]
    factory = SCENARIOS.get(name)
    scenario = factory() if isinstance(factory, type) else factory
    if not isinstance(scenario, Scenario):
        raise TypeError(f"scenario {name!r} must be a scenarios.base.Scenario, got {type(scenario).__name__}")
    return scenario


def scenario_config(name: str = DEFAULT_SCENARIO, split: str = "train") -> ScenarioConfig:
    """The ``split`` configuration of scenario ``name`` (``"name@version"`` picks a version of a scenario
    that has several; a bare name gives its default version)."""
    bare, version = parse_scenario_ref(name)
    scenario = get_scenario(bare)
    if version is None:
        return scenario.config(split)
    canonical_scenario(name)  # an unknown version (or another than a single-version scenario's own) lists the known
    return scenario.config(split, version=version) if _versions(scenario) else scenario.config(split)


def default_config(split: str = "train") -> ScenarioConfig:
    """The ``split`` configuration of the default scenario (what a predictor built without one gets)."""
    return scenario_config(DEFAULT_SCENARIO, split)


def register_scenario(name: str, scenario: type[Scenario] | Scenario) -> type[Scenario] | Scenario:
    """Register a scenario in-process (a :class:`scenarios.base.Scenario` subclass or instance) under ``name``."""
    if not (isinstance(scenario, Scenario) or (isinstance(scenario, type) and issubclass(scenario, Scenario))):
        raise TypeError(f"scenario {name!r} must be a scenarios.base.Scenario, got {scenario!r}")
    return SCENARIOS.register(name, scenario)


def register_envs() -> None:
    """Register every scenario's gymnasium environments; a scenario that fails is logged, not fatal."""
    for name in SCENARIOS.names():
        try:
            get_scenario(name).register_envs()
        except Exception as exc:  # noqa: BLE001 - a broken plugin must not make `import capo` fail
            log.warning("scenario %r: could not register its environments: %s", name, exc)


__all__ = ["DEFAULT_SCENARIO", "get_scenario", "scenario_config", "default_config", "register_scenario",
           "register_envs", "parse_scenario_ref", "canonical_scenario", "stored_scenario_name", "scenario_from_store"]
