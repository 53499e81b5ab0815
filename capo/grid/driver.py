"""The grid driver: run every cell not already in the store, write results as cells finish.

Only this process writes the store; workers return :class:`~capo.grid.cells.CellResult`s.
Phase 1 collects one dataset per (planner, seed) with trained cells to run, phase 2 trains the
shared NLL pretrainings (``train.init = "pretrained"``), phase 3 runs the cells. Phase 4, the
*diagnose stage* (``[diagnose] frames > 0``), scores every done cell of the grid that has no
diagnosis with the current settings open-loop on held-out frames (:mod:`capo.diagnose`) and
stores the metrics in the store's ``diagnostics`` table; a rerun on a finished store runs
only the missing diagnoses. Phase 5, the *frontier stage* (``[frontier] cruise_speeds``), reruns
the chosen done cells' test episodes at other cruise speeds and test-time K
(:mod:`capo.grid.frontier_stage`); a rerun measures only the missing points.
"""

from __future__ import annotations

import json
import time
import traceback
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Callable, Iterator, Sequence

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
from capo.grid.executors import TaskFailure, make_executor, report_progress, report_stage
from capo.grid.frontier_stage import run_frontier_stage
from capo.progress import Progress


@dataclass
class GridSummary:
    cells: int
    skipped: int
    ran: int
    failed: list[str]  # "label: error" of the cells that failed (a crash, the time limit, an exception)
    hashes: list[str]
    wall_s: float
    diagnosed: int = 0  # cells diagnosed by this run (the diagnose stage)
    diagnose_failed: list[str] = field(default_factory=list)  # "label: error" of failed diagnoses
    frontier_points: int = 0  # frontier points measured by this run (the frontier stage)
    frontier_failed: list[str] = field(default_factory=list)  # "point: error" of failed frontier points


def run_grid(cfg: GridConfig, out: Path, executor: str = "local", workers: int = 1, address: str | None = None,
             progress: bool = True, max_cells: int | None = None) -> GridSummary:
    """Run every cell not already done in ``out``'s store.

    Every task runs in a worker process (``workers=0``: in this one) under the time limit
    ``cfg.cell_timeout_s``; a task past it, or whose worker dies, fails its cells (recorded as
    failed, so the next run retries them) and the others go on. ``max_cells`` stops after that
    many new cells (used to test resumption).
    """
    from capo.store import ResultStore

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    cells = cell_configs(cfg)
    hashes = [c.hash for c in cells]
    limit = cfg.cell_timeout_s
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
                blocked: dict[str, str] = {}  # cell hash -> the error of the collection / pretraining it needs
                for stage, task, path_of in (("collect", collect_stage_task, dataset_path),
                                             ("pretrain", pretrain_stage_task, pretrain_path)):
                    needs = [c for c in trained if c.hash not in blocked
                             and (stage == "collect" or c.train.init == "pretrained")]
                    for path, seconds, error, users in _shared_tasks(ex, stage, task, path_of, needs, out, limit):
                        if error is None:
                            bar.print(f"  {'dataset' if stage == 'collect' else 'pretrained'} {Path(path).name} "
                                      f"({seconds:.0f} s)")
                            stages.write(stage, path, seconds)
                            continue
                        bar.print(f"  [red]{stage} failed[/] for {len(users)} cells: {_last_line(error)}")
                        blocked.update((c.hash, error) for c in users)
                for c in todo:
                    store.mark_running(c.to_dict())
                for c in (c for c in todo if c.hash in blocked):
                    _record(store, CellResult(c, [], error=blocked[c.hash]), failed, bar)
                runnable = [c for c in todo if c.hash not in blocked]
                for i, outcome in ex.map_unordered(cell_task, [(c, str(out)) for c in runnable], limit,
                                                   on_progress=bar.advancer("episodes")):
                    result = outcome if isinstance(outcome, CellResult) else CellResult(
                        runnable[i], [], error=failure_text(outcome, runnable[i], _first_stage(runnable[i])))
                    _record(store, result, failed, bar)
                    if result.error is None:
                        stages.write("train", result.cell.label, result.train_s, cell=result.cell)
                        stages.write("eval", result.cell.label, result.eval_s, cell=result.cell)
                diagnosed, diagnose_failed = _diagnose_stage(cfg, cells, store, ex, out, bar, stages)
                measured, frontier_failed = run_frontier_stage(cfg, cells, store, ex, out, bar, stages)
        finally:
            ex.close()
    return GridSummary(len(cells), skipped, len(todo), failed, hashes, time.perf_counter() - start, diagnosed,
                       diagnose_failed, measured, frontier_failed)


# ----------------------------------------------------------------------------- tasks and their failures

