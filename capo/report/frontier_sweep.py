"""A config field swept across stores, compared at matched speed: an arm against its reference per value.

The capacity sweep of issue 22 is the case in mind: ``train.hidden`` 16 / 32 / 64, ``cf_max``
against ``nll`` on idm, each value a grid with a frontier stage. :func:`sweep_rows` reads the
frontier rows of the two objectives from any number of stores and labels each arm with the
field's value (``cf_max@16``); a cell in two stores is read once. :func:`analyse_sweep` puts every
value's arms into one two-level bootstrap (:mod:`capo.frontier_stats`): the values share the
training seeds' expert data and the test episodes, so one draw of seeds and episodes serves every
value, and the difference between two values' gains (``(arm − reference) at v − (arm − reference)
at the baseline value``) gets an interval of its own, the question a capacity sweep asks ("does the
weighting help more when the model is small?"). Targets: speeds inside every value's two curves
(joint), else each value's own pair (pairwise, with no contrast), or given.
:func:`write_sweep` writes ``frontier_sweep.md``, ``.json`` and ``.png``; ``capo frontier-sweep``.
Nothing is filled in: a value without one of the arms, or whose curves miss a target, is said so.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from capo.frontier_stats import (
    DEFAULT_MARGIN,
    ArmCurve,
    ArmKey,
    Estimate,
    Matched,
    Targets,
    arm_curves,
    bootstrap_frontier,
    default_targets,
    estimate,
    frontier_data,
    given_targets,
    matched_at_speed,
    rate_at_speed,
)
from capo.report.exports import json_safe
from capo.report.stored import store_file
from capo.report.sweep import config_differences
from capo.store import ResultStore

FIELD, ARM, REFERENCE, PLANNER = "train.hidden", "cf_max", "nll", "idm"
# Config fields that differ between the cells of one sweep by design (besides the swept field).
_VARYING = {("seed",), ("objective",), ("objective_options",), ("collect", "seed"), ("train", "seed")}


def config_value(config: Mapping[str, Any], field: str) -> Any:
    """The value of dotted ``field`` (``train.hidden``) in a cell config; None where absent."""
    node: Any = config
    for part in field.split("."):
        if not isinstance(node, Mapping) or part not in node:
            return None
        node = node[part]
    return node


def arm_name(objective: str, value: Any) -> str:
    """The arm of ``objective`` at one value of the swept field, as the analysis labels it."""
    return f"{objective}@{value}"


def _sort_key(value: Any) -> tuple[int, Any]:
    return (0, value) if isinstance(value, (int, float)) and not isinstance(value, bool) else (1, str(value))


def sweep_rows(stores: Sequence[str | Path], field: str = FIELD, planner: str = PLANNER,
               objectives: Sequence[str] = (ARM, REFERENCE)) -> tuple[list[dict[str, Any]], list[Any], list[str]]:
    """The frontier rows of ``objectives`` on ``planner`` in ``stores``, each objective relabelled by its cell's
    value of ``field`` (:func:`arm_name`). Returns (rows, the values found in ascending order, notes)."""
    rows: list[dict[str, Any]] = []
    owner: dict[str, str] = {}  # cell hash -> the store it was read from
    configs: dict[str, Mapping[str, Any]] = {}  # cell hash -> its config, for the cells read
    notes: list[str] = []
    read: set[Path] = set()
    for store in stores:
        path = store_file(store)
        if not path.exists():
            raise FileNotFoundError(f"no store at {store} (looked for {path})")
        if path.resolve() in read:
            notes.append(f"{store} is named twice: read once.")
            continue
        read.add(path.resolve())
        with ResultStore(path, read_only=True) as db:
            config_of = {r["cell_hash"]: r["config"] for r in db.runs("done")}
            twice: set[str] = set()
            for row in db.frontier_episodes(planner=planner, objective=list(objectives)):
                h = row["cell_hash"]
                if owner.setdefault(h, str(store)) != str(store):
                    twice.add(h)
                    continue
                configs[h] = config_of[h]
                value = config_value(configs[h], field)
                if value is None:
                    raise ValueError(f"{store}: cell {row['objective']}/s{row['seed']} has no field {field!r}")
                rows.append({**row, "objective": arm_name(row["objective"], value)})
            if twice:
                notes.append(f"{len(twice)} cells of {store} are also in {owner[next(iter(twice))]}: read once.")
    found = sorted({config_value(c, field) for c in configs.values()}, key=_sort_key)
    across = config_differences(list(configs.values()), _VARYING | {tuple(field.split("."))})
    if across:
        notes.append(f"the cells differ in more than {field}: {'; '.join(across)}.")
    return rows, found, notes


@dataclass(frozen=True)
class ValueComparison:
    """``arm − reference`` at one value of the swept field and one target speed."""

    value: Any
    matched: Matched  # rates as fractions [-]
    scope: str  # "joint" | "pairwise" | "given"


@dataclass(frozen=True)
class Contrast:
    """How much more the arm gains at ``value`` than at ``baseline``: Δ(value) − Δ(baseline) at one speed [-]."""

    value: Any
    baseline: Any
    target: float  # [m/s]
    diff: Estimate  # [-] fractions of episodes


@dataclass(frozen=True)
class FrontierSweep:
    """Everything :func:`analyse_sweep` computes, with its settings."""

    field: str
    planner: str
    arm: str
    reference: str
    k: int
    quantity: str
    values: tuple[Any, ...]  # ascending
    baseline: Any  # the value the contrasts are taken against
    targets: tuple[Targets, ...]
    comparisons: tuple[ValueComparison, ...]
    contrasts: tuple[Contrast, ...]
    curves: tuple[ArmCurve, ...]
    resamples: int
    seed: int
    level: float
    notes: tuple[str, ...]


def analyse_sweep(rows: Sequence[Mapping[str, Any]], values: Sequence[Any], *, field: str = FIELD,
                  planner: str = PLANNER, arm: str = ARM, reference: str = REFERENCE, k: int = 1,
                  targets: Sequence[float] | None = None, baseline: Any = None, quantity: str = "collision",
                  resamples: int = 2000, seed: int = 0, level: float = 0.95, margin: float = DEFAULT_MARGIN,
                  notes: Sequence[str] = ()) -> FrontierSweep:
    """Per value, ``arm − reference`` in ``quantity`` at matched mean speed, and each value's gain against the
    ``baseline`` value's (default: the last value), from :func:`sweep_rows`' rows, at test-time ``k``."""
    out_notes = list(notes)
    mine = [r for r in rows if r["planner"] == planner and int(r["k"]) == k]
    if not mine:
        raise ValueError(f"no frontier rows of {planner} at K = {k}")
    data = frontier_data(mine)
    out_notes += data.notes
    boot = bootstrap_frontier(data, resamples, seed)
    scenario = next(iter(data.arms)).scenario
    key = {(obj, v): ArmKey(scenario, planner, arm_name(obj, v), k) for v in values for obj in (arm, reference)}
    present = [v for v in values if key[arm, v] in data.arms and key[reference, v] in data.arms]
    for v in values:
        missing = [obj for obj in (arm, reference) if key[obj, v] not in data.arms]
        if missing:
            out_notes.append(f"{field} = {v}: no frontier rows of {' or '.join(missing)} (K = {k}); not compared.")
    baseline = present[-1] if baseline is None and present else baseline
    if present and baseline not in present:
        raise ValueError(f"baseline value {baseline!r} has no comparison; values with both arms: {present}")
    every = [key[obj, v] for v in present for obj in (reference, arm)]
    plans: list[tuple[Targets, list[Any]]] = []
    if every and targets is not None:
        plans = [(given_targets(boot, every, targets), present)]
    elif every:
        joint = default_targets(boot, every, [key[reference, v] for v in present], margin)
        plans = [(joint, present)] if joint.speeds else []
        if not joint.speeds:
            out_notes.append(f"no joint target ({joint.rule.removeprefix('no target: ')}): each value compared "
                             f"at its own pair's speeds, no contrast between values.")
            for v in present:
                pair = replace(default_targets(boot, [key[reference, v], key[arm, v]], [key[reference, v]], margin),
                               scope="pairwise")
                plans.append((pair, [v]))
                if not pair.speeds:
                    out_notes.append(f"{field} = {v}: {pair.rule}.")
    comparisons, contrasts = [], []
    for t, at in plans:
        for speed in t.speeds:
            for v in at:
                comparisons.append(ValueComparison(v, matched_at_speed(boot, key[arm, v], key[reference, v], speed,
                                                                       quantity, level), t.scope))
            if len(at) < 2:
                continue
            gain = {v: rate_at_speed(boot, key[arm, v], speed, quantity)[0]
                    - rate_at_speed(boot, key[reference, v], speed, quantity)[0] for v in at}
            contrasts += [Contrast(v, baseline, float(speed), estimate(gain[v] - gain[baseline], level))
                          for v in at if v != baseline]
    curves = tuple(c for c in arm_curves(boot, level) if c.arm in set(every))
    return FrontierSweep(field, planner, arm, reference, k, quantity, tuple(present), baseline,
                         tuple(t for t, _ in plans), tuple(comparisons), tuple(contrasts), curves, resamples, seed,
                         level, tuple(out_notes))


# -- output ------------------------------------------------------------------------------------------

def _pp(e: Estimate, signed: bool = True) -> str:
    if not math.isfinite(e.value):
        return "n/a"
    f = "{:+.2f}" if signed else "{:.2f}"
    return f"{f.format(100 * e.value)} [{f.format(100 * e.ci_low)}, {f.format(100 * e.ci_high)}]"


def sweep_markdown(s: FrontierSweep, stores: Sequence[str]) -> str:
    pct = int(round(100 * s.level))
    lines = [f"# {s.field} swept: {s.arm} − {s.reference} at matched speed ({s.planner}, K = {s.k})", "",
             f"Stores: {', '.join(f'`{x}`' for x in stores)}. Values of `{s.field}`: "
             f"{', '.join(map(str, s.values)) or 'none with both arms'}.", "",
             f"Per value, {s.quantity}s of {s.arm} minus {s.reference} at the same mean speed, each training seed's "
             f"frontier interpolated linearly along its cruise speeds, never extrapolated (capo.frontier_stats); "
             f"[{pct}% CI]: {s.resamples} two-level bootstrap replicates (training seeds, then test episodes; one "
             f"draw for every value: the values share the seeds' expert data and the test episodes). Gain against "
             f"{s.field} = {s.baseline}: Δ at that value minus Δ at {s.baseline}, per replicate. Percentage points.",
             "", f"| {s.field} | matched at | {s.arm} (%) | {s.reference} (%) | Δ pp [{pct}% CI] | dropped | targets |",
             "|---:|---:|---:|---:|---:|---:|---|"]
    for c in s.comparisons:
        m = c.matched
        dropped = max(m.dropped_arm, m.dropped_reference)
        lines.append(f"| {c.value} | {m.target:.2f} m/s | {_pp(m.arm_value, False)} | {_pp(m.reference_value, False)} "
                     f"| {_pp(m.diff)} | {dropped} / {s.resamples} | {c.scope} |")
    if s.contrasts:
        lines += ["", f"| {s.field} | against | matched at | Δ − Δ({s.baseline}) pp [{pct}% CI] |",
                  "|---:|---:|---:|---:|"]
        lines += [f"| {c.value} | {c.baseline} | {c.target:.2f} m/s | {_pp(c.diff)} |" for c in s.contrasts]
    lines += ["", "Curves (means over seeds):", "", "| arm | cruise (m/s) | seeds | speed (m/s) | "
              f"{s.quantity}s (%) [{pct}% CI] |", "|---|---:|---:|---:|---:|"]
    for curve in s.curves:
        for p in curve.points:
            lines.append(f"| {curve.arm.objective} | {p.cruise_speed:.2f} | {p.seeds} | {p.speed.value:.2f} | "
                         f"{_pp(p.rate(s.quantity), False)} |")
    for t in s.targets:
        lines += ["", f"*Targets ({t.scope}): {t.rule}.*"]
    if s.notes:
        lines += ["", "Notes:", ""] + [f"- {n}" for n in s.notes]
    return "\n".join(lines) + "\n"


def sweep_payload(s: FrontierSweep, stores: Sequence[str]) -> dict[str, Any]:
    def est(e: Estimate) -> dict[str, Any]:
        return {"value": e.value, "ci_low": e.ci_low, "ci_high": e.ci_high, "replicates": e.replicates,
                "dropped": e.dropped}

    return {"field": s.field, "planner": s.planner, "arm": s.arm, "reference": s.reference, "k": s.k,
            "quantity": s.quantity, "values": list(s.values), "baseline": s.baseline, "stores": list(stores),
            "resamples": s.resamples, "bootstrap_seed": s.seed, "level": s.level, "units": "fractions of episodes",
            "comparisons": [{"value": c.value, "target_speed": c.matched.target, "scope": c.scope,
                             "arm": est(c.matched.arm_value), "reference": est(c.matched.reference_value),
                             "diff": est(c.matched.diff), "outside": list(c.matched.outside)}
                            for c in s.comparisons],
            "contrasts": [{"value": c.value, "baseline": c.baseline, "target_speed": c.target, "diff": est(c.diff)}
                          for c in s.contrasts],
            "curves": [{"arm": c.arm.objective, "kind": c.kind, "seeds": list(c.seeds),
                        "points": [{"cruise_speed": p.cruise_speed, "speed": est(p.speed),
                                    s.quantity: est(p.rate(s.quantity))} for p in c.points]} for c in s.curves],
            "notes": list(s.notes)}


def plot_sweep(s: FrontierSweep, path: Path) -> None:
    """Left: every value's two mean curves ({quantity} against speed). Right: Δ with its interval per value."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(10.0, 4.2), layout="constrained")
    FigureCanvasAgg(fig)
    left, right = fig.subplots(1, 2)
    colours = {v: f"C{i}" for i, v in enumerate(s.values)}
    for curve in s.curves:
        objective, _, value = curve.arm.objective.rpartition("@")
        match = [v for v in s.values if str(v) == value]
        if not match:
            continue
        x = [p.speed.value for p in curve.points]
        y = [100 * p.rate(s.quantity).value for p in curve.points]
        left.plot(x, y, marker="o", color=colours[match[0]], ls="-" if objective == s.arm else "--",
                  label=f"{objective} @ {value}")
    left.set_xlabel("mean speed (m/s)")
    left.set_ylabel(f"{s.quantity}s (%)")
    left.set_title(f"{s.planner}: {s.arm} (solid), {s.reference} (dashed)")
    if s.curves:
        left.legend(fontsize=7)
    speeds = sorted({c.matched.target for c in s.comparisons})
    for j, speed in enumerate(speeds):
        pts = [c for c in s.comparisons if c.matched.target == speed and math.isfinite(c.matched.diff.value)]
        if not pts:
            continue
        x = np.arange(len(s.values), dtype=float)[[s.values.index(c.value) for c in pts]] + 0.08 * (j - 0.5)
        y = np.array([100 * c.matched.diff.value for c in pts])
        lo = np.array([100 * c.matched.diff.ci_low for c in pts])
        hi = np.array([100 * c.matched.diff.ci_high for c in pts])
        right.errorbar(x, y, yerr=np.vstack([y - lo, hi - y]), marker="o", capsize=3, label=f"at {speed:.2f} m/s")
    right.axhline(0.0, color="0.5", lw=0.8, ls="--")
    right.set_xticks(range(len(s.values)), [str(v) for v in s.values])
    right.set_xlabel(s.field)
    right.set_ylabel(f"{s.quantity}s {s.arm} − {s.reference} (pp)")
    right.set_title(f"at matched speed, {int(round(100 * s.level))}% bootstrap interval")
    if speeds:
        right.legend(fontsize=8)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)


