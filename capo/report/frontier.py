"""The safety-speed frontier in the report: the matched-speed section in every table format, a figure per planner.

Drawn from a :class:`capo.frontier_stats.FrontierAnalysis` (:func:`capo.frontier_stats.analyse_frontier`
of the frontier stage's episode rows):

- :func:`frontier_sections`: neutral :class:`~capo.report.tables.Table` s, per planner: the
  curves (per arm and cruise speed: mean speed, collision / success / timeout rates with
  intervals), the headline (each arm's collisions minus the reference's at matched mean speed),
  the speed at matched collision rate, the value of foresight (constant velocity minus the
  oracle at matched speed, per oracle K), and the protocol (cruise speeds, episodes, seeds, K,
  interpolation, bootstrap, the target rule); each comparison names the rule that gave its
  targets (``Targets``: joint, pairwise or given, :attr:`capo.frontier_stats.Targets.scope`;
  each table's footnotes give the rules and the arms left without a target); beside each
  headline difference, as a secondary column, the fitted linear adjustment's difference for
  the same arm (``fits``: :func:`capo.report.speed.arm_fits`, the grid's cells at their own
  operating point);
- :func:`frontier_markdown`, :func:`frontier_latex`, :func:`frontier_csv` (one line per
  comparison), :func:`curves_csv` (one line per curve point), :func:`frontier_json`, and
  :func:`write_frontier_tables` (``frontier.md``, ``.tex``, ``.csv``, ``_curves.csv``, ``.json``);
- :func:`write_frontier_plots`: ``frontier_<planner>.png``, collision rate against mean speed,
  every arm and reference a curve with its interval band.

Rates print in %, their differences in percentage points (pp), speeds in m/s.
"""

from __future__ import annotations

import json
import math
import os
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from capo.frontier_stats import (
    INTERPOLATION_RULE,
    MATCHED_RATE_RULE,
    RATES,
    ArmCurve,
    ArmKey,
    Estimate,
    FrontierAnalysis,
    Matched,
    Targets,
    bootstrap_rule,
    default_target_rule,
    scope_of,
)
from capo.plugin_info import display_info, latex_escape, order_key
from capo.report.exports import csv_text, json_safe
from capo.report.latex import tex_comment, tex_table
from capo.report.markdown import md_table
from capo.report.speed import FITTED_RULE, SpeedFit
from capo.report.tables import Cell, Table

_PCT = 100.0
_RATE_LABEL = {"collision": "Collisions", "success": "Success", "timeout": "Timeouts"}
# The fitted linear adjustment of each headline arm (capo.report.speed.arm_fits), keyed by the arm at its cells' K;
# None: not computed (the report has no run configs, so the cells' K is unknown, or the caller gave no cells).
Fits = Mapping[ArmKey, SpeedFit] | None
FITTED_NOTE = f"Fitted: {FITTED_RULE}."


# -- printed values ---------------------------------------------------------------------------------

def _scale(quantity: str) -> tuple[float, str]:
    """(printed = scale x stored, unit) of a compared quantity: a rate in %, speed in m/s."""
    return (_PCT, "%") if quantity in RATES else (1.0, "m/s")


def estimate_text(e: Estimate, scale: float = 1.0, digits: int = 2, signed: bool = False) -> str:
    """``12.34 [11.90, 12.80]``; ``n/a`` when undefined, ``[no replicate]`` when no replicate defines it."""
    if not math.isfinite(e.value):
        return "n/a"
    fmt = f"{{:{'+' if signed else ''}.{digits}f}}"
    ci = (f"[{fmt.format(scale * e.ci_low)}, {fmt.format(scale * e.ci_high)}]" if math.isfinite(e.ci_low)
          else "[no replicate]")
    return f"{fmt.format(scale * e.value)} {ci}"


def _arm_cell(arm: ArmKey) -> Cell:
    info = display_info(arm.objective)
    return Cell(f"{info.label}, K = {arm.k}", tex=f"{info.latex}, $K = {arm.k}$")


