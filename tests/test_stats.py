"""Paired statistics (capo.stats) on cases with known answers.

The design: an arm is a grid x[seed, episode]; episodes are the independent units.
Known answers: one seed and a binary outcome is exact McNemar; duplicated seeds carry
no new information, so they must not shrink an interval or a p-value; a synthetic
two-level model with a known difference is covered at about the nominal rate.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from scipy.stats import binomtest, ttest_1samp

import capo.stats
from capo.stats import (
    PAIRED_T,
    SIGN_FLIP,
    cluster_bootstrap_ci,
    clustered_se,
    mcnemar_exact,
    pair_arms,
    paired_t_pvalue,
    paired_test,
    sign_flip_exact,
)


@pytest.mark.parametrize("b, c", [(5, 15), (20, 5), (0, 7), (3, 3), (1, 0)])
def test_mcnemar_exact_is_the_binomial_test_of_the_discordant_pairs(b: int, c: int) -> None:
    assert mcnemar_exact(b, c) == pytest.approx(binomtest(b, b + c, 0.5, alternative="two-sided").pvalue, rel=1e-12)
    assert mcnemar_exact(b, c) == mcnemar_exact(c, b)  # two-sided: symmetric


def test_mcnemar_known_values() -> None:
    assert mcnemar_exact(0, 0) == 1.0  # no discordant pair: no evidence
    assert mcnemar_exact(0, 5) == pytest.approx(2 * 0.5 ** 5)  # all discordant pairs one way
    assert mcnemar_exact(0, 10) == pytest.approx(2 / 1024)
    assert mcnemar_exact(5, 5) == pytest.approx(1.0)


def _binary_arms(b: int, c: int, both: int = 4, neither: int = 30) -> tuple[np.ndarray, np.ndarray]:
    """One seed: b episodes only the arm has the outcome, c only the reference, plus concordant ones."""
    x = np.r_[np.ones(b), np.zeros(c), np.ones(both), np.zeros(neither)]
    y = np.r_[np.zeros(b), np.ones(c), np.ones(both), np.zeros(neither)]
    return x, y


# -- (1) one seed, binary: the paired test is exact McNemar -----------------------------------


@pytest.mark.parametrize("b, c", [(5, 15), (20, 5), (0, 7), (3, 3), (1, 0), (0, 0), (37, 61)])
def test_one_seed_binary_test_is_exact_mcnemar(b: int, c: int) -> None:
    x, y = _binary_arms(b, c)
    t = paired_test("collision", x, y, binary=True, resamples=200)
    want = 1.0 if b + c == 0 else binomtest(b, b + c, 0.5, alternative="two-sided").pvalue
    assert t.p_value == pytest.approx(want, rel=1e-9)
    assert (t.b, t.c, t.test, t.episodes, t.seeds) == (b, c, SIGN_FLIP, b + c + 34, 1)
    assert t.diff == pytest.approx((b - c) / (b + c + 34))


def test_sign_flip_matches_brute_force_enumeration() -> None:
    # several magnitudes (as with 3 seeds: S * d_e in -3..3) and zeros
    k = np.array([2, -1, 3, 1, 0, -2, 1, 3, -3, 0, 2])
    a = np.abs(k[k != 0])
    t = abs(k.sum())
    hits = sum(abs(np.dot(signs, a)) >= t for signs in itertools.product((-1, 1), repeat=a.size))
    assert sign_flip_exact(k) == pytest.approx(hits / 2 ** a.size, rel=1e-12)
    assert sign_flip_exact(np.zeros(5)) == 1.0
    with pytest.raises(ValueError):
        sign_flip_exact(np.array([0.5, 1.0]))


def test_sign_flip_fft_path_matches_direct(monkeypatch: pytest.MonkeyPatch) -> None:
    rng = np.random.default_rng(4)
    k = rng.integers(-3, 4, size=300)
    direct = sign_flip_exact(k)
    monkeypatch.setattr(capo.stats, "_DIRECT_CONVOLVE", 0)
    assert sign_flip_exact(k) == pytest.approx(direct, rel=1e-9, abs=1e-15)


# -- (2) duplicated seeds carry no information ------------------------------------------------


def test_duplicated_seeds_do_not_shrink_interval_or_p_value() -> None:
    x, y = _binary_arms(6, 16)
    one = paired_test("collision", x, y, binary=True)
    x3, y3 = np.tile(x, (3, 1)), np.tile(y, (3, 1))  # three identical training seeds
    three = paired_test("collision", x3, y3, binary=True)
    assert three.seeds == 3 and one.seeds == 1
    assert (three.ci_low, three.ci_high) == pytest.approx((one.ci_low, one.ci_high), abs=1e-12)
    assert three.p_value == pytest.approx(one.p_value, rel=1e-12)
    assert three.diff == pytest.approx(one.diff)
    # What treating the (seed, episode) pairs as independent gave: smaller p, narrower interval.
    assert mcnemar_exact(3 * 6, 3 * 16) < one.p_value / 5
    flat = (x3 - y3).ravel()
    rng = np.random.default_rng(0)
    means = flat[rng.integers(0, flat.size, size=(2000, flat.size))].mean(axis=1)
    lo, hi = np.quantile(means, [0.025, 0.975])
    assert hi - lo < 0.7 * (one.ci_high - one.ci_low)


def test_duplicated_seeds_speed_t_test_unchanged() -> None:
    rng = np.random.default_rng(2)
    x, y = rng.normal(10.0, 1.0, 40), rng.normal(9.7, 1.0, 40)
    one = paired_test("speed", x, y, binary=False)
    three = paired_test("speed", np.tile(x, (3, 1)), np.tile(y, (3, 1)), binary=False)
    assert one.test == PAIRED_T and one.p_value == pytest.approx(ttest_1samp(x - y, 0.0).pvalue, rel=1e-12)
    assert three.p_value == pytest.approx(one.p_value, rel=1e-9)
    assert (three.ci_low, three.ci_high) == pytest.approx((one.ci_low, one.ci_high), abs=1e-12)


def test_t_test_is_on_per_episode_means_over_seeds() -> None:
    rng = np.random.default_rng(5)
    x, y = rng.normal(10.0, 1.0, (3, 25)), rng.normal(10.2, 1.0, (3, 25))
    t = paired_test("speed", x, y)
    assert not t.binary  # inferred: not 0/1
    assert t.p_value == pytest.approx(ttest_1samp((x - y).mean(axis=0), 0.0).pvalue, rel=1e-12)
    assert t.episodes == 25 and t.seeds == 3
    assert paired_t_pvalue(np.zeros(4)) == 1.0 and paired_t_pvalue(np.full(4, 0.5)) == 0.0
    assert math.isnan(paired_t_pvalue(np.array([1.0])))


def test_clustered_se_ignores_duplicated_seeds() -> None:
    rng = np.random.default_rng(3)
    v = (rng.random(50) < 0.3).astype(float)
    eps = np.arange(50)
    one = clustered_se(v, eps)
    assert one == pytest.approx(np.std(v, ddof=1) / math.sqrt(50))  # one row per episode: the usual SE
    assert clustered_se(np.tile(v, 3), np.tile(eps, 3)) == pytest.approx(one)
    # balanced seeds x episodes: std of the per-episode means over seeds / sqrt(episodes)
    grid = rng.normal(size=(4, 30))
    want = np.std(grid.mean(axis=0), ddof=1) / math.sqrt(30)
    assert clustered_se(grid.ravel(), np.tile(np.arange(30), 4)) == pytest.approx(want)
    assert math.isnan(clustered_se(np.ones(3), np.zeros(3)))  # one cluster
    assert clustered_se(np.array([1.0, np.nan, 3.0, 5.0]), np.array([0, 1, 1, 2])) == pytest.approx(
        np.std([1.0, 3.0, 5.0], ddof=1) / math.sqrt(3))


# -- (3) a known difference is covered --------------------------------------------------------


def test_known_difference_is_covered_at_about_the_nominal_rate() -> None:
    """Two-level model d[s, e] = delta + a_e + v_s + noise: the clustered interval covers delta ~95%."""
    rng = np.random.default_rng(0)
    delta, reps, covered, naive = 0.3, 120, 0, 0
    for r in range(reps):
        d = (delta + rng.normal(0, 1.0, 40)[None, :] + rng.normal(0, 0.2, 3)[:, None]
             + rng.normal(0, 0.3, (3, 40)))
        lo, hi = cluster_bootstrap_ci(d, 1000, 0.95, seed=r)
        covered += lo < delta < hi
        flat = d.ravel()  # the (seed, episode) pairs as independent units
        m = flat[rng.integers(0, flat.size, size=(1000, flat.size))].mean(axis=1)
        naive += bool(np.quantile(m, 0.025) < delta < np.quantile(m, 0.975))
    assert covered / reps >= 0.88
    assert naive / reps < covered / reps - 0.15


def test_binary_known_difference_is_covered() -> None:
    x = np.r_[np.ones(30), np.zeros(70)]  # 30% vs 20%: a known difference of 0.10
    y = np.r_[np.ones(20), np.zeros(80)]
    t = paired_test("collision", np.tile(x, (2, 1)), np.tile(y, (2, 1)))
    assert t.binary and t.diff == pytest.approx(0.10) and t.ci_low < 0.10 < t.ci_high
    assert -1 <= t.ci_low and t.ci_high <= 1 and (t.mean, t.reference_mean) == pytest.approx((0.3, 0.2))


# -- the bootstrap itself ---------------------------------------------------------------------


def _reference_ci(d: np.ndarray, resamples: int, level: float, seed: int) -> tuple[float, float]:
    """The two-level bootstrap written out with loops: resample episodes, then seeds, average the cross."""
    ep_rng, seed_rng = (np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(2))
    n_seeds, n_eps = d.shape
    means = []
    for _ in range(resamples):
        e = ep_rng.integers(0, n_eps, size=n_eps)
        s = seed_rng.integers(0, n_seeds, size=n_seeds)
        means.append(d[np.ix_(s, e)].mean())
    alpha = (1 - level) / 2
    lo, hi = np.quantile(means, [alpha, 1 - alpha])
    return float(lo), float(hi)


@pytest.mark.parametrize("shape", [(1, 30), (3, 20)])
def test_bootstrap_matches_the_written_out_algorithm(shape: tuple[int, int]) -> None:
    d = np.random.default_rng(1).normal(size=shape)
    got = cluster_bootstrap_ci(d, 300, 0.9, seed=7)
    assert got == pytest.approx(_reference_ci(d, 300, 0.9, 7), abs=1e-12)
    assert got == cluster_bootstrap_ci(d, 300, 0.9, seed=7)  # a fixed seed reproduces it
    narrow = cluster_bootstrap_ci(d, 300, 0.5, seed=7)
    assert got[0] <= narrow[0] <= narrow[1] <= got[1]


def test_one_seed_resamples_episodes_only() -> None:
    d = np.random.default_rng(6).normal(size=25)
    assert cluster_bootstrap_ci(d, 500, seed=2) == cluster_bootstrap_ci(d[None, :], 500, seed=2)


def test_seed_variation_widens_the_interval() -> None:
    rng = np.random.default_rng(8)
    base = rng.normal(0, 0.5, 40)
    same = np.tile(base, (4, 1))
    spread = same + np.array([-1.0, -0.3, 0.4, 0.9])[:, None]  # seeds disagree: more uncertainty
    a, b = cluster_bootstrap_ci(same), cluster_bootstrap_ci(spread)
    assert b[1] - b[0] > 1.5 * (a[1] - a[0])


def test_bootstrap_in_batches_matches_one_batch(monkeypatch: pytest.MonkeyPatch) -> None:
    d = np.random.default_rng(1).normal(size=(2, 50))
    whole = cluster_bootstrap_ci(d, 500, 0.9, seed=3)
    monkeypatch.setattr(capo.stats, "_BATCH_ELEMENTS", 50 * 7)  # 7 resamples per batch
    assert cluster_bootstrap_ci(d, 500, 0.9, seed=3) == pytest.approx(whole, abs=1e-12)


def test_bootstrap_edge_cases() -> None:
    assert cluster_bootstrap_ci(np.full((2, 40), 2.0)) == pytest.approx((2.0, 2.0))
    assert cluster_bootstrap_ci(np.array([1.0])) == (1.0, 1.0)  # one episode
    assert all(math.isnan(v) for v in cluster_bootstrap_ci(np.zeros((1, 0))))
    with pytest.raises(ValueError):
        cluster_bootstrap_ci(np.zeros((2, 2, 2)))
    with pytest.raises(ValueError):
        paired_test("speed", np.array([1.0, np.nan]), np.array([1.0, 2.0]))
    empty = paired_test("collision", np.zeros((1, 0)), np.zeros((1, 0)), binary=True)
    assert empty.episodes == 0 and math.isnan(empty.p_value) and math.isnan(empty.diff)


# -- (4) pairing: common seeds, baselines repeated, missing episodes dropped and counted -------


def _grid(values: np.ndarray, seeds: list[int], episodes: list[int]) -> dict[tuple[int, int], float]:
    return {(s, e): float(values[i, j]) for i, s in enumerate(seeds) for j, e in enumerate(episodes)}


def test_pairing_drops_missing_episodes_and_counts_them() -> None:
    rng = np.random.default_rng(0)
    arm = _grid(rng.random((2, 10)), [0, 1], list(range(10)))
    ref = _grid(rng.random((2, 10)), [0, 1], list(range(2, 12)))  # episodes 0, 1 and 10, 11 unmatched
    del ref[(1, 5)]  # episode 5 missing for seed 1 only
    arm[(0, 7)] = float("nan")  # a NaN value: episode 7 dropped too
    p = pair_arms(arm, ref)
    assert p.episodes == (2, 3, 4, 6, 8, 9) and p.dropped == 6 and p.seeds == (0, 1)
    assert p.x.shape == p.y.shape == (2, 6)
    assert p.x[1, 0] == arm[(1, 2)] and p.y[0, 5] == ref[(0, 9)]
    t = paired_test("speed", p.x, p.y, dropped=p.dropped)
    assert (t.episodes, t.dropped) == (6, 6)


def test_pairing_keeps_common_seeds() -> None:
    arm = _grid(np.ones((3, 4)), [0, 1, 2], list(range(4)))
    ref = _grid(np.zeros((2, 4)), [1, 2], list(range(4)))
    p = pair_arms(arm, ref)
    assert p.seeds == (1, 2) and p.dropped_seeds == (0,) and p.dropped == 0
    none = pair_arms(_grid(np.ones((1, 4)), [0], list(range(4))), ref)
    assert none.episodes == () and none.dropped == 4


def test_baseline_pairs_with_every_seed() -> None:
    base = _grid(np.array([[1.0, 0.0, 1.0, 0.0]]), [0], list(range(4)))  # one evaluation, seed 0
    ref = _grid(np.array([[0.0, 0.0, 1.0, 1.0], [1.0, 0.0, 0.0, 1.0], [0.0, 0.0, 0.0, 1.0]]), [0, 1, 2],
                list(range(4)))
    p = pair_arms(base, ref, arm_per_seed=False)
    assert p.seeds == (0, 1, 2) and p.episodes == (0, 1, 2, 3)
    assert (p.x == np.array([1.0, 0.0, 1.0, 0.0])).all()  # repeated over the seeds
    t = paired_test("collision", p.x, p.y, binary=True)
    d = np.array([1.0, 0.0, 1.0, 0.0]) - p.y.mean(axis=0)  # x_e minus the reference's mean over seeds
    assert t.diff == pytest.approx(d.mean()) and t.seeds == 3
    assert t.p_value == pytest.approx(sign_flip_exact(np.rint(3 * d)))
    both = pair_arms(base, base, arm_per_seed=False, ref_per_seed=False)
    assert both.seeds == () and both.x.shape == (1, 4)
