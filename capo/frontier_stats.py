"""The statistics of a safety-speed curve: every arm's frontier with intervals, arms compared at matched speed.

Input: the frontier stage's episode rows, one mapping per episode, with keys ``scenario``,
``planner``, ``objective``, ``kind`` (``trained`` | ``baseline``), ``seed``, ``cell_hash``,
``cruise_speed`` [m/s], ``k``, ``episode_seed``, ``outcome`` (``success`` | ``collision`` |
``timeout``) and ``speed`` [m/s] (the episode's mean speed). Numpy only; no store access.

The design. An *arm* is (scenario, planner, objective, k). A trained arm has one curve per
training seed, a baseline one (its lowest seed). A curve is, per cruise speed (ascending), the
mean over test episodes of the episode's mean speed and the collision, success and timeout
rates. Every arm, seed and cruise speed replays the same test episodes (common random
numbers), and seed ``s`` of every trained arm of a planner shares its data and pretraining,
so nothing is resampled on its own:

- **rows**: deduplicated on (``cell_hash``, ``cruise_speed``, ``k``, ``episode_seed``); an
  exact duplicate is dropped and counted, a duplicate key with another outcome or speed keeps
  the first row and is counted as a conflict (:attr:`FrontierData.notes`). Two cells for one
  (arm, seed) are an error.
- **bootstrap** (:func:`bootstrap_frontier`), per (scenario, planner): each replicate draws the
  planner's training seeds with replacement (one draw for every trained arm: the same seed
  indices) and, independently, its test episodes with replacement (one draw for every arm,
  seed and cruise speed), and recomputes every curve point as a weighted mean. Two streams
  per planner, spawned from (``seed``, a CRC32 of ``scenario/planner``): a planner's draws do
  not depend on which other planners are present, and the episode draws not on the seeds.
- **interpolation** (:func:`first_crossing`): along a curve in cruise-speed order, the first
  segment whose ends bracket the target (both ends included) gives the value, linearly; a
  segment flat at the target gives the mean of its ends. Mean speed normally rises with the
  cruise speed; where it does not, the first crossing is the lowest cruise speed at which the
  arm reaches the target, and every (replicate, seed) curve that crosses the target again with
  another value is counted (``ambiguous``). A missing point breaks the curve (no segment
  across it). Nothing is extrapolated: a target no segment brackets is undefined.
- **rate at matched speed** (:func:`matched_at_speed`, the headline): per seed, the rate where
  the seed's mean speed equals the target; the arm's value is the mean over its (drawn) seeds;
  ``arm − reference`` per replicate. A replicate in which the target falls outside the curve
  of any drawn seed of either arm is dropped from the interval and counted (``dropped_*``).
- **speed at matched rate** (:func:`matched_at_rate`): on the arm's mean curve (per cruise
  speed, the mean over drawn seeds of speed and rate; per-seed collision rates of a trained
  arm often share no value at all, so a per-seed inverse would be undefined in every
  replicate), the *fastest* speed at which the rate crosses the target
  (:func:`fastest_crossing`): the fastest the arm drives at that rate or below. A rate curve is
  noisy and often non-monotone; "fastest" is the frontier's reading. Undefined where the
  curve never crosses the target, or where its fastest point is still below it (the speed
  would only be a lower bound). The default target rates are the reference's mean-curve
  rate at each target speed, so the reference's own value is close to that speed.
- **intervals**: percentile intervals over the kept replicates; point values on the measured
  data (all seeds and episodes once).
- **default target speeds** (:func:`default_targets`): the common range of the compared arms
  is the intersection of every seed curve's measured speed range; its inner part drops
  ``margin`` of its width at either end (a target at the edge falls outside a resampled curve
  in about half the replicates). Each anchor arm's mean speed at its highest cruise speed (its
  default operating point: the road's limit) is clipped into the inner range; when fewer than
  two distinct speeds remain, the inner range's ends fill up to two. The headline's targets are
  *joint* (inside every compared arm's curves and the reference's, so every comparison of a
  planner and K is at the same speeds); where the joint range is empty (an arm far slower than
  the reference, or one measured at a single cruise speed, would otherwise block every
  comparison), they are *pairwise*: per compared arm, the rule on the reference and that arm
  alone; an arm whose pair has no range either is named in the notes with the measured ranges.
  :attr:`Targets.scope` says which rule gave them (:func:`comparison_targets`).

Rates are fractions of episodes [-] throughout (formatters print % and percentage points);
speeds are in m/s.

Example::

    data = frontier_data(rows)
    boot = bootstrap_frontier(data, resamples=2000, seed=0)
    analysis = analyse_frontier(rows)  # curves, headline, speed at matched rate, value of foresight
    print(format_analysis(analysis))
"""

from __future__ import annotations

import math
import zlib
from collections import defaultdict
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

QUANTITIES = ("collision", "success", "timeout", "speed")
RATES = QUANTITIES[:3]
OUTCOMES = {"collision": 0, "success": 1, "timeout": 2}  # outcome -> its indicator's index in QUANTITIES
_SPEED = QUANTITIES.index("speed")
REFERENCE = "nll"
MODEL = "constant_velocity"
PERFECT = "oracle"
DEFAULT_ANCHORS = (REFERENCE, PERFECT)
DEFAULT_MARGIN = 0.1
INTERPOLATION_RULE = ("linear along each seed's curve in cruise-speed order at the first segment that brackets "
                      "the target (the lowest cruise speed that reaches it), never extrapolated; the arm's value is "
                      "the mean over its seeds")
MATCHED_RATE_RULE = ("on the arm's mean curve (per cruise speed, the mean over seeds of speed and rate), the fastest "
                     "speed at which the rate crosses the target, linearly; undefined where it never does or where "
                     "the curve's fastest point is still below it; target rates: the reference's mean-curve rate at "
                     "each target speed")


@dataclass(frozen=True, order=True)
class ArmKey:
    """One compared arm: a predictor (objective or reference) with a planner at one test-time K."""

    scenario: str
    planner: str
    objective: str
    k: int  # test-time samples per agent

    @property
    def label(self) -> str:
        return f"{self.objective} (K = {self.k})"


