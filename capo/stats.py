"""Paired statistics that respect the grid's design: test episodes repeat once per training seed.

The design. An objective's cell is evaluated on the same test episodes for every
training seed, and the grid's common random numbers make an episode the same scene in
every arm. So an arm of a comparison is a grid ``x[s, e]`` (training seed ``s``, test
episode ``e``); a baseline predictor (evaluated once, seed 0) is one row ``x[e]`` that
pairs with every seed of the other arm. The rows of one episode are *not* independent
(they share the scene), and neither are the rows of one seed (they share the trained
model), so treating (seed, episode) pairs as independent units — as a one-level
bootstrap or McNemar over pairs does — makes intervals and p-values too small: three
identical seeds would look like three times the data.

What this module does instead:

- :func:`pair_arms` lines two arms up on their common training seeds and the test
  episodes present in both (an episode missing in either arm, or for any kept seed,
  is dropped and counted); a per-episode arm (a baseline) is repeated over the seeds;
- the paired difference per episode is ``d_e = mean_s (x[s, e] - y[s, e])``, and the
  estimate is ``mean_e d_e``;
- :func:`cluster_bootstrap_ci`: percentile interval from a two-level bootstrap that
  resamples test episodes with replacement (each with all its seeds) and, independently,
  training seeds with replacement;
- the p-value treats the episodes as the independent units: for a binary outcome
  (collision, success, timeout) the exact sign-flip permutation test of ``sum_e d_e``
  (:func:`sign_flip_exact`; with one seed it *is* the exact McNemar test, the binomial
  test of the discordant episodes), for a continuous one (speed) the paired t-test
  :func:`scipy.stats.ttest_1samp` of the ``d_e`` against 0;
- :func:`clustered_se`: the standard error of a mean over (seed, episode) rows
  clustered by episode (from the per-episode sums), what the report's tables show.

Why an exact sign-flip test rather than :func:`scipy.stats.wilcoxon`: with binary
outcomes the ``d_e`` take few values (multiples of ``1/S``), so Wilcoxon's ranks are
mostly ties and zeros and scipy falls back to a normal approximation, while the exact
null distribution of the sign-flip test is a convolution of a handful of binomials
(:data:`scipy.stats.binom`) and reduces to exact McNemar with one seed.

Example::

    x = np.array([[1, 0, 0, 1], [1, 0, 1, 1]])  # objective collided: 2 seeds x 4 episodes
    y = np.array([[1, 1, 0, 1], [1, 1, 0, 1]])  # reference, same seeds and episodes
    t = paired_test("collision", x, y, binary=True)
    t.diff, (t.ci_low, t.ci_high), t.p_value, t.episodes, t.seeds
"""

from __future__ import annotations

import math
from collections.abc import Hashable, Mapping
from dataclasses import dataclass

import numpy as np
from scipy.signal import fftconvolve
from scipy.stats import binom, binomtest, ttest_1samp

# Bootstrap weights per batch (resamples x max(episodes, seeds)): bounds memory to ~32 MB.
_BATCH_ELEMENTS = 4_000_000
# Above this many multiply-adds an exact convolution is done by FFT (error ~1e-16 absolute).
_DIRECT_CONVOLVE = 20_000_000

SIGN_FLIP = "exact sign-flip"
PAIRED_T = "paired t"


@dataclass(frozen=True)
class PairedTest:
    """One arm minus the reference arm on paired test episodes, for one quantity.

    Values are in the quantity's own units: fractions of episodes for a binary outcome
    (the report prints percentage points), m/s for speed. ``b``/``c``: episodes whose
    mean over seeds is higher / lower in the arm than in the reference (with one seed
    and a binary outcome: McNemar's discordant counts).
    """

    outcome: str  # e.g. "collision" | "success" | "timeout" | "speed"
    binary: bool
    episodes: int  # paired test episodes: the independent units
    seeds: int  # training seeds per episode in the pairing (1 when both arms are baselines)
    dropped: int  # episodes of either arm left out: no partner, or a missing / NaN value
    mean: float  # the arm's mean over the paired (seed, episode) values
    reference_mean: float
    diff: float  # mean - reference_mean = mean over episodes of d_e
    ci_low: float  # two-level cluster bootstrap percentile interval of diff
    ci_high: float
    p_value: float
    test: str  # SIGN_FLIP | PAIRED_T
    b: int
    c: int

    @property
    def rate(self) -> float:
        return self.mean

    @property
    def reference_rate(self) -> float:
        return self.reference_mean


