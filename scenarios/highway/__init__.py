"""A straight multi-lane highway with highway-env's traffic (IDM + MOBIL), batched in torch, and the
``highway`` scenario built on it (the ego keeps its lane among that traffic)."""

from .scenario import ENV_ID, HighwayScenario
from .sim import HighwayConfig, HighwaySim, highway_config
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

__all__ = ["ENV_ID", "HighwayScenario", "HighwayConfig", "HighwaySim", "highway_config", "AggressiveMerge",
           "HighwayRoad", "IDMParams", "SpawnConfig", "TrafficConfig", "TrafficState", "TraitRanges", "Traits",
           "closest_lane", "make_state", "sample_futures", "spawn", "step"]
