"""The report as neutral tables (header, lines, footnotes) that every renderer draws.

Each section builds its :class:`Table` from the report model and its
:class:`~capo.report.columns.Column` descriptions: the per-planner closed-loop tables
(metric and weight columns, ranked), the planner x objective matrices, the paired
comparisons, the open-loop diagnostics and their correlations with driving, the protocol.
A table may name a compact column set (``compact``) that a narrow terminal shows instead.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

from capo.plugin_info import display_info
from capo.report.columns import (
    DIAGNOSTIC_COLUMNS,
    WEIGHT_COLUMNS,
    Column,
    format_p,
    matrix_columns,
    metric_columns,
    paired_columns,
)
from capo.report.model import Report, RowSummary
from capo.report.paired import diff_text
from capo.report.protocol import PROTOCOL_COLUMNS
from capo.report.summaries import DEGENERATE_MARK, DEGENERATE_NOTE
from capo.stats import PAIRED_T, SIGN_FLIP

SECTION_TITLES = {"baseline": "Baselines:", "reference": "", "ours": "Our methods:", "other": "Other objectives:"}


@dataclass(frozen=True)
class Cell:
    """One table cell: text, its standard error (may be empty), rank (1 bold, 2 underlined)."""

    text: str
    se: str = ""
    rank: int = 0
    tex: str | None = None  # LaTeX source when it differs from escaping ``text``
    short: str | None = None  # a header's text in the compact view


@dataclass(frozen=True)
class Table:
    """A titled table; a ``str`` line starts a section (its heading, maybe empty).

    ``left``: leading left-aligned columns (the others are right-aligned). ``compact``:
    the column indices a narrow terminal shows, most important first (None: every column in
    order; empty: no compact view, the table wraps its text instead).
    """

    title: str
    header: tuple[Cell, ...]
    lines: tuple[tuple[Cell, ...] | str, ...]
    footnotes: tuple[str, ...] = ()
    left: int = 1
    compact: tuple[int, ...] | None = None


def header_cell(col: Column) -> Cell:
    """A column header: label and the arrow of its preferred direction (short form for the compact view)."""
    return Cell(col.header(), tex=col.header_tex(), short=col.header(short=True))


def label_cell(objective: str, degenerate: bool = False) -> Cell:
    """An objective's label; a degenerate row's with the degenerate mark (explained under the table)."""
    info = display_info(objective)
    if degenerate:
        return Cell(f"{info.label} {DEGENERATE_MARK}", tex=info.latex + r"$^\dagger$")
    return Cell(info.label, tex=info.latex)


# -- ranking -------------------------------------------------------------------------------

def _rank_value(row: RowSummary, col: Column) -> float:
    """The value ranked: as displayed (rounded), a count as a rate of the row's episodes."""
    v = float(row.summary[col.key])
    if col.counted:
        return v / row.episodes
    return round(v, col.digits) if math.isfinite(v) else v


def _places(values: Mapping[str, float], higher_is_better: bool) -> dict[str, int]:
    """name -> 1 (best), 2 (second) or 0 among finite values; ties share a place."""
    finite = sorted({v for v in values.values() if math.isfinite(v)}, reverse=higher_is_better)
    place = {v: i + 1 for i, v in enumerate(finite[:2])}
    return {o: place.get(v, 0) for o, v in values.items()}


def column_ranks(rows: Sequence[RowSummary], col: Column) -> dict[str, int]:
    """objective -> 1 (best), 2 (second) or 0 for a metric column; reference and degenerate rows are skipped.

    Empty for a column that is not ranked.
    """
    if not col.ranked:
        return {}
    return _places({r.objective: _rank_value(r, col) for r in rows if r.info.ranked and not r.degenerate},
                   bool(col.higher_is_better))


def diagnostic_ranks(rows: Sequence[RowSummary], col: Column) -> dict[str, int]:
    """objective -> 1 (lowest), 2 or 0 for one diagnostic column, as printed (rounded), like :func:`column_ranks`."""
    values = {}
    for r in rows:
        v = r.diagnostics.get(col.key, math.nan)
        if r.info.ranked and not r.degenerate and math.isfinite(v):
            values[r.objective] = round(col.scale * v, col.digits)
    return _places(values, bool(col.higher_is_better))


def ranks(report: Report, planner: str) -> dict[str, dict[str, int]]:
    """objective -> metric name -> rank (1 bold, 2 underlined, 0 plain) for one planner's ranked columns."""
    rows = report.rows[planner]
    per_col = {c.key: column_ranks(rows, c) for c in metric_columns() if c.ranked}
    return {r.objective: {k: per_col[k].get(r.objective, 0) for k in per_col} for r in rows}


# -- the sections --------------------------------------------------------------------------

