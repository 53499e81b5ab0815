"""Scenarios are plugins: a third-party scenario package (its own geometry, nothing borrowed from jaywalk) runs in
`capo eval`, trains, reloads and evaluates its checkpoints and runs a grid with learned cells from its entry point;
`import capo` registers every scenario's gymnasium environment."""

from __future__ import annotations

import importlib
import json
import re
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from capo.registry import SCENARIOS, UnknownNameError
from capo.scenarios import get_scenario, scenario_config
from scenarios.base import RoadLayout, Scenario, ScenarioConfig, Simulation

PLUGIN = Path(__file__).parent / "plugins" / "capo_crossing_scenario"


def _capo(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "capo.cli", *args], capture_output=True, text=True)


@pytest.fixture(scope="module")
def crossing_plugin(install_plugin):
    install_plugin(PLUGIN.name)
    # In this process the registry may have read the entry points before the install: register it here too.
    importlib.invalidate_caches()
    module = importlib.import_module("capo_crossing_scenario")
    added = "crossing_demo" not in SCENARIOS.names()
    if added:
        SCENARIOS.register("crossing_demo", module.CrossingScenario)
    try:
        yield "crossing_demo"
    finally:
        if added:
            SCENARIOS.unregister("crossing_demo")


def test_builtin_scenario_implements_the_protocol():
    scenario = get_scenario("jaywalk")
    assert isinstance(scenario, Scenario) and scenario.env_id == "capo/Jaywalk-v0"
    for split in ("train", "test"):
        cfg = scenario_config("jaywalk", split)
        assert isinstance(cfg, ScenarioConfig) and cfg.split == split
        assert isinstance(cfg.simulation([0, 1]), Simulation)
        assert set(cfg.road()) == {"lane_center", "ego_length", "ego_width", "agent_radius", "speed_limit", "dt"}
    with pytest.raises(ValueError, match="split must be one of"):
        scenario.config("validation")
    with pytest.raises(UnknownNameError, match="known scenarios: .*jaywalk"):
        get_scenario("moon_base")


def test_import_capo_registers_the_gym_env_and_it_passes_check_env():
    code = ("import warnings; warnings.simplefilter('ignore')\n"
            "import gymnasium, capo\n"
            "from gymnasium.utils.env_checker import check_env\n"
            "env = gymnasium.make('capo/Jaywalk-v0', split='test')\n"
            "check_env(env.unwrapped)\n"
            "obs, info = env.reset(seed=3)\n"
            "print(info['outcome'])\n")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == "running"


def test_third_party_scenario_in_eval_and_grid(crossing_plugin, tmp_path):
    listed = _capo("scenarios")
    assert listed.returncode == 0 and "crossing_demo" in listed.stdout and "jaywalk" in listed.stdout
    results = {}
    for predictor in ("oracle", "constant_velocity"):
        res = _capo("eval", "--scenario", crossing_plugin, "--planner", "idm", "--predictor", predictor,
                    "--episodes", "4", "--json")
        assert res.returncode == 0, res.stderr
        results[predictor] = json.loads(res.stdout)
    # The oracle foresees the crossing and stops for it.
    assert results["oracle"]["collisions"] == 0 and results["oracle"]["episodes"] == 4
    grid = _capo("grid", "--preset", "smoke", "--out", str(tmp_path), "--workers", "1", "--quiet",
                 f"scenario={crossing_plugin}", "eval.episodes=2", "collect.episodes=2", "collect.frame_stride=5",
                 "diagnose.frames=4", "diagnose.batch_episodes=1")  # every stage, each at a small budget
    assert grid.returncode == 0, grid.stdout + grid.stderr
    table = json.loads((tmp_path / "table.json").read_text())
    assert set(table["tables"]["idm"]) == {"nll", "cf_max", "constant_velocity"}


def test_plugin_stands_on_the_protocol_alone(crossing_plugin):
    source = (PLUGIN / "capo_crossing_scenario" / "__init__.py").read_text()
    assert "jaywalk" not in source.lower()
    for split in ("train", "test"):
        cfg = scenario_config(crossing_plugin, split)
        assert isinstance(cfg, ScenarioConfig) and cfg.split == split and cfg.scenario == crossing_plugin
        layout = cfg.road_layout()
        assert isinstance(layout, RoadLayout) and layout.y_curb_right < 0 < layout.y_curb_left
        assert layout.landmark_spacing is None


