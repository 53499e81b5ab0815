"""Paired statistics (capo.stats) on cases with known answers."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.stats import binomtest

from capo.stats import mcnemar_exact, paired_bootstrap_ci, paired_test


@pytest.mark.parametrize("b, c", [(5, 15), (20, 5), (0, 7), (3, 3), (1, 0)])
def test_mcnemar_exact_is_the_binomial_test_of_the_discordant_pairs(b: int, c: int) -> None:
    assert mcnemar_exact(b, c) == pytest.approx(binomtest(b, b + c, 0.5, alternative="two-sided").pvalue, rel=1e-12)
    assert mcnemar_exact(b, c) == mcnemar_exact(c, b)  # two-sided: symmetric


def test_mcnemar_known_values() -> None:
    assert mcnemar_exact(0, 0) == 1.0  # no discordant pair: no evidence
    assert mcnemar_exact(0, 5) == pytest.approx(2 * 0.5 ** 5)  # all discordant pairs one way
    assert mcnemar_exact(0, 10) == pytest.approx(2 / 1024)
    assert mcnemar_exact(5, 5) == pytest.approx(1.0)


def _reference_ci(d: np.ndarray, resamples: int, level: float, seed: int) -> tuple[float, float]:
    """The percentile bootstrap written out: one index draw of shape [resamples, n], quantiles of the means."""
    rng = np.random.default_rng(seed)
    means = d[rng.integers(0, d.size, size=(resamples, d.size))].mean(axis=1)
    alpha = (1 - level) / 2
    lo, hi = np.quantile(means, [alpha, 1 - alpha])
    return float(lo), float(hi)


def test_bootstrap_covers_the_known_difference_and_matches_the_written_out_algorithm() -> None:
    x = np.r_[np.ones(30), np.zeros(70)]  # 30% vs 20%: a known difference of 0.10
    y = np.r_[np.ones(20), np.zeros(80)]
    lo, hi = paired_bootstrap_ci(x, y, 2000, 0.95, seed=7)
    assert lo < 0.10 < hi and -1 <= lo and hi <= 1
    assert (lo, hi) == paired_bootstrap_ci(x, y, 2000, 0.95, seed=7)  # a fixed seed reproduces it
    assert (lo, hi) == pytest.approx(_reference_ci(x - y, 2000, 0.95, 7), abs=1e-12)
    narrow = paired_bootstrap_ci(x, y, 2000, 0.5, seed=7)
    assert lo <= narrow[0] <= narrow[1] <= hi


def test_bootstrap_of_a_constant_difference_is_that_difference() -> None:
    x, y = np.full(40, 3.0), np.full(40, 1.0)
    assert paired_bootstrap_ci(x, y) == pytest.approx((2.0, 2.0))
    assert paired_bootstrap_ci(np.array([1.0]), np.array([0.0])) == (1.0, 1.0)  # one pair
    assert all(math.isnan(v) for v in paired_bootstrap_ci(np.array([]), np.array([])))
    with pytest.raises(ValueError):
        paired_bootstrap_ci(np.zeros(3), np.zeros(4))


def test_bootstrap_in_batches_matches_one_batch(monkeypatch: pytest.MonkeyPatch) -> None:
    import capo.stats

    rng = np.random.default_rng(1)
    x, y = rng.random(50) < 0.3, rng.random(50) < 0.5
    whole = paired_bootstrap_ci(x, y, 500, 0.9, seed=3)
    monkeypatch.setattr(capo.stats, "_BATCH_ELEMENTS", 50 * 7)  # 7 resamples per batch
    assert paired_bootstrap_ci(x, y, 500, 0.9, seed=3) == pytest.approx(whole, abs=1e-12)


def test_paired_test_counts_and_rates() -> None:
    # objective collides on 0-9, reference on 5-24, out of 100 pairs: b = 5, c = 15.
    x = np.arange(100) < 10
    y = (np.arange(100) >= 5) & (np.arange(100) < 25)
    t = paired_test("collision", x, y, resamples=1000, seed=0)
    assert (t.outcome, t.b, t.c) == ("collision", 5, 15)
    assert (t.rate, t.reference_rate) == pytest.approx((0.10, 0.20)) and t.diff == pytest.approx(-0.10)
    assert t.ci_low < -0.10 < t.ci_high
    assert t.p_value == pytest.approx(binomtest(5, 20, 0.5).pvalue)