@dataclass(frozen=True, eq=False)
class ArmData:
    """One arm's episodes as a grid (seed x cruise speed x test episode)."""

    key: ArmKey
    kind: str  # "trained" | "baseline"
    seeds: tuple[int, ...]  # training seeds (a baseline: its one seed)
    cruise_speeds: tuple[float, ...]  # [m/s] ascending
    # [4, S, C, E] in QUANTITIES order: collision / success / timeout indicators (0 or 1) and the episode's mean
    # speed [m/s]; NaN where not measured. E: the planner's test episodes (FrontierData.episodes).
    values: np.ndarray


@dataclass(frozen=True, eq=False)
class FrontierData:
    """Every arm's grid, the test episodes per (scenario, planner), and what deduplication removed."""

    arms: Mapping[ArmKey, ArmData]  # sorted by key
    episodes: Mapping[tuple[str, str], tuple[int, ...]]  # (scenario, planner) -> episode seeds, the E axis
    rows: int  # rows read
    duplicates: int  # rows dropped as exact duplicates of a key
    conflicts: int  # rows dropped whose key repeats with another outcome or speed (the first row is kept)
    notes: tuple[str, ...] = ()


@dataclass(frozen=True, eq=False)
class FrontierBootstrap:
    """Every curve on the measured data and in every bootstrap replicate.

    ``points[arm]``: [4, 1 + B, S, C] in QUANTITIES order: rates [-] and mean speed [m/s] per
    seed and cruise speed; index 0 on the measured episodes, 1.. the B replicates.
    ``weights[arm]``: [1 + B, S]: how often each seed was drawn (row 0 and a baseline: 1).
    """

    data: FrontierData
    resamples: int
    seed: int
    points: Mapping[ArmKey, np.ndarray]
    weights: Mapping[ArmKey, np.ndarray]


@dataclass(frozen=True)
class Estimate:
    """A value on the measured data with its bootstrap percentile interval (units: of its owner's field)."""

    value: float  # NaN: undefined on the measured data (a target outside a curve)
    ci_low: float
    ci_high: float
    replicates: int  # replicates where it is defined (the interval's)
    dropped: int  # replicates where it is undefined, left out of the interval


@dataclass(frozen=True)
class CurvePoint:
    """One cruise speed of an arm's curve: means over its seeds with intervals."""

    cruise_speed: float  # [m/s]
    seeds: int  # seeds measured at this cruise speed
    episodes: int  # distinct test episodes measured (any seed)
    speed: Estimate  # [m/s] mean over seeds of the mean over episodes of the episode's mean speed
    collision: Estimate  # [-] fraction of episodes, mean over seeds
    success: Estimate  # [-]
    timeout: Estimate  # [-]

    def rate(self, quantity: str) -> Estimate:
        return getattr(self, quantity)


@dataclass(frozen=True)
class SeedCurve:
    """One seed's measured curve (NaN where a cruise speed was not measured)."""

    seed: int
    cruise_speeds: tuple[float, ...]  # [m/s]
    speed: tuple[float, ...]  # [m/s]
    collision: tuple[float, ...]  # [-]
    success: tuple[float, ...]  # [-]
    timeout: tuple[float, ...]  # [-]


@dataclass(frozen=True)
class ArmCurve:
    """An arm's safety-speed curve: per cruise speed the mean over seeds, and every seed's own curve."""

    arm: ArmKey
    kind: str
    seeds: tuple[int, ...]
    points: tuple[CurvePoint, ...]  # ascending cruise speed
    per_seed: tuple[SeedCurve, ...]


@dataclass(frozen=True)
class Targets:
    """The targets at which arms are compared, and the compared arms' common speed range."""

    scenario: str
    planner: str
    arms: tuple[ArmKey, ...]  # the arms whose curves bound the targets
    speeds: tuple[float, ...]  # [m/s] ascending; empty when the curves share no speed
    low: float  # [m/s] common range: the highest lowest mean speed over the arms' seed curves (NaN: none)
    high: float  # [m/s] the lowest highest mean speed
    rule: str  # how the speeds were chosen, as printed
    # "joint": every compared arm and the reference bound them; "pairwise": the reference and one arm (the joint
    # rule had no target); "given": the caller's speeds
    scope: str = "joint"


@dataclass(frozen=True)
class Matched:
    """``arm − reference`` of one quantity at a matched value of another.

    ``given == "speed"``: the rates at mean speed ``target`` [m/s] (per seed, then the mean over
    seeds); values and ``diff`` are fractions [-]. ``given`` a rate: the mean speed [m/s] where
    the arm's mean curve has rate ``target`` [-]; values and ``diff`` in m/s.
    """

    arm: ArmKey
    reference: ArmKey
    given: str  # "speed" | "collision" | "success" | "timeout": what is matched
    target: float  # [m/s] for speed, [-] for a rate
    quantity: str  # what is compared at the target: a rate when given is "speed", else "speed"
    arm_value: Estimate
    reference_value: Estimate
    diff: Estimate  # arm − reference
    dropped_arm: int  # replicates where the target is outside a drawn curve of the arm
    dropped_reference: int  # the same for the reference
    ambiguous: int  # replicates where a drawn curve of either arm crosses the target again with another value
    outside: tuple[str, ...]  # measured curves that miss the target (then the values are NaN); empty: none

    @property
    def planner(self) -> str:
        return self.arm.planner


@dataclass(frozen=True)
class FrontierAnalysis:
    """Everything :func:`analyse_frontier` computes, with its settings."""

    curves: tuple[ArmCurve, ...]
    targets: tuple[Targets, ...]  # per (scenario, planner, K) of the headline
    headline: tuple[Matched, ...]  # rate of each arm − the reference at matched speed
    matched_rate: tuple[Matched, ...]  # speed of each arm − the reference at matched collision rate
    foresight_targets: tuple[Targets, ...]  # per (scenario, planner, oracle K)
    foresight: tuple[Matched, ...]  # constant velocity − the oracle at matched speed
    reference: str
    model: str
    perfect: str
    quantity: str  # the headline's rate
    resamples: int
    seed: int
    level: float
    margin: float  # [-] share of the common speed range left out at either end for default targets
    anchors: tuple[str, ...]  # predictors whose default operating points are the default targets
    rows: int
    duplicates: int
    conflicts: int
    notes: tuple[str, ...]

    @property
    def planners(self) -> tuple[tuple[str, str], ...]:
        """(scenario, planner) of every curve, sorted."""
        return tuple(sorted({(c.arm.scenario, c.arm.planner) for c in self.curves}))


