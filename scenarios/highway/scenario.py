"""The highway scenario as a registered plugin (entry point ``capo.scenarios: highway``)."""

from __future__ import annotations

from typing import Any

from ..base import Renderer, Scenario
from .sim import DEFAULT_VERSION, VERSIONS, HighwayConfig, highway_config

ENV_ID = "capo/Highway-v0"


class HighwayScenario(Scenario):
    """highway-env traffic (IDM + MOBIL, hidden traits, aggressive cut-ins); the ego keeps its lane."""

    name = "highway"
    env_id = ENV_ID
    versions = tuple(VERSIONS)
    default_version = DEFAULT_VERSION

    def config(self, split: str = "train", version: int | None = None, **overrides: Any) -> HighwayConfig:
        return highway_config(split, version=DEFAULT_VERSION if version is None else version, **overrides)

    def renderer(self, config: HighwayConfig) -> Renderer:
        from .render import HighwayRenderer  # highway-env and pygame load only when drawing

        return HighwayRenderer(config)

    def register_envs(self) -> None:
        from gymnasium.envs.registration import register, registry

        if ENV_ID not in registry:
            register(id=ENV_ID, entry_point="scenarios.highway.gym_env:HighwayEnv")


__all__ = ["HighwayScenario", "ENV_ID"]
