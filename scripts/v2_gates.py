"""The gates of jaywalk version 2 (issue 22) from the frontier points of results/calibration/v2/run.sh.

    python scripts/v2_gates.py [results/calibration/v2] [--plot results/calibration/v2/frontier.png]
    python scripts/v2_gates.py results/highway/gates --limit 30 --targets 14,15,16,17   # highway@2's

``--limit`` is the road's limit (the default cruise speed, gate 1's point; jaywalk's by default) and
``--targets`` the matched mean speeds of gates 2 and 3 (jaywalk's 10-16 m/s by default).

Reads every ``<planner>-<predictor>-k<K>-s<seed>-c<cruise>.json`` (one ``capo frontier --json``
point each), pools the evaluation seeds per (planner, predictor, K, cruise speed) and prints:

- each reference's curve: mean speed, collision rate with its Wilson 95 % interval, success, timeouts;
- gate 1: the oracle at K = 1 at the road's limit (the default cruise speed): success >= 95 %,
  collisions <= 1.5 %;
- gate 2, the value of foresight: at matched mean speeds 10, 11, ..., 16 m/s (each curve
  interpolated linearly between its measured points, never extrapolated), constant velocity's
  collision rate against the oracle's at K = 5 (>= 3x and >= 3 pp) and at K = 1 (>= 2x).
  A speed outside either curve's measured range is reported as such, not as a pass;
- gate 3, learned and competent (the points of ``learned.sh``, predictors ``nll_t<training seed>``): at
  the same matched speeds, the mean over training seeds of the `nll` R2P2's collision rate (each
  seed's curve interpolated alone) lies below constant velocity's by at least a third of the value
  of foresight there (constant velocity − the oracle at K = 1, the learned models' test-time K).

``--plot PATH`` also draws the frontier figure: per planner, collision rate (Wilson 95 % bars)
against mean speed for each reference, the seeds pooled.
"""

from __future__ import annotations

import argparse
import json
import math
import re
from collections import defaultdict
from pathlib import Path

NAME = re.compile(r"^(?P<planner>[a-z_]+)-(?P<predictor>[a-z_]+(?:_t\d+)?)"
                  r"-k(?P<k>\d+)-s(?P<seed>\d+)-c(?P<cruise>[\d.]+)\.json$")
TARGETS = [10.0, 11.0, 12.0, 13.0, 14.0, 15.0, 16.0]  # [m/s] matched mean speeds of gate 2
LIMIT = 20.1168  # [m/s] the road's limit, the default cruise speed


def wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95 % Wilson score interval of a proportion k / n."""
    if n == 0:
        return math.nan, math.nan
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return centre - half, centre + half


def load(root: Path) -> dict[tuple[str, str, int], dict[float, dict[str, float]]]:
    """(planner, predictor, K) -> cruise speed -> pooled point (speed, collisions, episodes, ...)."""
    pooled: dict[tuple[str, str, int], dict[float, dict[str, float]]] = defaultdict(dict)
    for path in sorted(root.glob("*.json")):
        m = NAME.match(path.name)
        if not m:
            continue
        (point,) = json.loads(path.read_text())
        key = (m["planner"], m["predictor"], int(m["k"]))
        cruise = float(m["cruise"])
        acc = pooled[key].setdefault(cruise, {"speed_sum": 0.0, "collisions": 0, "timeouts": 0, "successes": 0.0,
                                              "episodes": 0, "seeds": 0})
        n = int(point["episodes"])
        acc["speed_sum"] += float(point["speed"]) * n
        acc["collisions"] += int(point["collisions"])
        acc["timeouts"] += int(point["timeouts"])
        acc["successes"] += float(point["success_rate"]) / 100 * n
        acc["episodes"] += n
        acc["seeds"] += 1
    return pooled


def curve(points: dict[float, dict[str, float]]) -> list[tuple[float, float]]:
    """(mean speed, collision rate) in cruise-speed order."""
    return [(p["speed_sum"] / p["episodes"], p["collisions"] / p["episodes"]) for _, p in sorted(points.items())]


def at_speed(c: list[tuple[float, float]], target: float) -> float:
    """The collision rate at mean speed ``target`` on the first segment that brackets it; NaN outside."""
    for (x0, y0), (x1, y1) in zip(c, c[1:]):
        lo, hi = min(x0, x1), max(x0, x1)
        if lo <= target <= hi:
            return y0 if hi == lo else y0 + (y1 - y0) * (target - x0) / (x1 - x0)
    return math.nan


def plot(data: dict[tuple[str, str, int], dict[float, dict[str, float]]], path: Path) -> None:
    """One panel per planner: each reference's collision rate against its mean speed, 95 % Wilson bars."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    planners = sorted({p for p, _, _ in data})
    fig, axes = plt.subplots(1, len(planners), figsize=(4.2 * len(planners), 3.4), sharey=True, squeeze=False)
    for ax, planner in zip(axes[0], planners):
        for (name, predictor, k), points in sorted(data.items()):
            if name != planner:
                continue
            rows = sorted(points.values(), key=lambda q: q["speed_sum"] / q["episodes"])
            speed = [q["speed_sum"] / q["episodes"] for q in rows]
            rate = [100 * q["collisions"] / q["episodes"] for q in rows]
            bounds = [wilson(int(q["collisions"]), int(q["episodes"])) for q in rows]
            err = [[r - 100 * lo for r, (lo, _) in zip(rate, bounds)],
                   [100 * hi - r for r, (_, hi) in zip(rate, bounds)]]
            ax.errorbar(speed, rate, yerr=err, marker="o", capsize=3, label=f"{predictor} K={k}")
        ax.set_title(planner)
        ax.set_xlabel("mean speed [m/s]")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)  # per panel: the panels hold different series (learned gates per planner)
    axes[0][0].set_ylabel("collisions [% of episodes]")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("root", nargs="?", default="results/calibration/v2")
    ap.add_argument("--plot", type=Path, default=None, help="also write the frontier figure here (PNG)")
    ap.add_argument("--limit", type=float, default=LIMIT, help="the road's limit [m/s]: gate 1's cruise speed")
    ap.add_argument("--targets", default=",".join(f"{t:g}" for t in TARGETS),
                    help="matched mean speeds of gates 2 and 3 [m/s], comma-separated")
    args = ap.parse_args()
    limit, targets = args.limit, [float(t) for t in args.targets.split(",")]
    data = load(Path(args.root))
    if args.plot is not None:
        plot(data, args.plot)
    planners = sorted({p for p, _, _ in data})
    print("| planner | predictor | cruise m/s | seeds | episodes | mean speed m/s | collisions [95 % CI] | success "
          "| timeouts |")
    print("|---|---|---:|---:|---:|---:|---:|---:|---:|")
    for key in sorted(data):
        for cruise, p in sorted(data[key].items()):
            n = p["episodes"]
            lo, hi = wilson(p["collisions"], n)
            print(f"| {key[0]} | {key[1]} K={key[2]} | {cruise:.1f} | {p['seeds']} | {n} | {p['speed_sum'] / n:.2f} | "
                  f"{100 * p['collisions'] / n:.1f} % [{100 * lo:.1f}, {100 * hi:.1f}] | "
                  f"{100 * p['successes'] / n:.1f} % | "
                  f"{100 * p['timeouts'] / n:.1f} % |")
    print()
    for planner in planners:
        o1 = data.get((planner, "oracle", 1), {}).get(limit)
        if o1:
            n = o1["episodes"]
            ok = o1["successes"] / n >= 0.95 and o1["collisions"] / n <= 0.015
            print(f"{planner}: gate 1, oracle K=1 at the limit: success {100 * o1['successes'] / n:.1f} %, collisions "
                  f"{100 * o1['collisions'] / n:.2f} % ({n} episodes): {'met' if ok else 'MISSED'}")
        cv = curve(data.get((planner, "constant_velocity", 1), {}))
        for k, ratio, gap in ((5, 3.0, 0.03), (1, 2.0, None)):
            oc = curve(data.get((planner, "oracle", k), {}))
            if not cv or not oc:
                continue
            parts = []
            for t in targets:
                a, b = at_speed(cv, t), at_speed(oc, t)
                if math.isnan(a) or math.isnan(b):
                    parts.append(f"{t:g}: outside")
                    continue
                passed = a >= ratio * b and (gap is None or a - b >= gap)
                parts.append(f"{t:g}: {100 * a:.1f} vs {100 * b:.1f} % {'ok' if passed else 'MISS'}")
            print(f"{planner}: gate 2, CV vs oracle K={k} (>= {ratio:g}x{'' if gap is None else ' and >= 3 pp'}): "
                  + "; ".join(parts))
        learned_gate(planner, data, cv, targets)


def learned_gate(planner: str, data: dict[tuple[str, str, int], dict[float, dict[str, float]]],
                 cv: list[tuple[float, float]], targets: list[float]) -> None:
    """Print gate 3 for one planner: nll (mean over training seeds) vs CV − (CV − oracle K=1) / 3."""
    seeds = sorted(p for (name, p, k) in data if name == planner and k == 1 and p.startswith("nll_t"))
    o1 = curve(data.get((planner, "oracle", 1), {}))
    if not seeds or not cv or not o1:
        return
    curves = [curve(data[(planner, s, 1)]) for s in seeds]
    parts = []
    for t in targets:
        a, b = at_speed(cv, t), at_speed(o1, t)
        rates = [at_speed(c, t) for c in curves]
        if math.isnan(a) or math.isnan(b) or any(math.isnan(r) for r in rates):
            parts.append(f"{t:g}: outside")
            continue
        learned = sum(rates) / len(rates)
        need = a - (a - b) / 3  # at most this: below CV by a third of the value of foresight
        parts.append(f"{t:g}: nll {100 * learned:.1f} vs CV {100 * a:.1f} / oracle {100 * b:.1f} % "
                     f"(need <= {100 * need:.1f}) {'ok' if learned <= need else 'MISS'}")
    print(f"{planner}: gate 3, nll R2P2 ({len(seeds)} training seeds: {', '.join(seeds)}) below CV by a third of "
          f"the value of foresight: " + "; ".join(parts))


if __name__ == "__main__":
    main()