def collect_stage_task(cell: Cell, root: str) -> tuple[str, float]:
    """:func:`~capo.grid.cells.collect_task` in a worker: (data set path, seconds)."""
    report_stage("collect")
    return timed(collect_task, cell, root)


def pretrain_stage_task(cell: Cell, root: str) -> tuple[str, float]:
    """:func:`~capo.grid.cells.pretrain_task` in a worker: (pretraining path, seconds)."""
    report_stage("pretrain")
    return timed(pretrain_task, cell, root)


def cell_task(cell: Cell, root: str) -> CellResult:
    """:func:`~capo.grid.cells.run_cell` in a worker, its stage and finished episodes reported to the driver."""
    report_stage(_first_stage(cell))
    return run_cell(cell, root, CELL_THREADS, on_episode_done=report_progress, on_stage=report_stage)


def _first_stage(cell: Cell) -> str:
    return "train" if cell.kind == "trained" else "eval"


def describe_plugins(cell: Cell, stage: str, predictor: bool = True) -> str:
    """The plugins ``stage`` of ``cell`` runs, e.g. ``"planner 'idm', objective 'nll', scenario 'jaywalk'"``;
    ``predictor=False`` for a task of the planner alone (its diagnostic frames)."""
    from capo.plugin_info import model_family, pretrain_objective

    what = f"planner {cell.planner!r}"
    if stage == "pretrain":
        family = model_family(cell.objective)
        what += f", predictor {family!r} pretrained with objective {pretrain_objective(family)!r}"
    elif predictor and stage != "collect":
        what += f", {'predictor' if cell.kind == 'baseline' else 'objective'} {cell.objective!r}"
    return f"{what}, scenario {cell.scenario!r}"


def failure_text(failure: TaskFailure, cell: Cell, stage: str, predictor: bool = True) -> str:
    """The stored error of a task of ``cell`` that gave nothing back (``stage``: where it started; the
    stage it last reported wins); its last line names the stage and the plugins."""
    stage = failure.stage or stage
    how = f"raised {failure.message}" if failure.reason == "raised" else failure.message
    line = f"the {stage} stage of {describe_plugins(cell, stage, predictor)} {how}"
    return f"{failure.detail.rstrip()}\n{line}" if failure.detail else line


def _last_line(error: str) -> str:
    return error.strip().splitlines()[-1]


def _shared_tasks(ex: Any, stage: str, task: Callable[[Cell, str], tuple[str, float]],
                  path_of: Callable[[Cell, Path], Path], cells: Sequence[Cell], out: Path,
                  limit: float) -> Iterator[tuple[str, float, str | None, list[Cell]]]:
    """Run ``task`` once per missing file ``path_of(cell)`` (shared by several cells); yield
    (path, seconds, error or None, the cells that need it) as they finish."""
    users: dict[Path, list[Cell]] = {}
    for c in cells:
        users.setdefault(path_of(c, out), []).append(c)
    missing = [group for path, group in users.items() if not path.exists()]
    for i, outcome in ex.map_unordered(task, [(group[0], str(out)) for group in missing], limit):
        first = missing[i][0]
        if isinstance(outcome, TaskFailure):
            error = failure_text(outcome, first, stage)
            yield str(path_of(first, out)), 0.0, error, missing[i]
        else:
            path, seconds = outcome
            yield path, seconds, None, missing[i]


# ----------------------------------------------------------------------------- the diagnose stage

def diagnose_settings(cfg: GridConfig) -> dict[str, Any]:
    """What a stored diagnosis was computed with; a diagnosis with other settings is computed again."""
    return asdict(cfg.diagnose)


@dataclass
class DiagnosisResult:
    """One diagnose task's outcome (a worker returns it; the driver writes the store)."""

    cell: Cell
    metrics: dict[str, Any] | None
    wall_s: float
    error: str | None = None


def diagnose_frames_task(cell: Cell, root: str, frames: int, seed: int,
                         batch_episodes: int = 16) -> tuple[str, float, str | None]:
    """Record (or load) the diagnostic frames and oracle weights of ``cell``'s planner, cached in ``root/diagnose``.

    Returns (planner, seconds, error); never raises.
    """
    report_stage("diagnose")
    start = time.perf_counter()
    try:
        import torch

        from capo.diagnose import DiagnoseConfig, diagnostic_frames
        from capo.registry import planner_from_spec
        from capo.scenarios import scenario_config

        torch.set_num_threads(CELL_THREADS)
        diagnostic_frames(scenario_config(cell.scenario, "test"), planner_from_spec(cell.planner_spec), frames,
                          seed=seed, root=Path(root) / "diagnose", planner_spec=cell.planner_spec,
                          diag=DiagnoseConfig(batch_episodes=batch_episodes))
        return cell.planner, time.perf_counter() - start, None
    except Exception:  # noqa: BLE001 - recorded for the planner's cells, never ends the grid
        return cell.planner, time.perf_counter() - start, traceback.format_exc()


