"""Scenario plugins as capo uses them: resolve a name, build a split's config, describe the road.

Every scenario comes through the ``capo.scenarios`` entry points (the built-in ``jaywalk``
included) or :func:`capo.registry.register_scenario`; see :mod:`scenarios.base` for the
protocol a scenario implements.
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


def register_envs() -> None:
    """Register every scenario's gymnasium environments; a scenario that fails is logged, not fatal."""
    for name in SCENARIOS.names():
        try:
            get_scenario(name).register_envs()
        except Exception as exc:  # noqa: BLE001 - a broken plugin must not make `import capo` fail
            log.warning("scenario %r: could not register its environments: %s", name, exc)


__all__ = ["DEFAULT_SCENARIO", "get_scenario", "scenario_config", "register_envs"]
