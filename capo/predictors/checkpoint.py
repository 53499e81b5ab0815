"""Predictor checkpoints: safetensors weights plus a JSON sidecar; nothing is ever unpickled.

``model.safetensors`` holds the ``state_dict``; ``model.json`` beside it holds::

    {"format_version": 1, "predictor": "<registry name>", "config": model.config_dict(),
     "scenario": {"name": ..., "version": ..., "split": ..., "past_steps": ..., "future_steps": ...,
                  "geometry": {...}}}

The scenario is the one the model was built for (trained on). :func:`load_predictor` rebuilds
that configuration through ``capo.scenarios`` (the registered scenario ``name``, its ``split``,
with the recorded steps and geometry), checks the scenario's version, builds the model through
``capo.registry.PREDICTORS`` as ``cls(scenario=..., **config)`` and loads the weights strictly.
A sidecar without ``name``, ``version`` or ``split`` is of :data:`LEGACY_SCENARIO`.

Asked to load for another scenario (``scenario=`` of another name or version, or with other
steps or ``dt``), it raises :class:`CheckpointError` unless ``allow_other_scenario=True``: then
the model is built against that scenario (its road layout, ``dt`` and horizon) with the same
weights.
"""

from __future__ import annotations

import json
from dataclasses import asdict, fields, is_dataclass, replace
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save_file

from capo.predictors.base import Predictor
from scenarios.base import ScenarioConfig

FORMAT_VERSION = 1
# What a sidecar that names no scenario was trained on: the first version of the built-in one.
LEGACY_SCENARIO = {"name": "jaywalk", "version": 1, "split": "train"}


class CheckpointError(ValueError):
    """A checkpoint that is missing, malformed, does not match its predictor or is loaded for another scenario."""


def _paths(path: str | Path) -> tuple[Path, Path]:
    path = Path(path)
    if path.suffix != ".safetensors":
        raise CheckpointError(f"checkpoint path must end with .safetensors, got {str(path)!r}")
    return path, path.with_suffix(".json")


def scenario_record(scenario: ScenarioConfig) -> dict[str, Any]:
    """What a checkpoint records of the configuration its model was built for (JSON-able)."""
    missing = [a for a in ("scenario", "scenario_version", "split", "past_steps", "future_steps")
               if not hasattr(scenario, a)]
    if missing:
        raise CheckpointError(f"scenario config {type(scenario).__name__} lacks {', '.join(missing)} "
                              "(scenarios.base.ScenarioConfig)")
    record: dict[str, Any] = {"name": scenario.scenario, "version": int(scenario.scenario_version),
                              "split": scenario.split, "past_steps": int(scenario.past_steps),
                              "future_steps": int(scenario.future_steps)}
    geometry = getattr(scenario, "geometry", None)
    if is_dataclass(geometry) and not isinstance(geometry, type):
        record["geometry"] = asdict(geometry)
    return record


def save_predictor(model: Predictor, path: str | Path, scenario: ScenarioConfig | None = None) -> Path:
    """Write ``path`` (weights, safetensors) and ``path.with_suffix('.json')`` (sidecar); returns ``path``.

    ``scenario`` defaults to the model's own ``scenario`` attribute where it has one, else
    the default scenario's training split with the model's horizon.
    """
    from capo.scenarios import default_config

    weights, sidecar = _paths(path)
    scenario = scenario or getattr(model, "scenario", None) or replace(default_config(), future_steps=model.horizon)
    if scenario.future_steps != model.horizon:
        raise CheckpointError(f"scenario.future_steps={scenario.future_steps} != model horizon {model.horizon}")
    meta: dict[str, Any] = {
        "format_version": FORMAT_VERSION,
        "predictor": model.name,
        "config": model.config_dict(),
        "scenario": scenario_record(scenario),
    }
    weights.parent.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().to("cpu").contiguous().clone() for k, v in model.state_dict().items()}
    save_file(state, str(weights), metadata={"predictor": model.name, "format_version": str(FORMAT_VERSION)})
    sidecar.write_text(json.dumps(meta, indent=2, sort_keys=True) + "\n")
    return weights


