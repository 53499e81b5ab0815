"""Paired comparisons: one arm against a reference arm on the same test episodes.

The one pairing of the package: the report's objective-vs-reference tables, the data-size
sweep (:mod:`capo.report.sweep`) and the option-effect comparison of two stores
(:mod:`capo.report.option_effect`) all call :func:`compare_arms`. An arm is
``{(training seed, test episode seed): episode row}``; a baseline arm (a predictor
evaluated once) pairs with every seed of the other arm. Per :class:`~capo.report.columns.Column`
the rows are lined up with :func:`capo.stats.pair_arms` and tested with
:func:`capo.stats.paired_test` (exact sign-flip for outcomes, paired t for means; a
two-level cluster-bootstrap interval).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from capo.report.columns import Column
from capo.stats import PAIRED_T, SIGN_FLIP, PairedTest, Pairing, pair_arms, paired_test

ArmRows = Mapping[tuple[int, int], Mapping[str, Any]]


@dataclass(frozen=True)
class PairedComparison:
    """One objective (or baseline) against the reference of the same planner.

    ``episodes``/``seeds``/``unpaired``: of the outcome pairing (test episodes kept,
    training seeds per episode, episodes of either arm dropped for want of a partner);
    ``dropped_seeds``: training seeds of one arm that the other lacks. ``tests``: column
    key (:func:`~capo.report.columns.paired_columns`) -> :class:`capo.stats.PairedTest`.
    """

    planner: str
    objective: str
    reference: str
    episodes: int
    seeds: int
    unpaired: int
    tests: Mapping[str, PairedTest]
    baseline: bool = False  # the objective is a per-episode arm (a baseline predictor)
    dropped_seeds: tuple[int, ...] = ()

    @property
    def n_pairs(self) -> int:
        return self.episodes

    @property
    def collision(self) -> PairedTest | None:
        return self.tests.get("collision")

    @property
    def success(self) -> PairedTest | None:
        return self.tests.get("success")

    @property
    def timeout(self) -> PairedTest | None:
        return self.tests.get("timeout")

    @property
    def speed(self) -> PairedTest | None:
        return self.tests.get("speed")


def arm_rows(rows: Sequence[Mapping[str, Any]], where: str, notes: list[str]) -> dict[tuple[int, int], Any]:
    """(seed, episode_seed) -> row of one arm's rows; duplicates keep the last and are noted."""
    out = {(int(r["seed"]), int(r["episode_seed"])): r for r in rows}
    if len(out) < len(rows):
        notes.append(f"{where}: {len(rows) - len(out)} duplicate (seed, episode_seed) rows; "
                     f"pairing kept the last of each.")
    return out


def compare_arms(planner: str, objective: str, reference: str, arm: ArmRows, ref: ArmRows,
                 columns: Sequence[Column], *, arm_per_seed: bool = True, ref_per_seed: bool = True,
                 resamples: int = 2000, level: float = 0.95, seed: int = 0) -> PairedComparison:
    """``arm`` minus ``ref`` per column on their paired test episodes (see the module docstring).

    The comparison's episode and seed counts are those of the first binary column's pairing
    (every outcome pairs the same episodes), else of the bare episode keys.
    """
    tests: dict[str, PairedTest] = {}
    outcome: Pairing | None = None
    for col in columns:
        pairing = pair_arms({k: col.episode_value(r) for k, r in arm.items()},
                            {k: col.episode_value(r) for k, r in ref.items()},
                            arm_per_seed=arm_per_seed, ref_per_seed=ref_per_seed)
        if outcome is None and col.binary:
            outcome = pairing
        tests[col.key] = paired_test(col.key, pairing.x, pairing.y, binary=col.binary, dropped=pairing.dropped,
                                     resamples=resamples, level=level, seed=seed)
    if outcome is None:
        outcome = pair_arms({k: 0.0 for k in arm}, {k: 0.0 for k in ref}, arm_per_seed=arm_per_seed,
                            ref_per_seed=ref_per_seed)
    return PairedComparison(planner, objective, reference, len(outcome.episodes), max(1, len(outcome.seeds)),
                            outcome.dropped, tests, not arm_per_seed, outcome.dropped_seeds)


def pairing_notes(where: str, pc: PairedComparison, columns: Sequence[Column]) -> list[str]:
    """What a pairing left out, one sentence each (``where`` names the comparison)."""
    if not pc.episodes:
        return [f"{where}: no test episode in both arms for a common seed; no paired statistics."]
    notes = []
    if pc.dropped_seeds:
        notes.append(f"{where}: training seeds {', '.join(map(str, pc.dropped_seeds))} are not in both arms and "
                     f"were left out of the pairing.")
    if pc.unpaired:
        notes.append(f"{where}: {pc.unpaired} test episodes without a partner (missing in one arm or for one seed) "
                     f"were dropped from the pairing; {pc.episodes} paired.")
    for col in columns:
        t = pc.tests[col.key]
        if not col.binary and t.dropped > pc.unpaired:
            notes.append(f"{where}: {col.key} paired on {t.episodes} episodes ({t.dropped} dropped: missing or "
                         f"non-finite values).")
    return notes


def paired_note(reference: str, level: float, resamples: int, seed: int) -> str:
    """How the paired statistics were computed, as printed under their tables."""
    return (f"Per test episode, d = mean over training seeds of (objective − {reference}); a baseline, "
            f"evaluated once, pairs with every seed. Δ = mean of d (pp for rates, m/s for speed); interval: "
            f"{int(round(100 * level))}% percentile two-level bootstrap resampling test episodes (each with "
            f"all its seeds) and training seeds, {resamples} resamples, seed {seed}; "
            f"p: {SIGN_FLIP} test of the d for collisions, success and timeouts (exact McNemar with one seed), "
            f"{PAIRED_T}-test of the d for speed; p treats the training seeds as fixed (it asks whether these "
            f"trained models differ on this episode population), the interval also resamples seeds, so with few "
            f"seeds p can be far smaller than the interval's width suggests. Episodes: paired test episodes; "
            f"Seeds: training seeds per episode; "
            f"Unpaired: episodes of either arm dropped for want of a partner.")


PRINTED_TEST_KEYS = ("diff", "ci_low", "ci_high", "p_value", "test", "unit", "mean", "reference_mean", "episodes",
                     "seeds", "dropped", "b", "c")


def printed_test(t: PairedTest, col: Column) -> dict[str, Any]:
    """A test in printed units (:data:`PRINTED_TEST_KEYS`): diff, interval and means in pp or the metric's unit."""
    return {"diff": col.scale * t.diff, "ci_low": col.scale * t.ci_low, "ci_high": col.scale * t.ci_high,
            "p_value": t.p_value, "test": t.test, "unit": col.unit, "mean": col.scale * t.mean,
            "reference_mean": col.scale * t.reference_mean, "episodes": t.episodes, "seeds": t.seeds,
            "dropped": t.dropped, "b": t.b, "c": t.c}


def diff_text(t: PairedTest, col: Column) -> str:
    """Δ with its interval in printed units: ``-10.0 [-18.0, -2.0]``."""
    return f"{col.signed(t.diff)} [{col.signed(t.ci_low)}, {col.signed(t.ci_high)}]"
