"""The ``capo`` command line: planners, scenarios, eval, diagnose, render, collect, train, grid, table, plot, and the
studies over stores: sweep, option-effect, compare-stores, speed-adjusted."""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
from pathlib import Path
from typing import Any, Callable, Sequence

from capo.registry import PLANNERS, UnknownNameError


def cmd_planners(args: argparse.Namespace) -> int:
    from capo.registry import make_planner
    from planners.base import describe

    for name in PLANNERS.names():
        try:
            planner = make_planner(name)
            print(f"{name:<16} differentiable={planner.differentiable!s:<5} "
                  f"cruise_speed={planner.honours_cruise_speed!s:<5}  {describe(planner)}")
        except Exception as exc:  # noqa: BLE001 - a broken plugin is listed, not fatal
            print(f"{name:<16} (failed to load: {exc})")
    return 0


def cmd_eval(args: argparse.Namespace) -> int:
    from capo.evaluate import episode_seeds, run_episodes
    from capo.metrics import summarize
    from capo.predictors.build import build_predictor, default_k
    from capo.progress import bar
    from capo.scenarios import scenario_config

    _require_positive(episodes=args.episodes, k=args.k, predict_every=args.predict_every)
    cfg = scenario_config(args.scenario, args.split)
    planner, _ = _planner(args)
    predictor = build_predictor(args.predictor, cfg, seed=args.seed, allow_other_scenario=args.allow_other_scenario)
    k = args.k if args.k is not None else default_k(args.predictor)
    seeds = episode_seeds(args.seed, args.episodes)
    with bar(f"eval {args.planner}/{Path(args.predictor).name}", args.episodes, quiet=args.json) as progress:
        rows = run_episodes(cfg, planner, predictor, seeds, k, on_episode_done=progress.advancer("main"),
                            predict_every=args.predict_every)
    summary = summarize(rows)
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        print(format_summary(args.planner, args.predictor, summary))
    return 0


def cmd_frontier(args: argparse.Namespace) -> int:
    from capo.frontier import format_frontier, measure_frontier, parse_cruise_speeds
    from capo.predictors.build import build_predictor, default_k
    from capo.progress import bar
    from capo.scenarios import scenario_config

    _require_positive(episodes=args.episodes, k=args.k, predict_every=args.predict_every)
    planner = {"name": args.planner, "config": _planner(args)[1]}  # built once here: a bad option fails fast
    speeds = [None] if args.cruise is None else parse_cruise_speeds(args.cruise)
    cfg = scenario_config(args.scenario, args.split)
    predictor = build_predictor(args.predictor, cfg, seed=args.seed)
    k = args.k if args.k is not None else default_k(args.predictor)
    with bar(f"frontier {args.planner}/{Path(args.predictor).name}", args.episodes * len(speeds),
             quiet=args.json) as progress:
        points = measure_frontier(cfg, planner, predictor, k, speeds, args.episodes, args.seed,
                                  on_episode_done=progress.advancer("main"), predict_every=args.predict_every)
    if args.json:
        print(json.dumps([p.to_json() for p in points], indent=2))
    else:
        options = "".join(f" {key}={value}" for key, value in planner["config"].items())
        print(f"planner={args.planner}{options} predictor={args.predictor} k={k} episodes={args.episodes} "
              f"seed={args.seed}")
        print(format_frontier(points))
    return 0


def cmd_diagnose(args: argparse.Namespace) -> int:
    from capo.diagnose import DiagnoseConfig, diagnosis_json, format_diagnosis, run_diagnose
    from capo.grid import load_grid_config

    _require_positive(frames=args.frames, batch_episodes=args.batch_episodes)
    collect = load_grid_config(args.preset, [f"scenario={args.scenario}"]).collect
    diag = DiagnoseConfig() if args.batch_episodes is None else DiagnoseConfig(batch_episodes=args.batch_episodes)
    result = run_diagnose(args.planner, args.predictor, frames=args.frames, seed=args.seed, scenario=args.scenario,
                          root=Path(args.out), collect=collect, diag=diag)
    print(diagnosis_json(result) if args.json else format_diagnosis(args.planner, args.predictor, result))
    return 0


def _require_positive(**values: int | None) -> None:
    """A clear error for a count given as 0 or negative (None means "use the default")."""
    for name, value in values.items():
        if value is not None and value < 1:
            raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {value}")


