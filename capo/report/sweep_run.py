"""``capo sweep run``: the grid of a preset per planner and training-set size, into one store.

Per planner and size ``N`` it runs the preset's grid restricted to the arm and the reference
objective, no baselines, ``train.max_frames=N``: the cells of different sizes differ by their
train config, so they are distinct cells of one store, and ``capo grid`` skips the done ones
(rerun the same command to resume). The shared NLL pretraining of a cell is keyed by
``max_frames`` too and trains on the same ``N``-frame subset. Sizes are absolute (``sizes``)
or fractions of each planner's dataset (``fractions``: ``N = floor(f * min over seeds of the
dataset's frames)``). The full size is *not* run: it is the paper store's own cells
(``max_frames = 0``), which ``capo sweep report`` reads. The datasets are the paper store's
(same collection config, same key): they are hard-linked (or copied) into the sweep's
store, so nothing is collected twice; missing ones are collected first. The grid's diagnose
stage is switched off (``diagnose=True`` keeps it). Every command is printed before it runs.
"""

from __future__ import annotations

import json
import math
import os
import shlex
import shutil
import subprocess
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from capo.report.sweep import ARM, PLANNERS, REFERENCE, dataset_frames

DEFAULT_FRACTIONS = (0.25, 0.5)


def base_overrides(arm: str = ARM, reference: str = REFERENCE, diagnose: bool = False) -> list[str]:
    """The grid overrides every size shares: the two objectives, no baselines, no frontier stage (no diagnose
    stage)."""
    return [f"objectives={json.dumps([reference, arm])}", "baselines=[]", "frontier.cruise_speeds=[]",
            *([] if diagnose else ["diagnose.frames=0"])]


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


def reuse_datasets(cfg: Any, out: Path, paper: Path | None, dry_run: bool = False,
                   reference: str = REFERENCE) -> dict[tuple[str, int], int | None]:
    """Link the paper store's datasets of ``cfg``'s (planner, seed) into ``out``; their frame counts.

    A dataset is identified by its key (scenario, planner spec, collection config), so the
    paper store's file is exactly what ``capo grid`` would collect into ``out``. The
    sidecar goes first, the weights last (their presence means the sidecar is there).
    """
    from capo.grid.cells import dataset_path, make_cell

    frames: dict[tuple[str, int], int | None] = {}
    for planner in cfg.planners:
        for seed in cfg.seeds:
            cell = make_cell(cfg, planner, reference, seed)
            mine = dataset_path(cell, out)
            if not mine.exists() and paper is not None:
                theirs = dataset_path(cell, paper)
                if theirs.exists() and theirs.with_suffix(".json").exists():
                    print(f"# reuse {theirs} -> {mine}", flush=True)
                    if not dry_run:
                        _link_or_copy(theirs.with_suffix(".json"), mine.with_suffix(".json"))
                        _link_or_copy(theirs, mine)
                    frames[(planner, seed)] = dataset_frames(theirs)
                    continue
            frames[(planner, seed)] = dataset_frames(mine) if mine.exists() else None
    return frames


def collect_missing(cfg: Any, out: Path, frames: dict[tuple[str, int], int | None],
                    reference: str = REFERENCE) -> None:
    """Collect (in this process, as ``capo grid``'s first phase would) the datasets still missing."""
    from capo.grid.cells import collect_task, make_cell

    for (planner, seed), n in sorted(frames.items()):
        if n is None:
            print(f"# collect the {planner} dataset of seed {seed} into {out}/datasets", flush=True)
            path = collect_task(make_cell(cfg, planner, reference, seed), str(out))
            frames[(planner, seed)] = dataset_frames(Path(path))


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


def run_sweep(out: Path, paper: Path | None, preset: str = "paper", planners: Sequence[str] = PLANNERS,
              sizes: Sequence[int] = (), fractions: Sequence[float] = DEFAULT_FRACTIONS, workers: int = 2,
              arm: str = ARM, reference: str = REFERENCE, diagnose: bool = False, dry_run: bool = False,
              overrides: Sequence[str] = ()) -> int:
    """Link the datasets, collect the missing ones, run one grid per (planner, size); the exit status."""
    from capo.grid import load_grid_config

    shared = [*base_overrides(arm, reference, diagnose), *overrides]
    cfg = load_grid_config(preset, [*shared, f"planners={json.dumps(list(planners))}"])
    if cfg.train.max_frames:
        print(f"# note: the preset's train.max_frames={cfg.train.max_frames} is replaced by each size", flush=True)
    fractions = () if sizes else tuple(fractions)
    if any(not 0.0 < f < 1.0 for f in fractions):
        raise ValueError("--fractions must lie in (0, 1): the full size is the paper store itself")
    frames = reuse_datasets(cfg, out, paper, dry_run=dry_run, reference=reference)
    if fractions and any(n is None for n in frames.values()):
        if dry_run:
            print("# some datasets are not collected yet: the fractions' sizes are computed after collecting",
                  flush=True)
        else:
            collect_missing(cfg, out, frames, reference)
    commands = []
    for planner in cfg.planners:
        counts = sorted({n for (p, _), n in frames.items() if p == planner and n is not None})
        planned = planner_sizes(frames, planner, sizes, fractions)
        if None in planned:
            print(f"# {planner}: sizes {list(fractions)} of its dataset (unknown until collected)", flush=True)
            continue
        for n in planned:
            if counts and n >= min(counts):  # type: ignore[operator]
                print(f"# warning: {planner} max_frames={n} >= the smallest dataset ({min(counts)} frames): "
                      f"that seed trains on all its frames", flush=True)
            commands.append(grid_command(preset, out, workers, planner, int(n), shared))  # type: ignore[arg-type]
    print(f"# full size: the {reference} and {arm} cells of {paper or '(no paper store given)'} "
          f"(max_frames=0), reused, not run", flush=True)
    for command in commands:
        print(shlex.join(command), flush=True)
        if not dry_run:
            rc = subprocess.call(command)
            if rc:
                print(f"# failed with exit status {rc}; rerun the same sweep command to resume", flush=True)
                return rc
    stores = [str(out)] + ([str(paper)] if paper is not None else [])
    print("# then:", shlex.join(["capo", "sweep", "report", *stores, "--out", str(out)]), flush=True)
    return 0