def diagnose_cell_task(cell: Cell, root: str, frames: int, seed: int, checkpoint: str | None,
                       collect: Any, batch_episodes: int = 16) -> DiagnosisResult:
    """:func:`capo.diagnose.diagnose_model` of one done cell: its checkpoint (trained) or its baseline
    predictor (constant velocity with its spread fitted on the planner's training data set
    ``collect``, the grid's first seed's). Never raises: a failure comes back as ``error``."""
    report_stage("diagnose")
    start = time.perf_counter()
    try:
        import torch

        from capo.diagnose import DiagnoseConfig, diagnose_model
        from capo.predictors.build import build_predictor
        from capo.registry import planner_from_spec
        from capo.scenarios import scenario_config

        torch.set_num_threads(CELL_THREADS)
        if cell.kind == "trained":
            if checkpoint is None:
                raise FileNotFoundError(f"{cell.label}: the store records no checkpoint artifact")
            model = build_predictor(checkpoint, scenario_config(cell.scenario, "test"), seed=cell.seed)
        else:
            model = build_predictor(cell.objective, scenario_config(cell.scenario, "test"), seed=cell.seed)
        planner = planner_from_spec(cell.planner_spec)
        metrics = diagnose_model(planner, cell.planner_spec, model, cell.scenario, root, n_frames=frames, seed=seed,
                                 collect=collect, diag=DiagnoseConfig(batch_episodes=batch_episodes))
        return DiagnosisResult(cell, metrics.as_dict(), time.perf_counter() - start)
    except Exception:  # noqa: BLE001 - one failing diagnosis must not end the grid; it is recorded
        return DiagnosisResult(cell, None, time.perf_counter() - start, traceback.format_exc())


def _diagnose_stage(cfg: GridConfig, cells: Sequence[Cell], store: Any, ex: Any, out: Path, bar: Progress,
                    stages: StageLog) -> tuple[int, list[str]]:
    """Diagnose every done cell of ``cells`` without a diagnosis of the current settings; (done, failures)."""
    n = cfg.diagnose.frames
    if n <= 0:
        return 0, []
    settings, batch = diagnose_settings(cfg), cfg.diagnose.batch_episodes
    done, have = store.done_hashes(), store.diagnostics(settings=settings)
    todo = [c for c in cells if c.hash in done and c.hash not in have]
    if not todo:
        return 0, []
    bar.print(f"[bold]diagnose[/]: {len(todo)} cells without open-loop diagnostics ({n} frames per planner)")
    bar.add("diagnose", "diagnoses", len(todo))
    failures: list[str] = []
    first = {}
    for c in todo:
        first.setdefault(c.planner, c)
    frame_errors: dict[str, str] = {}
    firsts = list(first.values())
    for i, outcome in ex.map_unordered(diagnose_frames_task, [(c, str(out), n, cfg.diagnose.seed, batch)
                                                              for c in firsts], cfg.cell_timeout_s):
        if isinstance(outcome, TaskFailure):
            outcome = (firsts[i].planner, 0.0, failure_text(outcome, firsts[i], "diagnose", predictor=False))
        planner, seconds, error = outcome
        stages.write("diagnose", f"{planner} frames", seconds, planner=planner)
        if error is not None:
            frame_errors[planner] = error
            bar.print(f"  [red]diagnostic frames failed[/] for {planner}: {error.strip().splitlines()[-1]}")
        else:
            bar.print(f"  diagnostic frames of {planner} ({seconds:.0f} s)")
    collect = replace(cfg.collect, seed=cfg.seeds[0])
    args = []
    for c in todo:
        if c.planner in frame_errors:
            result = DiagnosisResult(c, None, 0.0, frame_errors[c.planner])
            _record_diagnosis(store, result, settings, failures, bar)
            continue
        ckpt = store.artifacts(c.hash).get("checkpoint", {}).get("path") if c.kind == "trained" else None
        args.append((c, str(out), n, cfg.diagnose.seed, ckpt, collect, batch))
    count = 0
    for i, outcome in ex.map_unordered(diagnose_cell_task, args, cfg.cell_timeout_s):
        result = outcome if isinstance(outcome, DiagnosisResult) else DiagnosisResult(
            args[i][0], None, 0.0, failure_text(outcome, args[i][0], "diagnose"))
        count += _record_diagnosis(store, result, settings, failures, bar)
        stages.write("diagnose", result.cell.label, result.wall_s, cell=result.cell)
    return count, failures