def _planner_name(analysis: FrontierAnalysis, scenario: str, planner: str) -> str:
    """A planner's title key: ``scenario/planner`` when the analysis spans several scenarios."""
    return f"{scenario}/{planner}" if len({s for s, _ in analysis.planners}) > 1 else planner


def _dropped_cell(m: Matched) -> Cell:
    return Cell(f"{m.diff.dropped} / {m.diff.replicates + m.diff.dropped}")


def _outside_note(m: Matched) -> str:
    return f"{m.arm.label} at {_target_text(m)}: outside the curve of {', '.join(m.outside)}; not extrapolated"


def _target_text(m: Matched) -> str:
    return f"{m.target:.2f} m/s" if m.given == "speed" else f"{_PCT * m.target:.2f} % {m.given}"


# -- tables ---------------------------------------------------------------------------------------

def curve_table(analysis: FrontierAnalysis, scenario: str, planner: str) -> Table:
    """One planner's curves: per arm (a section) and cruise speed, speed and rates with intervals."""
    pct = int(round(100 * analysis.level))
    header = (Cell("Cruise speed (m/s)", short="Cruise"), Cell("Seeds"), Cell("Episodes"),
              Cell(f"Speed (m/s) [{pct}% CI]", short="Speed"),
              *(Cell(f"{_RATE_LABEL[q]} (%) [{pct}% CI]", tex=f"{_RATE_LABEL[q]} (\\%) [{pct}\\% CI]",
                     short=_RATE_LABEL[q]) for q in RATES))
    lines: list[tuple[Cell, ...] | str] = []
    for c in _curves_of(analysis, scenario, planner):
        lines.append(f"{display_info(c.arm.objective).label}, K = {c.arm.k} ({c.kind}, seeds "
                     f"{', '.join(map(str, c.seeds))})")
        lines += [(Cell(f"{p.cruise_speed:.2f}"), Cell(str(p.seeds)), Cell(str(p.episodes)),
                   Cell(estimate_text(p.speed)), *(Cell(estimate_text(p.rate(q), _PCT, 1)) for q in RATES))
                  for p in c.points]
    return Table(f"Planner {_planner_name(analysis, scenario, planner)}: safety–speed curves (means over seeds)",
                 header, tuple(lines), compact=(0, 3, 4, 5, 6, 1, 2))


def _curves_of(analysis: FrontierAnalysis, scenario: str, planner: str) -> list[ArmCurve]:
    curves = [c for c in analysis.curves if (c.arm.scenario, c.arm.planner) == (scenario, planner)]
    return sorted(curves, key=lambda c: (order_key(c.arm.objective), c.arm.k))


def _matched_lines(results: Sequence[Matched], targets: Sequence[Targets], digits: int = 2
                   ) -> tuple[tuple[Cell, ...], ...]:
    """Per comparison: arm, target, the two values, the difference, dropped replicates, ambiguous ones, and the
    rule of its targets (of ``targets``: joint, pairwise or given)."""
    out = []
    for m in results:
        scale, _ = _scale(m.quantity)
        out.append((_arm_cell(m.arm), Cell(_target_text(m)),
                    Cell(estimate_text(m.arm_value, scale, digits)),
                    Cell(estimate_text(m.reference_value, scale, digits)),
                    Cell(estimate_text(m.diff, scale, digits, signed=True)), _dropped_cell(m), Cell(str(m.ambiguous)),
                    Cell(scope_of(targets, m))))
    return tuple(out)


def _matched_header(first: str, value: str, reference: str, unit: str, level: float) -> tuple[Cell, ...]:
    pct = int(round(100 * level))
    tex_unit = unit.replace("%", r"\%")
    return (Cell(first), Cell("Matched at", short="At"), Cell(f"{value} ({unit})", tex=f"{value} ({tex_unit})"),
            Cell(f"{reference} ({unit})", tex=f"{latex_escape(reference)} ({tex_unit})"),
            Cell(f"Δ {'pp' if unit == '%' else unit} [{pct}% CI]", tex=f"$\\Delta$ {'pp' if unit == '%' else unit} "
                 f"[{pct}\\% CI]", short="Δ"), Cell("Dropped"), Cell("Ambiguous", short="Amb."), Cell("Targets"))


