"""Result tables: the paper's Table III per planner, a planner x objective matrix, paired statistics.

:func:`build_report` pools a grid's episode rows per (planner, objective) over training
seeds with :func:`capo.metrics.summarize`, and compares every objective with the
reference objective (``nll``, the paper's R2P2 Gain_y) on the *same* test episodes:
episodes are paired by (training seed, episode seed), which the grid's common random
numbers make identical scenes. For each pair set it reports the difference in
collision and success rate with a paired bootstrap CI and an exact McNemar test
(:mod:`capo.stats`). The columns, their order, units, precision and ranking
direction come from :data:`capo.metrics.METRICS`.

Renderers: :func:`to_markdown`, :func:`to_latex`, :func:`to_csv`, :func:`to_json`,
:func:`to_terminal` (rich), and :func:`write_tables` for all four files.

Example::

    report = build_report(ResultStore("capo-results/results.sqlite"))
    write_tables(report, "capo-results/tables")
    rich.print(to_terminal(report))
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
from collections import defaultdict
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from capo.metrics import METRICS, Metric, summarize
from capo.stats import PairedTest, paired_test

REFERENCE_OBJECTIVE = "nll"
GROUPS = ("baseline", "reference", "ours", "other")
_SECTION_TITLES = {"baseline": "Baselines:", "reference": "", "ours": "Our methods:", "other": "Other objectives:"}


@dataclass(frozen=True)
class ObjectiveInfo:
    """How an objective (or baseline predictor) is shown: label, LaTeX label, table group."""

    name: str
    label: str
    latex: str
    group: str  # one of GROUPS; "reference" rows (oracle, constant velocity) are not ranked

    @property
    def ranked(self) -> bool:
        return self.group != "reference"


# Paper order (Table III): baselines, the oracle, then ours. Constant velocity sits with
# the oracle: both are reference predictors that no objective trained.
KNOWN_OBJECTIVES: tuple[ObjectiveInfo, ...] = (
    ObjectiveInfo("nll", "R2P2 Gain_y", r"R2P2 Gain$_{\mathbf{y}}$", "baseline"),
    ObjectiveInfo("control_error", "R2P2 Gain_pi1", r"R2P2 Gain$_{\pi 1}$", "baseline"),
    ObjectiveInfo("grad_pred", "R2P2 Weight_grad-yhat", r"R2P2 Weight$_{\nabla \hat{\mathbf{y}}}$", "baseline"),
    ObjectiveInfo("grad_true", "R2P2 Weight_grad-y", r"R2P2 Weight$_{\nabla \mathbf{y}}$", "baseline"),
    ObjectiveInfo("attention", "Attention", "Attention", "baseline"),
    ObjectiveInfo("oracle", "Oracle distribution", r"\textit{Oracle distribution}", "reference"),
    ObjectiveInfo("constant_velocity", "Constant velocity", r"\textit{Constant velocity}", "reference"),
    ObjectiveInfo("cf_mean", "R2P2 Weight_pi", r"R2P2 Weight$_{\pi}$", "ours"),
    ObjectiveInfo("cf_max", "R2P2 Weight_pik", r"R2P2 Weight$_{\pi k}$", "ours"),
    ObjectiveInfo("attention_weight", "Attention Weight_alpha", r"Attention Weight$_{\alpha}$", "ours"),
)
_KNOWN = {o.name: o for o in KNOWN_OBJECTIVES}


def objective_info(name: str) -> ObjectiveInfo:
    """Display info of an objective; a third-party one keeps its raw name, group "other"."""
    return _KNOWN.get(name) or ObjectiveInfo(name, name, latex_escape(name), "other")


def _order_key(name: str) -> tuple[int, str]:
    names = [o.name for o in KNOWN_OBJECTIVES]
    return (names.index(name), "") if name in _KNOWN else (len(names), name)


@dataclass(frozen=True)
class RowSummary:
    """The pooled summary of one (planner, objective): all its training seeds' episodes."""

    planner: str
    objective: str
    seeds: tuple[int, ...]
    summary: Mapping[str, float | int]  # capo.metrics.summarize output

    @property
    def info(self) -> ObjectiveInfo:
        return objective_info(self.objective)

    @property
    def episodes(self) -> int:
        return int(self.summary["episodes"])


