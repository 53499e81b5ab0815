"""The ``capo`` command line: eval, planners, render, collect, train, grid, table, plot."""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import Any, Sequence

from capo.registry import PLANNERS, UnknownNameError


def _progress(description: str, total: int, quiet: bool = False) -> Any:
    """A rich progress bar (a no-op object when quiet)."""
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    if quiet:
        class _Null:
            def __enter__(self) -> "_Null":
                return self

            def __exit__(self, *a: object) -> None:
                return None

            def advance(self, n: int = 1) -> None:
                return None
        return _Null()

    class _Bar:
        def __enter__(self) -> "_Bar":
            self.p = Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                              TimeElapsedColumn(), transient=True, console=Console(stderr=True))
            self.p.__enter__()
            self.task = self.p.add_task(description, total=total)
            return self

        def __exit__(self, *a: object) -> None:
            self.p.__exit__(*a)

        def advance(self, n: int = 1) -> None:
            self.p.advance(self.task, n)
    return _Bar()


def cmd_planners(args: argparse.Namespace) -> int:
    from planners.base import describe

    for name in PLANNERS.names():
        try:
            cls = PLANNERS.get(name)
            flag = getattr(cls, "differentiable", "?")
            print(f"{name:<16} differentiable={flag!s:<5}  {describe(cls())}")
        except Exception as exc:  # noqa: BLE001 - a broken plugin is listed, not fatal
            print(f"{name:<16} (failed to load: {exc})")
    return 0


def cmd_eval(args: argparse.Namespace) -> int:
    from capo.evaluate import episode_seeds, run_episodes
    from capo.metrics import summarize
    from capo.predictors.build import build_predictor, default_k
    from capo.registry import make_planner
    from scenarios.jaywalk import jaywalk_config

    cfg = jaywalk_config(args.split)
    planner = make_planner(args.planner)
    predictor = build_predictor(args.predictor, cfg, seed=args.seed)
    k = args.k if args.k is not None else default_k(args.predictor)
    seeds = episode_seeds(args.seed, args.episodes)
    with _progress(f"eval {args.planner}/{Path(args.predictor).name}", args.episodes, quiet=args.json) as bar:
        rows = run_episodes(cfg, planner, predictor, seeds, k, on_episode_done=bar.advance)
    summary = summarize(rows)
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        print(format_summary(args.planner, args.predictor, summary))
    return 0


def format_summary(planner: str, predictor: str, s: dict[str, Any]) -> str:
    """The paper's columns, one line each."""
    lines = [f"planner={planner} predictor={predictor} episodes={s['episodes']}",
             f"  Success Rate   {s['success_rate']:6.1f} %  ± {s['success_rate_se']:.1f}",
             f"  Collisions     {s['collisions']:6d}    ± {s['collisions_se']:.1f}",
             f"  Timeouts       {s['timeouts']:6d}",
             f"  Speed (m/s)    {s['speed']:8.2f}  ± {s['speed_se']:.3f}",
             f"  Jerk (m/s^3)   {s['jerk']:8.2f}  ± {s['jerk_se']:.3f}",
             f"  ADE (m)        {s['ade']:8.2f}  ± {s['ade_se']:.3f}",
             f"  Control Error  {s['control_error']:8.2f}  ± {s['control_error_se']:.3f}",
             f"  fallbacks: planner {s['planner_fallbacks']}, prediction {s['prediction_fallbacks']}"]
    return "\n".join(lines)


def cmd_render(args: argparse.Namespace) -> int:
    from capo.render import render_episode

    path = render_episode(args.planner, args.predictor, args.seed, Path(args.out), split=args.split, k=args.k,
                          max_steps=args.max_steps)
    print(f"wrote {path}")
    return 0


def cmd_collect(args: argparse.Namespace) -> int:
    from capo.data import CollectConfig, load_or_collect
    from capo.registry import make_planner
    from scenarios.jaywalk import jaywalk_config

    cfg = jaywalk_config("train")
    planner = make_planner(args.planner)
    ccfg = CollectConfig(episodes=args.episodes, seed=args.seed)
    with _progress(f"collect {args.planner}", args.episodes) as bar:
        data, path = load_or_collect(cfg, planner, planner.spec(), ccfg, Path(args.out) / "datasets",
                                     on_episode_done=bar.advance)
    print(f"{len(data)} frames, {data.mask.shape[1]} agent slots -> {path}")
    return 0


