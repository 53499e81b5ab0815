"""Training-set size sweep: an arm (``cf_max``) against the reference (``nll``) per planner and data size.

:func:`compare_sizes` groups the done trained cells of any number of stores by (planner,
size), where the size is ``train.max_frames`` or, for ``max_frames = 0``, the full dataset
(its frame count from the dataset's sidecar), and compares the arm with the reference on
the paired test episodes of each group with the report's own pairing
(:func:`capo.report.paired.compare_arms`: per test episode the difference averaged over
the common training seeds, a two-level cluster-bootstrap interval, the exact sign-flip
test for outcomes, the paired t-test for speed). :func:`write_sweep` writes ``sweep.md``,
``sweep.csv``, ``sweep.json`` and ``sweep.png`` (the collision difference with its
interval against training frames, one line per planner). Missing cells (a planner, the
full size, an arm, a seed) are reported as missing, never filled in; a cell present in
two stores (same hash) is counted once. ``capo sweep run`` (:mod:`capo.report.sweep_run`)
makes the sweep's store.
"""

from __future__ import annotations

import json
import math
from collections import defaultdict
from collections.abc import Collection, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from capo.report.columns import paired_columns
from capo.report.exports import csv_text, json_safe
from capo.report.markdown import md_table
from capo.report.paired import PairedComparison, arm_rows, compare_arms, pairing_notes, printed_test
from capo.report.stored import StoredCell, read_cells, store_file
from capo.report.tables import Cell, Table, paired_cells, paired_header

ARM, REFERENCE = "cf_max", "nll"
PLANNERS = ("idm", "stopper", "mpc")
# Fields of a cell config that may differ between the cells of one planner's sweep.
_VARYING = {("seed",), ("objective",), ("objective_options",), ("collect", "seed"), ("train", "seed"),
            ("train", "max_frames")}


def dataset_frames(path: str | Path) -> int | None:
    """Frames of a dataset from its JSON sidecar (None when absent or unreadable)."""
    sidecar = Path(path).with_suffix(".json")
    try:
        return int(json.loads(sidecar.read_text())["frames"])
    except (OSError, KeyError, TypeError, ValueError):
        return None


def cell_dataset_frames(cell: StoredCell) -> int | None:
    """Frames of a cell's dataset: its recorded artifact, else the file its config names under the store."""
    artifact = cell.artifacts.get("dataset", {}).get("path")
    if artifact:
        n = dataset_frames(Path(artifact))
        if n is not None:
            return n
    config = cell.config
    try:  # the dataset this config would use under the store's own directory
        from capo.data import CollectConfig, dataset_key
        from capo.scenarios import scenario_config, scenario_from_store

        key = dataset_key(scenario_config(scenario_from_store(config["scenario"]), "train"), config["planner_spec"],
                          CollectConfig(**config["collect"]))
    except (KeyError, TypeError, ValueError):
        return None
    root = store_file(cell.store).parent
    return dataset_frames(root / "datasets" / f"{config['planner']}-{key}.safetensors")


def sweep_cells(stores: Sequence[str | Path], arm: str = ARM, reference: str = REFERENCE) -> list[StoredCell]:
    """The done trained cells of the two objectives in every store (read-only)."""
    return [c for s in stores for c in read_cells(s, objectives=[arm, reference])
            if c.config.get("kind", "trained") == "trained"]


@dataclass
class SizePoint:
    """One (planner, size): the arm against the reference on their paired test episodes."""

    planner: str
    max_frames: int  # 0 = the full dataset
    frames: float  # mean frames trained on over the group's cells (NaN when unknown)
    frames_min: int | None
    frames_max: int | None
    arm_seeds: tuple[int, ...]
    reference_seeds: tuple[int, ...]
    status: str  # "ok" or what is missing
    comparison: PairedComparison | None = None
    stores: tuple[str, ...] = ()

    @property
    def full(self) -> bool:
        return self.max_frames == 0

    @property
    def tests(self) -> Mapping[str, Any]:
        return {} if self.comparison is None or self.status != "ok" else self.comparison.tests