@dataclass(frozen=True)
class PairedComparison:
    """One objective against the reference objective of the same planner and seeds."""

    planner: str
    objective: str
    reference: str
    n_pairs: int
    collision: PairedTest
    success: PairedTest


@dataclass(frozen=True)
class Report:
    """Everything the renderers show; build it with :func:`build_report`.

    ``planners`` are table keys: the planner name, prefixed ``scenario/`` when the rows
    span several scenarios. ``rows[planner]`` is in display order.
    """

    planners: tuple[str, ...]
    rows: Mapping[str, tuple[RowSummary, ...]]
    paired: Mapping[str, tuple[PairedComparison, ...]]
    notes: tuple[str, ...] = ()
    reference: str = REFERENCE_OBJECTIVE
    level: float = 0.95
    resamples: int = 2000
    bootstrap_seed: int = 0

    def row(self, planner: str, objective: str) -> RowSummary | None:
        return next((r for r in self.rows.get(planner, ()) if r.objective == objective), None)

    @property
    def objectives(self) -> tuple[str, ...]:
        """Every objective present under any planner, in display order."""
        return tuple(sorted({r.objective for rs in self.rows.values() for r in rs}, key=_order_key))


# -- building ------------------------------------------------------------------------------


def _load_rows(source: Any) -> list[Mapping[str, Any]]:
    # Duck-typed so any store with ResultStore.episodes() works, not only ours.
    return list(source.episodes()) if hasattr(source, "episodes") else list(source)


def build_report(source: Any, *, scenario: str | None = None, reference: str = REFERENCE_OBJECTIVE,
                 resamples: int = 2000, level: float = 0.95, seed: int = 0) -> Report:
    """Aggregate episode rows (a :class:`capo.store.ResultStore` or an iterable of row dicts).

    Each row needs ``planner, objective, seed, episode_seed, outcome`` and the metric
    keys of :func:`capo.metrics.summarize`; ``scenario`` is optional (filtered on when
    given). ``resamples``/``level``/``seed`` configure the paired bootstrap.
    """
    rows = [r for r in _load_rows(source) if scenario is None or r.get("scenario") == scenario]
    scenarios = {r.get("scenario") for r in rows}
    multi = len(scenarios) > 1
    # With several scenarios, pooling them would mix worlds: key tables by scenario too.
    key = (lambda r: f"{r.get('scenario')}/{r['planner']}") if multi else (lambda r: str(r["planner"]))
    cells: dict[str, dict[str, list[Mapping[str, Any]]]] = defaultdict(lambda: defaultdict(list))
    for r in rows:
        cells[key(r)][str(r["objective"])].append(r)

    notes: list[str] = []
    tables: dict[str, tuple[RowSummary, ...]] = {}
    paired: dict[str, tuple[PairedComparison, ...]] = {}
    for planner in sorted(cells):
        by_obj = cells[planner]
        tables[planner] = tuple(
            RowSummary(planner, obj, tuple(sorted({int(r["seed"]) for r in by_obj[obj]})), summarize(by_obj[obj]))
            for obj in sorted(by_obj, key=_order_key))
        counts = {r.episodes for r in tables[planner] if r.info.ranked}
        if len(counts) > 1:
            notes.append(f"{planner}: rows have different episode counts {sorted(counts)}; "
                         f"collisions are ranked by rate, not count.")
        paired[planner] = _pair_planner(planner, by_obj, reference, resamples, level, seed, notes)
    return Report(tuple(tables), tables, paired, tuple(notes), reference, level, resamples, seed)


