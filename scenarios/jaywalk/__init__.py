"""The paper's pedestrian jaywalking scenario (Section V-A)."""

from ..base import COLLISION, OUTCOME_NAMES, RUNNING, SUCCESS, TIMEOUT, Observation
from .geometry import DEFAULT_GEOMETRY, RoadGeometry
from .pedestrians import CROSS as CROSS_MODE
from .pedestrians import PedestrianConfig, PedestrianState, PedestrianType, sample_futures, spawn, step
from .scenario import ENV_ID, JaywalkScenario
from .sim import JaywalkConfig, JaywalkSim, jaywalk_config, oracle_sample

__all__ = ["CROSS_MODE", "DEFAULT_GEOMETRY", "RoadGeometry", "PedestrianConfig", "PedestrianState", "PedestrianType",
           "sample_futures", "spawn", "step", "COLLISION", "OUTCOME_NAMES", "RUNNING", "SUCCESS", "TIMEOUT",
           "JaywalkConfig", "JaywalkSim", "Observation", "jaywalk_config", "oracle_sample", "JaywalkScenario", "ENV_ID"]