def _value_cell(value: float, se: float, col: Column, rank: int = 0) -> Cell:
    """A value (± its standard error when finite); ``n/a`` for a missing or NaN value."""
    return Cell(col.format(value), col.format(se, se=True) if math.isfinite(se) else "", rank)


def _metric_cell(row: RowSummary, col: Column, rank: int) -> Cell:
    se = row.summary.get(col.key + "_se", math.nan) if col.has_se else math.nan
    return _value_cell(row.summary.get(col.key, math.nan), se, col, rank)


def _weight_cell(row: RowSummary, col: Column) -> Cell:
    if col.key not in row.weights:
        return Cell("–", tex="--")
    return Cell(col.format(row.weights[col.key]))


def _grouped(rows: Sequence[RowSummary], line: Callable[[RowSummary], tuple[Cell, ...]]
             ) -> tuple[tuple[Cell, ...] | str, ...]:
    """The rows' lines, each group (baselines, reference, ours, other) after its section heading."""
    lines: list[tuple[Cell, ...] | str] = []
    group = None
    for row in rows:
        if row.info.group != group:
            group = row.info.group
            lines.append(SECTION_TITLES[group])
        lines.append(line(row))
    return tuple(lines)


def _footnotes(rows: Sequence[RowSummary]) -> tuple[str, ...]:
    return (DEGENERATE_NOTE,) if any(r.degenerate for r in rows) else ()


def planner_table(report: Report, planner: str) -> Table:
    """The closed-loop table of one planner (Table III): metric columns, then the weight columns."""
    rk = ranks(report, planner)
    columns = metric_columns()
    weights = WEIGHT_COLUMNS if report.has_weights else ()
    rows = report.rows[planner]
    lines = _grouped(rows, lambda row: (
        label_cell(row.objective, row.degenerate),
        *(_metric_cell(row, c, rk[row.objective].get(c.key, 0)) for c in columns),
        *(_weight_cell(row, c) for c in weights)))
    header = (Cell("Predictive Model", short="Model"), *(header_cell(c) for c in (*columns, *weights)))
    ranked = [i + 1 for i, c in enumerate(columns) if c.ranked]
    compact = (0, *ranked, *(i for i in range(1, len(header)) if i not in ranked))
    return Table(f"Planner {planner}", header, lines, _footnotes(rows), compact=compact)


def matrix_tables(report: Report) -> tuple[Table, ...]:
    """One planner x objective table per matrix metric."""
    header = (Cell("Objective"), *(Cell(p) for p in report.planners))
    footnotes = (DEGENERATE_NOTE,) if report.has_degenerate else ()
    out = []
    for col in matrix_columns():
        lines = []
        for obj in report.objectives:
            cells = [label_cell(obj)]
            for p in report.planners:
                r = report.row(p, obj)
                if r is None:
                    cells.append(Cell("–", tex="--"))
                    continue
                cell = _metric_cell(r, col, 0)
                cells.append(Cell(f"{cell.text} {DEGENERATE_MARK}", cell.se) if r.degenerate else cell)
            lines.append(tuple(cells))
        out.append(Table(f"{col.label} by planner and objective", header, tuple(lines), footnotes))
    return tuple(out)


def paired_header(columns: Sequence[Column], level: float, tests: bool = True) -> tuple[Cell, ...]:
    """Per paired column a ``Δ label unit [CI]`` header and a p header (naming its test with ``tests``)."""
    pct = int(round(100 * level))
    out: list[Cell] = []
    for col in columns:
        p = f"p ({SIGN_FLIP if col.binary else PAIRED_T})" if tests else "p"
        out += [Cell(f"Δ {col.label} {col.unit} [{pct}% CI]", short=f"Δ {col.label} {col.unit}"), Cell(p, short="p")]
    return tuple(out)


def paired_cells(tests: Mapping[str, object], columns: Sequence[Column]) -> tuple[Cell, ...]:
    """Per paired column the difference with its interval and the p-value."""
    out: list[Cell] = []
    for col in columns:
        t = tests[col.key]
        out += [Cell(diff_text(t, col)), Cell(format_p(t.p_value))]  # type: ignore[attr-defined]
    return tuple(out)


def paired_tables(report: Report) -> tuple[Table, ...]:
    """Per planner: every objective against the reference on paired test episodes."""
    columns = paired_columns()
    header = (Cell("Objective"), Cell("Episodes"), Cell("Seeds"), Cell("Unpaired"),
              *paired_header(columns, report.level))
    # Compact: the first outcome (collisions) and the first mean (speed) first, then their p, then the rest.
    first = [i for i in (next((i for i, c in enumerate(columns) if c.binary), None),
                         next((i for i, c in enumerate(columns) if not c.binary), None)) if i is not None]
    priority = [4 + 2 * i for i in first] + [5 + 2 * i for i in first]
    compact = (0, *priority, *(i for i in range(4, len(header)) if i not in priority), 1, 2, 3)
    out = []
    for planner in report.planners:
        lines = []
        for pc in report.paired[planner]:
            row = report.row(planner, pc.objective)
            lines.append((label_cell(pc.objective, row is not None and row.degenerate), Cell(str(pc.episodes)),
                          Cell(str(pc.seeds)), Cell(str(pc.unpaired)), *paired_cells(pc.tests, columns)))
        if lines:
            title = f"Planner {planner}: paired against {display_info(report.reference).label} ({report.reference})"
            out.append(Table(title, header, tuple(lines), compact=compact))
    return tuple(out)