def _flatten(config: Mapping[str, Any], prefix: tuple[str, ...] = ()) -> dict[tuple[str, ...], Any]:
    out: dict[tuple[str, ...], Any] = {}
    for k, v in config.items():
        key = (*prefix, str(k))
        if isinstance(v, Mapping) and key != ("planner_spec",):
            out.update(_flatten(v, key))
        else:
            out[key] = json.dumps(v, sort_keys=True) if isinstance(v, (Mapping, list)) else v
    return out


def protocol_differences(cells: Sequence[StoredCell]) -> list[str]:
    """Config fields (beyond seed, objective and max_frames) on which a planner's cells disagree."""
    return config_differences([c.config for c in cells], _VARYING)


def config_differences(configs: Sequence[Mapping[str, Any]], varying: Collection[tuple[str, ...]]) -> list[str]:
    """Dotted config fields, other than ``varying`` (key tuples), on which ``configs`` disagree, with their values."""
    flat = [_flatten(c) for c in configs]
    out = []
    for key in sorted(set().union(*flat)) if flat else []:
        if key in varying:
            continue
        values = {repr(f.get(key)) for f in flat}
        if len(values) > 1:
            out.append(f"{'.'.join(key)} ({', '.join(sorted(values))})")
    return out


def _frames(cell: StoredCell, dataset: int | None) -> int | None:
    """Frames the cell trained on (before the held-out split): the subset, or the whole dataset."""
    if cell.max_frames == 0:
        return dataset
    return cell.max_frames if dataset is None else min(cell.max_frames, dataset)


def compare_sizes(cells: Sequence[StoredCell], arm: str = ARM, reference: str = REFERENCE,
                  planners: Sequence[str] = PLANNERS, resamples: int = 2000, level: float = 0.95,
                  seed: int = 0) -> tuple[list[SizePoint], list[str]]:
    """The paired comparison per (planner, size) and the notes (what is missing or inconsistent)."""
    notes: list[str] = []
    unique: dict[str, StoredCell] = {}
    for c in cells:
        if c.hash in unique:
            if unique[c.hash].store != c.store:
                notes.append(f"cell {c.planner}/{c.objective}/s{c.seed} (max_frames {c.max_frames}) is in "
                             f"{unique[c.hash].store} and {c.store}: counted once, from the first.")
            continue
        unique[c.hash] = c
    by_planner: dict[str, list[StoredCell]] = defaultdict(list)
    for c in unique.values():
        if c.objective in (arm, reference):
            by_planner[c.planner].append(c)
    points: list[SizePoint] = []
    for planner in [*planners, *sorted(set(by_planner) - set(planners))]:
        mine = by_planner.get(planner, [])
        if not mine:
            notes.append(f"{planner}: no {arm} or {reference} cell in any store: missing.")
            points.append(SizePoint(planner, 0, float("nan"), None, None, (), (), "missing: no cells"))
            continue
        differ = protocol_differences(mine)
        if differ:
            notes.append(f"{planner}: the cells differ in more than the data size: {'; '.join(differ)}.")
        groups: dict[int, list[StoredCell]] = defaultdict(list)
        for c in mine:
            groups[c.max_frames].append(c)
        if 0 not in groups:
            groups[0] = []
            notes.append(f"{planner}: no full-size (max_frames = 0) cells: pass the paper store to the report.")
        for n in sorted(groups, key=lambda m: (m == 0, m)):
            points.append(_point(planner, n, groups[n], arm, reference, resamples, level, seed, notes))
        full = next(p for p in points if p.planner == planner and p.full)
        for p in points:
            if p.planner == planner and not p.full and math.isfinite(full.frames) and full.frames_min is not None \
                    and p.max_frames >= full.frames_min:
                notes.append(f"{planner}: max_frames {p.max_frames} >= the smallest full dataset "
                             f"({full.frames_min} frames): some seeds trained on all their frames.")
    return points, notes