@dataclass(frozen=True)
class Pairing:
    """Two arms on common seeds and episodes: ``x``, ``y`` are [S, E] (NaN-free)."""

    seeds: tuple[int, ...]  # () when both arms are per-episode (baselines): S = 1
    episodes: tuple[Hashable, ...]
    x: np.ndarray
    y: np.ndarray
    dropped: int  # episodes in either arm that are not in ``episodes``
    dropped_seeds: tuple[int, ...]  # seeds of one per-seed arm that the other lacks


def mcnemar_exact(b: int, c: int) -> float:
    """Exact two-sided McNemar p-value from the discordant counts (1.0 with none)."""
    return 1.0 if b + c == 0 else float(binomtest(b, b + c, 0.5).pvalue)


def pair_arms(arm: Mapping[tuple[int, Hashable], float], ref: Mapping[tuple[int, Hashable], float], *,
              arm_per_seed: bool = True, ref_per_seed: bool = True) -> Pairing:
    """Line up two arms given as ``{(seed, episode): value}``.

    A per-seed arm (``*_per_seed=True``, a trained objective) is a grid over its seeds;
    a per-episode arm (a baseline, seed-independent) uses one value per episode — its
    lowest seed's — repeated over the other arm's seeds. Two per-seed arms keep their
    common seeds. An episode is kept when every kept seed has a finite value for it in
    both arms; the others are dropped and counted.
    """
    def per_episode(values: Mapping[tuple[int, Hashable], float]) -> dict[Hashable, float]:
        out: dict[Hashable, float] = {}
        for (_seed, e), v in sorted(values.items(), key=lambda kv: kv[0][0], reverse=True):
            out[e] = v  # the lowest seed is written last
        return out

    arm_seeds = {s for s, _ in arm}
    ref_seeds = {s for s, _ in ref}
    if arm_per_seed and ref_per_seed:
        seeds = sorted(arm_seeds & ref_seeds)
        dropped_seeds = tuple(sorted(arm_seeds ^ ref_seeds))
    elif arm_per_seed or ref_per_seed:
        seeds = sorted(arm_seeds if arm_per_seed else ref_seeds)
        dropped_seeds = ()
    else:
        seeds, dropped_seeds = [], ()
    rows = seeds or [None]

    def grid(values: Mapping[tuple[int, Hashable], float], per_seed: bool,
             episodes: list[Hashable]) -> np.ndarray:
        if per_seed:
            return np.array([[values.get((s, e), np.nan) for e in episodes] for s in rows], dtype=float)
        flat = per_episode(values)
        return np.tile(np.array([flat.get(e, np.nan) for e in episodes], dtype=float), (len(rows), 1))

    all_episodes = sorted({e for _, e in arm} | {e for _, e in ref}, key=_sort_key)
    x, y = grid(arm, arm_per_seed, all_episodes), grid(ref, ref_per_seed, all_episodes)
    keep = np.isfinite(x).all(axis=0) & np.isfinite(y).all(axis=0)  # no common seed: nothing kept
    episodes = tuple(e for e, k in zip(all_episodes, keep) if k)
    return Pairing(tuple(seeds), episodes, x[:, keep], y[:, keep], int((~keep).sum()), dropped_seeds)


def _sort_key(e: Hashable) -> tuple[str, object]:
    return (type(e).__name__, e)