# -- rows -> grids ---------------------------------------------------------------------------

def _row_value(row: Mapping[str, Any]) -> tuple[str, float]:
    outcome = str(row["outcome"])
    if outcome not in OUTCOMES:
        raise ValueError(f"unknown outcome {outcome!r} in a frontier row (known: {', '.join(OUTCOMES)})")
    speed = row.get("speed")
    speed = float("nan") if speed is None else float(speed)
    return outcome, speed


def frontier_data(rows: Iterable[Mapping[str, Any]]) -> FrontierData:
    """The rows as one grid per arm (see the module docstring for the deduplication)."""
    seen: dict[tuple[str, float, int, int], tuple[str, float]] = {}
    cells: dict[tuple[ArmKey, int], set[str]] = defaultdict(set)
    kinds: dict[ArmKey, set[str]] = defaultdict(set)
    by_arm: dict[ArmKey, dict[tuple[int, float, int], tuple[str, float]]] = defaultdict(dict)
    n = duplicates = conflicts = 0
    for row in rows:
        n += 1
        cruise = row.get("cruise_speed")
        if cruise is None or not math.isfinite(float(cruise)):
            raise ValueError(f"a frontier row needs a finite cruise_speed, got {cruise!r}")
        key = (str(row["cell_hash"]), float(cruise), int(row["k"]), int(row["episode_seed"]))
        value = _row_value(row)
        if key in seen:
            same = seen[key][0] == value[0] and (seen[key][1] == value[1] or all(map(math.isnan, (seen[key][1],
                                                                                                   value[1]))))
            duplicates += same
            conflicts += not same
            continue
        seen[key] = value
        arm = ArmKey(str(row["scenario"]), str(row["planner"]), str(row["objective"]), int(row["k"]))
        seed = int(row["seed"])
        if row["kind"] not in ("trained", "baseline"):
            raise ValueError(f"a frontier row's kind must be 'trained' or 'baseline', got {row['kind']!r} "
                             f"({arm.planner}/{arm.label} seed {seed})")
        cells[(arm, seed)].add(key[0])
        kinds[arm].add(str(row["kind"]))
        by_arm[arm][(seed, key[1], key[3])] = value
    for (arm, seed), hashes in cells.items():
        if len(hashes) > 1:
            raise ValueError(f"{arm.planner}/{arm.label} seed {seed} has rows of {len(hashes)} cells "
                             f"({', '.join(sorted(hashes))}); give one cell per arm and seed")
    notes = []
    if duplicates:
        notes.append(f"{duplicates} exact duplicate rows (same cell, cruise speed, K and episode) were dropped.")
    if conflicts:
        notes.append(f"{conflicts} rows repeat a (cell, cruise speed, K, episode) with another outcome or speed; "
                     f"the first of each was kept.")
    episodes: dict[tuple[str, str], set[int]] = defaultdict(set)
    for arm, values in by_arm.items():
        episodes[(arm.scenario, arm.planner)].update(e for _, _, e in values)
    universe = {g: tuple(sorted(e)) for g, e in sorted(episodes.items())}
    arms = {}
    for arm in sorted(by_arm):
        if len(kinds[arm]) > 1:
            raise ValueError(f"{arm.planner}/{arm.label} has rows of kinds {sorted(kinds[arm])}")
        (kind,) = kinds[arm]
        values = by_arm[arm]
        seeds = tuple(sorted({s for s, _, _ in values}))
        if kind == "baseline" and len(seeds) > 1:
            notes.append(f"{arm.planner}/{arm.label} (a baseline) has seeds {seeds}; seed {seeds[0]} is used.")
            seeds = seeds[:1]
        cruise = tuple(sorted({c for _, c, _ in values}))
        eps = universe[(arm.scenario, arm.planner)]
        col = {e: i for i, e in enumerate(eps)}
        grid = np.full((len(QUANTITIES), len(seeds), len(cruise), len(eps)), np.nan)
        si, ci = {s: i for i, s in enumerate(seeds)}, {c: i for i, c in enumerate(cruise)}
        for (s, c, e), (outcome, speed) in values.items():
            if s not in si:
                continue
            grid[:len(RATES), si[s], ci[c], col[e]] = 0.0
            grid[OUTCOMES[outcome], si[s], ci[c], col[e]] = 1.0
            grid[_SPEED, si[s], ci[c], col[e]] = speed
        measured = np.isfinite(grid[0]).any(axis=2)  # [S, C]
        for i, s in enumerate(seeds):
            missing = [f"{c:g}" for c, ok in zip(cruise, measured[i]) if not ok]
            if missing:
                notes.append(f"{arm.planner}/{arm.label} seed {s} lacks cruise speeds {', '.join(missing)} m/s; "
                             f"its curve has no segment across them.")
        short = int((np.isfinite(grid[0]).sum(axis=2)[measured] < len(eps)).sum())
        if short:
            notes.append(f"{arm.planner}/{arm.label}: {short} (seed, cruise speed) points lack some of the planner's "
                         f"{len(eps)} test episodes; their rates are over the episodes measured.")
        arms[arm] = ArmData(arm, kind, seeds, cruise, grid)
    return FrontierData(arms, universe, n, duplicates, conflicts, tuple(notes))


# -- the bootstrap ---------------------------------------------------------------------------

def _streams(seed: int, name: str) -> tuple[np.random.Generator, np.random.Generator]:
    """(episode, seed) generators of one planner (``scenario/planner``), independent of the other planners."""
    ss = np.random.SeedSequence(seed, spawn_key=(zlib.crc32(name.encode()),))
    ep, sd = ss.spawn(2)
    return np.random.default_rng(ep), np.random.default_rng(sd)


def _draw_counts(rng: np.random.Generator, n: int, resamples: int) -> np.ndarray:
    """[1 + B, n]: row 0 all ones (the measured data), then how often each unit was drawn in a replicate."""
    counts = rng.multinomial(n, np.full(n, 1.0 / n), size=resamples) if n else np.zeros((resamples, 0))
    return np.vstack([np.ones((1, n)), counts]).astype(float)