FITTED_HEADER = Cell("Fitted Δ pp ± SE (linear, cells)", tex=r"Fitted $\Delta$ pp $\pm$ SE (linear, cells)",
                     short="Fitted Δ")


def _matched_table(title: str, results: Sequence[Matched], targets: Sequence[Targets], first: str, value: str,
                   reference: str, unit: str, level: float, footnotes: Sequence[str] = (),
                   fitted: Sequence[Cell] | None = None) -> Table:
    """A comparison table (``targets``: those the comparisons were made at); ``fitted`` (the headline): per
    comparison the fitted difference, a column after Δ."""
    outside = tuple(_outside_note(m) for m in results if m.outside)
    header, lines = _matched_header(first, value, reference, unit, level), _matched_lines(results, targets)
    compact = (0, 1, 4, 5, 2, 3, 6, 7)
    if fitted is not None:
        header = (*header[:5], FITTED_HEADER, *header[5:])
        lines = tuple((*line[:5], f, *line[5:]) for line, f in zip(lines, fitted))
        compact = (0, 1, 4, 5, 6, 2, 3, 7, 8)
    return Table(title, header, lines, (*footnotes, *outside), compact=compact)


def fit_of(fits: Fits, m: Matched) -> SpeedFit | None:
    """The fitted linear adjustment of comparison ``m`` (collisions at matched speed), None without one."""
    if fits is None or m.given != "speed" or m.quantity != "collision":
        return None
    fit = fits.get(m.arm)
    return fit if fit is not None and fit.objectives[0] == m.reference.objective else None


def fitted_text(fit: SpeedFit | None, objective: str) -> str:
    """``-0.81 ± 0.90 (6 cells)``; ``± n/a`` without residual dof; ``–`` where the fit is not defined."""
    if fit is None:
        return "–"
    value, se = fit.offsets[objective], fit.offsets_se[objective]
    if not math.isfinite(value):
        return f"– ({fit.cells} cells)"
    return f"{value:+.2f} ± {f'{se:.2f}' if math.isfinite(se) else 'n/a'} ({fit.cells} cells)"


def _fitted_cell(fit: SpeedFit | None, objective: str) -> Cell:
    text = fitted_text(fit, objective)
    return Cell(text, tex=text.replace("–", "--").replace("±", r"$\pm$"))


def _fits_note(fits: Fits, scenario: str, planner: str, k: int) -> tuple[str, ...]:
    """Why a headline table's fitted column is empty, when it is for the whole table."""
    if fits is None:
        return ("Fitted: not computed (it needs the grid's cells with their run configs, which give their "
                "test-time K).",)
    ks = sorted({a.k for a in fits if (a.scenario, a.planner) == (scenario, planner)})
    if ks and k not in ks:
        return (f"Fitted: the cells were measured at K = {', '.join(map(str, ks))}, none at K = {k}.",)
    return ()


def _group(results: Sequence[Matched], scenario: str, planner: str) -> dict[int, list[Matched]]:
    """K of the reference -> the comparisons of one planner."""
    out: dict[int, list[Matched]] = {}
    for m in results:
        if (m.arm.scenario, m.arm.planner) == (scenario, planner):
            out.setdefault(m.reference.k, []).append(m)
    return out


def _targets_of(targets: Sequence[Targets], scenario: str, planner: str) -> list[Targets]:
    return [t for t in targets if (t.scenario, t.planner) == (scenario, planner)]


