"""The grid driver: run every cell not already in the store, write results as cells finish.

Only this process writes the store; workers return :class:`~capo.grid.cells.CellResult`s.
Phase 1 collects one dataset per (planner, seed) with trained cells to run, phase 2 trains the
shared NLL pretrainings (``train.init = "pretrained"``), phase 3 runs the cells.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

from capo.grid.cells import (
    CELL_THREADS,
    Cell,
    CellResult,
    cell_configs,
    collect_task,
    dataset_path,
    pretrain_path,
    pretrain_task,
    run_cell,
    timed,
)
from capo.grid.config import GridConfig
from capo.grid.executors import make_executor
from capo.progress import Progress


@dataclass
class GridSummary:
    cells: int
    skipped: int
    ran: int
    failed: list[str]
    hashes: list[str]
    wall_s: float


def run_grid(cfg: GridConfig, out: Path, executor: str = "local", workers: int = 1, address: str | None = None,
             progress: bool = True, max_cells: int | None = None) -> GridSummary:
    """Run every cell not already done in ``out``'s store.

    ``max_cells`` stops after that many new cells (used to test resumption).
    """
    from capo.store import ResultStore

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    cells = cell_configs(cfg)
    hashes = [c.hash for c in cells]
    with ResultStore(out / "results.sqlite") as store:
        done = store.done_hashes()
        todo = [c for c in cells if c.hash not in done]
        if max_cells is not None:
            todo = todo[:max_cells]
        skipped = sum(h in done for h in hashes)
        failed: list[str] = []
        ex = make_executor(executor, workers, address)
        stages = StageLog(out / "stages.jsonl")
        try:
            with Progress(progress) as bar:
                bar.print(f"[bold]grid[/]: {len(cells)} cells, {skipped} already done (skipped), {len(todo)} to run")
                bar.add("cells", "cells", len(todo))
                bar.add("episodes", "episodes", sum(c.eval.episodes for c in todo))
                trained = [c for c in todo if c.kind == "trained"]
                datasets = {dataset_path(c, out): c for c in trained}
                missing = [c for p, c in datasets.items() if not p.exists()]
                for path, seconds in ex.map_unordered(timed, [(collect_task, c, str(out)) for c in missing]):
                    bar.print(f"  dataset {Path(path).name} ({seconds:.0f} s)")
                    stages.write("collect", path, seconds)
                starts = {pretrain_path(c, out): c for c in trained if c.train.init == "pretrained"}
                missing = [c for p, c in starts.items() if not p.exists()]
                for path, seconds in ex.map_unordered(timed, [(pretrain_task, c, str(out)) for c in missing]):
                    bar.print(f"  pretrained {Path(path).name} ({seconds:.0f} s)")
                    stages.write("pretrain", path, seconds)
                for c in todo:
                    store.mark_running(c.to_dict())
                # Episode progress can only be reported from this process.
                args = [(c, str(out), CELL_THREADS, bar.advancer("episodes")) if ex.in_process else (c, str(out))
                        for c in todo]
                for result in ex.map_unordered(run_cell, args):
                    _record(store, result, failed)
                    stages.write("train", result.cell.label, result.train_s, cell=result.cell)
                    stages.write("eval", result.cell.label, result.eval_s, cell=result.cell)
                    _report_cell(bar, result, counted_episodes=ex.in_process)
        finally:
            ex.close()
    return GridSummary(len(cells), skipped, len(todo), failed, hashes, time.perf_counter() - start)


class StageLog:
    """Appends one JSON line per finished stage (collect, pretrain, train, eval) with its wall time [s]:
    what ``benchmarks/grid.py`` breaks the grid's time down by."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def write(self, stage: str, what: str, seconds: float, cell: Cell | None = None) -> None:
        entry: dict[str, Any] = {"stage": stage, "what": what if cell is not None else Path(what).name,
                                 "wall_s": round(seconds, 3)}
        if cell is not None:
            entry.update(planner=cell.planner, objective=cell.objective, seed=cell.seed, kind=cell.kind)
        else:
            entry["planner"] = Path(what).name.split("-")[0]
        with self.path.open("a") as f:
            f.write(json.dumps(entry) + "\n")


def _record(store: Any, result: CellResult, failed: list[str]) -> None:
    config = result.cell.to_dict()
    if result.error is None:
        store.finish(config, result.rows, result.train_log, result.artifacts, result.wall_s)
    else:
        store.mark_failed(config, result.error)
        failed.append(f"{result.cell.label}: {result.error.strip().splitlines()[-1]}")


def _report_cell(bar: Progress, result: CellResult, counted_episodes: bool) -> None:
    bar.advance("cells")
    if not counted_episodes:
        bar.advance("episodes", result.cell.eval.episodes)
    if result.error:
        bar.print(f"  [red]failed[/] {result.cell.label}")
    else:
        coll = sum(r["outcome"] == "collision" for r in result.rows)
        bar.print(f"  done {result.cell.label}: {coll} collisions in {len(result.rows)} episodes "
                  f"({result.wall_s:.0f} s)")


def report_grid(out: Path, hashes: Sequence[str] | None = None) -> Any:
    """Build the report of a results directory (restricted to ``hashes`` if given).

    The done cells' training logs go with it: the report's weight statistics and
    degenerate rows (:func:`capo.report.weight_summary`).
    """
    from capo.report import build_report
    from capo.store import ResultStore

    with ResultStore(Path(out) / "results.sqlite") as store:
        rows = store.episodes()
        runs = store.runs(status="done")
        if hashes is not None:
            keep = set(hashes)
            rows = [r for r in rows if r["cell_hash"] in keep]
            runs = [r for r in runs if r["cell_hash"] in keep]
        train_logs = {r["cell_hash"]: store.train_log(r["cell_hash"]) for r in runs}
    return build_report(rows, runs=runs, train_logs=train_logs)


__all__ = ["GridSummary", "run_grid", "report_grid"]