def _outcomes(planner: str, objective: str, rows: Sequence[Mapping[str, Any]],
              notes: list[str]) -> dict[tuple[int, int], str]:
    """(seed, episode_seed) -> outcome of one cell group's rows."""
    out = {(int(r["seed"]), int(r["episode_seed"])): str(r["outcome"]) for r in rows}
    if len(out) < len(rows):
        notes.append(f"{planner}/{objective}: {len(rows) - len(out)} duplicate (seed, episode_seed) rows; "
                     f"pairing kept the last of each.")
    return out


def _pair_planner(planner: str, by_obj: Mapping[str, Sequence[Mapping[str, Any]]], reference: str,
                  resamples: int, level: float, seed: int, notes: list[str]) -> tuple[PairedComparison, ...]:
    if reference not in by_obj:
        notes.append(f"{planner}: no {reference} cell, so no paired statistics.")
        return ()
    ref = _outcomes(planner, reference, by_obj[reference], notes)
    out = []
    for obj in sorted(by_obj, key=_order_key):
        if obj == reference:
            continue
        mine = _outcomes(planner, obj, by_obj[obj], notes)
        keys = sorted(mine.keys() & ref.keys())
        if not keys:
            notes.append(f"{planner}/{obj}: no episode shares (seed, episode_seed) with {reference}; "
                         f"no paired statistics.")
            continue
        tests = {}
        for outcome in ("collision", "success"):
            x = np.array([mine[k] == outcome for k in keys])
            y = np.array([ref[k] == outcome for k in keys])
            tests[outcome] = paired_test(outcome, x, y, resamples, level, seed)
        out.append(PairedComparison(planner, obj, reference, len(keys), tests["collision"], tests["success"]))
    return tuple(out)


# -- ranking -------------------------------------------------------------------------------


def _rank_value(row: RowSummary, metric: Metric) -> float:
    """The value ranked for a metric: as displayed (rounded), a count as a rate of the row's episodes."""
    v = float(row.summary[metric.name])
    if metric.aggregate == "count":
        return v / row.episodes
    return round(v, metric.digits) if math.isfinite(v) else v


def column_ranks(rows: Sequence[RowSummary], metric: Metric) -> dict[str, int]:
    """objective -> 1 (best), 2 (second) or 0; ties share a rank; reference rows are skipped.

    Empty for a metric that is not ranked (:attr:`capo.metrics.Metric.ranked`).
    """
    if not metric.ranked:
        return {}
    values = {r.objective: _rank_value(r, metric) for r in rows if r.info.ranked}
    finite = sorted({v for v in values.values() if math.isfinite(v)}, reverse=bool(metric.higher_is_better))
    place = {v: i + 1 for i, v in enumerate(finite[:2])}
    return {o: place.get(v, 0) for o, v in values.items()}


def ranks(report: Report, planner: str) -> dict[str, dict[str, int]]:
    """objective -> metric name -> rank (1 bold, 2 underlined, 0 plain) for one planner's ranked columns."""
    rows = report.rows[planner]
    per_col = {m.name: column_ranks(rows, m) for m in METRICS.table() if m.ranked}
    return {r.objective: {k: per_col[k].get(r.objective, 0) for k in per_col} for r in rows}


# -- a neutral table model, rendered by markdown / latex / rich ----------------------------


@dataclass(frozen=True)
class _Cell:
    text: str
    se: str = ""
    rank: int = 0
    tex: str | None = None  # LaTeX source when it differs from escaping ``text``


@dataclass(frozen=True)
class _Table:
    title: str
    header: tuple[_Cell, ...]
    lines: tuple[tuple[_Cell, ...] | str, ...]  # a str line starts a section (its heading, maybe "")


def _value_cell(row: RowSummary, metric: Metric, rank: int) -> _Cell:
    """A summary value (± its standard error when finite); ``n/a`` for a missing or NaN value."""
    v = row.summary.get(metric.name, float("nan"))
    se = row.summary.get(metric.name + "_se", float("nan")) if metric.has_se else float("nan")
    return _Cell(metric.format(v), metric.format(se, se=True) if math.isfinite(se) else "", rank)