def _record_diagnosis(store: Any, result: DiagnosisResult, settings: dict[str, Any], failures: list[str],
                      bar: Progress) -> int:
    """Write one diagnosis (or its failure) to the store; 1 when it succeeded."""
    bar.advance("diagnose")
    h = result.cell.hash
    if result.error is None and result.metrics is not None:
        store.finish_diagnosis(h, result.metrics, settings, result.wall_s)
        m = result.metrics
        bar.print(f"  diagnosed {result.cell.label}: ade {m['ade']:.3g} m, phantom {m['phantom_brake_rate']:.3g}, "
                  f"missed {m['missed_brake_rate']:.3g} ({result.wall_s:.0f} s)")
        return 1
    error = result.error or "no metrics"
    store.fail_diagnosis(h, error, settings, result.wall_s)
    failures.append(f"{result.cell.label}: {error.strip().splitlines()[-1]}")
    bar.print(f"  [red]diagnosis failed[/] {result.cell.label}: {error.strip().splitlines()[-1]}")
    return 0


class StageLog:
    """Appends one JSON line per finished stage (collect, pretrain, train, eval, diagnose: a planner's
    diagnostic frames, then each cell's diagnosis) with its wall time [s]: what ``benchmarks/grid.py``
    breaks the grid's time down by."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def write(self, stage: str, what: str, seconds: float, cell: Cell | None = None,
              planner: str | None = None) -> None:
        entry: dict[str, Any] = {"stage": stage, "what": what if cell is not None or planner else Path(what).name,
                                 "wall_s": round(seconds, 3)}
        if cell is not None:
            entry.update(planner=cell.planner, objective=cell.objective, seed=cell.seed, kind=cell.kind)
        else:
            entry["planner"] = planner or Path(what).name.split("-")[0]
        with self.path.open("a") as f:
            f.write(json.dumps(entry) + "\n")


def _record(store: Any, result: CellResult, failed: list[str], bar: Progress) -> None:
    """Write one cell's outcome to the store and the progress display."""
    config = result.cell.to_dict()
    bar.advance("cells")
    if result.error is None:
        store.finish(config, result.rows, result.train_log, result.artifacts, result.wall_s)
        coll = sum(r["outcome"] == "collision" for r in result.rows)
        bar.print(f"  done {result.cell.label}: {coll} collisions in {len(result.rows)} episodes "
                  f"({result.wall_s:.0f} s)")
    else:
        store.mark_failed(config, result.error)
        failed.append(f"{result.cell.label}: {_last_line(result.error)}")
        bar.print(f"  [red]failed[/] {result.cell.label}: {_last_line(result.error)}")


def report_grid(out: Path, hashes: Sequence[str] | None = None, reference: str | None = None) -> Any:
    """Build the report of a results directory (restricted to ``hashes`` if given); paired statistics
    against ``reference`` (default :data:`capo.report.REFERENCE_OBJECTIVE`, ``nll``).

    The done cells' training logs go with it: the report's weight statistics and
    degenerate rows (:func:`capo.report.weight_summary`); so do their stored open-loop
    diagnostics (the diagnose stage): the report's diagnostic columns and correlations; and
    their frontier points (the frontier stage): the report's matched-speed section and figures.
    """
    from capo.report import REFERENCE_OBJECTIVE, build_report
    from capo.store import ResultStore

    with ResultStore(Path(out) / "results.sqlite", read_only=True) as store:
        rows = store.episodes()
        runs = store.runs(status="done")
        if hashes is not None:
            keep = set(hashes)
            rows = [r for r in rows if r["cell_hash"] in keep]
            runs = [r for r in runs if r["cell_hash"] in keep]
        train_logs = {r["cell_hash"]: store.train_log(r["cell_hash"]) for r in runs}
        diagnostics = {h: d["metrics"] for h, d in store.diagnostics().items() if d["metrics"] is not None}
        frontier = store.frontier_episodes()
        if hashes is not None:
            diagnostics = {h: m for h, m in diagnostics.items() if h in keep}
            frontier = [r for r in frontier if r["cell_hash"] in keep]
    return build_report(rows, runs=runs, train_logs=train_logs, diagnostics=diagnostics, frontier_rows=frontier,
                        reference=reference or REFERENCE_OBJECTIVE)


__all__ = ["GridSummary", "DiagnosisResult", "run_grid", "report_grid", "diagnose_settings", "diagnose_frames_task",
           "diagnose_cell_task", "collect_stage_task", "pretrain_stage_task", "cell_task", "describe_plugins",
           "failure_text"]