def target_notes(targets: Sequence[Targets]) -> list[str]:
    """The footnotes of one table's targets: each rule, which rule gave whose targets, the arms left without."""
    out = []
    for t in targets:
        reason = t.rule.removeprefix("no target: ")
        if t.scope != "pairwise":
            out.append(f"Targets: {t.rule}." if t.speeds else
                       f"No joint target ({reason}): targets pairwise, each arm with {t.arms[0].label} alone.")
        elif t.speeds:
            out.append(f"Targets, pairwise with {t.arms[1].label}: {t.rule}.")
        else:
            out.append(f"{t.arms[1].label}: not compared, no pairwise target either ({reason}).")
    return out


def matched_tables(analysis: FrontierAnalysis, scenario: str, planner: str, fits: Fits = None) -> tuple[Table, ...]:
    """One planner's headline (per K, with the fitted column from ``fits``), speed at matched rate (per K) and
    value of foresight (per oracle K)."""
    name = _planner_name(analysis, scenario, planner)
    ref = display_info(analysis.reference).label
    rate = _RATE_LABEL[analysis.quantity]
    out = []
    for k, results in sorted(_group(analysis.headline, scenario, planner).items()):
        targets = [t for t in _targets_of(analysis.targets, scenario, planner) if any(a.k == k for a in t.arms)]
        rules = target_notes(targets)
        fitted = None  # the fit is of collisions only
        if analysis.quantity == "collision":
            fitted = [_fitted_cell(fit_of(fits, m), m.arm.objective) for m in results]
            rules += _fits_note(fits, scenario, planner, k)
        out.append(_matched_table(f"Planner {name}, K = {k}: {rate.lower()} against {ref} at matched mean speed",
                                  results, targets, "Arm", rate, ref, "%", analysis.level, rules, fitted))
    for k, results in sorted(_group(analysis.matched_rate, scenario, planner).items()):
        out.append(_matched_table(f"Planner {name}, K = {k}: mean speed against {ref} at matched "
                                  f"{analysis.quantity} rate (that of {ref}'s mean curve at each target speed)",
                                  results, analysis.targets, "Arm", "Speed", ref, "m/s", analysis.level))
    results = [m for ms in _group(analysis.foresight, scenario, planner).values() for m in ms]
    if results:
        perfect = display_info(analysis.perfect).label
        lines = _matched_lines(results, analysis.foresight_targets)
        # The arm column names the oracle's K: the row is "constant velocity − the oracle at K".
        lines = tuple((Cell(f"{perfect}, K = {m.reference.k}", tex=f"{display_info(analysis.perfect).latex}, "
                            f"$K = {m.reference.k}$"), *line[1:]) for m, line in zip(results, lines))
        rules = target_notes(_targets_of(analysis.foresight_targets, scenario, planner))
        header = _matched_header("Oracle", display_info(analysis.model).label, perfect, "%", analysis.level)
        out.append(Table(f"Planner {name}: value of foresight, {display_info(analysis.model).label} − {perfect} "
                         f"{rate.lower()} at matched mean speed", header, lines,
                         (*rules, *(_outside_note(m) for m in results if m.outside)),
                         compact=(0, 1, 4, 5, 2, 3, 6, 7)))
    return tuple(out)