def _title_cell(metric: Metric) -> _Cell:
    """A column header: the metric's label and the arrow of its preferred direction."""
    arrow = {"↑": r" $\uparrow$", "↓": r" $\downarrow$"}.get(metric.arrow, "")
    latex = metric.latex if metric.latex is not None else latex_escape(metric.label)
    return _Cell(f"{metric.label} {metric.arrow}".rstrip(), tex=latex + arrow)


def _label_cell(objective: str) -> _Cell:
    info = objective_info(objective)
    return _Cell(info.label, tex=info.latex)


def _planner_table(report: Report, planner: str) -> _Table:
    rk = ranks(report, planner)
    columns = METRICS.table()
    lines: list[tuple[_Cell, ...] | str] = []
    group = None
    for row in report.rows[planner]:
        if row.info.group != group:
            group = row.info.group
            lines.append(_SECTION_TITLES[group])
        lines.append((_label_cell(row.objective),
                      *(_value_cell(row, m, rk[row.objective].get(m.name, 0)) for m in columns)))
    header = (_Cell("Predictive Model"), *(_title_cell(m) for m in columns))
    return _Table(f"Planner {planner}", header, tuple(lines))


def _matrix_metrics() -> tuple[Metric, ...]:
    return tuple(m for m in METRICS if m.matrix)


def _matrix_tables(report: Report) -> tuple[_Table, ...]:
    header = (_Cell("Objective"), *(_Cell(p) for p in report.planners))
    out = []
    for metric in _matrix_metrics():
        lines = []
        for obj in report.objectives:
            cells = [report.row(p, obj) for p in report.planners]
            lines.append((_label_cell(obj), *(_Cell("–", tex="--") if r is None else _value_cell(r, metric, 0)
                                              for r in cells)))
        out.append(_Table(f"{metric.label} by planner and objective", header, tuple(lines)))
    return tuple(out)


def _pp(x: float) -> str:
    return f"{100.0 * x:+.1f}"


def _paired_tables(report: Report) -> tuple[_Table, ...]:
    pct = int(round(100 * report.level))
    header = tuple(_Cell(t) for t in (
        "Objective", "Pairs", f"Δ collisions pp [{pct}% CI]", "b / c", "McNemar p",
        f"Δ success pp [{pct}% CI]", "b / c", "McNemar p"))
    out = []
    for planner in report.planners:
        lines = []
        for pc in report.paired[planner]:
            cells = [_label_cell(pc.objective), _Cell(str(pc.n_pairs))]
            for t in (pc.collision, pc.success):
                cells += [_Cell(f"{_pp(t.diff)} [{_pp(t.ci_low)}, {_pp(t.ci_high)}]"), _Cell(f"{t.b} / {t.c}"),
                          _Cell(f"{t.p_value:.3g}")]
            lines.append(tuple(cells))
        if lines:
            title = f"Planner {planner}: paired against {objective_info(report.reference).label} ({report.reference})"
            out.append(_Table(title, header, tuple(lines)))
    return tuple(out)


def _all_tables(report: Report) -> tuple[tuple[_Table, ...], tuple[_Table, ...], tuple[_Table, ...]]:
    return (tuple(_planner_table(report, p) for p in report.planners), _matrix_tables(report), _paired_tables(report))


# -- markdown ------------------------------------------------------------------------------


def _md_cell(cell: _Cell) -> str:
    text = cell.text.replace("|", r"\|")
    text = {1: f"**{text}**", 2: f"<u>{text}</u>"}.get(cell.rank, text)
    return f"{text} ± {cell.se}" if cell.se else text


def _md_table(table: _Table) -> str:
    width = len(table.header)
    out = [f"#### {table.title}", "", "| " + " | ".join(_md_cell(c) for c in table.header) + " |",
           "|" + "---|" + "---:|" * (width - 1)]
    for line in table.lines:
        if isinstance(line, str):
            if line:
                out.append(f"| *{line}* |" + " |" * (width - 1))
            continue
        out.append("| " + " | ".join(_md_cell(c) for c in line) + " |")
    return "\n".join(out)


