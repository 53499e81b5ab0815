"""A checkpoint records its scenario (name, version, split, steps, geometry) and reloads against it;
loading it for another scenario is a clear error unless asked for."""

from __future__ import annotations

import json
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import ClassVar

import pytest
import torch

from capo.predictors.checkpoint import CheckpointError, load_predictor, save_predictor
from capo.predictors.constant_velocity import ConstantVelocityPredictor
from capo.predictors.r2p2 import R2P2Predictor
from capo.registry import SCENARIOS
from capo.scenarios import register_scenario, scenario_config
from scenarios.base import Scenario
from scenarios.jaywalk import JaywalkConfig, RoadGeometry, jaywalk_config

ROOT = Path(__file__).resolve().parents[2]


@dataclass(frozen=True)
class WideConfig(JaywalkConfig):
    """Jaywalk's world registered as a scenario of its own, on a road with wider lanes."""

    scenario: ClassVar[str] = "wide_jaywalk"
    scenario_version: ClassVar[int] = 1


class WideScenario(Scenario):
    """Jaywalk on wide lanes."""

    name = "wide_jaywalk"

    def config(self, split: str = "train") -> WideConfig:
        cfg = jaywalk_config(split)
        values = {f.name: getattr(cfg, f.name) for f in fields(cfg)}
        return WideConfig(**{**values, "geometry": RoadGeometry(lane_width=4.5)})


@pytest.fixture(scope="module")
def wide():
    register_scenario("wide_jaywalk", WideScenario)
    try:
        yield "wide_jaywalk"
    finally:
        SCENARIOS.unregister("wide_jaywalk")


def _perturbed(model: R2P2Predictor) -> R2P2Predictor:
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.01 * torch.randn_like(p))
    return model


def test_a_checkpoint_reloads_against_its_own_scenario(wide, tmp_path):
    model = _perturbed(R2P2Predictor(scenario_config(wide, "train"), seed=2, hidden=8))
    path = save_predictor(model, tmp_path / "m.safetensors")
    record = json.loads(path.with_suffix(".json").read_text())["scenario"]
    assert (record["name"], record["version"], record["split"]) == (wide, 1, "train")
    assert record["geometry"]["lane_width"] == 4.5
    back = load_predictor(path)  # no scenario given: the recorded one, from the registry
    assert type(back.scenario) is WideConfig and back.scenario.geometry.lane_width == 4.5
    assert back.layout == model.layout and back.layout.y_curb_left == 9.0
    back = load_predictor(path, scenario=scenario_config(wide, "test"))  # its own scenario's test split: fine
    assert back.scenario.split == "train"
    assert all(torch.equal(a, b) for a, b in zip(model.state_dict().values(), back.state_dict().values()))


def test_another_scenario_is_refused_unless_asked_for(wide, tmp_path):
    model = _perturbed(R2P2Predictor(scenario_config(wide, "train"), seed=2, hidden=8))
    path = save_predictor(model, tmp_path / "m.safetensors")
    jaywalk = scenario_config("jaywalk", "test")
    with pytest.raises(CheckpointError, match=r"'wide_jaywalk' v1 .*'jaywalk'.*allow_other_scenario"):
        load_predictor(path, scenario=jaywalk)
    there = load_predictor(path, scenario=jaywalk, allow_other_scenario=True)
    assert there.scenario is jaywalk and there.layout == jaywalk.road_layout()
    assert all(torch.equal(a, b) for a, b in zip(model.state_dict().values(), there.state_dict().values()))


def test_other_steps_of_the_same_scenario_are_refused(tmp_path):
    short = replace(JaywalkConfig(), future_steps=20)
    cv = ConstantVelocityPredictor(short).set_spread(torch.linspace(0.1, 0.5, 20))
    path = save_predictor(cv, tmp_path / "cv.safetensors")
    assert load_predictor(path).horizon == 20
    with pytest.raises(CheckpointError, match="future_steps 20 vs 30"):
        load_predictor(path, scenario=jaywalk_config("test"))
    with pytest.raises(CheckpointError, match="shape mismatches"):  # its spread has 20 steps, not 30
        load_predictor(path, scenario=jaywalk_config("test"), allow_other_scenario=True)


def test_version_and_installation_are_checked(wide, tmp_path):
    path = save_predictor(R2P2Predictor(scenario_config(wide), hidden=8), tmp_path / "m.safetensors")
    sidecar = path.with_suffix(".json")
    meta = json.loads(sidecar.read_text())
    meta["scenario"]["version"] = 2
    sidecar.write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match="version 2; the installed one is version 1"):
        load_predictor(path)
    assert load_predictor(path, allow_other_scenario=True).scenario.scenario_version == 1
    meta["scenario"]["name"] = "moon_base"
    sidecar.write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match="'moon_base', which is not installed.*known scenarios"):
        load_predictor(path)


def test_committed_checkpoints_name_no_scenario_and_load_as_jaywalk_v1():
    for rel in ("results/paper/checkpoints", "results/paper-cached/checkpoints", "results/paper/pretrained"):
        sidecar = sorted((ROOT / rel).glob("*.json"))[0]
        assert "name" not in json.loads(sidecar.read_text())["scenario"]
        model = load_predictor(sidecar.with_suffix(".safetensors"), scenario=jaywalk_config("test", version=1))
        assert type(model.scenario) is JaywalkConfig and model.scenario.split == "train"
        assert model.scenario == JaywalkConfig()
        # ... and refuse the default world, version 2, unless asked
        with pytest.raises(CheckpointError, match="version 1 vs 2"):
            load_predictor(sidecar.with_suffix(".safetensors"), scenario=jaywalk_config("test"))