def format_summary(planner: str, predictor: str, s: dict[str, Any]) -> str:
    """Every metric of :data:`capo.metrics.METRICS`, one line each (± its standard error)."""
    import math

    from capo.metrics import METRICS

    lines = [f"planner={planner} predictor={predictor} episodes={s['episodes']}"]
    for m in METRICS:
        line = f"  {m.label:<22}{m.format(s.get(m.name)):>10}"
        se = s.get(m.name + "_se") if m.has_se else None
        if se is not None and math.isfinite(se):
            line += f"  ± {m.format(se, se=True)}"
        lines.append(line)
    return "\n".join(lines)


def cmd_render(args: argparse.Namespace) -> int:
    from capo.render import render_episode

    _require_positive(k=args.k, max_steps=args.max_steps)
    path = render_episode(args.planner, args.predictor, args.seed, Path(args.out), split=args.split, k=args.k,
                          max_steps=args.max_steps, scenario=args.scenario)
    print(f"wrote {path}")
    return 0


def cmd_scenarios(args: argparse.Namespace) -> int:
    from capo.registry import SCENARIOS
    from capo.scenarios import get_scenario

    for name in SCENARIOS.names():
        try:
            scenario = get_scenario(name)
            env = f"env={scenario.env_id}" if scenario.env_id else "no env"
            versions = tuple(getattr(scenario, "versions", ()) or ())
            listed = (f" (versions {', '.join(map(str, versions))}: {name}@N; default {scenario.default_version})"
                      if versions else "")
            print(f"{name:<16} {env:<22} {scenario.describe()}{listed}")
        except Exception as exc:  # noqa: BLE001 - a broken plugin is listed, not fatal
            print(f"{name:<16} (failed to load: {exc})")
    return 0


def _single_cell(args: argparse.Namespace) -> Any:
    """The trained cell (planner, objective, seed) of ``--preset`` with overrides: ``capo train``'s unit of work."""
    from capo.grid import load_grid_config, make_cell

    cfg = load_grid_config(args.preset, [f"scenario={args.scenario}", f"planners=[\"{args.planner}\"]",
                                         f"objectives=[\"{args.objective}\"]", *args.set])
    return make_cell(cfg, args.planner, args.objective, args.seed)