def cmd_train(args: argparse.Namespace) -> int:
    from capo.grid import cell_configs, collect_task, load_grid_config, train_cell
    from capo.registry import planner_from_spec
    from capo.store import cell_hash

    cfg = load_grid_config(args.preset, [f"planners=[\"{args.planner}\"]", f"objectives=[\"{args.objective}\"]",
                                         f"seeds=[{args.seed}]", "baselines=[]", *args.set])
    cell = cell_configs(cfg)[0]
    out = Path(args.out)
    collect_task(cell, str(out))
    model, log, artifacts = train_cell(cell, out, planner_from_spec(cell["planner_spec"]), cell_hash(cell))
    for entry in log:
        print("  ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in entry.items()))
    print(f"checkpoint: {artifacts['checkpoint']}")
    return 0


def cmd_grid(args: argparse.Namespace) -> int:
    from capo.grid import load_grid_config, report_grid, run_grid
    from capo.plots import write_plots
    from capo.report import to_terminal, write_tables

    cfg = load_grid_config(args.preset, args.set)
    out = Path(args.out)
    summary = run_grid(cfg, out, executor=args.executor, workers=args.workers, address=args.address,
                       progress=not args.quiet, max_cells=args.max_cells)
    report = report_grid(out, summary.hashes)
    write_tables(report, out)
    plots = write_plots(report, out) if report.planners else []
    from rich.console import Console

    Console().print(to_terminal(report))
    print(f"{summary.cells} cells: {summary.skipped} already done, {summary.ran} run, {len(summary.failed)} failed "
          f"in {summary.wall_s:.0f} s; tables and {len(plots)} plots in {out}/")
    for line in summary.failed:
        print(f"  failed: {line}")
    return 1 if summary.failed else 0


def cmd_table(args: argparse.Namespace) -> int:
    from capo import report as rp
    from capo.grid import report_grid

    _require_store(Path(args.dir))
    report = report_grid(Path(args.dir))
    render = {"md": rp.to_markdown, "latex": rp.to_latex, "csv": rp.to_csv,
              "json": lambda r: json.dumps(rp.to_json(r), indent=2)}[args.format]
    print(render(report))
    return 0


def cmd_plot(args: argparse.Namespace) -> int:
    from capo.grid import report_grid
    from capo.plots import write_plots

    _require_store(Path(args.dir))
    for path in write_plots(report_grid(Path(args.dir)), Path(args.dir)):
        print(f"wrote {path}")
    return 0


def _require_store(directory: Path) -> None:
    if not (directory / "results.sqlite").exists():
        raise FileNotFoundError(f"{directory} holds no results.sqlite (run `capo grid --out {directory}` first)")


def _add_common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--split", default="test", choices=["train", "test"], help="scenario configuration")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="capo", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("planners", help="list registered planners")
    p.set_defaults(func=cmd_planners)

    p = sub.add_parser("eval", help="closed-loop evaluation of a planner with a predictor")
    p.add_argument("--planner", required=True)
    p.add_argument("--predictor", required=True, help="registered name or a .safetensors checkpoint")
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--k", type=int, default=None, help="samples per agent (default: 5 oracle, 1 learned)")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    _add_common(p)
    p.set_defaults(func=cmd_eval)

    p = sub.add_parser("render", help="write an animated episode (GIF)")
    p.add_argument("--planner", required=True)
    p.add_argument("--predictor", required=True)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="episode.gif")
    p.add_argument("--k", type=int, default=None)
    p.add_argument("--max-steps", type=int, default=None)
    _add_common(p)
    p.set_defaults(func=cmd_render)

    p = sub.add_parser("collect", help="record expert frames on the training configuration")
    p.add_argument("--planner", required=True)
    p.add_argument("--episodes", type=int, default=64)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="capo-results")
    p.set_defaults(func=cmd_collect)

    p = sub.add_parser("train", help="train a predictor against a planner with an objective")
    p.add_argument("--planner", required=True)
    p.add_argument("--objective", required=True)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--preset", default="quick", help="preset whose collect/train options are used")
    p.add_argument("--out", default="capo-results")
    p.add_argument("set", nargs="*", metavar="field=value", help="override preset fields, e.g. train.epochs=5")
    p.set_defaults(func=cmd_train)

    p = sub.add_parser("grid", help="run a planner x objective x seed grid and print the tables")
    p.add_argument("--preset", default="quick", help="smoke | quick | paper | path/to/grid.toml")
    p.add_argument("--out", default="capo-results", help="results directory (SQLite store, tables, plots)")
    p.add_argument("--executor", default="local", choices=["local", "ray"])
    p.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1))
    p.add_argument("--address", default=None, help="address of an existing Ray cluster")
    p.add_argument("--max-cells", type=int, default=None, help="stop after this many new cells")
    p.add_argument("--quiet", action="store_true")
    p.add_argument("set", nargs="*", metavar="field=value", help="override preset fields, e.g. eval.episodes=50")
    p.set_defaults(func=cmd_grid)

    p = sub.add_parser("table", help="print the tables of a results directory")
    p.add_argument("dir")
    p.add_argument("--format", default="md", choices=["md", "latex", "csv", "json"])
    p.set_defaults(func=cmd_table)

    p = sub.add_parser("plot", help="write PNG figures of a results directory")
    p.add_argument("dir")
    p.set_defaults(func=cmd_plot)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    os.environ.setdefault("PYTHONWARNINGS", "ignore::UserWarning")
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (UnknownNameError, ValueError, FileNotFoundError, ImportError) as exc:
        print(f"capo {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
