"""capo frontier: the default point is capo eval's, a lower cruise speed drives slower, bad input is a clear error."""

from __future__ import annotations

import json

import pytest

import capo.frontier as measure_frontier_module
from capo.cli import main
from capo.frontier import FrontierPoint, measure_frontier, parse_cruise_speeds
from capo.predictors.build import build_predictor
from capo.scenarios import scenario_config

CFG = scenario_config("jaywalk", "test")
LIMIT = CFG.road()["speed_limit"]
KEYS = ("cruise_speed", "speed", "success_rate", "collisions", "timeouts", "episodes")


def test_the_default_point_is_capo_eval(capsys):
    args = ["--planner", "stopper", "--predictor", "constant_velocity", "--episodes", "3", "--seed", "4", "--json"]
    assert main(["eval", *args]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert main(["frontier", *args]) == 0
    (point,) = json.loads(capsys.readouterr().out)
    assert point["cruise_speed"] == LIMIT
    assert {k: point[k] for k in KEYS[1:]} == {k: summary[k] for k in KEYS[1:]}
    # the limit given explicitly is the same point
    assert main(["frontier", *args, "--cruise", str(LIMIT)]) == 0
    assert json.loads(capsys.readouterr().out) == [point]


def test_a_lower_cruise_speed_drives_slower_on_the_same_episodes():
    predictor = build_predictor("constant_velocity", CFG, seed=1)
    slow, default = measure_frontier(CFG, {"name": "idm", "config": {}}, predictor, 1, [9.0, None], episodes=3,
                                     seed=1)
    assert isinstance(slow, FrontierPoint) and (slow.cruise_speed, default.cruise_speed) == (9.0, LIMIT)
    assert slow.speed < 9.0 < default.speed
    assert slow.episodes == default.episodes == 3
    assert slow.collisions + slow.timeouts <= 3 and 0.0 <= slow.collision_rate <= 1.0


def test_cli_prints_one_line_per_cruise_speed(capsys):
    assert main(["frontier", "--planner", "stopper", "--predictor", "oracle", "--k", "1", "--cruise", "10,15",
                 "--episodes", "2", "--seed", "3"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert lines[0].startswith("planner=stopper predictor=oracle k=1 episodes=2")
    assert lines[1].split() == list(KEYS)
    assert [float(line.split()[0]) for line in lines[2:]] == [10.0, 15.0]
    assert all(int(line.split()[-1]) == 2 for line in lines[2:])


def test_parse_cruise_speeds():
    assert parse_cruise_speeds("10, 13,16.5") == [10.0, 13.0, 16.5]
    for bad, message in (("abc", "comma-separated"), ("10,,12", "comma-separated"), ("-3", "positive"),
                         ("0", "positive"), ("inf", "finite")):
        with pytest.raises(ValueError, match=message):
            parse_cruise_speeds(bad)


@pytest.mark.parametrize("cruise, message", [("abc", "--cruise must be comma-separated speeds"),
                                             ("10,-3", "must be positive"),
                                             ("25", "outside (0, 20.1168] m/s, the road's speed limit")])
def test_cli_bad_cruise_is_a_clear_error(capsys, cruise, message):
    assert main(["frontier", "--planner", "idm", "--predictor", "oracle", "--cruise", cruise, "--episodes", "1"]) == 2
    assert message in capsys.readouterr().err


def test_measure_frontier_refuses_bad_arguments():
    predictor = build_predictor("constant_velocity", CFG)
    with pytest.raises(ValueError, match="at least one cruise speed"):
        measure_frontier(CFG, "idm", predictor, 1, [], episodes=1, seed=0)
    with pytest.raises(ValueError, match="episodes must be >= 1"):
        measure_frontier(CFG, "idm", predictor, 1, [10.0], episodes=0, seed=0)


def test_cli_runs_on_the_threads_asked_for_and_leaves_torch_as_it_was(monkeypatch):
    import torch

    seen = []
    real = measure_frontier_module.measure_frontier

    def spy(*args, **kwargs):
        seen.append(torch.get_num_threads())
        return real(*args, **kwargs)

    monkeypatch.setattr(measure_frontier_module, "measure_frontier", spy)
    before = torch.get_num_threads()
    args = ["frontier", "--planner", "idm", "--predictor", "constant_velocity", "--episodes", "1"]
    assert main(args) == 0 and main([*args, "--threads", "2"]) == 0
    assert seen == [1, 2] and torch.get_num_threads() == before
    with pytest.raises(SystemExit, match="threads"):
        main([*args, "--threads", "0"])


def test_planner_options_reach_the_planner_and_a_bad_one_is_a_clear_error(monkeypatch, capsys):
    seen = []
    real = measure_frontier_module.measure_frontier

    def spy(cfg, planner, *args, **kwargs):
        seen.append(planner)
        return real(cfg, planner, *args, **kwargs)

    monkeypatch.setattr(measure_frontier_module, "measure_frontier", spy)
    args = ["--planner", "idm", "--predictor", "constant_velocity", "--episodes", "1"]
    assert main(["frontier", *args, "--planner-option", "moving_obstacles=true"]) == 0
    assert seen == [{"name": "idm", "config": {"moving_obstacles": True}}]
    assert capsys.readouterr().out.startswith("planner=idm moving_obstacles=True predictor=constant_velocity")
    for command in ("frontier", "eval"):
        assert main([command, *args, "--planner-option", "bogus=1"]) == 2
        err = capsys.readouterr().err
        assert "--planner-option for 'idm'" in err and "bogus" in err
    assert main(["eval", *args, "--planner-option", "moving_obstacles=true", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["episodes"] == 1
