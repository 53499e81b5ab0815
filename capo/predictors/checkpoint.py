"""Predictor checkpoints: safetensors weights plus a JSON sidecar; nothing is ever unpickled.

``model.safetensors`` holds the ``state_dict``; ``model.json`` beside it holds::

    {"format_version": 1, "predictor": "<registry name>", "config": model.config_dict(),
     "scenario": {"past_steps": ..., "future_steps": ..., "geometry": {...}}}

:func:`load_predictor` rebuilds the model through ``capo.registry.PREDICTORS`` as
``cls(scenario=..., **config)`` and loads the weights strictly.
"""

from __future__ import annotations

import json
from dataclasses import asdict, fields, replace
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save_file

from capo.predictors.base import Predictor
from scenarios.jaywalk import JaywalkConfig, RoadGeometry

FORMAT_VERSION = 1


class CheckpointError(ValueError):
    """A checkpoint that is missing, malformed or does not match its predictor."""


def _paths(path: str | Path) -> tuple[Path, Path]:
    path = Path(path)
    if path.suffix != ".safetensors":
        raise CheckpointError(f"checkpoint path must end with .safetensors, got {str(path)!r}")
    return path, path.with_suffix(".json")


def save_predictor(model: Predictor, path: str | Path, scenario: JaywalkConfig | None = None) -> Path:
    """Write ``path`` (weights, safetensors) and ``path.with_suffix('.json')`` (sidecar); returns ``path``.

    ``scenario`` defaults to the model's own ``scenario`` attribute where it has one, else
    the default scenario with the model's horizon.
    """
    weights, sidecar = _paths(path)
    scenario = scenario or getattr(model, "scenario", None) or replace(JaywalkConfig(), future_steps=model.horizon)
    if scenario.future_steps != model.horizon:
        raise CheckpointError(f"scenario.future_steps={scenario.future_steps} != model horizon {model.horizon}")
    geometry = scenario.geometry
    meta: dict[str, Any] = {
        "format_version": FORMAT_VERSION,
        "predictor": model.name,
        "config": model.config_dict(),
        "scenario": {"past_steps": scenario.past_steps, "future_steps": scenario.future_steps,
                     "geometry": asdict(geometry)},
    }
    weights.parent.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().to("cpu").contiguous().clone() for k, v in model.state_dict().items()}
    save_file(state, str(weights), metadata={"predictor": model.name, "format_version": str(FORMAT_VERSION)})
    sidecar.write_text(json.dumps(meta, indent=2, sort_keys=True) + "\n")
    return weights


def load_predictor(path: str | Path, map_location: str | torch.device = "cpu") -> Predictor:
    """Rebuild the predictor saved at ``path`` (see :func:`save_predictor`)."""
    from capo.registry import PREDICTORS

    weights, sidecar = _paths(path)
    if not weights.is_file():
        raise CheckpointError(f"checkpoint weights not found: {weights}")
    if not sidecar.is_file():
        raise CheckpointError(f"checkpoint sidecar not found: {sidecar} (expected beside {weights.name})")
    try:
        meta = json.loads(sidecar.read_text())
    except json.JSONDecodeError as err:
        raise CheckpointError(f"checkpoint sidecar {sidecar} is not valid JSON: {err}") from err
    for key in ("format_version", "predictor", "config", "scenario"):
        if key not in meta:
            raise CheckpointError(f"checkpoint sidecar {sidecar} lacks {key!r}")
    if meta["format_version"] != FORMAT_VERSION:
        raise CheckpointError(f"checkpoint {sidecar} has format_version {meta['format_version']}, "
                              f"this code reads {FORMAT_VERSION}")
    sc = meta["scenario"]
    known = {f.name for f in fields(RoadGeometry)}
    geometry = RoadGeometry(**{k: v for k, v in sc.get("geometry", {}).items() if k in known})
    scenario = replace(JaywalkConfig(), past_steps=int(sc["past_steps"]), future_steps=int(sc["future_steps"]),
                       geometry=geometry)
    cls = PREDICTORS.get(meta["predictor"])
    model = cls(scenario=scenario, **meta["config"])
    state = load_file(str(weights), device=str(map_location))
    expected = model.state_dict()
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    mismatched = [f"{k}: checkpoint {tuple(state[k].shape)} vs model {tuple(v.shape)}"
                  for k, v in expected.items() if k in state and state[k].shape != v.shape]
    if missing or unexpected or mismatched:
        parts = []
        if missing:
            parts.append(f"missing keys {missing}")
        if unexpected:
            parts.append(f"unexpected keys {unexpected}")
        if mismatched:
            parts.append(f"shape mismatches {mismatched}")
        raise CheckpointError(f"checkpoint {weights} does not match predictor {meta['predictor']!r} "
                              f"with config {meta['config']}: " + "; ".join(parts))
    model.load_state_dict(state, strict=True)
    return model.to(map_location)