def _counts(idx: np.ndarray, n: int) -> np.ndarray:
    """Per row of resampled indices [b, n], how often each of the n units was drawn: [b, n]."""
    b = idx.shape[0]
    flat = (idx + n * np.arange(b)[:, None]).ravel()
    return np.bincount(flat, minlength=b * n).reshape(b, n).astype(float)


def cluster_bootstrap_ci(d: np.ndarray, resamples: int = 2000, level: float = 0.95,
                         seed: int = 0) -> tuple[float, float]:
    """Percentile interval of ``mean(d)`` from a two-level (episodes x seeds) bootstrap.

    ``d``: [S, E] paired differences (training seed x test episode), or [E] for one seed.
    Each resample draws E episodes with replacement (an episode keeps all its seeds) and,
    independently, S seeds with replacement, and takes the mean of the S x E cross.
    Episodes and seeds draw from two streams spawned from ``seed``, so the episode draws
    do not depend on S. NaN without episodes; constant ``d`` gives that value at both ends.

    :func:`scipy.stats.bootstrap` resamples one level only (independent observations, or
    rows of paired samples); it cannot resample two crossed factors, so this is written
    out, vectorised: a resample's mean is ``w_s @ d @ w_e / (S E)`` with ``w`` the draw counts.
    """
    d = np.asarray(d, dtype=float)
    if d.ndim == 1:
        d = d[None, :]
    if d.ndim != 2:
        raise ValueError(f"differences must be [S, E] or [E], got shape {d.shape}")
    n_seeds, n_eps = d.shape
    if n_eps == 0 or n_seeds == 0:
        return float("nan"), float("nan")
    ep_rng, seed_rng = (np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(2))
    means = np.empty(resamples)
    batch = max(1, _BATCH_ELEMENTS // max(n_eps, n_seeds))
    for start in range(0, resamples, batch):
        b = min(batch, resamples - start)
        w_e = _counts(ep_rng.integers(0, n_eps, size=(b, n_eps)), n_eps)  # [b, E]
        w_s = _counts(seed_rng.integers(0, n_seeds, size=(b, n_seeds)), n_seeds)  # [b, S]
        means[start:start + b] = np.einsum("be,be->b", w_s @ d, w_e) / (n_seeds * n_eps)
    alpha = (1.0 - level) / 2.0
    lo, hi = np.quantile(means, [alpha, 1.0 - alpha])
    return float(lo), float(hi)


def _convolve(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    if a.size * b.size <= _DIRECT_CONVOLVE:
        return np.convolve(a, b)
    return np.clip(fftconvolve(a, b), 0.0, None)


def sign_flip_exact(k: np.ndarray) -> float:
    """Exact two-sided p-value of ``sum(k)`` under independent random signs of the ``k``.

    ``k``: integer per-episode statistics (for binary outcomes, ``S * d_e``: the sum over
    seeds of the arm's minus the reference's indicator). The null distribution of
    ``T = sum(±|k_e|)`` is a convolution over the distinct magnitudes ``v`` (``m`` episodes
    each) of ``v * (2 K - m)``, ``K ~ Binomial(m, 1/2)``; the p-value is ``P(|T| >= |t|)``.
    With every ``|k_e|`` in {0, 1} (one seed) this is exact McNemar on the discordant counts.
    """
    k = np.asarray(k)
    ki = np.rint(k).astype(np.int64)
    if not np.array_equal(ki, k):
        raise ValueError("the sign-flip test needs integer per-episode statistics")
    a = np.abs(ki[ki != 0])
    if a.size == 0:
        return 1.0
    pmf = np.ones(1)
    for v, m in zip(*np.unique(a, return_counts=True)):
        part = np.zeros(2 * int(v) * int(m) + 1)
        part[::2 * int(v)] = binom.pmf(np.arange(m + 1), m, 0.5)
        pmf = _convolve(pmf, part)
    values = np.arange(pmf.size) - int(a.sum())  # T from -sum|k| to +sum|k|
    p = float(pmf[np.abs(values) >= abs(int(ki.sum()))].sum())
    return min(1.0, p)


def paired_t_pvalue(d: np.ndarray) -> float:
    """Two-sided paired t-test p-value of the per-episode differences (``ttest_1samp`` against 0).

    NaN with fewer than two episodes; with no spread, 1.0 for all-zero differences, 0.0 otherwise.
    """
    d = np.asarray(d, dtype=float)
    if d.size < 2:
        return float("nan")
    if np.ptp(d) == 0.0:
        return 1.0 if d[0] == 0.0 else 0.0
    return float(ttest_1samp(d, 0.0).pvalue)


def paired_test(outcome: str, x: np.ndarray, y: np.ndarray, *, binary: bool | None = None, dropped: int = 0,
                resamples: int = 2000, level: float = 0.95, seed: int = 0) -> PairedTest:
    """Compare an arm ``x`` with the reference ``y`` on the same seeds and episodes.

    ``x``, ``y``: [S, E] (or [E] for one seed, or [1, E] to repeat a per-episode arm over
    the other's seeds), finite; bools or 0/1 for a binary outcome (``binary=None``: binary
    when both hold only 0 and 1). ``dropped`` is passed through (see :func:`pair_arms`).
    """
    x, y = np.atleast_2d(np.asarray(x, dtype=float)), np.atleast_2d(np.asarray(y, dtype=float))
    x, y = np.broadcast_arrays(x, y)
    if x.ndim != 2:
        raise ValueError(f"arms must be [S, E] or [E], got {x.shape}")
    if not (np.isfinite(x).all() and np.isfinite(y).all()):
        raise ValueError("paired values must be finite (drop the episodes first: pair_arms)")
    if binary is None:
        binary = bool(np.isin(x, (0.0, 1.0)).all() and np.isin(y, (0.0, 1.0)).all())
    n_seeds, n_eps = x.shape
    diff = x - y
    d = diff.mean(axis=0) if n_eps else np.zeros(0)
    lo, hi = cluster_bootstrap_ci(diff, resamples, level, seed)
    if n_eps == 0:
        p = float("nan")
    elif binary:
        p = sign_flip_exact(np.rint(diff.sum(axis=0)))
    else:
        p = paired_t_pvalue(d)
    mean = float(x.mean()) if n_eps else float("nan")
    ref = float(y.mean()) if n_eps else float("nan")
    return PairedTest(outcome, binary, n_eps, n_seeds, int(dropped), mean, ref,
                      float(d.mean()) if n_eps else float("nan"), lo, hi, p, SIGN_FLIP if binary else PAIRED_T,
                      int((d > 0).sum()), int((d < 0).sum()))


def clustered_se(values: np.ndarray, clusters: np.ndarray) -> float:
    """Standard error of ``mean(values)`` clustered by ``clusters`` (e.g. the test episode).

    ``sqrt(G / (G - 1) * sum_g (sum_{i in g} (v_i - mean))^2) / n`` over the finite
    values (G clusters, n values): the cluster-robust (sandwich) standard error of a
    mean. With the same number of values per cluster it is ``std(m_g, ddof=1) / sqrt(G)``
    of the per-cluster means; with one value per cluster, the usual ``std / sqrt(n)``.
    NaN with fewer than two clusters.
    """
    v = np.asarray(values, dtype=float)
    g = np.asarray(clusters)
    ok = np.isfinite(v)
    v, g = v[ok], g[ok]
    if v.size == 0:
        return float("nan")
    _, idx = np.unique(g, return_inverse=True)
    n_clusters = int(idx.max()) + 1
    if n_clusters < 2:
        return float("nan")
    resid = np.bincount(idx, weights=v - v.mean(), minlength=n_clusters)
    return math.sqrt(n_clusters / (n_clusters - 1) * float(np.sum(resid ** 2))) / v.size