def _resampled(arms: Sequence[ArmData], n_eps: int, streams: tuple[np.random.Generator, np.random.Generator],
               resamples: int) -> Iterable[tuple[ArmKey, np.ndarray, np.ndarray]]:
    """(arm, points [4, 1 + B, S, C], seed weights [1 + B, S]) of arms that share one episode and seed draw.

    One matrix product: the episode draw counts [1 + B, E] times the stacked indicator sums and
    masks of every (arm, seed, cruise speed) point [E, 6 P].
    """
    w_e = _draw_counts(streams[0], n_eps, resamples)  # [1 + B, E]
    universe = sorted({s for a in arms if a.kind == "trained" for s in a.seeds})
    w_s = _draw_counts(streams[1], len(universe), resamples)  # [1 + B, U]
    blocks = []
    for a in arms:
        v = a.values.reshape(len(QUANTITIES), -1, n_eps)  # [4, P, E]
        ok_rate, ok_speed = np.isfinite(v[0]), np.isfinite(v[_SPEED])
        blocks += [np.where(ok_rate, v[:len(RATES)], 0.0).reshape(-1, n_eps), ok_rate,
                   np.where(ok_speed, v[_SPEED], 0.0), ok_speed]
    sums = w_e @ np.concatenate(blocks, axis=0).T  # per arm: 3 rate sums, rate mask, speed sum, speed mask
    start = 0
    for a in arms:
        p = len(a.seeds) * len(a.cruise_speeds)
        part = sums[:, start:start + 6 * p].reshape(-1, 6, p)
        start += 6 * p
        with np.errstate(invalid="ignore", divide="ignore"):
            rates = part[:, :len(RATES)] / part[:, len(RATES)][:, None]
            speed = part[:, 4] / part[:, 5]
        grid = np.concatenate([rates, speed[:, None]], axis=1)  # [1 + B, 4, P]
        points = grid.transpose(1, 0, 2).reshape(len(QUANTITIES), resamples + 1, len(a.seeds), len(a.cruise_speeds))
        weights = (w_s[:, [universe.index(s) for s in a.seeds]] if a.kind == "trained"
                   else np.ones((resamples + 1, len(a.seeds))))
        yield a.key, points, weights


def bootstrap_frontier(data: FrontierData, resamples: int = 2000, seed: int = 0,
                       paired: bool = True) -> FrontierBootstrap:
    """Every curve point on the measured data and in ``resamples`` two-level replicates (module docstring).

    ``paired=False`` gives every arm its own seed and episode draws (as if the arms had been
    run on independent episodes and models): what the pairing is worth, for comparison only.
    """
    if resamples < 1:
        raise ValueError(f"resamples must be >= 1, got {resamples}")
    points: dict[ArmKey, np.ndarray] = {}
    weights: dict[ArmKey, np.ndarray] = {}
    for (scenario, planner), eps in data.episodes.items():
        arms = [a for a in data.arms.values() if (a.key.scenario, a.key.planner) == (scenario, planner)]
        units = ([(f"{scenario}/{planner}", arms)] if paired
                 else [(f"{scenario}/{planner}/{a.key.objective}/{a.key.k}", [a]) for a in arms])
        for name, share in units:
            for key, p, w in _resampled(share, len(eps), _streams(seed, name), resamples):
                points[key], weights[key] = p, w
    return FrontierBootstrap(data, resamples, seed, points, weights)


# -- interpolation and seed means ----------------------------------------------------------------

def _segments(x: np.ndarray, y: np.ndarray, target: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per segment of curves [..., C]: whether its ends bracket ``target`` in ``x`` (ends included, finite
    ends only) and ``y`` there, linearly (a segment flat at the target: the mean of its ends), NaN
    elsewhere: ([..., C - 1], [..., C - 1]); and whether two bracketing segments disagree [...]."""
    x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    x0, x1, y0, y1 = x[..., :-1], x[..., 1:], y[..., :-1], y[..., 1:]
    with np.errstate(invalid="ignore"):
        inside = (np.minimum(x0, x1) <= target) & (target <= np.maximum(x0, x1)) & np.isfinite(y0) & np.isfinite(y1)
        dx = x1 - x0
        frac = np.where(dx != 0.0, (target - x0) / np.where(dx != 0.0, dx, 1.0), 0.5)
    values = np.where(inside, y0 + frac * (y1 - y0), np.nan)
    spread = (np.max(np.where(inside, values, -np.inf), axis=-1, initial=-np.inf)
              - np.min(np.where(inside, values, np.inf), axis=-1, initial=np.inf))
    return inside, values, inside.any(axis=-1) & (spread > 1e-12)


def first_crossing(x: np.ndarray, y: np.ndarray, target: float) -> tuple[np.ndarray, np.ndarray]:
    """``y`` where ``x`` first reaches ``target`` along the last axis (the curve in cruise-speed order).

    ``x``, ``y``: [..., C]. Returns (value [...], ambiguous [...]): the linear interpolation on
    the first segment whose ends bracket ``target`` (ends included; a segment flat at the
    target: the mean of its ends), NaN when no segment does (never extrapolated; a NaN end
    brackets nothing); ``ambiguous``: a later segment brackets it too with another value.
    """
    inside, values, ambiguous = _segments(x, y, target)
    if values.shape[-1] == 0:
        return np.full(values.shape[:-1], np.nan), ambiguous
    first = np.argmax(inside, axis=-1)[..., None]
    return np.take_along_axis(values, first, axis=-1)[..., 0], ambiguous


def fastest_crossing(rate: np.ndarray, speed: np.ndarray, target: float) -> tuple[np.ndarray, np.ndarray]:
    """The fastest mean speed at which a curve's ``rate`` crosses ``target``, and whether it crosses it at others.

    ``rate`` [-], ``speed`` [m/s]: [..., C]. NaN where no segment brackets the target, or where
    the curve's fastest point has a lower rate (the arm is safer than the target there, so the
    fastest speed at that rate or below is only bounded from below).
    """
    _, values, ambiguous = _segments(rate, speed, target)
    best = np.max(np.where(np.isnan(values), -np.inf, values), axis=-1, initial=-np.inf)
    ok = np.isfinite(rate) & np.isfinite(speed)
    top = np.argmax(np.where(ok, speed, -np.inf), axis=-1)[..., None]
    top_rate = np.where(ok.any(axis=-1), np.take_along_axis(rate, top, axis=-1)[..., 0], np.nan)
    with np.errstate(invalid="ignore"):
        return np.where(np.isfinite(best) & ~(top_rate < target), best, np.nan), ambiguous


def seed_mean(x: np.ndarray, w: np.ndarray, strict: bool) -> np.ndarray:
    """Mean over seeds weighted by their draw counts: ``x`` [R, S, ...], ``w`` [R, S] -> [R, ...].

    A seed with a NaN value is left out; ``strict``: then the whole mean is NaN (a drawn seed's
    curve misses the target). NaN when no drawn seed has a value.
    """
    w = w.reshape(w.shape + (1,) * (x.ndim - 2))
    ok = np.isfinite(x)
    total = (w * ok).sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        out = (np.where(ok, x, 0.0) * w).sum(axis=1) / total
    if strict:
        out = np.where(((w > 0) & ~ok).any(axis=1), np.nan, out)
    return np.where(total > 0, out, np.nan)


def estimate(values: np.ndarray, level: float) -> Estimate:
    """[1 + B] (measured, replicates) -> Estimate with the percentile interval of the finite replicates."""
    reps = values[1:]
    ok = np.isfinite(reps)
    alpha = (1.0 - level) / 2.0
    lo, hi = np.quantile(reps[ok], [alpha, 1.0 - alpha]) if ok.any() else (np.nan, np.nan)
    return Estimate(float(values[0]), float(lo), float(hi), int(ok.sum()), int((~ok).sum()))


# -- curves ------------------------------------------------------------------------------------

def arm_curves(boot: FrontierBootstrap, level: float = 0.95) -> tuple[ArmCurve, ...]:
    """Every arm's curve: per cruise speed the seed means with intervals, and the measured seed curves."""
    out = []
    for key, a in boot.data.arms.items():
        pts, w = boot.points[key], boot.weights[key]
        means = [seed_mean(pts[q], w, strict=False) for q in range(len(QUANTITIES))]  # each [1 + B, C]
        measured = np.isfinite(a.values[0])  # [S, C, E]
        points = tuple(CurvePoint(c, int(measured[:, i].any(axis=1).sum()), int(measured[:, i].any(axis=0).sum()),
                                  *(estimate(means[q][:, i], level) for q in (_SPEED, *range(len(RATES)))))
                       for i, c in enumerate(a.cruise_speeds))
        per_seed = tuple(SeedCurve(s, a.cruise_speeds, *(tuple(map(float, pts[q][0, i]))
                                                          for q in (_SPEED, *range(len(RATES)))))
                         for i, s in enumerate(a.seeds))
        out.append(ArmCurve(key, a.kind, a.seeds, points, per_seed))
    return tuple(out)


