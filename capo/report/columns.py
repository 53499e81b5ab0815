"""One description of a report column, used by every section and every renderer.

A :class:`Column` says what a value is (its key in the section's source), how its header
reads (label, LaTeX, a short form for narrow terminals, the arrow of its preferred
direction), how it prints (scale, unit, decimals) and whether it is ranked. The sections
build their columns here:

- :func:`metric_columns`: the closed-loop metrics of :data:`capo.metrics.METRICS`
  (the metrics stay defined there; a registered metric becomes a column);
- :func:`paired_columns`: the quantities compared between paired arms (a binary outcome
  in percentage points, or a per-episode mean in the metric's unit);
- :data:`WEIGHT_COLUMNS`: the weighted objectives' training-log terms (fields of
  :class:`capo.train.EpochRecord`);
- :data:`DIAGNOSTIC_COLUMNS`: the open-loop metrics of the grid's diagnose stage (the metric
  fields of :class:`capo.diagnose.DiagnosticMetrics`);
- :data:`PROTOCOL_COLUMNS` (in :mod:`capo.report.protocol`): the protocol settings.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from typing import Any

from capo.diagnose import DiagnosticMetrics
from capo.metrics import METRICS, FieldInfo, Metric
from capo.plugin_info import latex_escape
from capo.train import EpochRecord

_ARROW = {True: "↑", False: "↓"}
_ARROW_TEX = {True: r" $\uparrow$", False: r" $\downarrow$"}


@dataclass(frozen=True)
class Column:
    """How one column of a report table is read, headed, printed and ranked.

    ``key``: the value's key in its section's source (a summary key, a paired quantity
    name, a training-log key, a diagnose key, a protocol key). ``scale``: printed value =
    ``scale`` x stored value; ``unit == "%"`` prints ``%`` after a value (not after its
    standard error). ``metric``: the :data:`capo.metrics.METRICS` entry whose episode rows
    the column reads (None for a value that is not an episode metric). ``counted``: a count
    of episodes, ranked as a rate of the row's episodes. ``show_inf``: an infinite value
    prints as ``inf`` (a meaningful value of a weight statistic) rather than ``n/a``.
    """

    key: str
    label: str
    latex: str | None = None  # None: the label, escaped
    short: str | None = None  # header in the compact terminal table; None: the label
    unit: str = ""
    scale: float = 1.0
    digits: int = 2
    se_digits: int = 3
    higher_is_better: bool | None = None
    ranked: bool = False
    binary: bool = False  # a 0/1 outcome per episode (paired: sign-flip test, percentage points)
    counted: bool = False
    has_se: bool = True
    metric: str | None = None
    show_inf: bool = False
    doc: str = ""

    @property
    def arrow(self) -> str:
        return _ARROW.get(self.higher_is_better, "")  # type: ignore[arg-type]

    def header(self, short: bool = False) -> str:
        """The header as printed: label (or its short form) and the direction arrow."""
        label = self.short if short and self.short else self.label
        return f"{label} {self.arrow}".rstrip()

    def header_tex(self) -> str:
        latex = self.latex if self.latex is not None else latex_escape(self.label)
        return latex + _ARROW_TEX.get(self.higher_is_better, "")  # type: ignore[arg-type]

    def format(self, value: float | None, se: bool = False) -> str:
        """A stored value (or, with ``se``, its standard error) as printed; ``n/a`` when not finite."""
        if value is None or not math.isfinite(float(value)):
            if self.show_inf and value is not None and math.isinf(float(value)):
                return "inf" if float(value) > 0 else "-inf"
            return "n/a"
        text = f"{self.scale * float(value):.{self.se_digits if se else self.digits}f}"
        return text + "%" if self.unit == "%" and not se else text

    def signed(self, value: float) -> str:
        """A difference in printed units with its sign (``+1.5``); ``n/a`` when not finite."""
        v = self.scale * float(value)
        return f"{v:+.{self.digits}f}" if math.isfinite(v) else "n/a"

    def episode_value(self, row: Mapping[str, Any]) -> float:
        """One episode row's value of the column's metric: 1.0 / 0.0 for an outcome, else the field (NaN if absent)."""
        if self.metric is None:
            raise ValueError(f"column {self.key!r} reads no episode metric")
        m = METRICS[self.metric]
        if self.binary:
            return float(row.get(m.field) == m.outcome) if m.outcome is not None else float(bool(row.get(m.field)))
        v = row.get(m.field)
        return float("nan") if v is None else float(v)


def short_label(label: str) -> str:
    """A label's first word, for a narrow terminal: ``Speed (m/s)`` -> ``Speed``, ``Success Rate`` -> ``Success``."""
    return label.split()[0] if label.split() else label


