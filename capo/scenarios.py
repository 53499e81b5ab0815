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


def get_scenario(name: str = DEFAULT_SCENARIO) -> Scenario:
    """The registered scenario ``name`` (an unknown name lists the known ones)."""
    factory = SCENARIOS.get(name)
    scenario = factory() if isinstance(factory, type) else factory
    if not isinstance(scenario, Scenario):
        raise TypeError(f"scenario {name!r} must be a scenarios.base.Scenario, got {type(scenario).__name__}")
    return scenario


def scenario_config(name: str = DEFAULT_SCENARIO, split: str = "train") -> ScenarioConfig:
    """The ``split`` configuration of scenario ``name``."""
    return get_scenario(name).config(split)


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
           "register_envs"]
