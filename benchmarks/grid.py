"""Wall time and peak memory of a grid preset with 1 and 2 local workers and with Ray.

    python benchmarks/grid.py [--preset quick] [--skip-ray] [field=value ...]

Each configuration runs `capo grid` in a fresh subprocess and a fresh results
directory. Peak memory is the largest resident set of any process the run waited for
(getrusage RUSAGE_CHILDREN); Ray's worker processes belong to the raylet, not to the
run, so for Ray it covers the driver only.
"""

from __future__ import annotations

import argparse
import resource
import subprocess
import sys
import tempfile
import time


def run(preset: str, extra: list[str], executor: str, workers: int, keep: str | None) -> tuple[float, float]:
    with tempfile.TemporaryDirectory() as tmp:
        out = f"{keep}/{executor}-x{workers}" if keep else tmp
        cmd = [sys.executable, "-m", "capo.cli", "grid", "--preset", preset, "--out", out, "--workers", str(workers),
               "--executor", executor, "--quiet", *extra]
        before = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
        start = time.perf_counter()
        subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
        wall = time.perf_counter() - start
        peak = max(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss, before) / 1024.0  # [MiB]
    return wall, peak


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--preset", default="quick")
    parser.add_argument("--skip-ray", action="store_true")
    parser.add_argument("--keep", default=None, help="keep each run's results under this directory")
    parser.add_argument("set", nargs="*")
    args = parser.parse_args()
    configs = [("local", 1), ("local", 2)] + ([] if args.skip_ray else [("ray", 2)])
    results = {}
    for executor, workers in configs:
        wall, peak = run(args.preset, args.set, executor, workers, args.keep)
        results[(executor, workers)] = wall
        print(f"{args.preset:>6} {executor:>5} x{workers}: {wall:8.1f} s wall, peak RSS {peak:7.0f} MiB", flush=True)
    base = results[("local", 1)]
    for (executor, workers), wall in results.items():
        print(f"speed-up {executor} x{workers} over local x1: {base / wall:.2f}x")


if __name__ == "__main__":
    main()
