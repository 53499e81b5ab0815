"""GitHub Markdown rendering of the report's tables (best in **bold**, second <u>underlined</u>)."""

from __future__ import annotations

from capo.report.model import Report
from capo.report.paired import paired_note
from capo.report.summaries import CORRELATION_NOTE, DIAGNOSTICS_NOTE, SE_NOTE
from capo.report.tables import Cell, Table, sections


def md_cell(cell: Cell) -> str:
    text = cell.text.replace("|", r"\|")
    text = {1: f"**{text}**", 2: f"<u>{text}</u>"}.get(cell.rank, text)
    return f"{text} ± {cell.se}" if cell.se else text


def md_table(table: Table, heading: bool = True) -> str:
    """One table: a ``####`` title (with ``heading``), the header, the lines, its footnotes in italics."""
    width = len(table.header)
    out = [f"#### {table.title}", ""] if heading else []
    out += ["| " + " | ".join(md_cell(c) for c in table.header) + " |",
            "|" + "---|" * table.left + "---:|" * (width - table.left)]
    for line in table.lines:
        if isinstance(line, str):
            if line:
                out.append(f"| *{line}* |" + " |" * (width - 1))
            continue
        out.append("| " + " | ".join(md_cell(c) for c in line) + " |")
    if table.footnotes:
        out += [""] + [f"*{n}*" for n in table.footnotes]
    return "\n".join(out)


def to_markdown(report: Report) -> str:
    """All tables as GitHub Markdown, the protocol first."""
    tables = sections(report)
    parts = ["## Protocol", md_table(tables.protocol, heading=False)]
    parts.append("## Closed-loop results (mean ± standard error clustered by test episode, "
                 "pooled over training seeds)")
    parts.append(SE_NOTE)
    parts += [md_table(t) for t in tables.planners]
    if report.weights_note:
        parts.append(report.weights_note)
    if report.has_diagnostics:
        parts.append("## Open-loop diagnostics (held-out test frames, mean ± standard error over training seeds)")
        parts.append(DIAGNOSTICS_NOTE)
        parts += [md_table(t) for t in tables.diagnostics]
        parts.append("## Which open-loop metric predicts driving")
        parts.append(CORRELATION_NOTE)
        parts += [md_table(t) for t in tables.correlations] or [
            "No learned cell has diagnostics, so no correlations."]
    parts.append("## Planner × objective")
    parts += [md_table(t) for t in tables.matrix]
    parts.append(f"## Paired statistics against {report.reference} (clustered by test episode)")
    parts.append(paired_note(report.reference, report.level, report.resamples, report.bootstrap_seed))
    parts += [md_table(t) for t in tables.paired] or ["No paired statistics."]
    if report.frontier is not None:
        from capo.report.frontier import frontier_markdown

        parts.append(frontier_markdown(report.frontier, report.frontier_fits).rstrip("\n"))
    if report.notes:
        parts.append("## Notes\n\n" + "\n".join(f"- {n}" for n in report.notes))
    return "\n\n".join(parts) + "\n"
