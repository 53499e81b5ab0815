"""Build a predictor from a registered name or a checkpoint path."""

from __future__ import annotations

from pathlib import Path

from capo.plugin_info import default_k as declared_k
from capo.predictors.base import Predictor
from capo.registry import PREDICTORS
from scenarios.base import ScenarioConfig


def is_checkpoint(spec: str) -> bool:
    return spec.endswith(".safetensors")


def build_predictor(spec: str, scenario: ScenarioConfig, seed: int = 0,
                    allow_other_scenario: bool = False) -> Predictor:
    """``spec`` is a registered predictor name or a path to a ``.safetensors`` checkpoint.

    A checkpoint of another scenario than ``scenario`` is refused unless ``allow_other_scenario``
    (:func:`capo.predictors.checkpoint.load_predictor`).
    """
    if is_checkpoint(spec):
        from capo.predictors.checkpoint import load_predictor

        if not Path(spec).exists():
            raise FileNotFoundError(f"checkpoint {spec} does not exist")
        return load_predictor(spec, scenario=scenario, allow_other_scenario=allow_other_scenario)
    return PREDICTORS.create(spec, scenario=scenario, seed=seed)


def default_k(spec: str) -> int:
    """Samples per agent at test time for this predictor: the ``default_k`` its class declares
    (:func:`capo.plugin_info.default_k`), 1 for a trained checkpoint."""
    return 1 if is_checkpoint(spec) else declared_k(spec)