def _point(planner: str, n: int, group: Sequence[StoredCell], arm: str, reference: str, resamples: int,
           level: float, seed: int, notes: list[str]) -> SizePoint:
    mine = [c for c in group if c.objective == arm]
    ref = [c for c in group if c.objective == reference]
    counts = [f for f in (_frames(c, cell_dataset_frames(c)) for c in group) if f is not None]
    frames = float(np.mean(counts)) if counts else float("nan")
    label = f"{planner} at {'the full size' if n == 0 else f'max_frames {n}'}"
    point = SizePoint(planner, n, frames, min(counts) if counts else None, max(counts) if counts else None,
                      tuple(sorted(c.seed for c in mine)), tuple(sorted(c.seed for c in ref)), "ok",
                      stores=tuple(sorted({c.store for c in group})))
    if len(counts) < len(group):
        notes.append(f"{label}: the dataset frame count of {len(group) - len(counts)} cells is unknown "
                     f"(dataset file not found).")
    missing = [name for name, cs in ((arm, mine), (reference, ref)) if not cs]
    if missing:
        point.status = f"missing: {' and '.join(missing)}"
        notes.append(f"{label}: no {' or '.join(missing)} cell: missing, not compared.")
        return point
    columns = paired_columns()
    arm_of = arm_rows([r for c in mine for r in c.rows], f"{label}/{arm}", notes)
    ref_of = arm_rows([r for c in ref for r in c.rows], f"{label}/{reference}", notes)
    point.comparison = compare_arms(planner, arm, reference, arm_of, ref_of, columns, resamples=resamples,
                                    level=level, seed=seed)
    notes += pairing_notes(label, point.comparison, columns)
    if not point.comparison.episodes:
        point.status = "missing: no paired episodes"
    return point


_TEST_KEYS = ("diff", "ci_low", "ci_high", "p_value", "test", "unit", "mean", "reference_mean", "b", "c")  # per column


def flat_rows(points: Sequence[SizePoint]) -> list[dict[str, Any]]:
    """One dict per (planner, size), differences in printed units (pp for outcomes, m/s for speed)."""
    full = {p.planner: p.frames for p in points if p.full}
    out = []
    for p in points:
        ref_frames = full.get(p.planner, float("nan"))
        pc = p.comparison
        row: dict[str, Any] = {
            "planner": p.planner, "max_frames": p.max_frames, "size": "full" if p.full else str(p.max_frames),
            "frames": p.frames, "frames_min": p.frames_min, "frames_max": p.frames_max,
            "fraction_of_full": p.frames / ref_frames if math.isfinite(ref_frames) and ref_frames else float("nan"),
            "status": p.status, "arm_seeds": " ".join(map(str, p.arm_seeds)),
            "reference_seeds": " ".join(map(str, p.reference_seeds)),
            "paired_episodes": pc.episodes if pc else 0, "paired_seeds": pc.seeds if pc else 0,
            "unpaired_episodes": pc.unpaired if pc else 0, "stores": " ".join(p.stores)}
        for col in paired_columns():
            t = p.tests.get(col.key)
            values = ({k: float("nan") for k in _TEST_KEYS} | {"test": "", "unit": col.unit} if t is None else
                      {k: v for k, v in printed_test(t, col).items() if k in _TEST_KEYS})
            row.update({f"{col.key}_{k}": v for k, v in values.items()})
        out.append(row)
    return out


def _frames_text(p: SizePoint) -> str:
    if not math.isfinite(p.frames):
        return "unknown"
    text = f"{p.frames:.0f}"
    if p.frames_min is not None and p.frames_min != p.frames_max:
        text += f" ({p.frames_min}–{p.frames_max})"
    return text


def sweep_table(points: Sequence[SizePoint], level: float) -> Table:
    """The size table: per (planner, size) the frames, seeds, paired episodes and each paired difference."""
    columns = paired_columns()
    header = (Cell("Planner"), Cell("Size"), Cell("Frames"), Cell("Seeds"), Cell("Episodes"),
              *paired_header(columns, level, tests=False))
    lines = []
    for p in points:
        cells = [Cell(p.planner), Cell("full" if p.full else str(p.max_frames)), Cell(_frames_text(p))]
        if p.status != "ok" or p.comparison is None:
            cells += [Cell(" ".join(map(str, p.arm_seeds)) or "–"), Cell("–")]
            cells += [Cell(p.status), Cell("")] * len(columns)
        else:
            cells += [Cell(str(p.comparison.seeds)), Cell(str(p.comparison.episodes)),
                      *paired_cells(p.comparison.tests, columns)]
        lines.append(tuple(cells))
    return Table("", header, tuple(lines), left=2)


