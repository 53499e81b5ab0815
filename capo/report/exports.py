"""The report as data: CSV (one line per planner and objective), JSON, and the four table files."""

from __future__ import annotations

import csv
import io
import json
import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from capo.metrics import METRICS
from capo.report.columns import DIAGNOSTIC_KEYS, WEIGHT_COLUMNS, Column, matrix_columns, paired_columns
from capo.report.latex import to_latex
from capo.report.markdown import to_markdown
from capo.report.model import Report, RowSummary
from capo.report.paired import PRINTED_TEST_KEYS, PairedComparison, paired_note, printed_test
from capo.report.protocol import PROTOCOL_COLUMNS
from capo.report.summaries import CORRELATION_NOTE, DEGENERATE_NOTE, DIAGNOSTICS_NOTE, SE_NOTE
from capo.report.tables import ranks
from capo.stats import PAIRED_T, SIGN_FLIP

_WEIGHT_KEYS = tuple(c.key for c in WEIGHT_COLUMNS)
_PROTOCOL_CSV = tuple(f"protocol_{c.key}" for c in PROTOCOL_COLUMNS)
_DIAGNOSTIC_CSV = (*(f"diag_{k}{se}" for k in DIAGNOSTIC_KEYS for se in ("", "_se")), "diag_cells")


def paired_csv_keys(columns: Sequence[Column]) -> tuple[str, ...]:
    """The CSV keys of a paired comparison's tests: ``<column>_<PRINTED_TEST_KEYS>``."""
    return tuple(f"{c.key}_{k}" for c in columns for k in PRINTED_TEST_KEYS)


def _paired_fields(pc: PairedComparison | None, columns: Sequence[Column]) -> dict[str, Any]:
    head = ("reference", "paired_episodes", "paired_seeds", "unpaired_episodes")
    if pc is None:
        return {k: float("nan") for k in (*head, *paired_csv_keys(columns))} | {"reference": ""}
    out: dict[str, Any] = {"reference": pc.reference, "paired_episodes": pc.episodes, "paired_seeds": pc.seeds,
                           "unpaired_episodes": pc.unpaired}
    for c in columns:
        out.update({f"{c.key}_{k}": v for k, v in printed_test(pc.tests[c.key], c).items()})
    return out


def _diagnostic_fields(row: RowSummary) -> dict[str, Any]:
    """A row's ``diag_*`` CSV columns (rates as fractions; empty strings without diagnostics)."""
    if not row.diagnostics:
        return {k: "" for k in _DIAGNOSTIC_CSV}
    return {**{f"diag_{k}": row.diagnostics.get(k, math.nan) for k in DIAGNOSTIC_KEYS + tuple(
        f"{k}_se" for k in DIAGNOSTIC_KEYS)}, "diag_cells": row.diagnostic_cells}


def to_csv(report: Report) -> str:
    """One line per (planner, objective): summary means, clustered standard errors, the cell's protocol
    (``protocol_*``, empty without run configs) and the paired statistics against the reference.

    Missing values are ``nan``; summary values are in the units of summarize (success in
    %, collisions and timeouts as counts), ``*_se`` clustered by test episode; a paired
    quantity's ``diff``, ``ci_low``, ``ci_high``, ``mean`` and ``reference_mean`` are in
    its ``unit`` (``pp``: percentage points of episodes; ``m/s`` for speed); ``b``/``c``:
    episodes where the objective's mean over seeds is above / below the reference's.
    ``degenerate``: 1 for a row marked degenerate (all weights zero), else 0;
    ``event_lift``, ``w_ess``, ``w_zero_frac`` (a fraction): the weight statistics
    (``inf`` / ``nan`` as such), empty for a row without them; ``weight_seeds``: the seeds
    they average. ``diag_<key>`` / ``diag_<key>_se``: the open-loop diagnostics (rates as
    fractions) mean and standard error over the row's ``diag_cells`` diagnosed cells, empty
    for a row without them.
    """
    columns = paired_columns()
    rows = []
    for planner in report.planners:
        pcs = {pc.objective: pc for pc in report.paired[planner]}
        for row in report.rows[planner]:
            rows.append({"planner": planner, "objective": row.objective, "label": row.info.label,
                         "group": row.info.group, "kind": row.kind, "seeds": " ".join(map(str, row.seeds)),
                         "test_episodes": row.test_episodes, "degenerate": int(row.degenerate),
                         **{k: row.summary.get(k, float("nan")) for k in METRICS.summary_keys()},
                         **{k: row.weights.get(k, "") for k in _WEIGHT_KEYS}, "weight_seeds": row.weight_seeds or "",
                         **{f"protocol_{c.key}": row.protocol.get(c.key, "") for c in PROTOCOL_COLUMNS},
                         **_diagnostic_fields(row), **_paired_fields(pcs.get(row.objective), columns)})
    fields = ["planner", "objective", "label", "group", "kind", "seeds", "test_episodes", "degenerate",
              *METRICS.summary_keys(), *_WEIGHT_KEYS, "weight_seeds", *_PROTOCOL_CSV, *_DIAGNOSTIC_CSV,
              "reference", "paired_episodes", "paired_seeds", "unpaired_episodes", *paired_csv_keys(columns)]
    return csv_text(rows, fields)


def csv_text(rows: Sequence[Mapping[str, Any]], fields: Sequence[str] | None = None) -> str:
    """Rows as CSV with a header (``fields``, default the first row's keys); empty without rows and fields."""
    buf = io.StringIO()
    if rows or fields:
        writer = csv.DictWriter(buf, fieldnames=list(fields or rows[0]), lineterminator="\n")
        writer.writeheader()
        writer.writerows(rows)
    return buf.getvalue()


