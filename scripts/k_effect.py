"""Test-time K at matched speed: each arm at K = K2 minus the same arm at K = K1, on a store's frontier rows.

    python scripts/k_effect.py results/paper [--k 1,5] [--planners idm,stopper,mpc] [--objectives nll,cf_max]

Issue 21 measures every compared arm at K = 1 (the cells) and K = 5 (the frontier stage). The
headline compares arms at one K; this asks the other question: does the same model, sampled five
times per agent instead of once, collide less *at the same mean speed*, or does it only drive slower?
Per (planner, arm) with frontier rows at both Ks: target speeds inside every seed curve of both
(``capo.frontier_stats.default_targets``, anchored at both arms' default operating points, as the
value of foresight is), and the collision (or ``--quantity``) rate at K2 minus at K1 there, with the
two-level bootstrap interval of ``capo.frontier_stats`` (seeds, then the paired test episodes,
resampled together for both Ks). Prints one Markdown table; a pair without a common speed range is
listed with the rule that says why.
"""

from __future__ import annotations

import argparse
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from capo import frontier_stats as fs  # noqa: E402
from capo.store import ResultStore  # noqa: E402


def k_rows(store_dir: str, k_low: int, k_high: int, planners: list[str] | None, objectives: list[str] | None,
           quantity: str, resamples: int, seed: int) -> list[str]:
    """Markdown lines: per (planner, arm) measured at both Ks, arm at ``k_high`` minus at ``k_low``."""
    with ResultStore(os.path.join(store_dir, "results.sqlite"), read_only=True) as store:
        rows = store.frontier_episodes()
    data = fs.frontier_data(rows)
    boot = fs.bootstrap_frontier(data, resamples, seed)
    lines = [f"| planner | arm | seeds' common speeds K = {k_low} / K = {k_high} (m/s) | matched at | "
             f"K = {k_low} | K = {k_high} | Δ pp [95 % CI] | dropped |", "|---|---|---|---:|---:|---:|---:|---:|"]
    pairs = sorted({(a.scenario, a.planner, a.objective) for a in data.arms})
    for scenario, planner, objective in pairs:
        low, high = fs.ArmKey(scenario, planner, objective, k_low), fs.ArmKey(scenario, planner, objective, k_high)
        if low not in data.arms or high not in data.arms:
            continue
        if (planners and planner not in planners) or (objectives and objective not in objectives):
            continue
        ranges = " / ".join("{:.2f}-{:.2f}".format(*fs.speed_range(boot, a)) for a in (low, high))
        targets = fs.default_targets(boot, [low, high], [high, low])
        if not targets.speeds:
            lines.append(f"| {planner} | `{objective}` | {ranges} | {targets.rule} | | | | |")
            continue
        for speed in targets.speeds:
            m = fs.matched_at_speed(boot, high, low, speed, quantity)
            d, before, after = m.diff, m.reference_value.value, m.arm_value.value
            lines.append(f"| {planner} | `{objective}` | {ranges} | {speed:.2f} | {100 * before:.2f} % | "
                         f"{100 * after:.2f} % | {100 * d.value:+.2f} [{100 * d.ci_low:+.2f}, "
                         f"{100 * d.ci_high:+.2f}] | {d.dropped} / {resamples} |")
    return lines


def _names(text: str) -> list[str]:
    return [x for x in text.split(",") if x]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("store_dir", help="a grid's output folder (its results.sqlite)")
    ap.add_argument("--k", default="1,5", help="the two test-time Ks, lower first")
    ap.add_argument("--planners", default="", help="comma-separated (default: every planner)")
    ap.add_argument("--objectives", default="", help="comma-separated arms (default: every arm at both Ks)")
    ap.add_argument("--quantity", default="collision", choices=fs.RATES)
    ap.add_argument("--resamples", type=int, default=2000)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    k_low, k_high = (int(x) for x in args.k.split(","))
    if k_low >= k_high:
        raise SystemExit(f"--k: the lower K first, got {args.k}")
    print("\n".join(k_rows(args.store_dir, k_low, k_high, _names(args.planners), _names(args.objectives),
                           args.quantity, args.resamples, args.seed)))


if __name__ == "__main__":
    main()