def sweep_markdown(points: Sequence[SizePoint], notes: Sequence[str], arm: str, reference: str, level: float,
                   resamples: int, stores: Sequence[str]) -> str:
    pct = int(round(100 * level))
    lines = [f"# Training-set size: {arm} − {reference}", "",
             f"Stores: {', '.join(f'`{s}`' for s in stores)}.", "",
             f"Per planner and training-set size, the paired difference {arm} − {reference} on the same test "
             f"episodes (common random numbers): per episode the difference averaged over the training seeds both "
             f"arms have, then the mean over episodes. [{pct}% CI]: two-level cluster bootstrap ({resamples} "
             f"resamples of test episodes, each with all its seeds, crossed with training seeds); p: exact "
             f"sign-flip test of the per-episode differences for collisions, success and timeouts, paired t-test "
             f"for speed (capo.stats). Outcomes in percentage points (pp) of episodes, speed in m/s. "
             f"Frames: the frames each cell trained on (`train.max_frames`, or the whole dataset for the full size; "
             f"mean over the cells, range when seeds differ), before the held-out split by episode. "
             f"Both arms start from the shared NLL pretraining of their size (trained on the same frames).", "",
             md_table(sweep_table(points, level), heading=False)]
    if notes:
        lines += ["", "Notes:", ""] + [f"- {n}" for n in notes]
    return "\n".join(lines) + "\n"


def plot_sweep(points: Sequence[SizePoint], path: Path, arm: str, reference: str, level: float) -> None:
    """Collision difference (pp) with its interval against training frames, one line per planner."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6.4, 4.2), layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    planners = list(dict.fromkeys(p.planner for p in points))
    drawn = 0
    for i, planner in enumerate(planners):
        pts = sorted((p for p in points if p.planner == planner and "collision" in p.tests
                      and math.isfinite(p.frames)), key=lambda p: p.frames)
        if not pts:
            continue
        shift = 1.0 + 0.02 * (i - (len(planners) - 1) / 2)  # side by side on the log axis
        x = np.array([p.frames for p in pts]) * shift
        y = np.array([100 * p.tests["collision"].diff for p in pts])
        lo = np.array([100 * p.tests["collision"].ci_low for p in pts])
        hi = np.array([100 * p.tests["collision"].ci_high for p in pts])
        ax.errorbar(x, y, yerr=np.vstack([y - lo, hi - y]), marker="o", capsize=3, label=planner)
        drawn += 1
    ax.axhline(0.0, color="0.5", lw=0.8, ls="--")
    if drawn:
        ax.set_xscale("log")
        ax.legend(title="planner")
    else:
        ax.text(0.5, 0.5, "no paired cells", ha="center", va="center", transform=ax.transAxes)
    ax.set_xlabel("training frames (before the held-out split)")
    ax.set_ylabel(f"collisions {arm} − {reference} (pp)")
    ax.set_title(f"Collision difference with its {int(round(100 * level))}% cluster-bootstrap interval")
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)


def write_sweep(stores: Sequence[str], out: Path, arm: str = ARM, reference: str = REFERENCE,
                planners: Sequence[str] = PLANNERS, resamples: int = 2000, level: float = 0.95,
                seed: int = 0) -> str:
    """Compare the sizes of ``stores`` and write sweep.md, sweep.csv, sweep.json and sweep.png into ``out``;
    returns the Markdown."""
    points, notes = compare_sizes(sweep_cells(stores, arm, reference), arm, reference, planners, resamples,
                                  level, seed)
    out.mkdir(parents=True, exist_ok=True)
    md = sweep_markdown(points, notes, arm, reference, level, resamples, stores)
    (out / "sweep.md").write_text(md)
    rows = flat_rows(points)
    (out / "sweep.csv").write_text(csv_text(rows))
    payload = {"arm": arm, "reference": reference, "level": level, "resamples": resamples, "bootstrap_seed": seed,
               "stores": list(stores), "units": {c.key: c.unit for c in paired_columns()}, "rows": rows,
               "notes": notes}
    (out / "sweep.json").write_text(json.dumps(json_safe(payload), indent=2) + "\n")
    plot_sweep(points, out / "sweep.png", arm, reference, level)
    return md
