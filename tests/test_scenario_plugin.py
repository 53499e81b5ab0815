"""Scenarios are plugins: a third-party scenario package runs in `capo eval` and a grid from its entry point,
and `import capo` registers every scenario's gymnasium environment."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from capo.registry import UnknownNameError
from capo.scenarios import get_scenario, scenario_config
from scenarios.base import Scenario, ScenarioConfig, Simulation

PLUGIN = Path(__file__).parent / "plugins" / "capo_crossing_scenario"


def _capo(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "capo.cli", *args], capture_output=True, text=True)


@pytest.fixture(scope="module")
def crossing_plugin(tmp_path_factory):
    source = tmp_path_factory.mktemp("plugin") / PLUGIN.name  # build there, not in the checkout
    shutil.copytree(PLUGIN, source, ignore=shutil.ignore_patterns("build", "*.egg-info", "__pycache__"))
    pip = [sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--no-build-isolation", str(source)]
    subprocess.run(pip, check=True, cwd=source)
    try:
        yield "crossing_demo"
    finally:
        subprocess.run([sys.executable, "-m", "pip", "uninstall", "-q", "-y", "capo-crossing-scenario"], check=False)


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
                 f"scenario={crossing_plugin}", "eval.episodes=2", "collect.episodes=2", "collect.frame_stride=5")
    assert grid.returncode == 0, grid.stdout + grid.stderr
    table = json.loads((tmp_path / "table.json").read_text())
    assert set(table["tables"]["idm"]) == {"nll", "cf_max", "constant_velocity"}