def _diagnostic_cell(row: RowSummary, col: Column, rank: int) -> Cell:
    if not row.diagnostics:
        return Cell("–", tex="--")
    cell = _value_cell(row.diagnostics.get(col.key, math.nan), row.diagnostics.get(col.key + "_se", math.nan),
                       col, rank)
    return Cell(cell.text, cell.se, rank, tex=cell.text.replace("%", r"\%"))


def diagnostics_tables(report: Report) -> tuple[Table, ...]:
    """Per planner with diagnostics: one line per row, the diagnostic columns ± SE over seeds."""
    header = (Cell("Predictive Model", short="Model"), *(header_cell(c) for c in DIAGNOSTIC_COLUMNS), Cell("Cells"))
    out = []
    for planner in report.planners:
        rows = report.rows[planner]
        if not any(r.diagnostics for r in rows):
            continue
        rk = {c.key: diagnostic_ranks(rows, c) for c in DIAGNOSTIC_COLUMNS}
        lines = _grouped(rows, lambda row: (
            label_cell(row.objective, row.degenerate),
            *(_diagnostic_cell(row, c, rk[c.key].get(row.objective, 0)) for c in DIAGNOSTIC_COLUMNS),
            Cell(str(row.diagnostic_cells) if row.diagnostics else "–")))
        out.append(Table(f"Planner {planner}: open-loop diagnostics", header, lines, _footnotes(rows)))
    return tuple(out)


def _signed_cell(x: float) -> Cell:
    return Cell(f"{x:+.2f}") if math.isfinite(x) else Cell("–", tex="--")


def _p_cell(p: float) -> Cell:
    return Cell(f"{p:.3g}") if math.isfinite(p) else Cell("–", tex="--")


def correlation_tables(report: Report) -> tuple[Table, ...]:
    """Per planner: which open-loop metric predicts driving (Spearman ρ against collision / success rate)."""
    header = (Cell("Open-loop metric"), Cell("Cells"), Cell("ρ collision rate", tex=r"$\rho$ collision rate"),
              Cell("p"), Cell("ρ success rate", tex=r"$\rho$ success rate"), Cell("p"))
    by_key = {c.key: c for c in DIAGNOSTIC_COLUMNS}
    out = []
    for planner in report.planners:
        corr = report.correlations.get(planner)
        if not corr:
            continue
        lines = tuple((Cell(by_key[c.metric].label, tex=by_key[c.metric].latex), Cell(str(c.cells)),
                       _signed_cell(c.collision_rho), _p_cell(c.collision_p), _signed_cell(c.success_rho),
                       _p_cell(c.success_p)) for c in corr)
        out.append(Table(f"Planner {planner}: which open-loop metric predicts driving", header, lines))
    return tuple(out)


def protocol_table(report: Report) -> Table:
    """The protocol settings (a line per :data:`~capo.report.protocol.PROTOCOL_COLUMNS` key recorded)."""
    header = (Cell("Setting"), Cell("Value"))
    if report.protocol is None:
        scenario = ((Cell("Scenario"), Cell(", ".join(report.scenarios))),) if report.scenarios else ()
        return Table("Protocol", header, (*scenario, (
            Cell("Run configs"), Cell("not recorded (the report was built from episode rows only)"))), left=2,
            compact=())
    lines = tuple((Cell(c.label), Cell(", ".join(report.protocol[c.key]))) for c in PROTOCOL_COLUMNS
                  if c.key in report.protocol)
    return Table("Protocol", header, lines or ((Cell("Run configs"), Cell("record no protocol setting")),), left=2,
                 compact=())


@dataclass(frozen=True)
class Sections:
    """Every table of a report, by section, in the order the renderers print them."""

    protocol: Table
    planners: tuple[Table, ...]
    diagnostics: tuple[Table, ...]
    correlations: tuple[Table, ...]
    matrix: tuple[Table, ...]
    paired: tuple[Table, ...]


def sections(report: Report) -> Sections:
    """The report's tables (diagnostics and correlations empty without diagnostics)."""
    diag = report.has_diagnostics
    return Sections(protocol_table(report), tuple(planner_table(report, p) for p in report.planners),
                    diagnostics_tables(report) if diag else (), correlation_tables(report) if diag else (),
                    matrix_tables(report), paired_tables(report))
