"""Wall time, peak memory and per-stage breakdown of a grid preset, with 1 and 2 local workers and with Ray.

    python benchmarks/grid.py [--preset quick] [--configs local:1,local:2,ray:2] [--keep DIR] [field=value ...]
    python benchmarks/grid.py --preset paper --configs local:2 --keep results/paper-run   # the 3-hour budget

Each configuration runs `capo grid` in a fresh subprocess and a fresh results directory
(or ``DIR/<executor>-x<workers>`` with ``--keep``, which also resumes an interrupted run).
Peak memory is the largest resident set of any process the run waited for
(getrusage RUSAGE_CHILDREN); Ray's worker processes belong to the raylet, not to the run,
so for Ray it covers the driver only. The breakdown sums the grid's ``stages.jsonl``
(collect, pretrain, each objective's training, evaluation) per planner; stage times are
per process, so with 2 workers they add up to about twice the wall time.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path


def run(preset: str, extra: list[str], executor: str, workers: int, out: Path) -> tuple[float, float]:
    cmd = [sys.executable, "-m", "capo.cli", "grid", "--preset", preset, "--out", str(out), "--workers", str(workers),
           "--executor", executor, "--quiet", *extra]
    before = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    start = time.perf_counter()
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
    wall = time.perf_counter() - start
    peak = max(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss, before) / 1024.0  # [MiB]
    return wall, peak


def breakdown(out: Path) -> str:
    """Markdown table: seconds per planner and stage (training per objective) from ``stages.jsonl``."""
    path = out / "stages.jsonl"
    if not path.exists():
        return "(no stages.jsonl)"
    seconds: dict[str, dict[str, float]] = defaultdict(lambda: defaultdict(float))
    for line in path.read_text().splitlines():
        e = json.loads(line)
        if e["stage"] == "train" and e.get("kind") == "baseline":
            continue
        column = f"train {e['objective']}" if e["stage"] == "train" else e["stage"]
        if e["stage"] == "eval":
            column = "eval baselines" if e.get("kind") == "baseline" else "eval learned"
        seconds[e["planner"]][column] += e["wall_s"]
    columns = sorted({c for per in seconds.values() for c in per}, key=lambda c: (not c.startswith("collect"),
                                                                                  not c.startswith("pretrain"),
                                                                                  c.startswith("eval"), c))
    lines = ["| planner | " + " | ".join(columns) + " | total |", "|---" * (len(columns) + 2) + "|"]
    for planner, per in sorted(seconds.items()):
        cells = [f"{per.get(c, 0.0):.0f}" for c in columns]
        lines.append(f"| {planner} | " + " | ".join(cells) + f" | {sum(per.values()):.0f} |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="quick")
    parser.add_argument("--configs", default="local:1,local:2,ray:2", help="executor:workers, comma separated")
    parser.add_argument("--keep", default=None, help="keep (and resume) each run's results under this directory")
    parser.add_argument("set", nargs="*")
    args = parser.parse_args()
    configs = [(c.split(":")[0], int(c.split(":")[1])) for c in args.configs.split(",")]
    results = {}
    for executor, workers in configs:
        with tempfile.TemporaryDirectory() as tmp:
            out = Path(args.keep) / f"{executor}-x{workers}" if args.keep else Path(tmp)
            wall, peak = run(args.preset, args.set, executor, workers, out)
            results[(executor, workers)] = wall
            print(f"{args.preset:>6} {executor:>5} x{workers}: {wall:8.1f} s wall, peak RSS {peak:7.0f} MiB",
                  flush=True)
            print(breakdown(out), flush=True)
    if ("local", 1) in results:
        base = results[("local", 1)]
        for (executor, workers), wall in results.items():
            print(f"speed-up {executor} x{workers} over local x1: {base / wall:.2f}x")


if __name__ == "__main__":
    main()
