"""Build a predictor from a registered name or a checkpoint path."""

from __future__ import annotations

from pathlib import Path

from capo.predictors.base import Predictor
from capo.registry import PREDICTORS
from scenarios.base import ScenarioConfig

# The paper's test-time sample counts: K = 5 for the oracle, K = 1 for learned models.
DEFAULT_K = {"oracle": 5}


def is_checkpoint(spec: str) -> bool:
    return spec.endswith(".safetensors")


def build_predictor(spec: str, scenario: ScenarioConfig, seed: int = 0) -> Predictor:
    """``spec`` is a registered predictor name or a path to a ``.safetensors`` checkpoint."""
    if is_checkpoint(spec):
        from capo.predictors.checkpoint import load_predictor

        if not Path(spec).exists():
            raise FileNotFoundError(f"checkpoint {spec} does not exist")
        return load_predictor(spec)
    return PREDICTORS.create(spec, scenario=scenario, seed=seed)


def default_k(spec: str) -> int:
    """Samples per agent at test time for this predictor."""
    return 1 if is_checkpoint(spec) else DEFAULT_K.get(spec, 1)
