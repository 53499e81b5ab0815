"""A straight multi-lane highway with highway-env's traffic (IDM + MOBIL), batched in torch, and the
``highway`` scenario built on it (the ego keeps its lane among that traffic)."""

from .scenario import ENV_ID, HighwayScenario
from .sim import DEFAULT_VERSION, VERSIONS, HighwayConfig, HighwaySim, HighwayV2Config, highway_config
from .traffic import (
    AggressiveMerge,
    HighwayRoad,
    IDMParams,
    SpawnConfig,
    TrafficConfig,
    TrafficState,
    TraitRanges,
    Traits,
    closest_lane,
    make_state,
    sample_futures,
    spawn,
    step,
)

__all__ = ["ENV_ID", "DEFAULT_VERSION", "VERSIONS", "HighwayScenario", "HighwayConfig", "HighwayV2Config", "HighwaySim",
           "highway_config", "AggressiveMerge", "HighwayRoad", "IDMParams", "SpawnConfig", "TrafficConfig",
           "TrafficState", "TraitRanges", "Traits", "closest_lane", "make_state", "sample_futures", "spawn", "step"]