def protocol_table(analysis: FrontierAnalysis) -> Table:
    """How the frontier was measured and compared: speeds, episodes, seeds, K, interpolation, intervals."""
    lines: list[tuple[Cell, ...]] = []
    for scenario, planner in analysis.planners:
        curves = _curves_of(analysis, scenario, planner)
        name = _planner_name(analysis, scenario, planner)
        cruise = sorted({p.cruise_speed for c in curves for p in c.points})
        episodes = sorted({p.episodes for c in curves for p in c.points})
        seeds = sorted({s for c in curves if c.kind == "trained" for s in c.seeds})
        ks = sorted({c.arm.k for c in curves})
        lines += [(Cell(f"{name}: cruise speeds (m/s)"), Cell(", ".join(f"{c:g}" for c in cruise))),
                  (Cell(f"{name}: test episodes per point"), Cell(", ".join(map(str, episodes)))),
                  (Cell(f"{name}: training seeds"), Cell(", ".join(map(str, seeds)) or "none (baselines only)")),
                  (Cell(f"{name}: K at test"), Cell(", ".join(map(str, ks))))]
    lines += [(Cell("Rate at matched speed"), Cell(INTERPOLATION_RULE)),
              (Cell("Speed at matched rate"), Cell(MATCHED_RATE_RULE)),
              (Cell("Intervals"), Cell(bootstrap_rule(analysis.resamples, analysis.seed, analysis.level))),
              (Cell("Default targets"), Cell(default_target_rule(analysis.margin, analysis.anchors))),
              (Cell("Rows"), Cell(f"{analysis.rows} read, {analysis.duplicates} exact duplicates and "
                                  f"{analysis.conflicts} conflicting duplicates dropped"))]
    return Table("Frontier protocol", (Cell("Setting"), Cell("Value")), tuple(lines), left=2, compact=())


@dataclass(frozen=True)
class FrontierSections:
    """Every frontier table, in the order the renderers print them."""

    protocol: Table
    curves: tuple[Table, ...]
    matched: tuple[Table, ...]
    notes: tuple[str, ...]


def frontier_sections(analysis: FrontierAnalysis, fits: Fits = None) -> FrontierSections:
    """The frontier tables of every planner of ``analysis`` (``fits``: the headline's fitted column)."""
    return FrontierSections(protocol_table(analysis), tuple(curve_table(analysis, *p) for p in analysis.planners),
                            tuple(t for p in analysis.planners for t in matched_tables(analysis, *p, fits)),
                            analysis.notes)


# -- renderers ------------------------------------------------------------------------------------

MATCHED_NOTE = ("Δ: arm − reference at the matched value, per bootstrap replicate on the same resampled seeds and "
                "episodes; Dropped: replicates left out because a target fell outside a resampled curve (of all "
                "replicates); Ambiguous: replicates in which a curve crosses the target more than once with "
                "different values (the first crossing is used); Targets: the rule that gave the comparison's target "
                "speeds: joint (inside the curves of every compared arm and the reference), pairwise (of the arm and "
                "the reference alone, where the joint range is empty) or given.")


def fitted_note(analysis: FrontierAnalysis) -> tuple[str, ...]:
    """How the fitted column was computed, where a headline table has one."""
    return (FITTED_NOTE,) if analysis.headline and analysis.quantity == "collision" else ()


def frontier_markdown(analysis: FrontierAnalysis, fits: Fits = None) -> str:
    """The matched-speed section as GitHub Markdown: protocol, matched comparisons, curves, notes."""
    s = frontier_sections(analysis, fits)
    parts = ["## Matched speed: the safety–speed frontier", md_table(s.protocol, heading=False), MATCHED_NOTE,
             *fitted_note(analysis)]
    parts += [md_table(t) for t in s.matched] or ["No matched comparison (no arm's curve shares a speed range with "
                                                   "its reference's; the notes say why)."]
    parts += [md_table(t) for t in s.curves]
    if s.notes:
        parts.append("#### Frontier notes\n\n" + "\n".join(f"- {n}" for n in s.notes))
    return "\n\n".join(parts) + "\n"


def frontier_latex(analysis: FrontierAnalysis, fits: Fits = None) -> str:
    """The matched-speed section as LaTeX tabulars; how it was computed as comments."""
    s = frontier_sections(analysis, fits)
    parts = [tex_table(s.protocol), tex_comment(MATCHED_NOTE), *map(tex_comment, fitted_note(analysis))]
    parts += [tex_table(t) for t in (*s.matched, *s.curves)]
    parts += [f"% note: {latex_escape(n)}" for n in s.notes]
    return "\n\n".join(parts) + "\n"


def _estimate_fields(prefix: str, e: Estimate, scale: float) -> dict[str, Any]:
    return {prefix: scale * e.value, f"{prefix}_ci_low": scale * e.ci_low, f"{prefix}_ci_high": scale * e.ci_high}