# -- matched comparisons -------------------------------------------------------------------------

def _check(boot: FrontierBootstrap, *arms: ArmKey) -> None:
    for arm in arms:
        if arm not in boot.data.arms:
            raise KeyError(f"no frontier rows for {arm.planner}/{arm.label}")
    if len({(a.scenario, a.planner) for a in arms}) > 1:
        raise ValueError("arms compared on paired episodes must share scenario and planner")


def _matched(arm: ArmKey, reference: ArmKey, given: str, target: float, quantity: str,
             per_arm: Mapping[ArmKey, tuple[np.ndarray, np.ndarray, tuple[str, ...]]], level: float) -> Matched:
    (a, amb_a, out_a), (r, amb_r, out_r) = per_arm[arm], per_arm[reference]
    return Matched(arm, reference, given, float(target), quantity, estimate(a, level), estimate(r, level),
                   estimate(a - r, level), int((~np.isfinite(a[1:])).sum()), int((~np.isfinite(r[1:])).sum()),
                   int((amb_a[1:] | amb_r[1:]).sum()), out_a + out_r)


def matched_at_speed(boot: FrontierBootstrap, arm: ArmKey, reference: ArmKey, target: float,
                     quantity: str = "collision", level: float = 0.95) -> Matched:
    """``quantity`` (a rate) of ``arm`` minus ``reference`` at mean speed ``target`` [m/s], paired.

    Per seed and replicate the rate where the seed's curve reaches ``target``
    (:func:`first_crossing`), the seed-weighted mean per arm, then the difference.
    """
    if quantity not in RATES:
        raise ValueError(f"a rate is compared at matched speed ({', '.join(RATES)}), got {quantity!r}")
    _check(boot, arm, reference)
    per_arm = {key: rate_at_speed(boot, key, target, quantity) for key in dict.fromkeys((arm, reference))}
    return _matched(arm, reference, "speed", target, quantity, per_arm, level)


def rate_at_speed(boot: FrontierBootstrap, arm: ArmKey, target: float, quantity: str = "collision"
                  ) -> tuple[np.ndarray, np.ndarray, tuple[str, ...]]:
    """One arm's ``quantity`` at mean speed ``target`` [m/s], measured and per replicate.

    Returns (values [1 + B]: the seed-weighted mean of each seed's interpolated rate, NaN where a
    drawn seed's curve misses the target; ambiguous [1 + B] bool: a drawn seed's curve crosses the
    target again with another value; the measured seed curves that miss it, as printed).
    """
    pts = boot.points[arm]
    v, amb = first_crossing(pts[_SPEED], pts[QUANTITIES.index(quantity)], target)  # [1 + B, S]
    seeds = boot.data.arms[arm].seeds
    missed = tuple(f"{arm.objective} seed {s}" for s, ok in zip(seeds, np.isfinite(v[0])) if not ok)
    return seed_mean(v, boot.weights[arm], strict=True), (amb & (boot.weights[arm] > 0)).any(axis=1), missed