def _recorded_scenario(record: dict[str, Any], sidecar: Path, check_version: bool = True) -> ScenarioConfig:
    """The configuration a checkpoint's model was built for, rebuilt from the registered scenario
    (its installed version, which must be the recorded one if ``check_version``)."""
    from capo.scenarios import get_scenario

    name, version, split = (record.get(k, LEGACY_SCENARIO[k]) for k in ("name", "version", "split"))
    try:
        scenario = get_scenario(name)
        # A scenario that keeps several versions rebuilds the recorded one; otherwise the installed one.
        selectable = int(version) in tuple(getattr(scenario, "versions", ()) or ())
        cfg = scenario.config(split, version=int(version)) if selectable else scenario.config(split)
    except KeyError as err:  # an unknown scenario: the registry's message lists the known ones
        raise CheckpointError(f"checkpoint {sidecar} was trained on scenario {name!r}, which is not installed: "
                              f"{err}") from err
    if check_version and cfg.scenario_version != version:
        raise CheckpointError(f"checkpoint {sidecar} was trained on scenario {name!r} version {version}; the "
                              f"installed one is version {cfg.scenario_version} (allow_other_scenario=True loads it "
                              "against the installed one)")
    changes: dict[str, Any] = {"past_steps": int(record["past_steps"]), "future_steps": int(record["future_steps"])}
    geometry = getattr(cfg, "geometry", None)
    if "geometry" in record and is_dataclass(geometry) and not isinstance(geometry, type):
        known = {f.name for f in fields(geometry)}
        changes["geometry"] = type(geometry)(**{k: v for k, v in record["geometry"].items() if k in known})
    return replace(cfg, **changes)


def _scenario_mismatch(trained: ScenarioConfig, wanted: ScenarioConfig) -> list[str]:
    """How ``wanted`` differs from ``trained`` in what a model depends on ([] when it may run there)."""
    out = []
    for label, a, b in (("scenario", trained.scenario, getattr(wanted, "scenario", None)),
                        ("version", trained.scenario_version, getattr(wanted, "scenario_version", None)),
                        ("past_steps", trained.past_steps, wanted.past_steps),
                        ("future_steps", trained.future_steps, wanted.future_steps), ("dt", trained.dt, wanted.dt)):
        if a != b:
            out.append(f"{label} {a!r} vs {b!r}")
    return out


def load_predictor(path: str | Path, map_location: str | torch.device = "cpu", scenario: ScenarioConfig | None = None,
                   allow_other_scenario: bool = False) -> Predictor:
    """Rebuild the predictor saved at ``path`` (see :func:`save_predictor`).

    ``scenario``: the configuration the model is to run in (e.g. the test split it is evaluated
    on); one of another scenario, version, ``past_steps``, ``future_steps`` or ``dt`` than the
    checkpoint's is a :class:`CheckpointError` unless ``allow_other_scenario``, which builds
    the model against ``scenario`` instead. Without ``scenario`` the model gets the recorded one.
    """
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
    record = meta["scenario"]
    for key in ("past_steps", "future_steps"):
        if key not in record:
            raise CheckpointError(f"checkpoint sidecar {sidecar} lacks scenario.{key}")
    if scenario is not None and allow_other_scenario:
        target = scenario
    else:
        target = _recorded_scenario(record, sidecar, check_version=not allow_other_scenario)
        differences = [] if scenario is None else _scenario_mismatch(target, scenario)
        if differences:
            raise CheckpointError(
                f"checkpoint {weights} was trained on scenario {target.scenario!r} v{target.scenario_version} "
                f"({target.split} split) and cannot run on {getattr(scenario, 'scenario', type(scenario).__name__)!r} "
                f"({'; '.join(differences)}); pass allow_other_scenario=True (capo eval --allow-other-scenario) to "
                "build it against that scenario")
    cls = PREDICTORS.get(meta["predictor"])
    model = cls(scenario=target, **meta["config"])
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