def cmd_collect(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from capo.data import FrameDataset
    from capo.grid import collect_task, load_grid_config, make_cell
    from capo.progress import bar

    _require_positive(episodes=args.episodes)
    cfg = load_grid_config(args.preset, [f"scenario={args.scenario}", f"planners=[\"{args.planner}\"]", *args.set])
    overrides = {k: v for k, v in (("episodes", args.episodes), ("seed", args.seed)) if v is not None}
    cfg = replace(cfg, collect=replace(cfg.collect, **overrides))
    cell = make_cell(cfg, args.planner, cfg.objectives[0], 0)
    with bar(f"collect {args.planner}", cell.collect.episodes) as progress:
        path = collect_task(cell, args.out, on_episode_done=progress.advancer("main"))
    data = FrameDataset.load(Path(path))
    print(f"{len(data)} frames, {data.mask.shape[1]} agent slots -> {path}")
    return 0


def cmd_train(args: argparse.Namespace) -> int:
    from capo.grid import collect_task, train_cell
    from capo.train import format_epoch

    cell = _single_cell(args)
    out = Path(args.out)
    collect_task(cell, str(out))
    print(f"train {cell.label} ({cell.train.epochs} epochs, batch {cell.train.batch_size}, k={cell.train.k})")
    print(format_epoch(None))
    trained = train_cell(cell, out, on_epoch=lambda record: print(format_epoch(record), flush=True),
                         tensorboard=None if args.tensorboard is None else Path(args.tensorboard))
    for entry in trained.log:
        if "note" in entry:
            print(f"note: {entry['note']}")
    print(f"estimator: {next((r['estimator'] for r in trained.log if 'estimator' in r), 'n/a')}")
    print(f"checkpoint: {trained.artifacts['checkpoint']}")
    return 0


def cmd_grid(args: argparse.Namespace) -> int:
    from capo.grid import load_grid_config, report_grid, run_grid
    from capo.report import to_terminal, write_tables
    from capo.report.plots import write_plots

    cfg = load_grid_config(args.preset, args.set)
    out = Path(args.out)
    summary = run_grid(cfg, out, executor=args.executor, workers=args.workers, address=args.address,
                       progress=not args.quiet, max_cells=args.max_cells)
    report = report_grid(out, summary.hashes)
    write_tables(report, out)
    plots = write_plots(report, out) if report.planners else []
    from rich.console import Console

    Console().print(to_terminal(report, full_tables=str(out / "table.md")))
    print(f"{summary.cells} cells: {summary.skipped} already done, {summary.ran} run, {len(summary.failed)} failed "
          f"in {summary.wall_s:.0f} s; tables and {len(plots)} plots in {out}/")
    for line in summary.failed:
        print(f"  failed: {line}")
    if summary.diagnose_failed:  # recorded in the store and retried by the next run
        print(f"{len(summary.diagnose_failed)} open-loop diagnoses failed:")
        for line in summary.diagnose_failed:
            print(f"  diagnose failed: {line}")
    if summary.frontier_points:
        print(f"frontier: {summary.frontier_points} points measured")
    if summary.frontier_failed:  # recorded in the store and retried by the next run
        print(f"{len(summary.frontier_failed)} frontier points failed:")
        for line in summary.frontier_failed:
            print(f"  frontier failed: {line}")
    return 1 if summary.failed or summary.diagnose_failed or summary.frontier_failed else 0


def cmd_table(args: argparse.Namespace) -> int:
    from capo import report as rp
    from capo.grid import report_grid

    _require_store(Path(args.dir))
    objectives = None if args.frontier_objectives is None else [
        o.strip() for o in args.frontier_objectives.split(",") if o.strip()]
    named = [("--reference", args.reference)] if args.reference is not None else []
    named += [("--frontier-objectives", o) for o in objectives or ()]
    if named:
        from capo.registry import OBJECTIVES, PREDICTORS

        known = sorted(set(OBJECTIVES.names()) | set(PREDICTORS.names()))
        for option, name in named:
            if name not in known:
                raise ValueError(f"unknown {option} {name!r}; known: {', '.join(known)}")
    if objectives is not None and not objectives:
        raise ValueError("--frontier-objectives needs at least one objective")
    report = report_grid(Path(args.dir), reference=args.reference)
    if objectives is not None and report.frontier is not None:  # the matched-speed section of these arms only
        from capo.report.model import with_frontier
        from capo.store import ResultStore

        with ResultStore(Path(args.dir) / "results.sqlite", read_only=True) as store:
            report = with_frontier(report, store.frontier_episodes(), objectives)
    render = {"md": rp.to_markdown, "latex": rp.to_latex, "csv": rp.to_csv,
              "json": lambda r: json.dumps(rp.to_json(r), indent=2)}[args.format]
    print(render(report))
    return 0


def cmd_plot(args: argparse.Namespace) -> int:
    from capo.grid import report_grid
    from capo.report.plots import write_plots

    _require_store(Path(args.dir))
    for path in write_plots(report_grid(Path(args.dir)), Path(args.dir)):
        print(f"wrote {path}")
    return 0


def cmd_sweep_run(args: argparse.Namespace) -> int:
    from capo.report.sweep_run import run_sweep

    return run_sweep(Path(args.out), Path(args.paper) if args.paper else None, args.preset, args.planners,
                     args.sizes, args.fractions, args.workers, args.arm, args.reference, args.diagnose,
                     args.dry_run, args.set)


def cmd_sweep_report(args: argparse.Namespace) -> int:
    from capo.report.sweep import write_sweep

    print(write_sweep(args.stores, Path(args.out), args.arm, args.reference, args.planners, args.resamples,
                      args.level, args.seed))
    print(f"wrote {args.out}/sweep.md, sweep.csv, sweep.json, sweep.png")
    return 0


def cmd_frontier_sweep(args: argparse.Namespace) -> int:
    from capo.frontier import parse_cruise_speeds
    from capo.report.frontier_sweep import write_sweep

    targets = parse_cruise_speeds(args.targets, "--targets") if args.targets else None
    print(write_sweep(args.stores, Path(args.out), field=args.field, planner=args.planner, arm=args.arm,
                      reference=args.reference, k=args.k, targets=targets, baseline=args.baseline,
                      resamples=args.resamples, seed=args.seed, level=args.level))
    print(f"wrote {args.out}/frontier_sweep.md, frontier_sweep.json, frontier_sweep.png")
    return 0


def cmd_option_effect(args: argparse.Namespace) -> int:
    from capo.report.markdown import md_table
    from capo.report.option_effect import effect_summary, effect_table, option_effects

    effects = option_effects(args.old, args.new, args.planner)
    if not effects:
        print("the stores have no (planner, objective) arm in common")
        return 2
    if args.markdown:
        print(md_table(effect_table(effects), heading=False))
    else:
        from rich.console import Console

        from capo.report.terminal import fitted

        Console().print(fitted(effect_table(effects)))
    print(f"\n{effect_summary(effects)}")
    return 0


def cmd_compare_stores(args: argparse.Namespace) -> int:
    from capo.report.compare_stores import compare_stores

    result = compare_stores(args.first, args.second, args.planner)
    print("\n".join(result.lines()))
    return result.status


def cmd_speed_adjusted(args: argparse.Namespace) -> int:
    from capo.report.speed import speed_adjusted_lines

    print("\n".join(speed_adjusted_lines(args.store, args.planner, args.objectives)))
    return 0


def _add_study_commands(sub: Any) -> None:
    """The commands over existing stores: the size sweep, an option's effect, two stores, matched speed."""
    from capo.report.sweep import ARM, PLANNERS, REFERENCE

    sweep = sub.add_parser("sweep", help="training-set size sweep: run it (grid per size), report it (paired "
                                         "differences against the reference per size)")
    steps = sweep.add_subparsers(dest="step", required=True)
    r = steps.add_parser("run", help="run the preset's grid per planner and size into one store (resumable)")
    r.add_argument("--out", default="results/sweep", help="the sweep's store directory")
    r.add_argument("--paper", default="results/paper",
                   help="the full-size store whose datasets are reused ('' = none)")
    r.add_argument("--preset", default="paper")
    r.add_argument("--planners", nargs="+", default=list(PLANNERS))
    r.add_argument("--sizes", nargs="+", type=int, default=[], help="absolute train.max_frames values")
    r.add_argument("--fractions", nargs="+", type=float, default=[0.25, 0.5],
                   help="fractions of each planner's smallest dataset (ignored with --sizes)")
    r.add_argument("--workers", type=int, default=2)
    r.add_argument("--arm", default=ARM)
    r.add_argument("--reference", default=REFERENCE)
    r.add_argument("--diagnose", action="store_true", help="keep the grid's diagnose stage")
    r.add_argument("--dry-run", action="store_true", help="print the commands, run and link nothing")
    r.add_argument("--set", nargs="*", default=[], metavar="field=value", help="more grid overrides")
    r.set_defaults(func=cmd_sweep_run)
    r = steps.add_parser("report", help="the size table (sweep.md/.csv/.json) and plot (sweep.png) of stores")
    r.add_argument("stores", nargs="+", help="store directories (or results.sqlite files)")
    r.add_argument("--out", required=True)
    r.add_argument("--arm", default=ARM)
    r.add_argument("--reference", default=REFERENCE)
    r.add_argument("--planners", nargs="+", default=list(PLANNERS), help="expected planners (missing ones are listed)")
    r.add_argument("--resamples", type=int, default=2000)
    r.add_argument("--level", type=float, default=0.95)
    r.add_argument("--seed", type=int, default=0, help="bootstrap seed")
    r.set_defaults(func=cmd_sweep_report)

    from capo.report.frontier_sweep import ARM as SWEEP_ARM
    from capo.report.frontier_sweep import FIELD, PLANNER
    from capo.report.frontier_sweep import REFERENCE as SWEEP_REFERENCE

    p = sub.add_parser("frontier-sweep", help="a config field swept across stores (e.g. train.hidden: the capacity "
                                              "sweep): an arm against its reference at matched speed per value, "
                                              "and each value's gain against the baseline value's")
    p.add_argument("stores", nargs="+", help="store directories (or results.sqlite files) with frontier rows")
    p.add_argument("--out", required=True)
    p.add_argument("--field", default=FIELD, help="the dotted cell-config field that differs between the values")
    p.add_argument("--planner", default=PLANNER)
    p.add_argument("--arm", default=SWEEP_ARM)
    p.add_argument("--reference", default=SWEEP_REFERENCE)
    p.add_argument("--k", type=int, default=1, help="test-time samples of the compared points")
    p.add_argument("--targets", default="", help="matched speeds in m/s, comma-separated (default: inside every "
                                                 "value's curves)")
    p.add_argument("--baseline", default=None, help="the value the gains are compared against (default: the last)")
    p.add_argument("--resamples", type=int, default=2000)
    p.add_argument("--level", type=float, default=0.95)
    p.add_argument("--seed", type=int, default=0, help="bootstrap seed")
    p.set_defaults(func=cmd_frontier_sweep)

    p = sub.add_parser("option-effect", help="what an option changed: two stores of one grid, paired arm by arm "
                                             "(new - old on the same seeds and test episodes)")
    p.add_argument("old", help="store directory or results.sqlite")
    p.add_argument("new")
    p.add_argument("--planner", default=None)
    p.add_argument("--markdown", action="store_true", help="a Markdown table (else a terminal table)")
    p.set_defaults(func=cmd_option_effect)

    p = sub.add_parser("compare-stores", help="are two stores' common done cells identical (episode rows, "
                                              "datasets, checkpoints)? exit 0 yes, 1 no, 2 none in common")
    p.add_argument("first", help="store directory or results.sqlite")
    p.add_argument("second")
    p.add_argument("--planner", default=None, help="compare this planner's cells only")
    p.set_defaults(func=cmd_compare_stores)

    p = sub.add_parser("speed-adjusted", help="collisions at matched speed: a cell-level fit of the collision "
                                              "rate on mean speed and the objective")
    p.add_argument("store", help="store directory or results.sqlite")
    p.add_argument("--planner", nargs="*", default=None)
    p.add_argument("--objectives", nargs="+", default=["nll", "cf_max"], help="the first is the reference")
    p.set_defaults(func=cmd_speed_adjusted)


def _require_store(directory: Path) -> None:
    if not (directory / "results.sqlite").exists():
        raise FileNotFoundError(f"{directory} holds no results.sqlite (run `capo grid --out {directory}` first)")


def _add_common(p: argparse.ArgumentParser, split: bool = True) -> None:
    if split:
        p.add_argument("--split", default="test", choices=["train", "test"], help="scenario configuration")
    p.add_argument("--scenario", default="jaywalk", help="registered scenario (see `capo scenarios`)")


def _add_planner_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--planner-option", action="append", default=[], metavar="FIELD=VALUE",
                   help="a field of the planner's config, VALUE a TOML literal (repeatable), e.g. "
                        "moving_obstacles=true for idm: as a grid's [planner_options.<planner>]")


