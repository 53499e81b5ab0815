"""Every CLI command at a tiny budget, and a third-party planner installed through its entry point."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
from stores import copy_store, reuse_caches

from capo.cli import main


def test_planners_lists_builtins_with_flag(capsys):
    assert main(["planners"]) == 0
    out = capsys.readouterr().out
    for name, flag in (("idm", "True"), ("stopper", "False"), ("mpc", "False")):
        line = next(ln for ln in out.splitlines() if ln.startswith(name + " "))
        assert f"differentiable={flag}" in line


def test_eval_json(capsys):
    assert main(["eval", "--planner", "stopper", "--predictor", "constant_velocity", "--episodes", "2",
                 "--seed", "0", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    for key in ("success_rate", "collisions", "timeouts", "speed", "jerk", "ade", "control_error", "episodes",
                "success_rate_se", "speed_se", "jerk_se", "ade_se", "control_error_se"):
        assert key in out
    assert out["episodes"] == 2


def test_eval_text_and_unknown_names(capsys):
    assert main(["eval", "--planner", "idm", "--predictor", "constant_velocity", "--episodes", "1"]) == 0
    assert "Success Rate" in capsys.readouterr().out
    assert main(["eval", "--planner", "nope", "--predictor", "oracle"]) == 2
    err = capsys.readouterr().err
    assert "unknown planner 'nope'" in err and "idm" in err and "mpc" in err
    assert main(["eval", "--planner", "idm", "--predictor", "nope"]) == 2
    assert "known predictors" in capsys.readouterr().err


@pytest.mark.parametrize("episodes", ["0", "-1"])
def test_eval_rejects_a_non_positive_episode_count(capsys, episodes):
    assert main(["eval", "--planner", "idm", "--predictor", "oracle", "--episodes", episodes]) == 2
    assert f"--episodes must be >= 1, got {episodes}" in capsys.readouterr().err


def test_scenarios_lists_the_builtin(capsys):
    assert main(["scenarios"]) == 0
    line = next(ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("jaywalk "))
    assert "capo/Jaywalk-v0" in line
    assert "versions 1, 2" in line and "default 2" in line


def test_a_scenario_version_that_does_not_exist_is_a_clear_error(capsys):
    assert main(["eval", "--scenario", "jaywalk@7", "--planner", "idm", "--predictor", "constant_velocity",
                 "--episodes", "1"]) == 2
    assert "versions 1, 2" in capsys.readouterr().err


def test_unknown_scenario_lists_known_ones(capsys):
    assert main(["eval", "--scenario", "moon", "--planner", "idm", "--predictor", "oracle", "--episodes", "1"]) == 2
    assert "known scenarios: highway, jaywalk" in capsys.readouterr().err


def test_render_gif(tmp_path):
    from PIL import Image

    out = tmp_path / "ep.gif"
    assert main(["render", "--planner", "idm", "--predictor", "constant_velocity", "--seed", "3", "--out", str(out),
                 "--max-steps", "5"]) == 0
    im = Image.open(out)
    assert im.n_frames == 6


def test_render_a_scenario_version(tmp_path, monkeypatch):
    """``capo render --scenario jaywalk@1`` draws version 1's world (the committed stores'), not the default."""
    import capo.render
    from scenarios.jaywalk.sim import JaywalkConfig, JaywalkV2Config

    seen = []
    real = capo.render.run_episodes
    monkeypatch.setattr(capo.render, "run_episodes",
                        lambda cfg, *a, **kw: seen.append(type(cfg)) or real(cfg, *a, **kw))
    for ref in ("jaywalk@1", "jaywalk"):
        assert main(["render", "--planner", "idm", "--predictor", "constant_velocity", "--seed", "3", "--out",
                     str(tmp_path / "ep.gif"), "--max-steps", "2", "--scenario", ref]) == 0
    assert seen == [JaywalkConfig, JaywalkV2Config]


def test_collect(tmp_path, capsys):
    assert main(["collect", "--planner", "idm", "--episodes", "1", "--preset", "smoke", "--out", str(tmp_path)]) == 0
    assert list((tmp_path / "datasets").glob("idm-*.safetensors"))
    assert "frames" in capsys.readouterr().out


def test_train_then_eval_checkpoint(smoke_store, tmp_path, capsys):
    reuse_caches(smoke_store, tmp_path)  # the smoke preset's expert data: training starts at once
    assert main(["train", "--planner", "idm", "--objective", "nll", "--seed", "0", "--preset", "smoke",
                 "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    header = next(ln for ln in out.splitlines() if ln.split()[:2] == ["epoch", "loss"])
    assert "stats=" not in out and "heldout_nll" in header  # readable columns, not a raw dict per epoch
    ckpt = out.strip().splitlines()[-1].split("checkpoint: ")[1]
    assert Path(ckpt).exists() and Path(ckpt).with_suffix(".json").exists()
    assert main(["eval", "--planner", "idm", "--predictor", ckpt, "--episodes", "1", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["episodes"] == 1


def test_grid_table_plot(smoke_store, tmp_path, capsys):
    # the shared store is `capo grid --preset smoke --out DIR --workers 1 --quiet` run on an empty DIR
    for name in ("table.md", "table.tex", "table.csv", "table.json", "results.sqlite"):
        assert (smoke_store.path / name).exists()
    assert "3 cells: 0 already done, 3 run, 0 failed" in smoke_store.printed
    out = copy_store(smoke_store, tmp_path / "res")
    assert main(["grid", "--preset", "smoke", "--out", str(out), "--workers", "1", "--quiet"]) == 0
    assert "3 already done, 0 run" in capsys.readouterr().out
    for fmt in ("md", "latex", "csv", "json"):
        assert main(["table", str(out), "--format", fmt]) == 0
        assert capsys.readouterr().out.strip()
    assert main(["table", str(out), "--reference", "cf_max"]) == 0  # pair against another arm
    text = capsys.readouterr().out
    assert "paired against" in text and "(cf_max)" in text and "(nll)" not in text
    assert main(["table", str(out), "--reference", "nonsense"]) == 2
    assert "known: " in capsys.readouterr().err
    assert main(["plot", str(out)]) == 0
    assert list(out.glob("*.png"))
    assert main(["grid", "--preset", "smoke", "--out", str(out), "eval.episodes=oops"]) == 2
    assert "eval.episodes" in capsys.readouterr().err


def test_third_party_planner_entry_point(tmp_path, install_plugin):
    """A tiny package declares a planner in its own pyproject; `capo eval` finds and runs it."""
    pkg = tmp_path / "capo_brake_plugin"
    (pkg / "capo_brake_plugin").mkdir(parents=True)
    (pkg / "pyproject.toml").write_text(textwrap.dedent("""
        [build-system]
        requires = ["setuptools>=68"]
        build-backend = "setuptools.build_meta"
        [project]
        name = "capo-brake-plugin"
        version = "0.0.1"
        [project.entry-points."capo.planners"]
        gentle_brake = "capo_brake_plugin:GentleBrake"
    """))
    (pkg / "capo_brake_plugin" / "__init__.py").write_text(textwrap.dedent('''
        import torch
        from planners.base import closest_conflict
        class GentleBrake:
            """Cruises, brakes gently for any predicted conflict within 30 m (a plain plugin class)."""
            differentiable = False
            def plan(self, inp):
                near = closest_conflict(inp, lateral_margin=0.3) < 30.0
                return torch.where(near, -3.0, 1.0).to(inp.futures.dtype)
            def plan_many(self, inp):  # optional capability, found by planners.base.as_planner
                return self.plan(inp)
            def spec(self):  # optional capability: how a worker rebuilds it
                return {"name": "gentle_brake", "config": {}}
    '''))
    install_plugin(pkg)  # uninstalled at the end of this module
    res = subprocess.run([sys.executable, "-m", "capo.cli", "eval", "--planner", "gentle_brake", "--predictor",
                          "constant_velocity", "--episodes", "1", "--json"], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    assert json.loads(res.stdout)["speed"] < 20.0
    listed = subprocess.run([sys.executable, "-m", "capo.cli", "planners"], capture_output=True, text=True)
    assert "gentle_brake" in listed.stdout
    grid = subprocess.run([sys.executable, "-m", "capo.cli", "grid", "--preset", "smoke", "--out",
                           str(tmp_path / "grid"), "--workers", "1", "--quiet", 'planners=["gentle_brake"]',
                           "eval.episodes=2", "diagnose.frames=0"], capture_output=True, text=True)
    assert grid.returncode == 0, grid.stdout + grid.stderr
    table = json.loads((tmp_path / "grid" / "table.json").read_text())
    assert set(table["tables"]["gentle_brake"]) == {"nll", "cf_max", "constant_velocity"}


def test_register_planner_in_process():
    from capo.registry import PLANNERS, register_planner
    from planners.stopper import StopperPlanner

    register_planner("stopper_copy", StopperPlanner)
    try:
        assert "stopper_copy" in PLANNERS.names()
        with pytest.raises(ValueError, match="already registered"):
            register_planner("stopper_copy", StopperPlanner)
    finally:
        PLANNERS.unregister("stopper_copy")


def test_diagnose_json_prints_the_named_keys(smoke_store, tmp_path, capsys):
    reuse_caches(smoke_store, tmp_path)  # the smoke preset's expert data, which the CV spread is fitted on
    assert main(["diagnose", "--planner", "idm", "--predictor", "constant_velocity", "--frames", "8",
                 "--batch-episodes", "1", "--preset", "smoke", "--out", str(tmp_path), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    for key in ("nll", "ade", "fde", "min_ade", "phantom_brake_rate", "missed_brake_rate", "weighted_nll",
                "weighted_ade"):
        assert key in out
    assert out["frames"] == 8 and out["nll"] is not None  # the CV Gaussian was fitted, so it has an NLL
    (frames,) = (tmp_path / "diagnose").glob("diagnose-idm-*.json")  # recorded here, one episode at a time
    assert json.loads(frames.read_text())["diagnose"]["batch_episodes"] == 1
    for bad in (["--frames", "0"], ["--batch-episodes", "0"]):
        assert main(["diagnose", "--planner", "idm", "--predictor", "oracle", *bad]) == 2
        assert f"{bad[0]} must be >= 1, got 0" in capsys.readouterr().err


def test_grid_help_lists_every_override_field(capsys):
    import dataclasses

    from capo.grid.config import GridConfig
    from capo.train import TrainConfig

    with pytest.raises(SystemExit) as stop:
        main(["grid", "--help"])
    assert stop.value.code == 0
    text = capsys.readouterr().out
    assert "eval.episodes=50" in text and "capo/presets/<name>.toml" in text  # an example, where fields live
    flat = " ".join(text.split())
    for f in dataclasses.fields(GridConfig):
        assert f.name in flat, f.name
    assert all(f.name in flat for f in dataclasses.fields(TrainConfig)) and "capo.train.TrainConfig" in flat
    assert max(len(line) for line in text.splitlines()) <= 80


@pytest.mark.parametrize("command", [["sweep", "run"], ["sweep", "report"], ["option-effect"], ["compare-stores"],
                                     ["speed-adjusted"], ["frontier-sweep"]])
def test_study_commands_have_help(command, capsys):
    with pytest.raises(SystemExit) as stop:
        main([*command, "--help"])
    assert stop.value.code == 0 and "usage: capo " + " ".join(command) in capsys.readouterr().out