def test_checkpoint_trained_on_the_plugin_reloads_and_evaluates_there(crossing_plugin, tmp_path):
    train = _capo("train", "--planner", "idm", "--objective", "nll", "--preset", "smoke", "--scenario",
                  crossing_plugin, "--out", str(tmp_path), "collect.episodes=2", "collect.frame_stride=5")
    assert train.returncode == 0, train.stdout + train.stderr
    ckpt = Path(re.search(r"checkpoint: (\S+)", train.stdout).group(1))
    recorded = json.loads(ckpt.with_suffix(".json").read_text())["scenario"]
    assert {k: recorded[k] for k in ("name", "version", "split", "past_steps", "future_steps")} == {
        "name": crossing_plugin, "version": 1, "split": "train", "past_steps": 8, "future_steps": 20}
    there = _capo("eval", "--scenario", crossing_plugin, "--planner", "idm", "--predictor", str(ckpt),
                  "--episodes", "2", "--json")
    assert there.returncode == 0, there.stderr
    summary = json.loads(there.stdout)
    assert summary["episodes"] == 2 and summary["prediction_fallbacks"] == 0  # T = 20 futures, as trained
    elsewhere = _capo("eval", "--scenario", "jaywalk", "--planner", "idm", "--predictor", str(ckpt), "--episodes", "1")
    assert elsewhere.returncode == 2
    err = elsewhere.stderr.strip()
    assert "Traceback" not in err and len(err.splitlines()) == 1, err
    assert "crossing_demo" in err and "jaywalk" in err and "allow_other_scenario" in err
    asked = _capo("eval", "--scenario", "jaywalk", "--planner", "idm", "--predictor", str(ckpt), "--episodes", "1",
                  "--json", "--allow-other-scenario")  # built against jaywalk's road and horizon (T = 30)
    assert asked.returncode == 0, asked.stderr
    assert json.loads(asked.stdout)["prediction_fallbacks"] == 0


def test_save_and_reload_in_process_on_the_plugin(crossing_plugin, tmp_path):
    from capo.evaluate import observation_batch, road_spec
    from capo.predictors.checkpoint import CheckpointError, load_predictor, save_predictor
    from capo.predictors.r2p2 import R2P2Predictor

    train_cfg, test_cfg = scenario_config(crossing_plugin, "train"), scenario_config(crossing_plugin, "test")
    model = R2P2Predictor(train_cfg, seed=4, hidden=8)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.01 * torch.randn_like(p))
    path = save_predictor(model, tmp_path / "m.safetensors")
    back = load_predictor(path, scenario=test_cfg)  # evaluated on its own scenario's test split
    assert type(back.scenario) is type(train_cfg) and back.horizon == 20 and back.scenario.split == "train"
    sim = test_cfg.simulation([0, 1, 2])
    for _ in range(15):  # the pedestrian is crossing by now
        sim.step(torch.zeros(3))
    batch = observation_batch(sim.observe(), road_spec(test_cfg), torch.arange(3),
                              torch.tensor([5, 6, 7]), sim.t)
    assert batch.mask.any()
    with torch.no_grad():
        assert torch.equal(model.sample(batch, 2), back.sample(batch, 2))
    with pytest.raises(CheckpointError, match="allow_other_scenario"):
        load_predictor(path, scenario=scenario_config("jaywalk", "test"))


def test_render_without_a_renderer_is_a_one_line_error(crossing_plugin, tmp_path):
    res = _capo("render", "--scenario", crossing_plugin, "--planner", "idm", "--predictor", "oracle",
                "--out", str(tmp_path / "x.gif"))
    assert res.returncode == 2
    err = res.stderr.strip()
    assert "Traceback" not in err and len(err.splitlines()) == 1, err
    assert "crossing_demo" in err and "renderer" in err
    assert not (tmp_path / "x.gif").exists()
