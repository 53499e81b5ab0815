"""LaTeX rendering: plain tabulars in the paper's style (no package needed), notes as comments."""

from __future__ import annotations

from capo.plugin_info import latex_escape
from capo.report.model import Report
from capo.report.paired import paired_note
from capo.report.summaries import CORRELATION_NOTE, DIAGNOSTICS_NOTE, SE_NOTE
from capo.report.tables import Cell, Table, sections


def tex_cell(cell: Cell) -> str:
    text = cell.tex if cell.tex is not None else latex_escape(cell.text)
    text = {1: rf"\textbf{{{text}}}", 2: rf"\underline{{{text}}}"}.get(cell.rank, text)
    return rf"{text} \scriptsize{{$\pm {cell.se}$}}" if cell.se else text


def tex_comment(text: str) -> str:
    return f"% {latex_escape(text)}"


def tex_table(table: Table) -> str:
    """One tabular: the title as a comment, a section line per group, the footnotes as comments."""
    width = len(table.header)
    columns = "l" * table.left + "c" * (width - table.left)
    out = [f"% {latex_escape(table.title)}", rf"\begin{{tabular}}{{{columns}}}", r"\hline",
           " & ".join(tex_cell(c) for c in table.header) + r" \\", r"\hline"]
    for i, line in enumerate(table.lines):
        if isinstance(line, str):
            if i > 0:
                out.append(r"\hline")
            if line:
                out.append(rf"\textit{{{latex_escape(line)}}} \\")
            continue
        out.append(" & ".join(tex_cell(c) for c in line) + r" \\")
    out += [r"\hline", r"\end{tabular}"]
    out += [tex_comment(n) for n in table.footnotes]
    return "\n".join(out)


def to_latex(report: Report) -> str:
    """All tables as LaTeX tabulars, the protocol first; how ``±`` and the paired statistics were computed
    is written as comments (a caption's text)."""
    tables = sections(report)
    parts = [tex_table(tables.protocol), tex_comment(SE_NOTE)]
    parts += [tex_table(t) for t in tables.planners]
    if report.weights_note:
        parts.append(tex_comment(report.weights_note))
    if report.has_diagnostics:
        parts.append(tex_comment(DIAGNOSTICS_NOTE))
        parts += [tex_table(t) for t in tables.diagnostics]
        parts.append(tex_comment(CORRELATION_NOTE))
        parts += [tex_table(t) for t in tables.correlations]
    parts += [tex_table(t) for t in tables.matrix]
    if tables.paired:
        parts.append(tex_comment(paired_note(report.reference, report.level, report.resamples,
                                             report.bootstrap_seed)))
    parts += [tex_table(t) for t in tables.paired]
    if report.frontier is not None:
        from capo.report.frontier import frontier_latex

        parts.append(frontier_latex(report.frontier, report.frontier_fits).rstrip("\n"))
    parts += [f"% note: {latex_escape(n)}" for n in report.notes]
    return "\n\n".join(parts) + "\n"