def to_markdown(report: Report) -> str:
    """All tables as GitHub Markdown (best in **bold**, second <u>underlined</u>)."""
    planner_tables, matrix, paired = _all_tables(report)
    parts = ["## Closed-loop results (mean ± standard error, pooled over training seeds)"]
    parts += [_md_table(t) for t in planner_tables]
    parts.append("## Planner × objective")
    parts += [_md_table(t) for t in matrix]
    parts.append(f"## Paired statistics against {report.reference} "
                 f"(episodes paired by seed and episode seed; bootstrap {report.resamples} resamples)")
    parts += [_md_table(t) for t in paired] or ["No paired statistics."]
    if report.notes:
        parts.append("## Notes\n\n" + "\n".join(f"- {n}" for n in report.notes))
    return "\n\n".join(parts) + "\n"


# -- latex ---------------------------------------------------------------------------------

_LATEX_SPECIALS = {"\\": r"\textbackslash{}", "&": r"\&", "%": r"\%", "$": r"\$", "#": r"\#", "_": r"\_",
                   "{": r"\{", "}": r"\}", "~": r"\textasciitilde{}", "^": r"\textasciicircum{}",
                   "Δ": r"$\Delta$", "–": "--", "×": r"$\times$"}


def latex_escape(text: str) -> str:
    """Text safe for LaTeX (special characters escaped)."""
    return "".join(_LATEX_SPECIALS.get(ch, ch) for ch in text)


def _tex_cell(cell: _Cell) -> str:
    text = cell.tex if cell.tex is not None else latex_escape(cell.text)
    text = {1: rf"\textbf{{{text}}}", 2: rf"\underline{{{text}}}"}.get(cell.rank, text)
    return rf"{text} \scriptsize{{$\pm {cell.se}$}}" if cell.se else text


def _tex_table(table: _Table) -> str:
    width = len(table.header)
    out = [f"% {latex_escape(table.title)}", rf"\begin{{tabular}}{{l{'c' * (width - 1)}}}", r"\hline",
           " & ".join(_tex_cell(c) for c in table.header) + r" \\", r"\hline"]
    for i, line in enumerate(table.lines):
        if isinstance(line, str):
            if i > 0:
                out.append(r"\hline")
            if line:
                out.append(rf"\textit{{{latex_escape(line)}}} \\")
            continue
        out.append(" & ".join(_tex_cell(c) for c in line) + r" \\")
    out += [r"\hline", r"\end{tabular}"]
    return "\n".join(out)


def to_latex(report: Report) -> str:
    """All tables as plain LaTeX tabulars in the paper's style (needs no package)."""
    planner_tables, matrix, paired = _all_tables(report)
    parts = [_tex_table(t) for t in (*planner_tables, *matrix, *paired)]
    parts += [f"% note: {latex_escape(n)}" for n in report.notes]
    return "\n\n".join(parts) + "\n"


# -- csv / json ----------------------------------------------------------------------------

_PAIRED_KEYS = ("n_pairs", *(f"{o}_{k}" for o in ("collision", "success")
                             for k in ("diff", "ci_low", "ci_high", "b", "c", "p_value")))


def _paired_fields(pc: PairedComparison | None) -> dict[str, Any]:
    if pc is None:
        return {k: float("nan") for k in _PAIRED_KEYS}
    out: dict[str, Any] = {"n_pairs": pc.n_pairs}
    for t in (pc.collision, pc.success):
        out.update({f"{t.outcome}_{k}": getattr(t, k) for k in ("diff", "ci_low", "ci_high", "b", "c", "p_value")})
    return out


