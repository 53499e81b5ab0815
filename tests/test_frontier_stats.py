"""Statistics of safety-speed curves (capo.frontier_stats) on hand-built frontiers with known answers.

The scene: every episode of a point drives exactly the point's mean speed, and the first n
episodes collide (the same episodes in every arm: common random numbers), so each curve is
known exactly. nll collides in 1 % per m/s above 8 m/s (speeds 10 / 12 / 14 m/s), cf_max in
0.5 % per m/s above 7 m/s (9 / 12 / 15 m/s), linear in speed, so linear interpolation is exact.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import pytest

from capo.frontier_stats import (
    ArmKey,
    analyse_frontier,
    arm_curves,
    bootstrap_frontier,
    comparison_targets,
    default_targets,
    fastest_crossing,
    first_crossing,
    format_analysis,
    frontier_data,
    matched_at_rate,
    matched_at_speed,
    matched_text,
)

E = 200  # test episodes per point: every rate below is a whole number of them
CRUISE = (12.0, 16.0, 20.0)  # [m/s]


def arm_rows(objective: str, speeds: Sequence[float], rate: Callable[[float], float], *, seeds: Sequence[int] = (0,),
             offsets: Sequence[float] | None = None, kind: str = "trained", k: int = 1, planner: str = "idm",
             episodes: int = E, speed_noise: float = 0.0, rng: np.random.Generator | None = None,
             cruise: Sequence[float] = CRUISE) -> list[dict[str, Any]]:
    """One arm's rows: per seed and cruise speed, every episode at ``speed`` (plus noise), the first
    ``(rate(speed) + offset) * episodes`` of them collisions, every tenth of the others a timeout."""
    offsets = offsets or [0.0] * len(seeds)
    rows = []
    for seed, off in zip(seeds, offsets):
        for c, v in zip(cruise, speeds):
            hits = round((rate(v) + off) * episodes)
            for e in range(episodes):
                outcome = "collision" if e < hits else ("timeout" if e % 10 == 9 else "success")
                speed = v + (rng.normal(0.0, speed_noise) if rng is not None else 0.0)
                rows.append({"scenario": "jaywalk", "planner": planner, "objective": objective, "kind": kind,
                             "seed": seed, "cell_hash": f"{planner}-{objective}-{seed}", "cruise_speed": c, "k": k,
                             "episode_seed": 1000 + e, "outcome": outcome, "speed": speed})
    return rows


def nll_rate(v: float) -> float:
    return 0.01 * (v - 8.0)


def cf_rate(v: float) -> float:
    return 0.005 * (v - 7.0)


def scene(seeds: Sequence[int] = (0, 1, 2)) -> list[dict[str, Any]]:
    """nll and cf_max (three seeds; nll's offset by 0 / +1 / -1 pp), the oracle at K = 1 and 5, constant velocity."""
    return (arm_rows("nll", (10.0, 12.0, 14.0), nll_rate, seeds=seeds, offsets=[0.0, 0.01, -0.01][:len(seeds)])
            + arm_rows("cf_max", (9.0, 12.0, 15.0), cf_rate, seeds=seeds)
            + arm_rows("oracle", (8.0, 10.0, 12.0), lambda v: 0.01, kind="baseline", k=1)
            + arm_rows("oracle", (7.0, 9.0, 11.0), lambda v: 0.0, kind="baseline", k=5)
            + arm_rows("constant_velocity", (9.0, 11.0, 13.0), lambda v: 0.01 * (v - 7.0), kind="baseline", k=1))


NLL, CF = ArmKey("jaywalk", "idm", "nll", 1), ArmKey("jaywalk", "idm", "cf_max", 1)


# -- interpolation ---------------------------------------------------------------------------


def test_first_crossing_interpolates_linearly_in_either_direction() -> None:
    x, y = np.array([10.0, 12.0, 14.0]), np.array([0.02, 0.04, 0.06])
    assert first_crossing(x, y, 11.0)[0] == pytest.approx(0.03)
    assert first_crossing(x, y, 12.0)[0] == pytest.approx(0.04)  # at a vertex
    assert first_crossing(x, y, 14.0)[0] == pytest.approx(0.06)  # at the end: inside, both ends included
    assert first_crossing(x[::-1], y[::-1], 13.0)[0] == pytest.approx(0.05)  # a decreasing curve


def test_first_crossing_never_extrapolates() -> None:
    x, y = np.array([10.0, 12.0, 14.0]), np.array([0.02, 0.04, 0.06])
    for target in (9.99, 14.01):
        value, ambiguous = first_crossing(x, y, target)
        assert math.isnan(value) and not ambiguous
    assert math.isnan(first_crossing(np.array([10.0]), np.array([0.02]), 10.0)[0])  # one point: no curve


def test_first_crossing_of_a_non_monotone_curve_takes_the_lowest_cruise_speed_and_flags_it() -> None:
    # Mean speed 10 -> 14 -> 12 over the cruise speeds: 13 m/s is reached first on the first segment.
    value, ambiguous = first_crossing(np.array([10.0, 14.0, 12.0]), np.array([0.0, 0.04, 0.10]), 13.0)
    assert value == pytest.approx(0.03) and ambiguous
    # Crossed twice with the same value: not ambiguous.
    value, ambiguous = first_crossing(np.array([10.0, 14.0, 12.0]), np.array([0.0, 0.04, 0.02]), 13.0)
    assert value == pytest.approx(0.03) and not ambiguous


def test_first_crossing_flat_segment_and_missing_point() -> None:
    assert first_crossing(np.array([10.0, 12.0, 12.0]), np.array([0.0, 0.02, 0.04]), 12.0)[0] == pytest.approx(0.02)
    # A flat segment at the target alone gives the mean of its ends.
    assert first_crossing(np.array([12.0, 12.0]), np.array([0.02, 0.04]), 12.0)[0] == pytest.approx(0.03)
    # A missing middle point breaks the curve: nothing between its neighbours.
    x = np.array([10.0, np.nan, 14.0])
    assert math.isnan(first_crossing(x, np.array([0.02, 0.04, 0.06]), 12.0)[0])


def test_fastest_crossing_reads_the_frontier_of_a_noisy_rate_curve() -> None:
    # Collision rate 2 -> 4 -> 3 -> 5 % at 10 / 12 / 14 / 16 m/s: 3.5 % is crossed three times; the fastest the
    # arm drives at 3.5 % or less is 14.5 m/s (between its 3 % and 5 % points).
    speed, rate = np.array([10.0, 12.0, 14.0, 16.0]), np.array([0.02, 0.04, 0.03, 0.05])
    value, ambiguous = fastest_crossing(rate, speed, 0.035)
    assert value == pytest.approx(14.5) and ambiguous
    value, ambiguous = fastest_crossing(rate, speed, 0.045)  # crossed once
    assert value == pytest.approx(15.5) and not ambiguous
    # Below the target at its fastest point: only a lower bound, so undefined; never at the target: undefined.
    assert math.isnan(fastest_crossing(np.array([0.02, 0.04, 0.03]), speed[:3], 0.035)[0])
    assert math.isnan(fastest_crossing(rate, speed, 0.06)[0]) and math.isnan(fastest_crossing(rate, speed, 0.01)[0])


def test_first_crossing_is_vectorised_over_leading_axes() -> None:
    x = np.array([[10.0, 12.0, 14.0], [9.0, 12.0, 15.0]])
    y = np.array([[0.02, 0.04, 0.06], [0.01, 0.025, 0.04]])
    np.testing.assert_allclose(first_crossing(x, y, 13.5)[0], [0.055, 0.0325])


# -- the curves and the data ----------------------------------------------------------------------


def test_curves_are_the_known_seed_means() -> None:
    boot = bootstrap_frontier(frontier_data(scene()), resamples=200)
    curves = {c.arm: c for c in arm_curves(boot)}
    nll = curves[NLL]
    assert nll.seeds == (0, 1, 2) and [p.cruise_speed for p in nll.points] == list(CRUISE)
    assert [p.speed.value for p in nll.points] == pytest.approx([10.0, 12.0, 14.0])
    assert [p.collision.value for p in nll.points] == pytest.approx([0.02, 0.04, 0.06])  # offsets average out
    assert [s.collision for s in nll.per_seed] == [pytest.approx((0.02, 0.04, 0.06)), pytest.approx((0.03, 0.05, 0.07)),
                                                   pytest.approx((0.01, 0.03, 0.05))]
    p = nll.points[1]
    assert p.seeds == 3 and p.episodes == E
    assert p.collision.value + p.success.value + p.timeout.value == pytest.approx(1.0)
    assert p.collision.ci_low < p.collision.value < p.collision.ci_high  # episodes and seeds resampled
    assert p.speed.ci_low == pytest.approx(12.0) and p.speed.ci_high == pytest.approx(12.0)  # every episode at 12
    assert p.collision.replicates == 200 and p.collision.dropped == 0


def test_two_cells_for_one_arm_and_seed_is_an_error() -> None:
    rows = arm_rows("nll", (10.0, 12.0, 14.0), nll_rate)
    other = [dict(r, cell_hash="another") for r in rows[:3]]
    with pytest.raises(ValueError, match="2 cells"):
        frontier_data(rows + other)


def test_rows_need_a_known_kind_and_outcome() -> None:
    row = arm_rows("nll", (10.0, 12.0, 14.0), nll_rate)[0]
    with pytest.raises(ValueError, match="kind must be"):
        frontier_data([dict(row, kind=None)])  # a baseline taken for a trained arm would follow seed 0's draws
    with pytest.raises(ValueError, match="unknown outcome"):
        frontier_data([dict(row, outcome="crash")])


def test_conflicting_duplicates_are_counted_and_the_first_kept() -> None:
    rows = arm_rows("nll", (10.0, 12.0, 14.0), nll_rate)
    flipped = dict(rows[0], outcome="success")  # rows[0] is a collision
    data = frontier_data([*rows, flipped, rows[1]])
    assert (data.duplicates, data.conflicts, data.rows) == (1, 1, len(rows) + 2)
    assert data.arms[NLL].values[0, 0, 0, 0] == 1.0
    assert any("another outcome" in n for n in data.notes)


# -- the headline: rate at matched speed --------------------------------------------------------


def test_matched_speed_difference_is_exact_on_known_linear_curves() -> None:
    boot = bootstrap_frontier(frontier_data(scene()), resamples=300)
    for target, nll, cf in ((11.0, 0.03, 0.02), (12.0, 0.04, 0.025), (13.6, 0.056, 0.033)):
        m = matched_at_speed(boot, CF, NLL, target)
        assert m.arm_value.value == pytest.approx(cf, abs=1e-12)
        assert m.reference_value.value == pytest.approx(nll, abs=1e-12)
        assert m.diff.value == pytest.approx(cf - nll, abs=1e-12)
        assert m.diff.ci_low <= m.diff.value <= m.diff.ci_high
        assert m.outside == () and m.dropped_arm == m.dropped_reference == 0  # speeds are exact: never outside


def test_identical_arms_differ_by_exactly_zero_in_every_replicate() -> None:
    rows = scene()
    twin = [dict(r, objective="twin", cell_hash=r["cell_hash"] + "-twin") for r in rows if r["objective"] == "nll"]
    boot = bootstrap_frontier(frontier_data(rows + twin), resamples=300)
    m = matched_at_speed(boot, ArmKey("jaywalk", "idm", "twin", 1), NLL, 12.5)
    assert (m.diff.value, m.diff.ci_low, m.diff.ci_high) == (0.0, 0.0, 0.0)
    assert m.reference_value.ci_high > m.reference_value.ci_low  # the arms themselves do vary


def test_speed_at_matched_collision_rate_is_exact() -> None:
    boot = bootstrap_frontier(frontier_data(scene()), resamples=300)
    for rate, nll, cf in ((0.03, 11.0, 13.0), (0.04, 12.0, 15.0)):
        m = matched_at_rate(boot, CF, NLL, rate)
        assert (m.given, m.quantity) == ("collision", "speed")
        assert m.arm_value.value == pytest.approx(cf) and m.reference_value.value == pytest.approx(nll)
        assert m.diff.value == pytest.approx(cf - nll)
    assert "speed at collision 3.00 %: +2.00" in matched_text(matched_at_rate(boot, CF, NLL, 0.03))


def test_a_target_outside_a_curve_is_reported_not_extrapolated() -> None:
    boot = bootstrap_frontier(frontier_data(scene()), resamples=100)
    m = matched_at_speed(boot, CF, NLL, 14.5)  # inside cf_max's 9-15 m/s, past nll's 14 m/s
    assert m.outside == ("nll seed 0", "nll seed 1", "nll seed 2")
    assert math.isnan(m.diff.value) and math.isnan(m.reference_value.value)
    assert m.arm_value.value == pytest.approx(cf_rate(14.5))  # the arm that reaches it still does
    assert m.dropped_reference == 100 and m.diff.replicates == 0 and m.diff.dropped == 100
    assert "outside the curve of nll seed 0, nll seed 1, nll seed 2 (not extrapolated)" in matched_text(m)
    # The inverse too: cf_max never collides in 5 % of episodes.
    assert matched_at_rate(boot, CF, NLL, 0.05).outside == ("cf_max (mean curve: below that rate throughout)",)


def test_replicates_where_the_target_leaves_a_resampled_curve_are_dropped_and_counted() -> None:
    rng = np.random.default_rng(3)
    rows = (arm_rows("nll", (10.0, 12.0, 14.0), nll_rate, seeds=(0, 1, 2), speed_noise=1.0, rng=rng)
            + arm_rows("cf_max", (9.0, 12.0, 15.0), cf_rate, seeds=(0, 1, 2), speed_noise=1.0, rng=rng))
    boot = bootstrap_frontier(frontier_data(rows), resamples=400)
    nll = next(c for c in arm_curves(boot) if c.arm == NLL)
    top = min(s.speed[-1] for s in nll.per_seed)  # the lowest top speed of nll's seeds
    m = matched_at_speed(boot, CF, NLL, top - 0.01)
    assert m.outside == () and math.isfinite(m.diff.value)
    assert 0 < m.dropped_reference < 400 and m.dropped_arm == 0
    assert m.diff.dropped == m.dropped_reference and m.diff.replicates + m.diff.dropped == 400
    assert f"{m.diff.dropped}/400 replicates dropped" in matched_text(m)


def test_duplicate_rows_do_not_change_any_interval() -> None:
    rows = scene()
    once = analyse_frontier(rows, resamples=300, seed=4)
    twice = analyse_frontier(rows + rows[::3] + rows[5:50], resamples=300, seed=4)
    assert twice.duplicates == len(rows[::3]) + 45 and once.duplicates == 0
    assert repr(twice.curves) == repr(once.curves) and repr(twice.headline) == repr(once.headline)
    assert repr(twice.matched_rate) == repr(once.matched_rate) and repr(twice.foresight) == repr(once.foresight)


def test_seeds_that_disagree_widen_the_interval() -> None:
    def width(offsets: Sequence[float]) -> float:
        rows = (arm_rows("nll", (10.0, 12.0, 14.0), nll_rate, seeds=(0, 1, 2), offsets=offsets, episodes=1000)
                + arm_rows("cf_max", (9.0, 12.0, 15.0), cf_rate, seeds=(0, 1, 2), episodes=1000))
        m = matched_at_speed(bootstrap_frontier(frontier_data(rows), resamples=1000, seed=1), CF, NLL, 12.0)
        assert m.diff.value == pytest.approx(-0.015)  # the same mean either way
        return m.diff.ci_high - m.diff.ci_low

    identical, apart = width([0.0, 0.0, 0.0]), width([-0.02, 0.0, 0.02])
    assert apart > 1.5 * identical


def test_pairing_narrows_the_interval_of_positively_correlated_arms() -> None:
    # cf_max collides in nll's episodes minus a few (the same scenes are hard for both).
    rows = (arm_rows("nll", (10.0, 12.0, 14.0), lambda v: 0.05 * (v - 8.0))
            + arm_rows("cf_max", (10.0, 12.0, 14.0), lambda v: 0.05 * (v - 8.0) - 0.01))
    data = frontier_data(rows)
    paired = matched_at_speed(bootstrap_frontier(data, resamples=1000), CF, NLL, 12.0)
    unpaired = matched_at_speed(bootstrap_frontier(data, resamples=1000, paired=False), CF, NLL, 12.0)
    assert paired.diff.value == unpaired.diff.value == pytest.approx(-0.01)
    assert 3 * (paired.diff.ci_high - paired.diff.ci_low) < unpaired.diff.ci_high - unpaired.diff.ci_low


def test_deterministic_given_a_seed_and_independent_of_other_planners() -> None:
    rows = scene()
    a, b = analyse_frontier(rows, resamples=200, seed=7), analyse_frontier(rows, resamples=200, seed=7)
    assert repr(a) == repr(b)  # NaN (a target past a curve) compares unequal to itself; its repr does not
    c = analyse_frontier(rows, resamples=200, seed=8)
    assert [m.diff.value for m in c.headline] == [m.diff.value for m in a.headline]
    assert [m.diff.ci_low for m in c.headline] != [m.diff.ci_low for m in a.headline]
    # Another planner's rows do not move idm's draws.
    other = [dict(r, planner="mpc", cell_hash="mpc-" + r["cell_hash"]) for r in rows]
    d = analyse_frontier(rows + other, resamples=200, seed=7)
    assert repr([m for m in d.headline if m.planner == "idm"]) == repr(list(a.headline))


# -- targets and the analysis ------------------------------------------------------------------


def test_default_targets_clip_the_anchors_default_speeds_into_the_inner_common_range() -> None:
    boot = bootstrap_frontier(frontier_data(scene()), resamples=50)
    oracle = ArmKey("jaywalk", "idm", "oracle", 1)
    t = default_targets(boot, [NLL, CF], [NLL, oracle], margin=0.1)
    # Common range 10-14 m/s (nll's seeds bound it), inner 10.4-13.6; nll's default 14 -> 13.6, oracle's 12.
    assert (t.low, t.high) == (pytest.approx(10.0), pytest.approx(14.0))
    assert t.speeds == (pytest.approx(12.0), pytest.approx(13.6))
    # One anchor: filled with the inner range's end farthest from it.
    assert default_targets(boot, [NLL, CF], [NLL]).speeds == (pytest.approx(10.4), pytest.approx(13.6))
    assert default_targets(boot, [NLL, CF], []).speeds == (pytest.approx(10.4), pytest.approx(13.6))
    # Curves that share no speed: no target, and the rule says why.
    slow = bootstrap_frontier(frontier_data(scene() + arm_rows("slow", (5.0, 6.0, 7.0), cf_rate)), resamples=50)
    far = default_targets(slow, [NLL, ArmKey("jaywalk", "idm", "slow", 1)], [NLL])
    assert far.speeds == () and (far.low, far.high) == (10.0, 7.0) and "share no mean speed" in far.rule


def test_analysis_headline_matched_rate_and_foresight() -> None:
    a = analyse_frontier(scene(), resamples=300)
    (t,) = a.targets
    assert t.speeds == (pytest.approx(12.0), pytest.approx(13.6)) and set(t.arms) == {NLL, CF}
    assert [(m.arm.objective, m.target) for m in a.headline] == [("cf_max", pytest.approx(12.0)),
                                                                 ("cf_max", pytest.approx(13.6))]
    assert [m.diff.value for m in a.headline] == [pytest.approx(-0.015), pytest.approx(-0.023)]
    # Speed at nll's matched-speed collision rates (4 % and 5.6 %): cf_max reaches them at 15 and 18.2 m/s; the
    # second is past its curve and reported.
    assert [m.target for m in a.matched_rate] == [pytest.approx(0.04), pytest.approx(0.056)]
    assert a.matched_rate[0].diff.value == pytest.approx(3.0)
    assert a.matched_rate[1].outside == ("cf_max (mean curve: below that rate throughout)",)
    # Foresight: constant velocity (K = 1, the only K it has) against the oracle at K = 1 and at K = 5.
    by_k = {m.reference.k: [] for m in a.foresight}
    for m in a.foresight:
        by_k[m.reference.k].append(m)
        assert m.arm.objective == "constant_velocity" and m.arm.k == 1
    # K = 1: both curves span 9-12 m/s (inner 9.3-11.7); oracle default 12 -> 11.7, cv default 13 -> 11.7: filled.
    assert [m.target for m in by_k[1]] == [pytest.approx(9.3), pytest.approx(11.7)]
    assert [m.diff.value for m in by_k[1]] == [pytest.approx(0.023 - 0.01), pytest.approx(0.047 - 0.01)]
    assert [m.diff.value for m in by_k[5]] == [pytest.approx(0.01 * (t - 7.0)) for t in (m.target for m in by_k[5])]
    text = format_analysis(a)
    assert "idm cf_max (K = 1) − nll (K = 1), collision at 12.00 m/s: -1.50 [" in text
    assert "value of foresight: constant_velocity − oracle" in text


def test_a_flat_reference_gives_one_matched_rate_row_per_rate() -> None:
    # nll on a floor (2 % at every speed): both target speeds give the same rate, so one speed-at-matched-rate
    # row per arm, not two identical ones; the matched-speed rows stay one per target speed.
    rows = (arm_rows("nll", (10.0, 12.0, 14.0), lambda v: 0.02, seeds=(0, 1))
            + arm_rows("cf_max", (9.0, 12.0, 15.0), cf_rate, seeds=(0, 1)))
    a = analyse_frontier(rows, targets={"idm": [11.0, 13.0]}, resamples=50)
    assert [m.target for m in a.headline] == [11.0, 13.0]
    assert [m.target for m in a.matched_rate] == [pytest.approx(0.02)]
    assert a.matched_rate[0].arm_value.value == pytest.approx(11.0)  # cf_max's curve reaches 2 % at 11 m/s


def test_given_targets_are_used_as_given() -> None:
    a = analyse_frontier(scene(), targets={"idm": [11.0, 20.0]}, resamples=50)
    assert [m.target for m in a.headline] == [11.0, 20.0]
    assert a.headline[0].diff.value == pytest.approx(-0.01)
    assert a.headline[1].outside and a.targets[0].rule.startswith("given")
    # 20 m/s is past nll's curve, so there is no rate to match the speeds at: said, not left out silently.
    assert [m.target for m in a.matched_rate] == [pytest.approx(0.03)]
    assert "idm K = 1: nll's mean curve has no collision rate at 20.00 m/s; no speed at matched collision rate " \
           "there." in a.notes


def test_rows_without_a_frontier_still_report() -> None:
    # One cruise speed per arm (the cells' own rows at the road's limit): curves of one point, no comparison.
    rows = [r for r in scene() if r["cruise_speed"] == CRUISE[-1]]
    a = analyse_frontier(rows, resamples=50)
    assert len(a.curves) == 5 and all(len(c.points) == 1 for c in a.curves)
    assert a.headline == () and a.foresight == ()
    assert any("fewer than two cruise speeds" in n for n in a.notes)
    assert "none" in format_analysis(a)


# -- joint targets, else pairwise ----------------------------------------------------------------

# grad_pred: 1 % collisions at 11 m/s, +2 pp per m/s (11 / 13 / 15 m/s); slow: 5-7 m/s, below every nll seed's curve.
SLOW, GRAD = ArmKey("jaywalk", "idm", "slow", 1), ArmKey("jaywalk", "idm", "grad_pred", 1)


def grad_rate(v: float) -> float:
    return 0.02 * (v - 10.5)


def apart() -> list[dict[str, Any]]:
    """The scene with two more trained arms: grad_pred (overlaps nll's 10-14 m/s on 11-14) and slow (does not)."""
    return (scene() + arm_rows("grad_pred", (11.0, 13.0, 15.0), grad_rate, seeds=(0, 1, 2))
            + arm_rows("slow", (5.0, 6.0, 7.0), cf_rate, seeds=(0, 1, 2)))


def test_an_arm_outside_the_reference_s_range_gives_pairwise_targets_for_the_others() -> None:
    a = analyse_frontier(apart(), resamples=300)
    joint, *pairs = a.targets
    assert joint.scope == "joint" and joint.speeds == () and set(joint.arms) == {NLL, CF, GRAD, SLOW}
    assert [(t.scope, t.arms) for t in pairs] == [("pairwise", (NLL, CF)), ("pairwise", (NLL, GRAD)),
                                                  ("pairwise", (NLL, SLOW))]
    by_arm = {t.arms[1]: t for t in pairs}
    # nll and cf_max: common 10-14 m/s, inner 10.4-13.6: the oracle's 12 and nll's 14 -> 13.6 (the joint scene's).
    assert by_arm[CF].speeds == (pytest.approx(12.0), pytest.approx(13.6))
    # nll and grad_pred: common 11-14 m/s, inner 11.3-13.7: the oracle's 12 and nll's 14 -> 13.7.
    assert (by_arm[GRAD].low, by_arm[GRAD].high) == (pytest.approx(11.0), pytest.approx(14.0))
    assert by_arm[GRAD].speeds == (pytest.approx(12.0), pytest.approx(13.7))
    assert by_arm[SLOW].speeds == () and (by_arm[SLOW].low, by_arm[SLOW].high) == (10.0, 7.0)
    got = [(m.arm.objective, m.target, m.diff.value) for m in a.headline]
    assert got == [("cf_max", pytest.approx(12.0), pytest.approx(cf_rate(12.0) - nll_rate(12.0))),
                   ("cf_max", pytest.approx(13.6), pytest.approx(cf_rate(13.6) - nll_rate(13.6))),
                   ("grad_pred", pytest.approx(12.0), pytest.approx(grad_rate(12.0) - nll_rate(12.0))),
                   ("grad_pred", pytest.approx(13.7), pytest.approx(grad_rate(13.7) - nll_rate(13.7)))]
    assert all(comparison_targets(a.targets, m) is by_arm[m.arm] for m in (*a.headline, *a.matched_rate))
    assert {m.arm.objective for m in a.matched_rate} == {"cf_max", "grad_pred"}
    # The arm left out is said, with both measured ranges; so is the fallback.
    assert ("idm K = 1: slow (K = 1) not compared at matched speed, no pairwise target either; measured: nll (K = 1) "
            "10.00-14.00 m/s, slow (K = 1) 5.00-7.00 m/s (no common speed).") in a.notes
    assert any(n.startswith("idm K = 1: no joint target (the seed curves share no mean speed") for n in a.notes)
    text = format_analysis(a)
    assert "targets idm (pairwise: grad_pred (K = 1)): 12.00, 13.70 m/s" in text
    assert "idm grad_pred (K = 1) − nll (K = 1), collision at 13.70 m/s: +0.70 [" in text
    assert text.count("[pairwise targets]") == len(a.headline) + len(a.matched_rate)


def test_a_pairwise_comparison_is_the_comparison_of_that_pair_alone() -> None:
    # Same rows, same bootstrap draws: the pair's targets and intervals are those of the analysis of the pair.
    a = analyse_frontier(apart(), resamples=300, seed=2)
    alone = analyse_frontier(apart(), objectives=["grad_pred"], resamples=300, seed=2)
    (t,) = alone.targets
    assert t.scope == "joint" and t.arms == (NLL, GRAD)
    assert repr(alone.headline) == repr(tuple(m for m in a.headline if m.arm == GRAD))
    assert repr(alone.matched_rate) == repr(tuple(m for m in a.matched_rate if m.arm == GRAD))


def test_an_arm_at_one_cruise_speed_no_longer_blocks_the_others() -> None:
    one = [r for r in arm_rows("grad_pred", (11.0, 13.0, 15.0), grad_rate, seeds=(0, 1, 2))
           if r["cruise_speed"] == CRUISE[-1]]
    a = analyse_frontier(scene() + one, resamples=100)
    assert [(t.scope, t.speeds) for t in a.targets] == [
        ("joint", ()), ("pairwise", (pytest.approx(12.0), pytest.approx(13.6))), ("pairwise", ())]
    assert [(m.arm, m.target) for m in a.headline] == [(CF, pytest.approx(12.0)), (CF, pytest.approx(13.6))]
    assert ("idm K = 1: grad_pred (K = 1) not compared at matched speed, no pairwise target either; measured: nll "
            "(K = 1) 10.00-14.00 m/s, grad_pred (K = 1) one cruise speed (20.00 m/s: mean speed 15.00 m/s).") in a.notes


def test_joint_targets_stay_first_where_they_exist() -> None:
    a = analyse_frontier(scene(), resamples=100)
    (t,) = a.targets
    assert t.scope == "joint" and all(comparison_targets(a.targets, m) is t for m in a.headline)
    assert not any("pairwise" in n or "joint" in n for n in a.notes)
    assert "targets idm (joint): 12.00, 13.60 m/s" in format_analysis(a)
    # The arm that would empty the joint range, left out by the caller: joint again, the scene's numbers.
    restricted = analyse_frontier(apart(), objectives=["cf_max", "grad_pred"], resamples=100)
    (t,) = restricted.targets
    assert t.scope == "joint" and t.arms == (NLL, CF, GRAD)
    assert t.speeds == (pytest.approx(12.0), pytest.approx(13.7))  # all three share 11-14 m/s: the pair's range
    # Given speeds stay given, even where no joint range exists.
    given = analyse_frontier(apart(), targets=[12.0], resamples=50)
    assert [(t.scope, t.speeds) for t in given.targets] == [("given", (12.0,))]
    assert {m.arm.objective for m in given.headline} == {"cf_max", "grad_pred", "slow"}


def test_asked_for_objectives_without_rows_are_said() -> None:
    a = analyse_frontier(scene(), objectives=["cf_max", "cf_mean"], resamples=50)
    assert "idm K = 1: no frontier rows of cf_mean; not compared." in a.notes
    assert {m.arm.objective for m in a.headline} == {"cf_max"}
