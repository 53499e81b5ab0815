"""The grid's frontier stage: every chosen arm's test episodes at several cruise speeds and test-time K.

A *point* is (done cell, cruise speed [m/s], K). Its episodes are the first ``episodes`` of the
cell's own test-episode seeds, so points differ by the cruise speed and K alone, and every arm
of a planner meets the same episodes (common random numbers). The point at the road's limit
with the cell's own K and all its episodes is the cell itself: it is recorded as reusing the
cell's rows, and nothing runs. A point is stored with its settings (:func:`frontier_settings`);
a rerun computes only the points the store lacks, and a cell that runs again loses its points.
"""

from __future__ import annotations

import time
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

from capo.grid.cells import CELL_THREADS, Cell
from capo.grid.config import GridConfig, extra_speeds_key
from capo.grid.executors import report_progress, report_stage

__all__ = ["FrontierTask", "FrontierResult", "frontier_settings", "plan_points", "frontier_task",
           "run_frontier_stage", "road_limit"]


@dataclass(frozen=True)
class FrontierTask:
    """One point to measure: ``cell``'s test episodes at ``cruise_speed`` [m/s] with ``k`` samples per agent.

    (A task of the stage; :class:`capo.frontier.FrontierPoint` is a measured point's summary.)
    """

    cell: Cell
    cruise_speed: float  # [m/s]
    k: int  # [samples] per agent at test time
    episodes: int  # [episodes] the first of the cell's test episodes
    reuses_cell: bool  # the cell's own operating point: its rows are the point's

    @property
    def key(self) -> tuple[str, float, int]:
        return self.cell.hash, self.cruise_speed, self.k

    @property
    def label(self) -> str:
        return f"{self.cell.label} @ {self.cruise_speed:g} m/s, K = {self.k}"


@dataclass
class FrontierResult:
    """One frontier task's outcome (a worker returns it; the driver writes the store)."""

    point: FrontierTask
    rows: list[dict[str, Any]]
    wall_s: float
    error: str | None = None


def frontier_settings(cfg: GridConfig) -> dict[str, Any]:
    """What a stored point was computed with; a point with other settings is measured again."""
    return {"episodes": cfg.frontier.episodes or cfg.eval.episodes}


def road_limit(scenario: str) -> float:
    """[m/s] the test road's speed limit of ``scenario``: the cells' own cruise speed."""
    from capo.evaluate import road_spec
    from capo.scenarios import scenario_config

    return float(road_spec(scenario_config(scenario, "test")).speed_limit)


def _cell_k(cell: Cell) -> int:
    return cell.eval.k_learned if cell.kind == "trained" else cell.eval.k_for(cell.objective)


def plan_points(cfg: GridConfig, cells: Sequence[Cell]) -> list[FrontierTask]:
    """Every point of ``cells`` the ``[frontier]`` config asks for, in the order they should run.

    Trained arms (``frontier.objectives`` the grid runs, default all) at their ``eval.k_learned`` at
    every cruise speed and the road's limit (the cell itself), and at each ``extra_k_learned`` at
    ``extra_k_speeds``; baselines (``frontier.baselines`` the grid runs, default all) at their own K
    at every speed, the oracle also at each ``extra_k_oracle``; an arm named in ``extra_speeds``
    also at those speeds, at its own K (``"planner/objective"``) or at the K it names
    (``"planner/objective@K"``). Order: the headline points first (each cell's own K and the
    learned arms' test-time K ``eval.k_learned``, which the value of foresight compares the
    oracle at), then the other K; within each, planner, arm (the order of ``frontier.objectives``,
    then the baselines), seed and speed, so that an interrupted run has the points that matter.
    """
    f = cfg.frontier
    if not f.cruise_speeds:
        return []
    episodes = f.episodes or cfg.eval.episodes
    arms = list(f.objectives or cfg.objectives) + list(f.baselines or cfg.baselines)
    limits = {s: road_limit(s) for s in {c.scenario for c in cells}}
    extra_speeds = [(extra_speeds_key(key), speeds) for key, speeds in f.extra_speeds.items()]
    ranked = []
    for cell in cells:
        if cell.objective not in arms:
            continue
        own, every = _cell_k(cell), {*f.cruise_speeds, limits[cell.scenario]}
        ks: dict[int, set[float]] = {own: set(every)}
        if cell.kind == "trained":
            ks.update((k, set(f.extra_k_speeds) or every) for k in f.extra_k_learned if k != own)
        elif cell.objective == "oracle":
            ks.update((k, set(every)) for k in f.extra_k_oracle if k != own)
        for (planner, arm, k), speeds in extra_speeds:
            if (planner, arm) == (cell.planner, cell.objective):
                ks.setdefault(own if k is None else k, set()).update(speeds)
        for k, speeds in ks.items():
            for speed in sorted(speeds):
                reuses = speed == limits[cell.scenario] and k == own and episodes == cell.eval.episodes
                point = FrontierTask(cell, float(speed), int(k), episodes, reuses)
                headline = k in (own, cell.eval.k_learned)
                rank = (not headline, cfg.planners.index(cell.planner), arms.index(cell.objective), cell.seed, speed)
                ranked.append((rank, point))
    return [p for _, p in sorted(ranked, key=lambda item: item[0])]