MATCHED_SECTIONS = ("matched_speed", "matched_rate", "foresight")


def _fitted_fields(fit: SpeedFit | None, objective: str) -> dict[str, Any]:
    """The fitted linear adjustment's fields [pp, pp per m/s]: NaN / None where there is none."""
    nan = math.nan
    return {"fitted_diff": fit.offsets[objective] if fit else nan,
            "fitted_diff_se": fit.offsets_se[objective] if fit else nan,
            "fitted_slope": fit.slope if fit else nan, "fitted_slope_se": fit.slope_se if fit else nan,
            "fitted_cells": fit.cells if fit else None, "fitted_dof": fit.dof if fit else None}


def matched_record(section: str, m: Matched, fit: SpeedFit | None = None, scope: str = "unknown") -> dict[str, Any]:
    """One comparison in printed units: rates in %, their differences in pp, speeds in m/s; ``fitted_*``: the
    fitted linear adjustment's difference for the same arm (:func:`fit_of`; NaN / None without one);
    ``target_scope``: the rule of its targets (joint, pairwise or given; :func:`capo.frontier_stats.scope_of`)."""
    scale, unit = _scale(m.quantity)
    target_scale, target_unit = _scale(m.given)
    return {"section": section, "scenario": m.arm.scenario, "planner": m.arm.planner, "objective": m.arm.objective,
            "k": m.arm.k, "reference": m.reference.objective, "reference_k": m.reference.k, "given": m.given,
            "target": target_scale * m.target, "target_unit": target_unit, "target_scope": scope,
            "quantity": m.quantity,
            "unit": unit, "diff_unit": "pp" if unit == "%" else unit,
            **_estimate_fields("value", m.arm_value, scale), **_estimate_fields("reference_value", m.reference_value,
                                                                                 scale),
            **_estimate_fields("diff", m.diff, scale), "replicates": m.diff.replicates, "dropped": m.diff.dropped,
            "dropped_arm": m.dropped_arm, "dropped_reference": m.dropped_reference, "ambiguous": m.ambiguous,
            "outside": "; ".join(m.outside), **_fitted_fields(fit, m.arm.objective)}


def _matched_records(analysis: FrontierAnalysis, fits: Fits) -> list[dict[str, Any]]:
    sections = zip(MATCHED_SECTIONS, (analysis.headline, analysis.matched_rate, analysis.foresight),
                   (analysis.targets, analysis.targets, analysis.foresight_targets))
    return [matched_record(name, m, fit_of(fits, m), scope_of(targets, m)) for name, results, targets in sections
            for m in results]


def curve_records(analysis: FrontierAnalysis) -> list[dict[str, Any]]:
    """One record per (arm, cruise speed): speed [m/s] and rates [%] with intervals, seeds and episodes."""
    out = []
    for c in analysis.curves:
        for p in c.points:
            out.append({"scenario": c.arm.scenario, "planner": c.arm.planner, "objective": c.arm.objective,
                        "k": c.arm.k, "kind": c.kind, "cruise_speed": p.cruise_speed, "seeds": p.seeds,
                        "episodes": p.episodes, **_estimate_fields("speed", p.speed, 1.0),
                        **{k: v for q in RATES for k, v in _estimate_fields(q, p.rate(q), _PCT).items()}})
    return out


def seed_curve_records(analysis: FrontierAnalysis) -> list[dict[str, Any]]:
    """One record per (arm, training seed, cruise speed) measured: that seed's mean speed [m/s] and rates [%].

    The seeds' own curves, which the matched comparisons interpolate (each seed along its own curve)
    and whose spread decides whether arms share a speed range at all.
    """
    out = []
    for c in analysis.curves:
        for sc in c.per_seed:
            for i, cruise in enumerate(sc.cruise_speeds):
                if not math.isfinite(sc.speed[i]):
                    continue  # not measured for this seed
                out.append({"scenario": c.arm.scenario, "planner": c.arm.planner, "objective": c.arm.objective,
                            "k": c.arm.k, "kind": c.kind, "seed": sc.seed, "cruise_speed": cruise,
                            "speed": sc.speed[i], **{q: _PCT * getattr(sc, q)[i] for q in RATES}})
    return out


