"""Result tables of a grid store: one report model, one column type, thin renderers, the study tools.

- :mod:`capo.report.model`: :func:`build_report` turns a store's episode rows, run configs,
  training logs and open-loop diagnostics into a :class:`Report` (per planner and
  objective a pooled :class:`RowSummary`, each objective's :class:`PairedComparison`
  against the reference, the protocol, weight statistics, diagnostics and their
  correlations with driving);
- :mod:`capo.report.columns`: :class:`Column`, the one description of a table column
  (metrics, paired quantities, weight statistics, diagnostics, protocol settings);
- :mod:`capo.report.tables`: the report as neutral tables, drawn by
  :mod:`~capo.report.markdown`, :mod:`~capo.report.latex`, :mod:`~capo.report.exports`
  (CSV, JSON, the four table files), :mod:`~capo.report.terminal` (rich, compact when
  narrow) and :mod:`~capo.report.plots` (PNG figures);
- the studies over the same model, each a ``capo`` subcommand: :mod:`~capo.report.sweep`
  (training-set size), :mod:`~capo.report.option_effect` (one option changed between two
  stores), :mod:`~capo.report.compare_stores` (are two stores' cells identical) and
  :mod:`~capo.report.speed` (collisions at matched speed).

Example::

    with ResultStore("capo-results/results.sqlite", read_only=True) as store:
        report = build_report(store)  # rows, run configs, training logs, diagnostics
    write_tables(report, "capo-results/tables")
    rich.print(to_terminal(report))
"""

from capo.report.columns import (
    DIAGNOSTIC_COLUMNS,
    DIAGNOSTIC_KEYS,
    WEIGHT_COLUMNS,
    Column,
    format_p,
    format_weight,
    matrix_columns,
    metric_columns,
    paired_columns,
)
from capo.report.exports import json_safe, to_csv, to_json, write_tables
from capo.report.latex import to_latex
from capo.report.markdown import to_markdown
from capo.report.model import REFERENCE_OBJECTIVE, Report, RowSummary, build_report
from capo.report.paired import PairedComparison, compare_arms, paired_note
from capo.report.protocol import PROTOCOL_COLUMNS, cell_protocol, protocol_of
from capo.report.summaries import (
    CORRELATION_NOTE,
    DEGENERATE_MARK,
    DEGENERATE_NOTE,
    DEGENERATE_TEXT,
    DIAGNOSTICS_NOTE,
    SE_NOTE,
    MetricCorrelation,
    clustered_summary,
    diagnostic_summary,
    metric_correlations,
    rank_correlation,
    weight_summary,
    weights_note,
)
from capo.report.tables import column_ranks, diagnostic_ranks, ranks
from capo.report.terminal import to_terminal

__all__ = [
    "CORRELATION_NOTE", "DEGENERATE_MARK", "DEGENERATE_NOTE", "DEGENERATE_TEXT", "DIAGNOSTICS_NOTE",
    "DIAGNOSTIC_COLUMNS", "DIAGNOSTIC_KEYS", "PROTOCOL_COLUMNS", "REFERENCE_OBJECTIVE", "SE_NOTE", "WEIGHT_COLUMNS",
    "Column", "MetricCorrelation", "PairedComparison", "Report", "RowSummary", "build_report", "cell_protocol",
    "clustered_summary", "column_ranks", "compare_arms", "diagnostic_ranks", "diagnostic_summary", "format_p",
    "format_weight", "json_safe", "matrix_columns", "metric_columns", "metric_correlations", "paired_columns",
    "paired_note", "protocol_of", "rank_correlation", "ranks", "to_csv", "to_json", "to_latex", "to_markdown",
    "to_terminal", "weight_summary", "weights_note", "write_tables",
]