def matched_at_rate(boot: FrontierBootstrap, arm: ArmKey, reference: ArmKey, target: float,
                    given: str = "collision", level: float = 0.95) -> Matched:
    """Mean speed [m/s] of ``arm`` minus ``reference``: the fastest at which each mean curve has rate ``target`` [-].

    (:func:`fastest_crossing` per replicate on the seed-weighted mean curves.)
    """
    if given not in RATES:
        raise ValueError(f"speed is compared at a matched rate ({', '.join(RATES)}), got {given!r}")
    _check(boot, arm, reference)
    per_arm = {}
    for key in dict.fromkeys((arm, reference)):
        rate, speed = mean_curve(boot, key, given)
        v, amb = fastest_crossing(rate, speed, target)  # [1 + B]
        missed = () if np.isfinite(v[0]) else (f"{key.objective} (mean curve: {_no_speed(rate[0], speed[0], target)})",)
        per_arm[key] = (v, amb, missed)
    return _matched(arm, reference, given, target, "speed", per_arm, level)


def _no_speed(rate: np.ndarray, speed: np.ndarray, target: float) -> str:
    """Why a measured mean curve [C] has no fastest speed at rate ``target``."""
    if np.isfinite(first_crossing(rate, speed, target)[0]):
        return "below that rate at its fastest point"
    if not np.isfinite(rate).any():
        return "no point"
    return "below that rate throughout" if np.nanmax(rate) < target else "above that rate throughout"


def mean_curve(boot: FrontierBootstrap, arm: ArmKey, quantity: str) -> tuple[np.ndarray, np.ndarray]:
    """(rate [-], mean speed [m/s]) of an arm's seed-weighted mean curve: each [1 + B, C] (row 0 measured)."""
    pts, w = boot.points[arm], boot.weights[arm]
    return seed_mean(pts[QUANTITIES.index(quantity)], w, False), seed_mean(pts[_SPEED], w, False)


# -- targets -------------------------------------------------------------------------------------

def _default_speed(boot: FrontierBootstrap, arm: ArmKey) -> float:
    """[m/s] an arm's measured mean speed over seeds at its highest cruise speed (its default operating point)."""
    pts = boot.points[arm][_SPEED, :1, :, -1]  # [1, S]
    return float(seed_mean(pts, boot.weights[arm][:1], strict=False)[0])


def speed_range(boot: FrontierBootstrap, arm: ArmKey) -> tuple[float, float]:
    """[m/s] (highest lowest, lowest highest) measured mean speed over an arm's seed curves: the range inside
    every one of them (empty when the first exceeds the second; NaN, NaN without a measured point)."""
    speed = boot.points[arm][_SPEED, 0]  # [S, C] measured
    rows = [row for row in speed if np.isfinite(row).any()]
    if not rows:
        return math.nan, math.nan
    return float(max(np.nanmin(r) for r in rows)), float(min(np.nanmax(r) for r in rows))


def range_text(boot: FrontierBootstrap, arm: ArmKey) -> str:
    """An arm's measured speed range (:func:`speed_range`) as printed: ``cf_mean (K = 1) 8.28-9.86 m/s``."""
    low, high = speed_range(boot, arm)
    cruise = boot.data.arms[arm].cruise_speeds
    if len(cruise) < 2:
        return f"{arm.label} one cruise speed ({cruise[0]:.2f} m/s: mean speed {_default_speed(boot, arm):.2f} m/s)"
    if low > high:
        return f"{arm.label} seed curves sharing no speed (highest lowest {low:.2f} > lowest highest {high:.2f} m/s)"
    return f"{arm.label} {low:.2f}-{high:.2f} m/s"


def default_targets(boot: FrontierBootstrap, arms: Sequence[ArmKey], anchors: Sequence[ArmKey] = (),
                    margin: float = DEFAULT_MARGIN) -> Targets:
    """Target speeds inside every seed curve of ``arms``: the anchors' default speeds, clipped (module docstring).

    ``anchors``: arms (measured, not necessarily compared) whose default operating points
    are wanted as targets; missing ones are skipped. ``margin`` [-] in [0, 0.5).
    """
    if not arms:
        raise ValueError("targets need at least one arm")
    if not 0.0 <= margin < 0.5:
        raise ValueError(f"margin must be in [0, 0.5), got {margin}")
    _check(boot, *arms)
    scenario, planner = arms[0].scenario, arms[0].planner
    short = [a.label for a in arms if len(boot.data.arms[a].cruise_speeds) < 2]
    if short:
        return Targets(scenario, planner, tuple(arms), (), math.nan, math.nan,
                       f"no target: {', '.join(short)} measured at fewer than two cruise speeds (no curve)")
    ranges = [r for r in (speed_range(boot, a) for a in arms) if math.isfinite(r[0])]
    low, high = max(r[0] for r in ranges), min(r[1] for r in ranges)
    if low > high:
        return Targets(scenario, planner, tuple(arms), (), float(low), float(high),
                       f"no target: the seed curves share no mean speed (highest lowest {low:.2f} m/s > lowest "
                       f"highest {high:.2f} m/s)")
    inner = (low + margin * (high - low), high - margin * (high - low))
    picked: list[float] = []
    described = []
    for a in anchors:
        if a not in boot.data.arms:
            continue
        raw = _default_speed(boot, a)
        picked.append(float(np.clip(raw, *inner)))
        described.append(f"{a.label} {raw:.2f} m/s" + (f" -> {picked[-1]:.2f}" if picked[-1] != raw else ""))
    speeds = sorted(set(picked))
    for end in sorted(inner, key=lambda e: -min((abs(e - s) for s in speeds), default=0.0)):
        if len(speeds) < 2 and end not in speeds:
            speeds = sorted({*speeds, end})
    rule = (f"common range {low:.2f}-{high:.2f} m/s (every seed curve of {', '.join(a.label for a in arms)}), "
            f"inner {inner[0]:.2f}-{inner[1]:.2f} m/s ({margin:.0%} off each end); default operating points: "
            + (", ".join(described) if described else "none measured") + "; filled to two with the inner range's "
            "ends")
    return Targets(scenario, planner, tuple(arms), tuple(float(s) for s in speeds), float(low), float(high), rule)


def given_targets(boot: FrontierBootstrap, arms: Sequence[ArmKey], speeds: Sequence[float]) -> Targets:
    """Targets as given [m/s] (a target outside a curve is reported by the comparisons, not moved)."""
    t = default_targets(boot, arms, margin=0.0)
    return Targets(t.scenario, t.planner, t.arms, tuple(sorted(float(s) for s in speeds)), t.low, t.high,
                   "given" + (f"; common range {t.low:.2f}-{t.high:.2f} m/s" if math.isfinite(t.low) else ""),
                   "given")