def seed_curves_csv(analysis: FrontierAnalysis) -> str:
    """One line per seed's curve point (:func:`seed_curve_records`)."""
    return csv_text(seed_curve_records(analysis))


def frontier_csv_texts(analysis: FrontierAnalysis, fits: Fits = None) -> dict[str, str]:
    """File name -> text of the frontier's CSV files: comparisons, curves (means over seeds), seed curves."""
    return {"frontier.csv": frontier_csv(analysis, fits), "frontier_curves.csv": curves_csv(analysis),
            "frontier_seed_curves.csv": seed_curves_csv(analysis)}


_PLACEHOLDER = Matched(ArmKey("", "", "", 0), ArmKey("", "", "", 0), "speed", 0.0, "collision",
                       *(Estimate(0.0, 0.0, 0.0, 0, 0),) * 3, 0, 0, 0, ())
_MATCHED_FIELDS = tuple(matched_record("", _PLACEHOLDER))  # the CSV header, also without comparisons


def frontier_csv(analysis: FrontierAnalysis, fits: Fits = None) -> str:
    """One line per comparison (:func:`matched_record`; ``section`` names the table); NaN as ``nan``, None empty."""
    return csv_text(_matched_records(analysis, fits), _MATCHED_FIELDS)


def curves_csv(analysis: FrontierAnalysis) -> str:
    """One line per curve point (:func:`curve_records`)."""
    return csv_text(curve_records(analysis))


def frontier_json(analysis: FrontierAnalysis, fits: Fits = None) -> dict[str, Any]:
    """A JSON-ready dict (NaN as None): settings, rules, targets, every comparison (the headline's with the
    fitted linear adjustment from ``fits``) and curve, notes."""
    targets = {name: [{"scenario": t.scenario, "planner": t.planner, "arms": [a.label for a in t.arms],
                       "speeds": list(t.speeds), "low": t.low, "high": t.high, "rule": t.rule, "scope": t.scope}
                      for t in ts]
               for name, ts in (("matched_speed", analysis.targets), ("foresight", analysis.foresight_targets))}
    records = _matched_records(analysis, fits)
    return json_safe({"reference": analysis.reference, "model": analysis.model, "perfect": analysis.perfect,
                       "quantity": analysis.quantity, "resamples": analysis.resamples, "seed": analysis.seed,
                       "level": analysis.level, "margin": analysis.margin,
                       "statistics": {"interpolation": INTERPOLATION_RULE, "matched_rate": MATCHED_RATE_RULE,
                                      "intervals": bootstrap_rule(analysis.resamples, analysis.seed, analysis.level),
                                      "fitted": FITTED_RULE + ("" if fits is not None else
                                                               " (not computed: no cells with run configs)"),
                                      "units": "rates in %, differences of rates in pp, speeds in m/s"},
                       "rows": analysis.rows, "duplicates": analysis.duplicates, "conflicts": analysis.conflicts,
                       "targets": targets,
                       **{name: [r for r in records if r["section"] == name] for name in MATCHED_SECTIONS},
                       "curves": curve_records(analysis), "notes": list(analysis.notes)})