def _flat_rows(report: Report) -> list[dict[str, Any]]:
    out = []
    for planner in report.planners:
        pcs = {pc.objective: pc for pc in report.paired[planner]}
        for row in report.rows[planner]:
            out.append({"planner": planner, "objective": row.objective, "label": row.info.label,
                        "group": row.info.group, "seeds": " ".join(map(str, row.seeds)),
                        **{k: row.summary.get(k, float("nan")) for k in METRICS.summary_keys()},
                        **_paired_fields(pcs.get(row.objective))})
    return out


def to_csv(report: Report) -> str:
    """One line per (planner, objective): summary means, standard errors and paired stats vs the reference.

    Missing values are ``nan``; rates are in the units of summarize (success in %,
    collisions as counts); paired diffs and CIs are fractions of episodes.
    """
    buf = io.StringIO()
    rows = _flat_rows(report)
    fields = ["planner", "objective", "label", "group", "seeds", *METRICS.summary_keys(), *_PAIRED_KEYS]
    writer = csv.DictWriter(buf, fieldnames=fields, lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    return buf.getvalue()


def _json_safe(x: Any) -> Any:
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, Mapping):
        return {str(k): _json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_json_safe(v) for v in x]
    if isinstance(x, np.generic):
        return _json_safe(x.item())
    return x


def to_json(report: Report) -> dict[str, Any]:
    """A JSON-ready dict: per planner per objective every summary key, the matrix, paired stats.

    NaN becomes None.
    """
    tables = {}
    for planner in report.planners:
        rk = ranks(report, planner)
        tables[planner] = {r.objective: {"label": r.info.label, "group": r.info.group, "seeds": list(r.seeds),
                                         **r.summary, "rank": rk[r.objective]} for r in report.rows[planner]}
    matrix = {m.name: {obj: {p: (None if report.row(p, obj) is None else report.row(p, obj).summary.get(m.name))
                             for p in report.planners} for obj in report.objectives}
              for m in _matrix_metrics()}
    paired = {planner: {pc.objective: {"reference": pc.reference, **_paired_fields(pc)}
                        for pc in report.paired[planner]} for planner in report.planners}
    return _json_safe({"reference": report.reference, "level": report.level, "resamples": report.resamples,
                       "bootstrap_seed": report.bootstrap_seed, "planners": list(report.planners),
                       "objectives": list(report.objectives), "tables": tables, "matrix": matrix,
                       "paired": paired, "notes": list(report.notes)})


def write_tables(report: Report, out_dir: str | os.PathLike[str]) -> list[Path]:
    """Write table.md, table.tex, table.csv and table.json into ``out_dir``; returns the paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    texts = {"table.md": to_markdown(report), "table.tex": to_latex(report), "table.csv": to_csv(report),
             "table.json": json.dumps(to_json(report), indent=2, allow_nan=False) + "\n"}
    paths = []
    for name, text in texts.items():
        (out / name).write_text(text, encoding="utf-8")
        paths.append(out / name)
    return paths


# -- terminal ------------------------------------------------------------------------------


def to_terminal(report: Report) -> Any:
    """A rich renderable of all tables (``rich.print(to_terminal(report))``); Markdown text without rich."""
    try:
        from rich.console import Group
        from rich.table import Table
        from rich.text import Text
    except ImportError:  # rich is a dependency, but a report must still print without it
        return to_markdown(report)
    styles = {1: "bold", 2: "underline"}
    renderables: list[Any] = []
    planner_tables, matrix, paired = _all_tables(report)
    for t in (*planner_tables, *matrix, *paired):
        table = Table(title=t.title, title_justify="left")
        for i, c in enumerate(t.header):
            table.add_column(c.text, justify="left" if i == 0 else "right")
        for line in t.lines:
            if isinstance(line, str):
                if table.row_count:
                    table.add_section()
                if line:
                    table.add_row(Text(line, style="italic"))
                continue
            table.add_row(*(Text.assemble((c.text, styles.get(c.rank, "")), f" ± {c.se}" if c.se else "")
                            for c in line))
        renderables.append(table)
    renderables += [Text(f"note: {n}", style="dim") for n in report.notes]
    return Group(*renderables)