def headline_targets(boot: FrontierBootstrap, reference: ArmKey, compared: Sequence[ArmKey],
                     anchors: Sequence[ArmKey] = (), margin: float = DEFAULT_MARGIN
                     ) -> tuple[list[tuple[Targets, tuple[ArmKey, ...]]], list[str]]:
    """The default targets of one (scenario, planner, K): joint, else pairwise (module docstring).

    Returns ([(targets, the arms compared at them)], notes): one joint entry (every compared
    arm; no arm when it has no speed, then one pairwise entry per arm follows, an arm whose
    pair has no speed compared at none), and the notes that say what fell back or was left out.
    """
    joint = default_targets(boot, [reference, *compared], anchors, margin)
    if joint.speeds:
        return [(joint, tuple(compared))], []
    planner = f"{reference.planner} K = {reference.k}"
    notes = [f"{planner}: no joint target ({joint.rule.removeprefix('no target: ')}); pairwise targets instead "
             f"(each arm with {reference.label} alone)."]
    plans: list[tuple[Targets, tuple[ArmKey, ...]]] = [(joint, ())]
    for arm in compared:
        pair = replace(default_targets(boot, [reference, arm], anchors, margin), scope="pairwise")
        plans.append((pair, (arm,) if pair.speeds else ()))
        if not pair.speeds:
            disjoint = " (no common speed)" if pair.low > pair.high else ""
            notes.append(f"{planner}: {arm.label} not compared at matched speed, no pairwise target either; measured: "
                         f"{range_text(boot, reference)}, {range_text(boot, arm)}{disjoint}.")
    return plans, notes


def comparison_targets(targets: Sequence[Targets], m: Matched) -> Targets | None:
    """The targets (of ``targets``) that a comparison was made at: the entry with speeds whose arms include
    both of ``m``'s (joint or given: all compared arms; pairwise: the arm and its reference); None if none."""
    return next((t for t in targets if t.speeds and m.arm in t.arms and m.reference in t.arms), None)


# -- the analysis --------------------------------------------------------------------------------

def _model_arm(arms: Iterable[ArmKey], scenario: str, planner: str, name: str, k: int) -> ArmKey | None:
    """The arm of predictor ``name`` at ``k``, else at its lowest measured K (a deterministic model's K is moot)."""
    have = sorted(a for a in arms if (a.scenario, a.planner, a.objective) == (scenario, planner, name))
    return next((a for a in have if a.k == k), have[0] if have else None)


def _anchor(arms: Iterable[ArmKey], scenario: str, planner: str, name: str, k: int) -> ArmKey | None:
    """The anchor ``name`` at ``k``, else at its highest measured K (the oracle's default K)."""
    have = sorted(a for a in arms if (a.scenario, a.planner, a.objective) == (scenario, planner, name))
    return next((a for a in have if a.k == k), have[-1] if have else None)


def analyse_frontier(rows: Iterable[Mapping[str, Any]], *, reference: str = REFERENCE,
                     objectives: Sequence[str] | None = None,
                     targets: Sequence[float] | Mapping[str, Sequence[float]] | None = None,
                     anchors: Sequence[str] = DEFAULT_ANCHORS, model: str = MODEL, perfect: str = PERFECT,
                     quantity: str = "collision", resamples: int = 2000, seed: int = 0, level: float = 0.95,
                     margin: float = DEFAULT_MARGIN) -> FrontierAnalysis:
    """Curves, the headline, the speed at matched rate and the value of foresight of the frontier rows.

    Headline, per (scenario, planner, K) with a ``reference`` arm: every arm of ``objectives``
    (default: every trained objective but the reference) minus the reference, ``quantity`` at
    each target speed; ``targets`` [m/s]: for every planner, or per planner name; default
    :func:`default_targets` over the compared arms with ``anchors`` (at the same K, else the
    anchor's highest K), joint, else pairwise per arm (:func:`headline_targets`). Speed at
    matched rate: at the rate of the reference's mean curve at each target speed. Foresight,
    per planner and K of ``perfect``: ``model`` (at that K, else its lowest) minus ``perfect``,
    targets inside both curves (anchors: the two arms). An objective of ``objectives`` without
    rows at a planner and K that has the reference is named in the notes.
    """
    data = frontier_data(rows)
    boot = bootstrap_frontier(data, resamples, seed)
    keys = tuple(data.arms)
    notes = list(data.notes)
    all_targets, headline, matched_rate, f_targets, foresight = [], [], [], [], []
    for scenario, planner, k in sorted({(a.scenario, a.planner, a.k) for a in keys}):
        ref = ArmKey(scenario, planner, reference, k)
        group = [a for a in keys if (a.scenario, a.planner, a.k) == (scenario, planner, k) and a != ref]
        compared = [a for a in group if (a.objective in objectives if objectives is not None
                                         else data.arms[a].kind == "trained")]
        if ref not in data.arms:
            if compared:
                notes.append(f"{planner} K = {k}: no {reference} arm; no headline comparison.")
            continue
        if objectives is not None:
            missing = [o for o in objectives if o != reference and o not in {a.objective for a in group}]
            if missing:
                notes.append(f"{planner} K = {k}: no frontier rows of {', '.join(missing)}; not compared.")
        if not compared:
            continue
        given = targets.get(planner) if isinstance(targets, Mapping) else targets
        if given is not None:
            t = given_targets(boot, [ref, *compared], given)
            plans = [(t, tuple(compared))]
            if not t.speeds:
                notes.append(f"{planner} K = {k}: {t.rule}.")
        else:
            plans, why = headline_targets(boot, ref, compared, [x for x in (_anchor(keys, scenario, planner, n, k)
                                                                             for n in anchors) if x], margin)
            notes += why
        ref_rate, ref_speed = mean_curve(boot, ref, quantity)
        for t, at in plans:
            all_targets.append(t)
            rates_done: set[float] = set()  # two target speeds on a flat stretch give one rate: one row, not two
            for speed in t.speeds if at else ():
                headline += [matched_at_speed(boot, a, ref, speed, quantity, level) for a in at]
                rate = float(first_crossing(ref_speed[0], ref_rate[0], speed)[0])  # the reference's mean-curve rate
                if math.isfinite(rate) and rate in rates_done:
                    continue
                if math.isfinite(rate):
                    rates_done.add(rate)
                    matched_rate += [matched_at_rate(boot, a, ref, rate, quantity, level) for a in at]
                else:  # said, so that a missing speed-at-matched-rate row is not silent
                    notes.append(f"{planner} K = {k}: {reference}'s mean curve has no {quantity} rate at "
                                 f"{speed:.2f} m/s; no speed at matched {quantity} rate there.")
    for oracle in sorted(a for a in keys if a.objective == perfect):
        cv = _model_arm(keys, oracle.scenario, oracle.planner, model, oracle.k)
        if cv is None:
            notes.append(f"{oracle.planner}: no {model} arm; no value of foresight.")
            continue
        given = targets.get(oracle.planner) if isinstance(targets, Mapping) else targets
        t = (given_targets(boot, [cv, oracle], given) if given is not None
             else default_targets(boot, [cv, oracle], [oracle, cv], margin))
        f_targets.append(t)
        if not t.speeds:
            notes.append(f"{oracle.planner} foresight ({oracle.label}): {t.rule}.")
        foresight += [matched_at_speed(boot, cv, oracle, s, quantity, level) for s in t.speeds]
    return FrontierAnalysis(arm_curves(boot, level), tuple(all_targets), tuple(headline), tuple(matched_rate),
                            tuple(f_targets), tuple(foresight), reference, model, perfect, quantity, resamples, seed,
                            level, margin, tuple(anchors), data.rows, data.duplicates, data.conflicts, tuple(notes))


