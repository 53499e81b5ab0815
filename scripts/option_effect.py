"""What did a protocol option change? Paired comparison of two result stores, arm by arm.

    python scripts/option_effect.py OLD.sqlite NEW.sqlite [--planner idm] [--markdown]

Cells are matched by (planner, objective, seed), not by hash: the two stores ran the same
grid with one option changed (e.g. ``train.weight_refresh``, ``eval.control_error_every``),
so the hashes differ. Per (planner, objective) present in both, the new arm is paired with the
old one on common training seeds and test episodes (common random numbers: the same episode
seeds), and :func:`capo.stats.paired_test` gives new - old for collisions, success, timeouts
(fractions of episodes; exact sign-flip test over episodes), speed [m/s] and the control
error [m/s^2] (paired t over episodes), each with a two-level cluster-bootstrap 95 % interval
that resamples test episodes with all their seeds together. Also counts the episodes whose
outcome and step count are identical in both stores (an option that leaves the driving alone
gives all of them). Read-only on both stores.
"""

from __future__ import annotations

import argparse
import sqlite3
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from capo.stats import pair_arms, paired_test  # noqa: E402

QUANTITIES = (("collision", True), ("success", True), ("timeout", True), ("speed", False), ("control_error", False))


def arms(path: str, planner: str | None) -> dict[tuple[str, str], dict[int, dict[int, dict[str, float]]]]:
    """(planner, objective) -> seed -> episode seed -> the row's quantities, of the done cells."""
    if not Path(path).is_file():
        raise SystemExit(f"no result store at {path}")
    con = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
    sql = ("SELECT r.planner, r.objective, r.seed, e.episode_seed, e.outcome, e.steps, e.speed, e.control_error "
           "FROM episodes e JOIN runs r USING (cell_hash) WHERE r.status = 'done'"
           + (" AND r.planner = ?" if planner else ""))
    out: dict[tuple[str, str], dict[int, dict[int, dict[str, float]]]] = {}
    for p, o, seed, episode, outcome, steps, speed, control_error in con.execute(sql, (planner,) if planner else ()):
        out.setdefault((p, o), {}).setdefault(int(seed), {})[int(episode)] = {
            "collision": float(outcome == "collision"), "success": float(outcome == "success"),
            "timeout": float(outcome == "timeout"), "speed": float(speed),
            "control_error": float("nan") if control_error is None else float(control_error),
            "outcome": outcome, "steps": int(steps)}
    con.close()
    return out


def compare(old: dict, new: dict) -> list[dict[str, object]]:
    """One result per (planner, objective) in both: identical-episode count and the paired tests."""
    results = []
    for key in sorted(set(old) & set(new)):
        a, b = old[key], new[key]
        same = total = 0
        for seed in set(a) & set(b):
            for e in set(a[seed]) & set(b[seed]):
                total += 1
                same += (a[seed][e]["outcome"], a[seed][e]["steps"]) == (b[seed][e]["outcome"], b[seed][e]["steps"])
        tests = {}
        for q, binary in QUANTITIES:
            flat = lambda arm: {(s, e): row[q] for s, rows in arm.items() for e, row in rows.items()}  # noqa: E731
            pairing = pair_arms(flat(b), flat(a))
            tests[q] = paired_test(q, pairing.x, pairing.y, binary=binary, dropped=pairing.dropped)
        results.append({"arm": f"{key[0]}/{key[1]}", "same": same, "total": total, "tests": tests})
    return results


def render(results: list[dict[str, object]], markdown: bool) -> str:
    def cell(t) -> str:  # noqa: ANN001
        scale, unit = (100.0, " pp") if t.binary else (1.0, "")
        return (f"{scale * t.diff:+.2f}{unit} [{scale * t.ci_low:+.2f}, {scale * t.ci_high:+.2f}] "
                f"p={t.p_value:.2g}")

    head = ["arm", "identical episodes", *[q for q, _ in QUANTITIES]]
    lines = []
    if markdown:
        lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in results:
        tests = r["tests"]
        values = [str(r["arm"]), f"{r['same']} / {r['total']}", *[cell(tests[q]) for q, _ in QUANTITIES]]
        lines.append("| " + " | ".join(values) + " |" if markdown else "  ".join(values))
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("old")
    ap.add_argument("new")
    ap.add_argument("--planner")
    ap.add_argument("--markdown", action="store_true", help="a Markdown table (else plain lines)")
    args = ap.parse_args(argv)
    results = compare(arms(args.old, args.planner), arms(args.new, args.planner))
    if not results:
        print("the stores have no (planner, objective) arm in common")
        return 2
    print(render(results, args.markdown))
    n = np.array([r["total"] for r in results])
    print(f"\n{len(results)} arms, {int(n.sum())} paired (seed, episode) rows; new - old, 95 % cluster-bootstrap "
          "intervals over test episodes (seeds resampled within)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
