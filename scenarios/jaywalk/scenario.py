"""The jaywalking scenario as a registered plugin (entry point ``capo.scenarios: jaywalk``)."""

from __future__ import annotations

from typing import Any

from ..base import Renderer, Scenario
from .sim import DEFAULT_VERSION, VERSIONS, JaywalkConfig, jaywalk_config

ENV_ID = "capo/Jaywalk-v0"


class JaywalkScenario(Scenario):
    """The paper's pedestrian jaywalking scenario (Sec. V-A): sidewalk pedestrians, rare crossings, 200 m road."""

    name = "jaywalk"
    env_id = ENV_ID
    versions = tuple(VERSIONS)
    default_version = DEFAULT_VERSION

    def config(self, split: str = "train", version: int | None = None, **overrides: Any) -> JaywalkConfig:
        return jaywalk_config(split, version=DEFAULT_VERSION if version is None else version, **overrides)

    def renderer(self, config: JaywalkConfig) -> Renderer:
        from .highway import JaywalkRenderer  # highway-env and pygame load only when drawing

        return JaywalkRenderer(config.geometry)

    def register_envs(self) -> None:
        # Only gymnasium's registry is imported here; the environment module loads on make().
        from gymnasium.envs.registration import register, registry

        if ENV_ID not in registry:
            register(id=ENV_ID, entry_point="scenarios.jaywalk.gym_env:JaywalkEnv")


__all__ = ["JaywalkScenario", "ENV_ID"]
