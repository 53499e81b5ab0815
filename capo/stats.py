"""Paired statistics of two predictors on the same episodes: exact McNemar, paired bootstrap.

The grid's common random numbers make an objective's test episodes the same scenes as
the reference objective's, so outcomes pair up by (training seed, episode seed).
:func:`paired_test` compares one binary outcome (e.g. collision) over such pairs: the
difference in rate with a paired bootstrap percentile interval
(:func:`scipy.stats.bootstrap`) and the exact McNemar p-value
(:func:`scipy.stats.binomtest` on the discordant pairs).

Example::

    x = np.array([True, False, False, True])  # objective collided, per pair
    y = np.array([True, True, False, True])   # reference collided, same pairs
    t = paired_test("collision", x, y)
    t.diff, (t.ci_low, t.ci_high), (t.b, t.c), t.p_value
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.stats import binomtest, bootstrap

# Resampled indices per bootstrap batch: bounds the index array to ~32 MB.
_BATCH_ELEMENTS = 4_000_000


@dataclass(frozen=True)
class PairedTest:
    """Objective minus reference on paired episodes, for one binary outcome.

    ``b``: episodes where only the objective had the outcome; ``c``: only the reference.
    ``p_value``: exact McNemar (two-sided binomial test of b among b + c at 1/2).
    """

    outcome: str  # e.g. "collision" | "success"
    rate: float  # share of paired episodes, objective
    reference_rate: float
    diff: float  # rate - reference_rate
    ci_low: float  # paired bootstrap percentile interval of diff
    ci_high: float
    b: int
    c: int
    p_value: float


def mcnemar_exact(b: int, c: int) -> float:
    """Exact two-sided McNemar p-value from the discordant counts (1.0 with none)."""
    return 1.0 if b + c == 0 else float(binomtest(b, b + c, 0.5).pvalue)


def _mean_difference(x: np.ndarray, y: np.ndarray, axis: int = -1) -> np.ndarray:
    return np.mean(x - y, axis=axis)


def paired_bootstrap_ci(x: np.ndarray, y: np.ndarray, resamples: int = 2000, level: float = 0.95,
                        seed: int = 0) -> tuple[float, float]:
    """Percentile bootstrap interval of mean(x - y), resampling pairs with replacement.

    ``x``, ``y``: [n] paired values. A fixed ``seed`` makes the interval reproducible.
    NaN for no pairs; a single pair gives its difference at both ends.
    """
    x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    if x.shape != y.shape or x.ndim != 1:
        raise ValueError(f"paired samples need equal 1-d shapes, got {x.shape} and {y.shape}")
    n = x.size
    if n == 0:
        return float("nan"), float("nan")
    if n == 1:  # scipy needs two observations; every resample is the one pair
        d = float(x[0] - y[0])
        return d, d
    res = bootstrap((x, y), _mean_difference, paired=True, vectorized=True, n_resamples=resamples,
                    batch=max(1, _BATCH_ELEMENTS // n), confidence_level=level, method="percentile",
                    random_state=np.random.default_rng(seed))
    return float(res.confidence_interval.low), float(res.confidence_interval.high)


def paired_test(outcome: str, x: np.ndarray, y: np.ndarray, resamples: int = 2000, level: float = 0.95,
                seed: int = 0) -> PairedTest:
    """Compare a binary outcome over pairs: ``x`` the objective's [n] bools, ``y`` the reference's."""
    x, y = np.asarray(x, dtype=bool), np.asarray(y, dtype=bool)
    b, c = int(np.sum(x & ~y)), int(np.sum(~x & y))
    lo, hi = paired_bootstrap_ci(x, y, resamples, level, seed)
    rate, ref = float(x.mean()), float(y.mean())
    return PairedTest(outcome, rate, ref, rate - ref, lo, hi, b, c, mcnemar_exact(b, c))
