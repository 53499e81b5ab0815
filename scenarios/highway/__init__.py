"""A straight multi-lane highway with highway-env's traffic (IDM + MOBIL), batched in torch."""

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

__all__ = ["AggressiveMerge", "HighwayRoad", "IDMParams", "SpawnConfig", "TrafficConfig", "TrafficState",
           "TraitRanges", "Traits", "closest_lane", "make_state", "sample_futures", "spawn", "step"]
