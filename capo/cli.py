"""The ``capo`` command line: eval, planners, render, collect, train, grid, table, plot."""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import Any, Callable, Sequence

from capo.registry import PLANNERS, UnknownNameError


def _progress(description: str, total: int, quiet: bool = False) -> Any:
    """A rich progress bar (a no-op object when quiet)."""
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
                              TimeElapsedColumn(), transient=True, stream=sys.stderr)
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

    for extra in _EXTRA_COMMANDS:
        extra(sub)
    return parser


_EXTRA_COMMANDS: list[Callable[[Any], None]] = []


def main(argv: Sequence[str] | None = None) -> int:
    os.environ.setdefault("PYTHONWARNINGS", "ignore::UserWarning")
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (UnknownNameError, ValueError, FileNotFoundError, TypeError) as exc:
        print(f"capo {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
