"""``capo option-effect`` (capo.report.option_effect): arm-by-arm paired differences of two stores that ran one
grid with an option changed."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from capo.cli import main
from capo.report.option_effect import option_effects
from capo.stats import pair_arms, paired_test
from capo.store import ResultStore


def _row(ep: int, **kw: Any) -> dict[str, Any]:
    row = {"episode_seed": ep, "outcome": "success", "steps": 100 + ep, "distance": 200.0, "speed": 10.0,
           "jerk": 8.0, "ade": 1.0, "fde": 3.0, "control_error": 0.5, "planner_fallbacks": 0,
           "prediction_fallbacks": 0, "planner_ms": 1.0}
    return {**row, **kw}


def _store(path: Path, cells: dict[tuple[str, int], list[dict[str, Any]]], option: int) -> str:
    with ResultStore(path) as store:
        for (objective, seed), rows in cells.items():  # the option enters the config: other hashes
            config = {"scenario": "jaywalk", "planner": "idm", "objective": objective, "seed": seed,
                      "train": {"weight_refresh": option}}
            store.finish(config, rows)
    return str(path)


def test_an_option_that_keeps_the_driving_shows_only_its_own_column(tmp_path: Path) -> None:
    old = {("nll", s): [_row(e) for e in range(20)] for s in (0, 1)}
    new = {("nll", s): [_row(e, control_error=0.7) for e in range(20)] for s in (0, 1)}
    (r,) = option_effects(_store(tmp_path / "a.sqlite", old, 1), _store(tmp_path / "b.sqlite", new, 0))
    assert r.arm == "idm/nll" and (r.same, r.total) == (40, 40)
    tests = r.comparison.tests
    assert tests["collision"].diff == 0.0 and tests["speed"].diff == 0.0
    assert tests["control_error"].diff == pytest.approx(0.2) and tests["control_error"].episodes == 20
    assert tests["control_error"].seeds == 2  # paired per (training seed, test episode)


def test_changed_outcomes_are_counted_and_paired_by_episode(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    old = {("cf_max", 0): [_row(e) for e in range(10)], ("nll", 0): [_row(e) for e in range(10)]}
    new = {("cf_max", 0): [_row(e, outcome="collision" if e < 4 else "success") for e in range(10)]}
    a, b = _store(tmp_path / "a.sqlite", old, 1), _store(tmp_path / "b.sqlite", new, 0)
    assert main(["option-effect", a, b, "--markdown"]) == 0
    out = capsys.readouterr().out
    assert "| idm/cf_max | 6 / 10 | +40.00 [" in out and "idm/nll" not in out  # only arms in both stores
    (r,) = option_effects(a, b)
    assert r.comparison.tests["success"].diff == pytest.approx(-0.4) and r.comparison.tests["collision"].b == 4
    # The same test as capo.stats computes on the rows directly: new - old on the paired episodes.
    collided = {(0, e): float(e < 4) for e in range(10)}
    pairing = pair_arms(collided, {(0, e): 0.0 for e in range(10)})
    direct = paired_test("collision", pairing.x, pairing.y, binary=True)
    assert r.comparison.tests["collision"].p_value == pytest.approx(direct.p_value)
    assert (r.comparison.tests["collision"].ci_low, r.comparison.tests["collision"].ci_high) == \
        pytest.approx((direct.ci_low, direct.ci_high))
    assert main(["option-effect", a, _store(tmp_path / "c.sqlite", {("grad_true", 0): [_row(0)]}, 0)]) == 2
