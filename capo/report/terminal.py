"""The report in a terminal (rich): every table, or a compact column set where the terminal is narrow.

:func:`to_terminal` returns a renderable that measures the console when it is printed: a
table whose full width fits is drawn whole (values ± standard errors); one that does not
is drawn with its compact column set (short headers, values without standard errors,
the most important columns that fit), so an 80-column terminal or a CI log shows no
header cut to "…"; the full tables are in ``table.md``. Without rich it is the Markdown.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from typing import Any

from capo.report.markdown import to_markdown
from capo.report.model import Report
from capo.report.paired import paired_note
from capo.report.summaries import CORRELATION_NOTE, DIAGNOSTICS_NOTE, SE_NOTE
from capo.report.tables import Cell, Table, sections

_STYLES = {1: "bold", 2: "underline"}


def _rich_table(t: Table, columns: Sequence[int] | None = None) -> Any:
    """A rich table of ``t``: every column, or (compact) the ``columns`` with short headers, without standard
    errors or vertical rules, wrapping only the first column's labels, never a value."""
    from rich import box
    from rich.table import Table as RichTable
    from rich.text import Text

    compact = columns is not None
    keep = list(columns) if columns is not None else list(range(len(t.header)))
    table = (RichTable(title=t.title, title_justify="left", box=box.SIMPLE_HEAD, show_edge=False, padding=(0, 0))
             if compact else RichTable(title=t.title, title_justify="left"))
    for i in keep:
        c = t.header[i]
        table.add_column((c.short or c.text) if compact else c.text, justify="left" if i == 0 else "right",
                         no_wrap=compact and i != 0)
    for line in t.lines:
        if isinstance(line, str):
            if table.row_count:
                table.add_section()
            if line:
                table.add_row(Text(line, style="italic"))
            continue
        cells: list[Cell] = [line[i] for i in keep]
        table.add_row(*(Text.assemble((c.text, _STYLES.get(c.rank, "")), f" ± {c.se}" if c.se and not compact else "")
                        for c in cells))
    return table


def _compact_width(t: Table, columns: Sequence[int]) -> int:
    """Width of the compact table of ``columns``: values whole, the first column at its longest word, one
    space between columns."""
    rows = [line for line in t.lines if not isinstance(line, str)]
    widths = []
    for i in columns:
        header = t.header[i].short or t.header[i].text
        if i == 0:
            words = [w for text in (header, *(r[0].text for r in rows)) for w in text.split()]
            widths.append(max((len(w) for w in words), default=1))
        else:
            widths.append(max([len(header), *(len(r[i].text) for r in rows)]))
    return sum(widths) + len(widths) - 1


def _full_width(console: Any, options: Any, table: Any) -> int:
    """The width a renderable takes unwrapped (rich caps a measure at the console's width, so measure wider)."""
    from rich.measure import Measurement

    return Measurement.get(console, options.update_width(1 << 16), table).maximum


def _compact_columns(t: Table) -> tuple[int, ...]:
    return tuple(range(len(t.header))) if t.compact is None else t.compact


class _Fitted:
    """A table drawn whole when it fits the console, else with its compact column set."""

    def __init__(self, table: Table) -> None:
        self.table = table

    def __rich_console__(self, console: Any, options: Any) -> Iterator[Any]:
        width = options.max_width
        full = _rich_table(self.table)
        compact = _compact_columns(self.table)
        if not compact or _full_width(console, options, full) <= width:
            yield full
            return
        # The most important columns that fit (at least the first two), shown in table order.
        n = next((n for n in range(len(compact), 2, -1) if _compact_width(self.table, compact[:n]) <= width), 2)
        yield _rich_table(self.table, sorted(compact[:n]))


class _TerminalReport:
    def __init__(self, report: Report, full_tables: str | None) -> None:
        self.report = report
        self.full_tables = full_tables

    def __rich_console__(self, console: Any, options: Any) -> Iterator[Any]:
        from rich.text import Text

        report = self.report
        narrow = False

        def fitted(t: Table) -> Any:
            nonlocal narrow
            if _compact_columns(t) and _full_width(console, options, _rich_table(t)) > options.max_width:
                narrow = True
            return _Fitted(t)

        tables = sections(report)
        yield fitted(tables.protocol)
        for t in tables.planners:
            yield fitted(t)
            yield from (Text(n, style="dim") for n in t.footnotes)
        if report.weights_note:
            yield Text(report.weights_note, style="dim")
        if report.has_diagnostics:
            yield from (fitted(t) for t in tables.diagnostics)
            yield Text(DIAGNOSTICS_NOTE, style="dim")
            yield from (fitted(t) for t in tables.correlations)
            yield Text(CORRELATION_NOTE, style="dim")
        yield from (fitted(t) for t in tables.matrix)
        yield Text(SE_NOTE, style="dim")
        yield from (fitted(t) for t in tables.paired)
        if tables.paired:
            yield Text(paired_note(report.reference, report.level, report.resamples, report.bootstrap_seed),
                       style="dim")
        if report.frontier is not None:  # the matched-speed comparisons; the curves are in the files
            from capo.report.frontier import MATCHED_NOTE, fitted_note, frontier_sections

            matched = frontier_sections(report.frontier, report.frontier_fits).matched
            for t in matched:
                yield fitted(t)
                yield from (Text(n, style="dim") for n in t.footnotes)
            if matched:
                yield Text(" ".join((MATCHED_NOTE, *fitted_note(report.frontier))), style="dim")
        yield from (Text(f"note: {n}", style="dim") for n in report.notes)
        if narrow:
            where = f"in {self.full_tables}" if self.full_tables else "in `capo table DIR`"
            yield Text(f"This terminal is too narrow for some tables: they show their main columns, without "
                       f"standard errors; every column is {where}.", style="dim")


def to_terminal(report: Report, full_tables: str | None = None) -> Any:
    """A rich renderable of the protocol and all tables (``rich.print(to_terminal(report))``); Markdown without rich.

    ``full_tables``: where the full tables are written (named when a narrow terminal shows compact ones).
    """
    try:
        import rich  # noqa: F401
    except ImportError:  # rich is a dependency, but a report must still print without it
        return to_markdown(report)
    return _TerminalReport(report, full_tables)


def fitted(table: Table) -> Any:
    """One table as a rich renderable: whole where it fits the console, else its compact columns."""
    return _Fitted(table)