def default_target_rule(margin: float, anchors: Sequence[str]) -> str:
    """The default target speeds' rule (:func:`default_targets`), as printed."""
    return (f"inside every seed curve of the compared arms, {margin:.0%} of their common range off each end: the "
            f"default operating points (mean speed at the highest cruise speed) of {' and '.join(anchors)}, clipped "
            f"into it; filled to two with its ends (value of foresight: those of the two compared predictors); joint "
            f"(every compared arm of a planner and K with the reference), or where those share no range, pairwise "
            f"(each arm with the reference alone)")


def bootstrap_rule(resamples: int, seed: int, level: float) -> str:
    """How the intervals were computed, as printed under the tables."""
    return (f"{int(round(100 * level))}% percentile intervals from {resamples} two-level bootstrap replicates "
            f"(seed {seed}): per planner, training seeds drawn with replacement (the same seeds for every trained "
            f"arm), then test episodes (the same episodes for every arm, seed and cruise speed), every curve and "
            f"interpolation recomputed; a replicate in which a target falls outside a drawn curve is dropped from "
            f"the interval and counted (Dropped)")


# -- text ----------------------------------------------------------------------------------------

def _interval(e: Estimate, scale: float, digits: int, signed: bool) -> str:
    fmt = f"{{:{'+' if signed else ''}.{digits}f}}"
    if not math.isfinite(e.value):
        return "n/a"
    ci = (f" [{fmt.format(scale * e.ci_low)}, {fmt.format(scale * e.ci_high)}]" if math.isfinite(e.ci_low)
          else " [no replicate]")
    return fmt.format(scale * e.value) + ci


def matched_text(m: Matched) -> str:
    """One comparison as a line: ``idm cf_max (K = 1) − nll (K = 1), collision at 12.50 m/s: -0.52 pp [...]``."""
    if m.given == "speed":
        at, unit, scale, digits = f"{m.quantity} at {m.target:.2f} m/s", "pp", 100.0, 2
    else:
        at, unit, scale, digits = f"speed at {m.given} {100 * m.target:.2f} %", "m/s", 1.0, 2
    head = f"{m.planner} {m.arm.label} − {m.reference.label}, {at}: "
    if m.outside:
        return head + f"outside the curve of {', '.join(m.outside)} (not extrapolated)"
    dropped = m.diff.dropped
    tail = f"; {dropped}/{m.diff.replicates + dropped} replicates dropped (target outside a resampled curve)"
    return (head + f"{_interval(m.diff, scale, digits, True)} {unit} "
            f"({_interval(m.arm_value, scale, digits, False)} vs {_interval(m.reference_value, scale, digits, False)})"
            + (tail if dropped else "") + (f"; {m.ambiguous} replicates cross the target twice" if m.ambiguous else ""))


def scope_text(t: Targets) -> str:
    """Which rule gave targets, as printed: ``joint``, ``given`` or ``pairwise: cf_max (K = 1)``."""
    return f"pairwise: {', '.join(a.label for a in t.arms[1:])}" if t.scope == "pairwise" else t.scope


def scope_of(targets: Sequence[Targets], m: Matched) -> str:
    """The scope (:attr:`Targets.scope`) of the targets comparison ``m`` was made at; ``unknown`` if none of
    ``targets`` holds it (a comparison made at the caller's own target)."""
    t = comparison_targets(targets, m)
    return t.scope if t is not None else "unknown"


def format_analysis(analysis: FrontierAnalysis) -> str:
    """The analysis as text: the targets and rule, then one line per comparison, then the notes."""
    lines = [f"Matched-speed statistics: {bootstrap_rule(analysis.resamples, analysis.seed, analysis.level)}; "
             f"interpolation {INTERPOLATION_RULE}; {analysis.rows} rows, {analysis.duplicates} duplicates dropped."]
    for title, printed, chosen, results in (
            (f"{analysis.quantity} − {analysis.reference} at matched speed", analysis.targets, analysis.targets,
             analysis.headline),
            (f"speed − {analysis.reference} at matched {analysis.quantity} rate", (), analysis.targets,
             analysis.matched_rate),
            (f"value of foresight: {analysis.model} − {analysis.perfect} at matched speed", analysis.foresight_targets,
             analysis.foresight_targets, analysis.foresight)):
        lines.append("")
        lines.append(f"{title}:")
        lines += [f"  targets {t.planner} ({scope_text(t)}): {', '.join(f'{s:.2f}' for s in t.speeds) or 'none'} m/s "
                  f"({t.rule})" for t in printed]
        lines += [f"  {matched_text(m)} [{scope_of(chosen, m)} targets]" for m in results] or ["  none"]
    if analysis.notes:
        lines += ["", "Notes:"] + [f"  - {n}" for n in analysis.notes]
    return "\n".join(lines)