def _planner(args: argparse.Namespace) -> tuple[Any, dict[str, Any]]:
    """The planner of ``--planner`` built with its ``--planner-option`` pairs, and those options
    (a field it does not take is a one-line error naming the planner)."""
    from capo.grid.config import checked_planner, parse_override

    options = dict(parse_override(text) for text in args.planner_option)
    return checked_planner(args.planner, options, f"--planner-option for {args.planner!r}"), options


def _add_threads(p: argparse.ArgumentParser) -> None:
    p.add_argument("--threads", type=int, default=None, metavar="N",
                   help="torch threads (default 1, as each grid worker: the closed loop is many small tensor ops, "
                        "and two threads beside any other load on a 2-core machine made them up to 300x slower)")


def grid_fields_help() -> str:
    """The ``field=value`` overrides of ``capo grid``: an example and every field, read from the config classes."""
    import dataclasses
    import textwrap
    import typing

    from capo.grid.config import GridConfig, preset_names

    hints = typing.get_type_hints(GridConfig)
    top, sections = [], []
    for f in dataclasses.fields(GridConfig):
        cls = hints[f.name]
        if dataclasses.is_dataclass(cls):
            names = ", ".join(g.name for g in dataclasses.fields(cls) if g.init)
            sections.append(textwrap.fill(f"{f.name}.*: {names} ({cls.__module__}.{cls.__name__})", 78,
                                          initial_indent="  ", subsequent_indent="    "))
        else:
            top.append(f.name)
    return "\n".join([
        "overrides: field=value after the options; VALUE is a TOML literal (a bare",
        "word is a string); a dotted name sets a field of a section, e.g.",
        "  capo grid --preset smoke eval.episodes=50 'planners=[\"idm\"]' seeds=[0,1]",
        "",
        "fields (documented on capo.grid.config.GridConfig and the classes named;",
        f"the presets {', '.join(preset_names())} are capo/presets/<name>.toml):",
        textwrap.fill(", ".join(top), 78, initial_indent="  ", subsequent_indent="  "),
        *sections])