def metric_column(m: Metric) -> Column:
    """The column of a closed-loop metric (its summary value, clustered standard error, direction)."""
    return Column(m.name, m.label, m.latex, short_label(m.label), m.unit, 1.0, m.digits, m.se_digits,
                  m.higher_is_better, m.ranked, binary=m.aggregate in ("rate", "count"),
                  counted=m.aggregate == "count", has_se=m.has_se, metric=m.name, doc=m.doc)


def metric_columns() -> tuple[Column, ...]:
    """The per-planner tables' metric columns, in order (read from METRICS at each call)."""
    return tuple(metric_column(m) for m in METRICS.table())


def matrix_columns() -> tuple[Column, ...]:
    """The metrics with a planner x objective table."""
    return tuple(metric_column(m) for m in METRICS if m.matrix)


# Quantities compared between paired arms: (name, METRICS entry, label, binary).
_PAIRED: tuple[tuple[str, str, str, bool], ...] = (
    ("collision", "collisions", "collisions", True),
    ("success", "success_rate", "success", True),
    ("timeout", "timeouts", "timeouts", True),
    ("speed", "speed", "speed", False),
    ("control_error", "control_error", "control error", False),
)
PAIRED_DEFAULT = ("collision", "success", "timeout", "speed")  # the report's and the sweep's comparison


def paired_column(name: str) -> Column:
    """The paired-difference column of a quantity of :data:`_PAIRED` (pp for an outcome, else the metric's unit)."""
    known = {q[0]: q for q in _PAIRED}
    if name not in known:
        raise ValueError(f"unknown paired quantity {name!r}; known: {', '.join(known)}")
    _, metric, label, binary = known[name]
    m = METRICS[metric]
    if binary:
        return Column(name, label, unit="pp", scale=100.0, digits=1, binary=True, metric=metric)
    return Column(name, label, unit=m.unit, digits=m.digits, metric=metric)


def paired_columns(names: Sequence[str] = PAIRED_DEFAULT) -> tuple[Column, ...]:
    """The paired quantities among ``names`` whose metric is registered."""
    metric_of = {q[0]: q[1] for q in _PAIRED}
    return tuple(paired_column(n) for n in names if metric_of.get(n, n) in METRICS)


def field_column(info: FieldInfo, **overrides: Any) -> Column:
    """The column of a typed record's field (its :class:`capo.metrics.FieldInfo`), with ``overrides``."""
    column = Column(info.key, info.label, info.latex, info.short, info.unit, info.scale, info.digits, info.digits + 1,
                    info.higher_is_better, doc=info.doc)
    return replace(column, **overrides)


# The weighted objectives' training-log terms shown beside the metrics (last held-out scoring of each
# seed; not ranked), as capo.train.EpochRecord declares them. Their headers name the unit ("Zero w. %"),
# so the values print bare.
WEIGHT_COLUMNS: tuple[Column, ...] = tuple(
    field_column(EpochRecord.info(key), short=None, unit="", show_inf=True)
    for key in ("event_lift", "w_ess", "w_zero_frac"))

# The open-loop metrics of capo.diagnose.DiagnosticMetrics (all lower is better; a rate stored as a fraction).
DIAGNOSTIC_COLUMNS: tuple[Column, ...] = tuple(
    field_column(f, short=f.short or short_label(f.label), ranked=True) for f in DiagnosticMetrics.metrics())
DIAGNOSTIC_KEYS = tuple(c.key for c in DIAGNOSTIC_COLUMNS)


def format_p(p: float) -> str:
    """A p-value to 3 significant digits (n/a when undefined)."""
    return f"{p:.3g}" if math.isfinite(p) else "n/a"


def format_weight(value: float | None, scale: float = 1.0, digits: int = 2) -> str:
    """A weight statistic as printed: ``inf``, ``n/a`` for NaN, ``–`` when absent."""
    if value is None:
        return "–"
    return Column("w", "w", scale=scale, digits=digits, show_inf=True).format(value)