def write_frontier_tables(analysis: FrontierAnalysis, out_dir: str | os.PathLike[str], fits: Fits = None
                          ) -> list[Path]:
    """Write frontier.md, .tex, .csv, .json, frontier_curves.csv and frontier_seed_curves.csv; returns the paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    texts = {"frontier.md": frontier_markdown(analysis, fits), "frontier.tex": frontier_latex(analysis, fits),
             **frontier_csv_texts(analysis, fits),
             "frontier.json": json.dumps(frontier_json(analysis, fits), indent=2, allow_nan=False) + "\n"}
    for name, text in texts.items():
        (out / name).write_text(text, encoding="utf-8")
    return [out / name for name in texts]


# -- the figure -----------------------------------------------------------------------------------

_MARKERS = "osD^v<>P*X"


def _figure_path(out: Path, name: str) -> Path:
    return out / f"frontier_{re.sub(r'[^A-Za-z0-9_.-]+', '_', name)}.png"


def plot_frontier(analysis: FrontierAnalysis, scenario: str, planner: str, path: str | os.PathLike[str]) -> None:
    """One planner's frontier: per arm its mean curve (collision % against mean speed) with the collision
    interval as a band and the speed interval as horizontal bars; references dashed, the targets dotted."""
    fig = Figure(figsize=(7.5, 5.0), layout="constrained")
    FigureCanvasAgg(fig)  # the Agg canvas, without pyplot's global state
    ax = fig.subplots()
    curves = _curves_of(analysis, scenario, planner)
    ks = sorted({c.arm.k for c in curves})
    trained = sorted({c.arm.objective for c in curves if display_info(c.arm.objective).ranked}, key=order_key)
    colour_of = {o: f"C{i}" for i, o in enumerate(trained)}  # a colour per objective, a marker per K
    for c in curves:
        pts = [p for p in c.points if math.isfinite(p.speed.value) and math.isfinite(p.collision.value)]
        if not pts:
            continue
        reference = not display_info(c.arm.objective).ranked
        colour = colour_of.get(c.arm.objective) or ("0.25" if c.arm.objective == analysis.perfect else "0.55")
        x = [p.speed.value for p in pts]
        y = [_PCT * p.collision.value for p in pts]
        lo = [_PCT * (p.collision.ci_low if math.isfinite(p.collision.ci_low) else p.collision.value) for p in pts]
        hi = [_PCT * (p.collision.ci_high if math.isfinite(p.collision.ci_high) else p.collision.value) for p in pts]
        xerr = [[max(0.0, p.speed.value - p.speed.ci_low) if math.isfinite(p.speed.ci_low) else 0.0 for p in pts],
                [max(0.0, p.speed.ci_high - p.speed.value) if math.isfinite(p.speed.ci_high) else 0.0 for p in pts]]
        ax.fill(x + x[::-1], hi + lo[::-1], color=colour, alpha=0.15, linewidth=0)  # any point order
        ax.errorbar(x, y, xerr=xerr, color=colour, linestyle="--" if reference else "-",
                    marker=_MARKERS[ks.index(c.arm.k) % len(_MARKERS)], markersize=4, capsize=2, linewidth=1.2,
                    label=f"{display_info(c.arm.objective).label}, K = {c.arm.k}")
    for t in (*_targets_of(analysis.targets, scenario, planner),):
        for s in t.speeds:
            ax.axvline(s, color="0.5", linestyle=":", linewidth=0.8)
    name = _planner_name(analysis, scenario, planner)
    ax.set_title(f"{name}: collisions against mean speed ({int(round(100 * analysis.level))}% bootstrap bands over "
                 f"seeds and episodes; dotted: target speeds)", fontsize="small")
    ax.set_xlabel("Mean speed (m/s) →")
    ax.set_ylabel("Collision rate (%) ↓")
    ax.grid(alpha=0.3)
    if curves:
        ax.legend(fontsize="x-small", ncols=2)
    fig.savefig(path, dpi=120)


def write_frontier_plots(analysis: FrontierAnalysis, out_dir: str | os.PathLike[str]) -> list[Path]:
    """``frontier_<planner>.png`` per planner of ``analysis`` (none without curves); returns the paths."""
    if not analysis.curves:
        return []
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for scenario, planner in analysis.planners:
        paths.append(_figure_path(out, _planner_name(analysis, scenario, planner)))
        plot_frontier(analysis, scenario, planner, paths[-1])
    return paths