def write_sweep(stores: Sequence[str], out: Path, *, field: str = FIELD, planner: str = PLANNER, arm: str = ARM,
                reference: str = REFERENCE, k: int = 1, targets: Sequence[float] | None = None,
                baseline: Any = None, resamples: int = 2000, seed: int = 0, level: float = 0.95) -> str:
    """Analyse ``stores`` and write frontier_sweep.md / .json / .png into ``out``; returns the Markdown."""
    rows, values, notes = sweep_rows(stores, field, planner, (arm, reference))
    if not rows:
        raise ValueError(f"no frontier rows of {arm} or {reference} on {planner} in {', '.join(map(str, stores))}")
    if baseline is not None:  # given on the command line as text: the value it names
        baseline = next((v for v in values if str(v) == str(baseline)), baseline)
    result = analyse_sweep(rows, values, field=field, planner=planner, arm=arm, reference=reference, k=k,
                           targets=targets, baseline=baseline, resamples=resamples, seed=seed, level=level,
                           notes=notes)
    out.mkdir(parents=True, exist_ok=True)
    md = sweep_markdown(result, [str(x) for x in stores])
    (out / "frontier_sweep.md").write_text(md)
    payload = json_safe(sweep_payload(result, [str(x) for x in stores]))
    (out / "frontier_sweep.json").write_text(json.dumps(payload, indent=2) + "\n")
    plot_sweep(result, out / "frontier_sweep.png")
    return md