def json_safe(x: Any) -> Any:
    """``x`` with NaN/inf as None, numpy scalars as Python ones, mapping keys as strings (for ``json.dumps``)."""
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, Mapping):
        return {str(k): json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [json_safe(v) for v in x]
    if isinstance(x, np.generic):
        return json_safe(x.item())
    return x


def _json_weights(row: RowSummary) -> dict[str, Any] | None:
    """A row's weight statistics for JSON: inf as the string ``"inf"``, NaN as None; None without any."""
    if not row.weights:
        return None
    out: dict[str, Any] = {k: ("inf" if v > 0 else "-inf") if math.isinf(v) else v for k, v in row.weights.items()}
    return out | {"seeds": row.weight_seeds, "source": "last held-out scoring of each seed's training log"}


def to_json(report: Report) -> dict[str, Any]:
    """A JSON-ready dict: the protocol, per planner per objective every summary key, the matrix, paired stats.

    NaN becomes None. ``statistics`` says how the ``_se`` and the paired statistics were
    computed; ``protocol`` is None without run configs (its ``scenario`` names the
    scenario). Each table row has ``degenerate`` (true: all weights zero in every scoring,
    not ranked), ``weights`` (the weight statistics' means, ``"inf"`` for inf, or None
    without statistics) and ``diagnostics`` (the open-loop metrics' means, ``<key>_se`` and
    ``cells``, rates as fractions, or None); ``correlations``: planner -> metric -> Spearman
    rho and p against the collision and success rates over the learned cells, with ``cells``.
    """
    columns = paired_columns()
    tables = {}
    for planner in report.planners:
        rk = ranks(report, planner)
        tables[planner] = {r.objective: {"label": r.info.label, "group": r.info.group, "kind": r.kind,
                                         "seeds": list(r.seeds), "test_episodes": r.test_episodes, **r.summary,
                                         "rank": rk[r.objective], "protocol": dict(r.protocol),
                                         "degenerate": r.degenerate, "weights": _json_weights(r),
                                         "diagnostics": ({**r.diagnostics, "cells": r.diagnostic_cells}
                                                         if r.diagnostics else None)}
                           for r in report.rows[planner]}
    matrix = {c.key: {obj: {p: (None if report.row(p, obj) is None else report.row(p, obj).summary.get(c.key))
                            for p in report.planners} for obj in report.objectives}
              for c in matrix_columns()}
    paired = {planner: {pc.objective: {"reference": pc.reference, "episodes": pc.episodes, "seeds": pc.seeds,
                                       "unpaired": pc.unpaired, "baseline": pc.baseline,
                                       **{c.key: printed_test(pc.tests[c.key], c) for c in columns}}
                        for pc in report.paired[planner]} for planner in report.planners}
    protocol = None if report.protocol is None else {
        c.key: {"label": c.label, "values": list(report.protocol[c.key])} for c in PROTOCOL_COLUMNS
        if c.key in report.protocol}
    statistics = {"se": SE_NOTE,
                  "paired": paired_note(report.reference, report.level, report.resamples, report.bootstrap_seed),
                  "interval": "two-level cluster bootstrap (test episodes x training seeds), percentile",
                  "tests": {c.key: SIGN_FLIP if c.binary else PAIRED_T for c in columns}}
    return json_safe({"reference": report.reference, "level": report.level, "resamples": report.resamples,
                       "bootstrap_seed": report.bootstrap_seed, "statistics": statistics, "protocol": protocol,
                       "planners": list(report.planners), "objectives": list(report.objectives), "tables": tables,
                       "matrix": matrix, "paired": paired, "notes": list(report.notes),
                       "weights_note": report.weights_note or None,
                       "diagnostics_note": DIAGNOSTICS_NOTE if report.has_diagnostics else None,
                       "correlations": {p: {c.metric: {"cells": c.cells, "collision_rho": c.collision_rho,
                                                       "collision_p": c.collision_p, "success_rho": c.success_rho,
                                                       "success_p": c.success_p} for c in cs}
                                        for p, cs in report.correlations.items()},
                       "correlation_note": CORRELATION_NOTE if report.correlations else None,
                       "degenerate_note": DEGENERATE_NOTE if report.has_degenerate else None,
                       "frontier": _frontier_json(report)})


def _frontier_json(report: Report) -> dict[str, Any] | None:
    if report.frontier is None:
        return None
    from capo.report.frontier import frontier_json

    return frontier_json(report.frontier, report.frontier_fits)


def write_tables(report: Report, out_dir: str | os.PathLike[str]) -> list[Path]:
    """Write table.md, table.tex, table.csv and table.json into ``out_dir``, and with frontier rows
    frontier.csv (one line per matched comparison), frontier_curves.csv (one per curve point) and
    frontier_seed_curves.csv (one per seed's curve point); returns the paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    texts = {"table.md": to_markdown(report), "table.tex": to_latex(report), "table.csv": to_csv(report),
             "table.json": json.dumps(to_json(report), indent=2, allow_nan=False) + "\n"}
    if report.frontier is not None:
        from capo.report.frontier import frontier_csv_texts

        texts.update(frontier_csv_texts(report.frontier, report.frontier_fits))
    paths = []
    for name, text in texts.items():
        (out / name).write_text(text, encoding="utf-8")
        paths.append(out / name)
    return paths
