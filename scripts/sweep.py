"""Training-set size sweep (issue 11): ``cf_max`` against ``nll`` per planner at several data sizes.

    python scripts/sweep.py run [--out results/sweep] [--paper results/paper] [--preset paper]
        [--fractions 0.25 0.5 | --sizes N ...] [--planners idm stopper mpc] [--workers 2]
        [--dry-run] [--set field=value ...]
    python scripts/sweep.py report STORE... --out DIR [--arm cf_max] [--reference nll]
        [--planners idm stopper mpc] [--resamples 2000] [--level 0.95]

``run`` runs, per planner and size ``N``, the grid of the preset restricted to the two
objectives, no baselines, ``train.max_frames=N`` into one store (``--out``): the cells of
different sizes differ by their train config, so they are distinct cells of that store,
and ``capo grid`` skips the done ones (rerun the same command to resume). The shared NLL
pretraining of a cell is keyed by ``max_frames`` too and trains on the same ``N``-frame
subset (``capo.grid.cells.pretrain_task`` passes the cell's train config, whose
``max_frames`` :func:`capo.train.train` applies with the train seed). Sizes are either
absolute (``--sizes``) or fractions of each planner's dataset (``--fractions``, default
1/4 and 1/2: ``N = floor(f * min over seeds of the dataset's frames)``). The full size is
*not* run: it is the paper store's own ``nll`` and ``cf_max`` cells (``max_frames = 0``),
which ``report`` reads. The datasets are the paper store's (same collection config, same
key): ``run`` hard-links (or copies) them into ``--out/datasets`` when they are there,
so nothing is collected twice; missing ones are collected first. The diagnose stage of
the grid (when the working tree has one) is switched off for the sweep (``--diagnose``
keeps it). Every command is printed before it runs.

``report`` reads any number of stores (read-only), groups the done cells by (planner,
size), objective and training seed, where the size is ``train.max_frames`` or, for
``max_frames = 0``, the full dataset (its actual frame count, from the dataset's sidecar),
and compares the arm with the reference on the paired test episodes of each group with
:mod:`capo.stats`, as ``capo.report`` does: per test episode the difference averaged over
the common training seeds, a two-level cluster bootstrap interval (episodes with all
their seeds x seeds), the exact sign-flip test for collisions, success and timeouts, the
paired t-test for speed. It writes ``sweep.md``, ``sweep.csv``, ``sweep.json`` and
``sweep.png`` (the collision difference with its interval against training frames, one
line per planner). Missing cells (a planner, the full size, an arm, a seed) are reported
as missing, never filled in. A cell present in two stores (same hash) is counted once.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import io
import json
import math
import os
import shlex
import shutil
import sqlite3
import subprocess
import sys
from collections import defaultdict
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from capo.report import PairedQuantity, format_p, json_safe, paired_quantities
from capo.stats import PairedTest, pair_arms, paired_test

ARM, REFERENCE = "cf_max", "nll"
PLANNERS = ("idm", "stopper", "mpc")
DEFAULT_FRACTIONS = (0.25, 0.5)
# Fields of a cell config that may differ between the cells of one planner's sweep.
_VARYING = {("seed",), ("objective",), ("objective_options",), ("collect", "seed"), ("train", "seed"),
            ("train", "max_frames")}


# ----------------------------------------------------------------------------- run

def _base_overrides(arm: str, reference: str) -> list[str]:
    return [f"objectives={json.dumps([reference, arm])}", "baselines=[]"]


def _has_diagnose() -> bool:
    from capo.grid.config import GridConfig

    return any(f.name == "diagnose" for f in dataclasses.fields(GridConfig))


def _dataset_frames(path: Path) -> int | None:
    """Frames of a dataset from its JSON sidecar (None when absent or unreadable)."""
    sidecar = Path(path).with_suffix(".json")
    try:
        return int(json.loads(sidecar.read_text())["frames"])
    except (OSError, KeyError, TypeError, ValueError):
        return None


def _link_or_copy(src: Path, dst: Path) -> None:
    dst.parent.mkdir(parents=True, exist_ok=True)
    tmp = dst.with_name(dst.name + ".partial")
    if tmp.exists():
        tmp.unlink()
    try:
        os.link(src, tmp)  # datasets are never rewritten in place (tmp + replace), so a link is safe
    except OSError:
        shutil.copy2(src, tmp)
    tmp.replace(dst)


def reuse_datasets(cfg: Any, out: Path, paper: Path | None, dry_run: bool = False) -> dict[tuple[str, int], int | None]:
    """Link the paper store's datasets of ``cfg``'s (planner, seed) into ``out``; their frame counts.

    A dataset is identified by its key (scenario, planner spec, collection config), so the
    paper store's file is exactly what ``capo grid`` would collect into ``out``. The
    sidecar goes first, the weights last (their presence means the sidecar is there).
    """
    from capo.grid.cells import dataset_path, make_cell

    frames: dict[tuple[str, int], int | None] = {}
    for planner in cfg.planners:
        for seed in cfg.seeds:
            cell = make_cell(cfg, planner, REFERENCE, seed)
            mine = dataset_path(cell, out)
            if not mine.exists() and paper is not None:
                theirs = dataset_path(cell, paper)
                if theirs.exists() and theirs.with_suffix(".json").exists():
                    print(f"# reuse {theirs} -> {mine}", flush=True)
                    if not dry_run:
                        _link_or_copy(theirs.with_suffix(".json"), mine.with_suffix(".json"))
                        _link_or_copy(theirs, mine)
                    frames[(planner, seed)] = _dataset_frames(theirs)
                    continue
            frames[(planner, seed)] = _dataset_frames(mine) if mine.exists() else None
    return frames


def collect_missing(cfg: Any, out: Path, frames: dict[tuple[str, int], int | None]) -> None:
    """Collect (in this process, as ``capo grid``'s first phase would) the datasets still missing."""
    from capo.grid.cells import collect_task, make_cell

    for (planner, seed), n in sorted(frames.items()):
        if n is None:
            print(f"# collect the {planner} dataset of seed {seed} into {out}/datasets", flush=True)
            path = collect_task(make_cell(cfg, planner, REFERENCE, seed), str(out))
            frames[(planner, seed)] = _dataset_frames(Path(path))


def planner_sizes(frames: Mapping[tuple[str, int], int | None], planner: str, sizes: Sequence[int],
                  fractions: Sequence[float]) -> list[int | None]:
    """The ``max_frames`` values of a planner: absolute ``sizes``, or ``fractions`` of its smallest dataset."""
    if sizes:
        return sorted(set(int(n) for n in sizes))
    counts = [n for (p, _), n in frames.items() if p == planner]
    if not counts or any(n is None for n in counts):
        return [None for _ in fractions]
    return sorted({max(1, int(math.floor(f * min(counts)))) for f in fractions})


def grid_command(preset: str, out: Path, workers: int, planner: str, max_frames: int,
                 overrides: Sequence[str]) -> list[str]:
    """The ``capo grid`` call of one (planner, size); ``overrides`` start after ``--workers N``."""
    return [sys.executable, "-m", "capo.cli", "grid", "--preset", preset, "--out", str(out), "--workers", str(workers),
            f"planners={json.dumps([planner])}", *overrides, f"train.max_frames={max_frames}"]


def cmd_run(args: argparse.Namespace) -> int:
    from capo.grid import load_grid_config

    out = Path(args.out)
    paper = Path(args.paper) if args.paper else None
    overrides = _base_overrides(args.arm, args.reference)
    if not args.diagnose and _has_diagnose():
        overrides.append("diagnose.frames=0")
    overrides += list(args.set)
    cfg = load_grid_config(args.preset, [*overrides, f"planners={json.dumps(list(args.planners))}"])
    if cfg.train.max_frames:
        print(f"# note: the preset's train.max_frames={cfg.train.max_frames} is replaced by each size", flush=True)
    fractions = () if args.sizes else tuple(args.fractions)
    if any(not 0.0 < f < 1.0 for f in fractions):
        raise SystemExit("--fractions must lie in (0, 1): the full size is the paper store itself")
    frames = reuse_datasets(cfg, out, paper, dry_run=args.dry_run)
    if fractions and any(n is None for n in frames.values()):
        if args.dry_run:
            print("# some datasets are not collected yet: the fractions' sizes are computed after collecting",
                  flush=True)
        else:
            collect_missing(cfg, out, frames)
    commands = []
    for planner in cfg.planners:
        counts = sorted({n for (p, _), n in frames.items() if p == planner and n is not None})
        sizes = planner_sizes(frames, planner, args.sizes, fractions)
        if None in sizes:
            print(f"# {planner}: sizes {list(fractions)} of its dataset (unknown until collected)", flush=True)
            continue
        for n in sizes:
            if counts and n >= min(counts):
                print(f"# warning: {planner} max_frames={n} >= the smallest dataset ({min(counts)} frames): "
                      f"that seed trains on all its frames", flush=True)
            commands.append(grid_command(args.preset, out, args.workers, planner, n, overrides))
    print(f"# full size: the {args.reference} and {args.arm} cells of {paper or '(no paper store given)'} "
          f"(max_frames=0), reused, not run", flush=True)
    for command in commands:
        print(shlex.join(command), flush=True)
        if not args.dry_run:
            rc = subprocess.call(command)
            if rc:
                print(f"# failed with exit status {rc}; rerun the same sweep command to resume", flush=True)
                return rc
    stores = [str(out)] + ([str(paper)] if paper is not None else [])
    print("# then:", shlex.join([sys.executable, __file__, "report", *stores, "--out", str(out)]), flush=True)
    return 0


# ----------------------------------------------------------------------------- reading stores

@dataclass
class StoredCell:
    """A done cell of one of the stores: its config, episode rows and dataset frame count."""

    store: str
    hash: str
    config: dict[str, Any]
    rows: list[dict[str, Any]]
    dataset_frames: int | None

    @property
    def planner(self) -> str:
        return str(self.config["planner"])

    @property
    def objective(self) -> str:
        return str(self.config["objective"])

    @property
    def seed(self) -> int:
        return int(self.config["seed"])

    @property
    def max_frames(self) -> int:
        return int(self.config.get("train", {}).get("max_frames", 0) or 0)

    @property
    def frames(self) -> int | None:
        """Frames the cell trained on (before the held-out split): the subset, or the whole dataset."""
        n = self.dataset_frames
        if self.max_frames == 0:
            return n
        return self.max_frames if n is None else min(self.max_frames, n)


def store_file(path: str | Path) -> Path:
    p = Path(path)
    return p / "results.sqlite" if p.is_dir() else p


def _connect_read_only(path: Path) -> sqlite3.Connection:
    if not path.exists():
        raise FileNotFoundError(f"{path}: no result store")
    conn = sqlite3.connect(f"{path.resolve().as_uri()}?mode=ro", uri=True, timeout=30.0)
    conn.row_factory = sqlite3.Row
    return conn


def _dataset_frames_of(config: Mapping[str, Any], artifact: str | None, root: Path) -> int | None:
    if artifact:
        n = _dataset_frames(Path(artifact))
        if n is not None:
            return n
    try:  # the dataset this config would use under the store's own directory
        from capo.data import CollectConfig, dataset_key
        from capo.scenarios import scenario_config

        key = dataset_key(scenario_config(config["scenario"], "train"), config["planner_spec"],
                          CollectConfig(**config["collect"]))
    except (KeyError, TypeError, ValueError):
        return None
    return _dataset_frames(root / "datasets" / f"{config['planner']}-{key}.safetensors")


def read_store(path: str | Path, objectives: Sequence[str]) -> list[StoredCell]:
    """The done trained cells of ``objectives`` in a store, opened read-only (a running grid may write it)."""
    file = store_file(path)
    conn = _connect_read_only(file)
    try:
        marks = ", ".join("?" * len(objectives))
        runs = conn.execute(f"SELECT cell_hash, config_json FROM runs WHERE status = 'done' AND objective IN ({marks})",
                            list(objectives)).fetchall()
        art = {r["cell_hash"]: r["path"] for r in conn.execute("SELECT cell_hash, path FROM artifacts "
                                                                 "WHERE kind = 'dataset'")}
        rows: dict[str, list[dict[str, Any]]] = defaultdict(list)
        for r in conn.execute(f"SELECT e.* FROM episodes e JOIN runs r USING (cell_hash) WHERE r.status = 'done' "
                              f"AND r.objective IN ({marks}) ORDER BY e.cell_hash, e.episode_seed", list(objectives)):
            rows[r["cell_hash"]].append(dict(r))
    finally:
        conn.close()
    out = []
    for r in runs:
        config = json.loads(r["config_json"])
        if config.get("kind", "trained") != "trained":
            continue
        out.append(StoredCell(str(path), r["cell_hash"], config, rows.get(r["cell_hash"], []),
                              _dataset_frames_of(config, art.get(r["cell_hash"]), file.parent)))
    return out


# ----------------------------------------------------------------------------- the comparison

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
    episodes: int = 0
    seeds: int = 0
    unpaired: int = 0
    tests: dict[str, PairedTest] = field(default_factory=dict)
    stores: tuple[str, ...] = ()

    @property
    def full(self) -> bool:
        return self.max_frames == 0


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
    flat = [_flatten(c.config) for c in cells]
    keys = sorted(set().union(*flat)) if flat else []
    out = []
    for key in keys:
        if key in _VARYING:
            continue
        values = {repr(f.get(key)) for f in flat}
        if len(values) > 1:
            out.append(f"{'.'.join(key)} ({', '.join(sorted(values))})")
    return out


def _arm(cells: Sequence[StoredCell], q: PairedQuantity) -> dict[tuple[int, int], float]:
    return {(c.seed, int(r["episode_seed"])): q.value(r) for c in cells for r in c.rows}


def compare(cells: Sequence[StoredCell], arm: str = ARM, reference: str = REFERENCE,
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
    counts = [c.frames for c in group if c.frames is not None]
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
    outcome = None
    for q in paired_quantities():
        pairing = pair_arms(_arm(mine, q), _arm(ref, q))
        if outcome is None and q.binary:
            outcome = pairing
        point.tests[q.name] = paired_test(q.name, pairing.x, pairing.y, binary=q.binary, dropped=pairing.dropped,
                                          resamples=resamples, level=level, seed=seed)
    assert outcome is not None
    point.episodes, point.seeds, point.unpaired = len(outcome.episodes), len(outcome.seeds), outcome.dropped
    if outcome.dropped_seeds:
        notes.append(f"{label}: training seeds {', '.join(map(str, outcome.dropped_seeds))} lack one arm "
                     f"(missing) and were left out of the pairing.")
    if outcome.dropped:
        notes.append(f"{label}: {outcome.dropped} test episodes without a partner were dropped; "
                     f"{point.episodes} paired.")
    if not point.episodes:
        point.status = "missing: no paired episodes"
        point.tests = {}
    return point


# ----------------------------------------------------------------------------- outputs

_TEST_KEYS = ("diff", "ci_low", "ci_high", "p_value", "test", "unit", "mean", "reference_mean", "b", "c")


def _test_fields(t: PairedTest | None, q: PairedQuantity) -> dict[str, Any]:
    if t is None:
        return {k: float("nan") for k in _TEST_KEYS} | {"test": "", "unit": q.unit}
    return {"diff": q.scale * t.diff, "ci_low": q.scale * t.ci_low, "ci_high": q.scale * t.ci_high,
            "p_value": t.p_value, "test": t.test, "unit": q.unit, "mean": q.scale * t.mean,
            "reference_mean": q.scale * t.reference_mean, "b": t.b, "c": t.c}


def flat_rows(points: Sequence[SizePoint]) -> list[dict[str, Any]]:
    """One dict per (planner, size), differences in printed units (pp for outcomes, m/s for speed)."""
    full = {p.planner: p.frames for p in points if p.full}
    out = []
    for p in points:
        ref_frames = full.get(p.planner, float("nan"))
        row: dict[str, Any] = {
            "planner": p.planner, "max_frames": p.max_frames, "size": "full" if p.full else str(p.max_frames),
            "frames": p.frames, "frames_min": p.frames_min, "frames_max": p.frames_max,
            "fraction_of_full": p.frames / ref_frames if math.isfinite(ref_frames) and ref_frames else float("nan"),
            "status": p.status, "arm_seeds": " ".join(map(str, p.arm_seeds)),
            "reference_seeds": " ".join(map(str, p.reference_seeds)), "paired_episodes": p.episodes,
            "paired_seeds": p.seeds, "unpaired_episodes": p.unpaired, "stores": " ".join(p.stores)}
        for q in paired_quantities():
            row.update({f"{q.name}_{k}": v for k, v in _test_fields(p.tests.get(q.name), q).items()})
        out.append(row)
    return out


def _fmt(x: Any, digits: int, signed: bool = True) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "n/a"
    return f"{x:+.{digits}f}" if signed else f"{x:.{digits}f}"


def _frames_text(row: Mapping[str, Any]) -> str:
    if not math.isfinite(row["frames"]):
        return "unknown"
    text = f"{row['frames']:.0f}"
    if row["frames_min"] is not None and row["frames_min"] != row["frames_max"]:
        text += f" ({row['frames_min']}–{row['frames_max']})"
    return text


def to_markdown(points: Sequence[SizePoint], notes: Sequence[str], arm: str, reference: str, level: float,
                resamples: int, stores: Sequence[str]) -> str:
    pct = int(round(100 * level))
    quantities = paired_quantities()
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
             f"Both arms start from the shared NLL pretraining of their size (trained on the same frames).", ""]
    header = ["Planner", "Size", "Frames", "Seeds", "Episodes"]
    for q in quantities:
        header += [f"Δ {q.label} {q.unit} [{pct}% CI]", "p"]
    lines += ["| " + " | ".join(header) + " |", "|" + "---|" * 2 + "---:|" * (len(header) - 2)]
    for row in flat_rows(points):
        cells = [row["planner"], row["size"], _frames_text(row)]
        if row["status"] != "ok":
            cells += [row["arm_seeds"] or "–", "–"] + [row["status"], ""] * len(quantities)
        else:
            cells += [str(row["paired_seeds"]), str(row["paired_episodes"])]
            for q in quantities:
                d = q.digits
                cells += [f"{_fmt(row[f'{q.name}_diff'], d)} [{_fmt(row[f'{q.name}_ci_low'], d)}, "
                          f"{_fmt(row[f'{q.name}_ci_high'], d)}]", format_p(row[f"{q.name}_p_value"])]
        lines.append("| " + " | ".join(cells) + " |")
    if notes:
        lines += ["", "Notes:", ""] + [f"- {n}" for n in notes]
    return "\n".join(lines) + "\n"


def to_csv(points: Sequence[SizePoint]) -> str:
    rows = flat_rows(points)
    buf = io.StringIO()
    if rows:
        writer = csv.DictWriter(buf, fieldnames=list(rows[0]), lineterminator="\n")
        writer.writeheader()
        writer.writerows(rows)
    return buf.getvalue()


def plot(points: Sequence[SizePoint], path: Path, arm: str, reference: str, level: float) -> None:
    """Collision difference (pp) with its interval against training frames, one line per planner."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6.4, 4.2), layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    planners = list(dict.fromkeys(p.planner for p in points))
    drawn = 0
    for i, planner in enumerate(planners):
        pts = [p for p in points if p.planner == planner and "collision" in p.tests and math.isfinite(p.frames)]
        pts.sort(key=lambda p: p.frames)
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


def cmd_report(args: argparse.Namespace) -> int:
    cells: list[StoredCell] = []
    for store in args.stores:
        cells += read_store(store, [args.arm, args.reference])
    points, notes = compare(cells, args.arm, args.reference, args.planners, args.resamples, args.level, args.seed)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    md = to_markdown(points, notes, args.arm, args.reference, args.level, args.resamples, args.stores)
    (out / "sweep.md").write_text(md)
    (out / "sweep.csv").write_text(to_csv(points))
    payload = {"arm": args.arm, "reference": args.reference, "level": args.level, "resamples": args.resamples,
               "bootstrap_seed": args.seed, "stores": list(args.stores),
               "units": {q.name: q.unit for q in paired_quantities()}, "rows": flat_rows(points), "notes": notes}
    (out / "sweep.json").write_text(json.dumps(json_safe(payload), indent=2) + "\n")
    plot(points, out / "sweep.png", args.arm, args.reference, args.level)
    print(md)
    print(f"wrote {out}/sweep.md, sweep.csv, sweep.json, sweep.png")
    return 0


# ----------------------------------------------------------------------------- CLI

def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawTextHelpFormatter)
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser("run", help="run the grid per planner and size into one store")
    r.add_argument("--out", default="results/sweep", help="the sweep's store directory")
    r.add_argument("--paper", default="results/paper", help="the full-size store whose datasets are reused ('' = none)")
    r.add_argument("--preset", default="paper")
    r.add_argument("--planners", nargs="+", default=list(PLANNERS))
    r.add_argument("--sizes", nargs="+", type=int, default=[], help="absolute max_frames values")
    r.add_argument("--fractions", nargs="+", type=float, default=list(DEFAULT_FRACTIONS),
                   help="fractions of each planner's smallest dataset (ignored with --sizes)")
    r.add_argument("--workers", type=int, default=2)
    r.add_argument("--arm", default=ARM)
    r.add_argument("--reference", default=REFERENCE)
    r.add_argument("--diagnose", action="store_true", help="keep the grid's diagnose stage")
    r.add_argument("--dry-run", action="store_true", help="print the commands, run and link nothing")
    r.add_argument("--set", nargs="*", default=[], metavar="field=value", help="more grid overrides")
    r.set_defaults(func=cmd_run)
    s = sub.add_parser("report", help="the size table and plot from one or more stores")
    s.add_argument("stores", nargs="+", help="store directories (or results.sqlite files)")
    s.add_argument("--out", required=True)
    s.add_argument("--arm", default=ARM)
    s.add_argument("--reference", default=REFERENCE)
    s.add_argument("--planners", nargs="+", default=list(PLANNERS), help="expected planners (missing ones are listed)")
    s.add_argument("--resamples", type=int, default=2000)
    s.add_argument("--level", type=float, default=0.95)
    s.add_argument("--seed", type=int, default=0, help="bootstrap seed")
    s.set_defaults(func=cmd_report)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = parser().parse_args(argv)
    return int(args.func(args))


if __name__ == "__main__":
    raise SystemExit(main())