class _GridHelp(argparse.Action):
    """``capo grid --help``: the usage, then the override fields (read only when asked for)."""

    def __init__(self, option_strings: Sequence[str], dest: str = argparse.SUPPRESS, **kwargs: Any) -> None:
        super().__init__(option_strings, dest, nargs=0, default=argparse.SUPPRESS, **kwargs)

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace, values: Any,
                 option_string: str | None = None) -> None:
        parser.epilog = grid_fields_help()
        parser.print_help()
        parser.exit()


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="capo", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("planners", help="list registered planners")
    p.set_defaults(func=cmd_planners)

    p = sub.add_parser("scenarios", help="list registered scenarios")
    p.set_defaults(func=cmd_scenarios)

    p = sub.add_parser("eval", help="closed-loop evaluation of a planner with a predictor")
    p.add_argument("--planner", required=True)
    p.add_argument("--predictor", required=True, help="registered name or a .safetensors checkpoint")
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--k", type=int, default=None,
                   help="samples per agent (default: the predictor class's declared default_k; 1 for a checkpoint)")
    p.add_argument("--predict-every", type=int, default=1, metavar="STEPS",
                   help="prediction refresh period: between refreshes (and on no step at which an agent came into "
                        "view) the last prediction is replayed, shifted; changes the rows (default 1: every step)")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.add_argument("--allow-other-scenario", action="store_true",
                   help="run a checkpoint trained on another scenario against this one")
    _add_planner_options(p)
    _add_common(p)
    _add_threads(p)
    p.set_defaults(func=cmd_eval)

    p = sub.add_parser("frontier", help="closed-loop evaluation of one predictor at several cruise speeds")
    p.add_argument("--planner", required=True)
    p.add_argument("--predictor", required=True, help="registered name or a .safetensors checkpoint")
    p.add_argument("--cruise", default=None, metavar="V1,V2,...",
                   help="cruise speeds in m/s, each at most the road's limit (default: the limit, capo eval's rows)")
    p.add_argument("--episodes", type=int, default=100, help="test episodes per cruise speed, the same at each")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--k", type=int, default=None, help="samples per agent (default: the predictor's default_k)")
    p.add_argument("--predict-every", type=int, default=1, metavar="STEPS",
                   help="prediction refresh period of every point (as capo eval's; default 1: every step)")
    p.add_argument("--json", action="store_true", help="print the points as a JSON list")
    _add_planner_options(p)
    _add_common(p)
    _add_threads(p)
    p.set_defaults(func=cmd_frontier)

    p = sub.add_parser("diagnose", help="control-aware open-loop scores of a predictor on held-out test frames")
    p.add_argument("--planner", required=True)
    p.add_argument("--predictor", required=True, help="registered name or a .safetensors checkpoint")
    p.add_argument("--frames", type=int, default=200, help="held-out test-configuration frames")
    p.add_argument("--batch-episodes", type=int, default=None,
                   help="episodes recorded in lockstep (default: capo.diagnose.DiagnoseConfig's; few frames need few)")
    p.add_argument("--seed", type=int, default=0, help="diagnostic-episode seed list")
    p.add_argument("--preset", default="quick", help="preset whose collect options fit the CV spread")
    p.add_argument("--out", default="capo-results", help="cache of frames and datasets")
    p.add_argument("--json", action="store_true", help="print the scores as JSON")
    _add_common(p, split=False)
    _add_threads(p)
    p.set_defaults(func=cmd_diagnose)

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
    p.add_argument("--episodes", type=int, default=None, help="default: the preset's collect.episodes")
    p.add_argument("--seed", type=int, default=None, help="collection seed (default: the preset's)")
    p.add_argument("--preset", default="quick", help="preset whose collect options are used")
    p.add_argument("--out", default="capo-results")
    p.add_argument("set", nargs="*", metavar="field=value", help="override preset fields, e.g. collect.frame_stride=4")
    _add_common(p, split=False)
    p.set_defaults(func=cmd_collect)

    p = sub.add_parser("train", help="train a predictor against a planner with an objective")
    p.add_argument("--planner", required=True)
    p.add_argument("--objective", required=True)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--preset", default="quick", help="preset whose collect/train options are used")
    p.add_argument("--out", default="capo-results")
    p.add_argument("set", nargs="*", metavar="field=value", help="override preset fields, e.g. train.epochs=5")
    p.add_argument("--tensorboard", default=None, metavar="DIR",
                   help="also write the epoch records as TensorBoard scalars under DIR/<planner>/<objective>/s<seed>")
    _add_common(p, split=False)
    p.set_defaults(func=cmd_train)

    p = sub.add_parser("grid", help="run a planner x objective x seed grid and print the tables", add_help=False,
                       formatter_class=argparse.RawDescriptionHelpFormatter,
                       description="Run the grid of a preset (with field=value overrides) and print its tables.")
    p.add_argument("-h", "--help", action=_GridHelp, help="show this help, with every override field, and exit")
    p.add_argument("--preset", default="quick", help="smoke | quick | paper | path/to/grid.toml")
    p.add_argument("--out", default="capo-results", help="results directory (SQLite store, tables, plots)")
    p.add_argument("--executor", default="local", choices=["local", "ray"])
    p.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1),
                   help="worker processes; 0 runs every task in this process (for a debugger: no time limit, "
                        "and a plugin that ends its process ends the grid)")
    p.add_argument("--address", default=None, help="address of an existing Ray cluster")
    p.add_argument("--max-cells", type=int, default=None, help="stop after this many new cells")
    p.add_argument("--quiet", action="store_true")
    p.add_argument("set", nargs="*", metavar="field=value",
                   help="override preset fields, e.g. eval.episodes=50 (every field: see below)")
    p.set_defaults(func=cmd_grid)

    p = sub.add_parser("table", help="print the tables of a results directory")
    p.add_argument("dir")
    p.add_argument("--format", default="md", choices=["md", "latex", "csv", "json"])
    p.add_argument("--reference", default=None,
                   help="objective every other row is paired against (default nll; e.g. attention for Weight_alpha)")
    p.add_argument("--frontier-objectives", default=None, metavar="OBJ[,OBJ...]",
                   help="compare only these objectives with the reference at matched speed (comma-separated, e.g. "
                        "cf_max,grad_pred; default: every trained objective). The target speeds lie inside every "
                        "compared arm's curves (joint), or where those share no speed range, inside each arm's and "
                        "the reference's (pairwise); naming fewer arms can give joint targets")
    p.set_defaults(func=cmd_table)

    p = sub.add_parser("plot", help="write PNG figures of a results directory")
    p.add_argument("dir")
    p.set_defaults(func=cmd_plot)
    _add_study_commands(sub)
    return parser


def _set_threads(threads: int | None) -> Callable[[], None]:
    """Set torch's intra-op threads for a command; returns what puts the previous count back."""
    import torch

    from capo.grid.cells import CELL_THREADS

    if threads is not None and threads < 1:
        raise SystemExit(f"capo: error: --threads must be >= 1, got {threads}")
    before = torch.get_num_threads()
    torch.set_num_threads(CELL_THREADS if threads is None else threads)
    return lambda: torch.set_num_threads(before)


def main(argv: Sequence[str] | None = None) -> int:
    os.environ.setdefault("PYTHONWARNINGS", "ignore::UserWarning")
    logging.basicConfig(level=logging.WARNING, format="capo: %(message)s")
    args = build_parser().parse_args(argv)
    restore = _set_threads(args.threads) if hasattr(args, "threads") else None
    try:
        return int(args.func(args) or 0)
    except (UnknownNameError, ValueError, FileNotFoundError, ImportError) as exc:
        print(f"capo {args.command}: error: {exc}", file=sys.stderr)
        return 2
    finally:
        if restore is not None:  # main() called in-process (a notebook, the tests) leaves torch as it was
            restore()


if __name__ == "__main__":
    raise SystemExit(main())
