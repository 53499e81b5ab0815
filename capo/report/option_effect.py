"""What did a protocol option change? Two stores that ran one grid with an option changed, arm by arm.

Cells are matched by (planner, objective, seed), not by hash: the two stores ran the same
grid with one option changed (e.g. ``train.weight_refresh``, ``eval.control_error_every``),
so the hashes differ. Per (planner, objective) present in both, the new arm is compared with
the old one on their common training seeds and test episodes (common random numbers: the
same episode seeds) by the report's pairing (:func:`capo.report.paired.compare_arms`):
new − old for collisions, success, timeouts (percentage points; exact sign-flip test over
episodes), speed [m/s] and the control error [m/s^2] (paired t over episodes), each with a
two-level cluster-bootstrap interval. It also counts the episodes whose outcome and step
count are identical in both stores (an option that leaves the driving alone gives all of them).
"""

from __future__ import annotations

import os
from collections import defaultdict
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace

from capo.report.columns import Column, paired_columns
from capo.report.paired import PairedComparison, compare_arms
from capo.report.stored import StoredCell, read_cells
from capo.report.tables import Cell, Table, paired_cells, paired_header

QUANTITIES = ("collision", "success", "timeout", "speed", "control_error")


def effect_columns() -> tuple[Column, ...]:
    """The compared quantities, printed to 2 decimals (an option's effect is often a fraction of a point)."""
    return tuple(replace(c, digits=2) for c in paired_columns(QUANTITIES))


@dataclass(frozen=True)
class OptionEffect:
    """One (planner, objective) of both stores: new − old, and the episodes that did not change."""

    planner: str
    objective: str
    same: int  # paired (seed, episode) rows with the same outcome and step count in both stores
    total: int  # (seed, episode) rows in both stores
    comparison: PairedComparison

    @property
    def arm(self) -> str:
        return f"{self.planner}/{self.objective}"


def _arms(cells: Sequence[StoredCell]) -> dict[tuple[str, str], dict[tuple[int, int], Mapping]]:
    """(planner, objective) -> (seed, episode seed) -> episode row."""
    out: dict[tuple[str, str], dict[tuple[int, int], Mapping]] = defaultdict(dict)
    for c in cells:
        for r in c.rows:
            out[(c.planner, c.objective)][(c.seed, int(r["episode_seed"]))] = r
    return out


def option_effects(old: str | os.PathLike[str], new: str | os.PathLike[str], planner: str | None = None,
                   resamples: int = 2000, level: float = 0.95, seed: int = 0) -> list[OptionEffect]:
    """One :class:`OptionEffect` per (planner, objective) done in both stores, in order."""
    before, after = _arms(read_cells(old, planner=planner)), _arms(read_cells(new, planner=planner))
    columns = effect_columns()
    out = []
    for key in sorted(before.keys() & after.keys()):
        a, b = before[key], after[key]
        common = a.keys() & b.keys()
        same = sum((a[k]["outcome"], a[k]["steps"]) == (b[k]["outcome"], b[k]["steps"]) for k in common)
        out.append(OptionEffect(*key, same, len(common), compare_arms(*key, f"{key[1]} (old)", b, a, columns,
                                                                      resamples=resamples, level=level, seed=seed)))
    return out


def effect_table(effects: Sequence[OptionEffect], level: float = 0.95) -> Table:
    """Per arm the identical-episode count and each quantity's new − old with its interval and p."""
    columns = effect_columns()
    header = (Cell("Arm"), Cell("Identical episodes", short="Same"), *paired_header(columns, level))
    lines = tuple((Cell(e.arm), Cell(f"{e.same} / {e.total}"), *paired_cells(e.comparison.tests, columns))
                  for e in effects)
    differences = tuple(2 + 2 * i for i in range(len(columns)))  # a narrow terminal shows the Δs first
    compact = (0, *differences, 1, *(d + 1 for d in differences))
    return Table("New − old, paired on (training seed, test episode)", header, lines, compact=compact)


def effect_summary(effects: Sequence[OptionEffect], level: float = 0.95) -> str:
    return (f"{len(effects)} arms, {sum(e.total for e in effects)} paired (seed, episode) rows; new − old, "
            f"{int(round(100 * level))} % cluster-bootstrap intervals over test episodes (seeds resampled within)")