def _checkpoint(path: str | None, out: Path, cell: Cell) -> str:
    """The cell's checkpoint: the stored path, or the file of that name under ``out/checkpoints`` (a store
    that was moved or cloned: its recorded paths are those of the machine that wrote it)."""
    if path is None:
        raise FileNotFoundError(f"{cell.label}: the store records no checkpoint artifact")
    if Path(path).exists():
        return path
    local = out / "checkpoints" / Path(path).name
    if local.exists():
        return str(local)
    raise FileNotFoundError(f"{cell.label}: checkpoint {path} is missing (nor is it at {local})")


def frontier_task(point: FrontierTask, checkpoint: str | None) -> FrontierResult:
    """Run one point's test episodes in a worker (``checkpoint``: a trained cell's weights). Never raises."""
    report_stage("frontier")
    start = time.perf_counter()
    try:
        import torch

        from capo.evaluate import episode_seeds, run_episodes
        from capo.predictors.build import build_predictor
        from capo.registry import planner_from_spec
        from capo.scenarios import scenario_config

        torch.set_num_threads(CELL_THREADS)
        cell = point.cell
        test_cfg = scenario_config(cell.scenario, "test")
        predictor = build_predictor(checkpoint if cell.kind == "trained" else cell.objective, test_cfg,
                                    seed=cell.seed)
        rows = run_episodes(test_cfg, planner_from_spec(cell.planner_spec), predictor,
                            episode_seeds(cell.eval.seed, point.episodes), point.k, on_episode_done=report_progress,
                            control_error_every=cell.eval.control_error_every, cruise_speed=point.cruise_speed,
                            predict_every=cell.eval.predict_every)  # the cell's period, as its rows (the limit point)
        return FrontierResult(point, rows, time.perf_counter() - start)
    except Exception:  # noqa: BLE001 - one failing point must not end the grid; it is recorded
        return FrontierResult(point, [], time.perf_counter() - start, traceback.format_exc())


def run_frontier_stage(cfg: GridConfig, cells: Sequence[Cell], store: Any, ex: Any, out: Path, bar: Any,
                       stages: Any) -> tuple[int, list[str]]:
    """Measure every point of the done ``cells`` the store lacks (with the current settings); (done, failures)."""
    from capo.grid.driver import failure_text

    settings = frontier_settings(cfg)
    done, have = store.done_hashes(), store.frontier_points(settings=settings)
    todo = [p for p in plan_points(cfg, cells) if p.cell.hash in done and p.key not in have]
    for p in (p for p in todo if p.reuses_cell):
        store.finish_frontier_point(p.cell.hash, p.cruise_speed, p.k, settings, [], 0.0, reuses_cell=True)
    todo = [p for p in todo if not p.reuses_cell]
    if not todo:
        return 0, []
    bar.print(f"[bold]frontier[/]: {len(todo)} points to measure ({settings['episodes']} episodes each, cruise "
              f"speeds {', '.join(f'{s:g}' for s in cfg.frontier.cruise_speeds)} m/s)")
    bar.add("frontier", "frontier points", len(todo))
    bar.add("frontier episodes", "episodes", sum(p.episodes for p in todo))
    count, failures, args = 0, [], []
    for p in todo:
        try:
            path = store.artifacts(p.cell.hash).get("checkpoint", {}).get("path")
            args.append((p, _checkpoint(path, out, p.cell) if p.cell.kind == "trained" else None))
        except FileNotFoundError:
            count += _record(store, FrontierResult(p, [], 0.0, traceback.format_exc()), settings, failures, bar, stages)
    for i, outcome in ex.map_unordered(frontier_task, args, cfg.cell_timeout_s,
                                       on_progress=bar.advancer("frontier episodes")):
        result = outcome if isinstance(outcome, FrontierResult) else FrontierResult(
            args[i][0], [], 0.0, failure_text(outcome, args[i][0].cell, "frontier"))
        count += _record(store, result, settings, failures, bar, stages)
    return count, failures


def _record(store: Any, result: FrontierResult, settings: dict[str, Any], failures: list[str], bar: Any,
            stages: Any) -> int:
    """Write one point (or its failure) to the store and the progress display; 1 when it succeeded."""
    bar.advance("frontier")
    p = result.point
    if result.error is not None:
        store.fail_frontier_point(p.cell.hash, p.cruise_speed, p.k, settings, result.error, result.wall_s)
        last = result.error.strip().splitlines()[-1]
        failures.append(f"{p.label}: {last}")
        bar.print(f"  [red]frontier point failed[/] {p.label}: {last}")
        return 0
    store.finish_frontier_point(p.cell.hash, p.cruise_speed, p.k, settings, result.rows, result.wall_s)
    coll = sum(r["outcome"] == "collision" for r in result.rows)
    speed = sum(r["speed"] for r in result.rows) / max(len(result.rows), 1)
    bar.print(f"  frontier {p.label}: {coll} collisions in {len(result.rows)} episodes, mean speed {speed:.2f} m/s "
              f"({result.wall_s:.0f} s)")
    stages.write("frontier", p.label, result.wall_s, cell=p.cell)
    return 1
