"""Metrics: one table of every closed-loop metric, and the display info of typed record fields.

:data:`METRICS` is the single definition of the closed-loop metrics: each
:class:`Metric` says its name, titles, unit, preferred direction, how episodes
aggregate into it, how it prints and how one episode's value is computed from the
closed loop's :class:`EpisodeRecord`. Evaluation rows (:mod:`capo.evaluate`), the
store's episode columns (:mod:`capo.store`), :func:`summarize`, the report's tables,
rankings and exports (:mod:`capo.report`), the plots and ``capo eval`` all iterate
it, so adding a metric is one :meth:`MetricTable.register` call (or one entry in
:data:`BUILTIN_METRICS`) plus its per-episode computation::

    METRICS.register(Metric("min_speed", "Min speed (m/s)", "mean", higher_is_better=True, unit="m/s",
                            per_episode=lambda ep: float(ep.trace["speed"].min())))

:class:`FieldInfo` is how one field of a typed record between stages is shown (the
training log's :class:`capo.train.EpochRecord`, the open-loop
:class:`capo.diagnose.DiagnosticMetrics`): each record declares it once per field, and the
terminal, the report and TensorBoard read it from there (:func:`record_fields`).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

from torch import Tensor

Aggregate = Literal["rate", "count", "mean", "sum"]
AGGREGATES = ("rate", "count", "mean", "sum")


@dataclass(frozen=True)
class EpisodeRecord:
    """What the closed loop recorded about one episode: the input of :attr:`Metric.per_episode`.

    ``totals``: the episode's sums over its steps (see ``capo.evaluate._Accumulator``:
    ``speed, jerk, steps, ade, fde, pred_steps, control_error, control_steps,
    planner_fallbacks, prediction_fallbacks, planner_s``). ``trace``: per-step values
    [steps] while the episode ran: ``speed`` (m/s after the step), ``accel`` (applied
    acceleration, m/s^2), ``planner_s`` (this episode's share of the planner call, s).
    """

    seed: int
    outcome: str
    steps: int
    distance: float
    totals: Mapping[str, float]
    trace: Mapping[str, Tensor] = field(default_factory=dict)


@dataclass(frozen=True)
class Metric:
    """One closed-loop metric, defined once.

    ``name``: its summary key (``name + "_se"`` is its standard error, except for
    ``sum``). ``label``: the column title without direction arrow, as printed
    (``latex``: the same in LaTeX; None escapes ``label``). ``unit``: the physical
    unit of the value (``"%"`` is printed after the value). ``higher_is_better``:
    the preferred direction (None: none). ``aggregate``: how episodes combine:

    - ``rate``: percentage of episodes whose ``field`` equals ``outcome`` (or is true
      without ``outcome``), standard error binomial;
    - ``count``: the number of such episodes, standard error ``n`` times binomial;
    - ``mean``: mean and standard error of the episodes' finite values;
    - ``sum``: the total over episodes (no standard error).

    ``field``: the episode row key (and store column) aggregated; defaults to
    ``name``, or ``"outcome"`` when ``outcome`` is set. ``per_episode`` computes that
    row value from an :class:`EpisodeRecord` (None for a field the loop writes itself,
    like ``outcome``); ``dtype`` is its type in rows and in the store; ``default`` the
    value of a row that lacks it. ``digits``/``se_digits``: printed decimals.
    ``paper_column``: a Table III column (shown, and ranked when it has a direction);
    ``shown``: in the per-planner tables although not a paper column; ``matrix``: in
    the planner x objective tables.
    """

    name: str
    label: str
    aggregate: Aggregate
    higher_is_better: bool | None = None
    unit: str = ""
    latex: str | None = None
    digits: int = 2
    se_digits: int = 3
    paper_column: bool = False
    shown: bool = False
    matrix: bool = False
    outcome: str | None = None
    field: str | None = None
    per_episode: Callable[[EpisodeRecord], Any] | None = None
    dtype: type = float
    default: Any = None
    doc: str = ""

    def __post_init__(self) -> None:
        if self.aggregate not in AGGREGATES:
            raise ValueError(f"metric {self.name!r}: aggregate {self.aggregate!r} is not one of {AGGREGATES}")
        if self.field is None:
            object.__setattr__(self, "field", "outcome" if self.outcome is not None else self.name)

    @property
    def in_table(self) -> bool:
        """Shown in the per-planner tables."""
        return self.paper_column or self.shown

    @property
    def ranked(self) -> bool:
        """Best bold / second underlined in the tables: a paper column with a direction."""
        return self.paper_column and self.higher_is_better is not None

    @property
    def has_se(self) -> bool:
        return self.aggregate != "sum"

    @property
    def arrow(self) -> str:
        return {True: "↑", False: "↓"}.get(self.higher_is_better, "")  # type: ignore[arg-type]

    def summary_keys(self) -> tuple[str, ...]:
        """The keys :func:`summarize` writes for this metric."""
        return (self.name, self.name + "_se") if self.has_se else (self.name,)

    def format(self, value: float | None, se: bool = False) -> str:
        """A value (or, with ``se``, a standard error) as printed; ``n/a`` when not finite."""
        if value is None or not math.isfinite(float(value)):
            return "n/a"
        text = f"{float(value):.{self.se_digits if se else self.digits}f}"
        return text + "%" if self.unit == "%" and not se else text

    def hits(self, summary: Mapping[str, Any], episodes: int) -> int:
        """Episodes counted by a ``rate``/``count`` metric, recovered from its summary value."""
        v = float(summary[self.name])
        if self.aggregate == "count":
            return int(v)
        if self.aggregate == "rate":
            return int(round(v * episodes / 100))
        raise ValueError(f"metric {self.name!r} ({self.aggregate}) does not count episodes")

    def aggregate_rows(self, rows: Sequence[Mapping[str, Any]]) -> dict[str, float | int]:
        """This metric's summary entries over episode rows (see :attr:`aggregate`)."""
        n = len(rows)
        key = self.field
        if self.aggregate in ("rate", "count"):
            if self.outcome is not None:
                hits = sum(r.get(key) == self.outcome for r in rows)
            else:
                hits = sum(bool(r.get(key)) for r in rows)
            p = hits / n
            se = math.sqrt(p * (1 - p) / n)
            if self.aggregate == "rate":
                return {self.name: 100.0 * p, self.name + "_se": 100.0 * se}
            return {self.name: hits, self.name + "_se": n * se}
        if self.aggregate == "mean":
            m, se = mean_se(r.get(key) for r in rows)
            return {self.name: m, self.name + "_se": se}
        values = (r.get(key) for r in rows)
        return {self.name: sum(self.dtype(0 if v is None else v) for v in values)}


class MetricTable:
    """The ordered registry of closed-loop metrics (iterate it; index it by name).

    ``register`` adds a metric at the end (a taken name is refused), ``unregister``
    removes one: the readers look the table up each time, so a registered metric
    appears in rows, the store, summaries, reports and ``capo eval`` at once.
    """

    def __init__(self, metrics: Iterable[Metric] = ()) -> None:
        self._metrics: dict[str, Metric] = {}
        for m in metrics:
            self.register(m)

    def register(self, metric: Metric) -> Metric:
        if metric.name in self._metrics:
            raise ValueError(f"metric {metric.name!r} is already registered; known: {', '.join(self._metrics)}")
        taken = {name for name, _ in BASE_FIELDS} | {m.field for m in self if m.per_episode is not None}
        if metric.per_episode is not None and metric.field in taken:
            raise ValueError(f"metric {metric.name!r}: episode field {metric.field!r} is already computed")
        self._metrics[metric.name] = metric
        return metric

    def unregister(self, name: str) -> None:
        self._metrics.pop(name, None)

    def __iter__(self) -> Iterator[Metric]:
        return iter(tuple(self._metrics.values()))

    def __len__(self) -> int:
        return len(self._metrics)

    def __contains__(self, name: object) -> bool:
        return name in self._metrics

    def __getitem__(self, name: str) -> Metric:
        try:
            return self._metrics[name]
        except KeyError:
            raise KeyError(f"unknown metric {name!r}; known: {', '.join(self._metrics)}") from None

    def names(self) -> list[str]:
        return list(self._metrics)

    def table(self) -> tuple[Metric, ...]:
        """The per-planner table's columns, in order."""
        return tuple(m for m in self if m.in_table)

    def summary_keys(self) -> tuple[str, ...]:
        """Every key of :func:`summarize`, in order."""
        return ("episodes", *(k for m in self for k in m.summary_keys()))


# The fields every episode row has whatever the metrics: (name, type).
BASE_FIELDS: tuple[tuple[str, type], ...] = (
    ("episode_seed", int), ("outcome", str), ("steps", int), ("distance", float),
)


def _per_step(total: str) -> Callable[[EpisodeRecord], float]:
    return lambda ep: ep.totals[total] / max(ep.totals["steps"], 1.0)


def _per_prediction(total: str) -> Callable[[EpisodeRecord], float]:
    def f(ep: EpisodeRecord) -> float:
        n = ep.totals["pred_steps"]
        return ep.totals[total] / n if n else float("nan")
    return f


def _count(total: str) -> Callable[[EpisodeRecord], int]:
    return lambda ep: int(ep.totals[total])


BUILTIN_METRICS: tuple[Metric, ...] = (
    Metric("success_rate", "Success Rate", "rate", True, unit="%", digits=1, se_digits=1, paper_column=True,
           matrix=True, outcome="success", doc="share of episodes that reached the goal"),
    Metric("collisions", "Collisions", "count", False, digits=0, se_digits=1, paper_column=True, matrix=True,
           outcome="collision", doc="episodes that ended in a collision (ranked as a rate)"),
    Metric("timeouts", "Timeouts", "count", False, digits=0, se_digits=1, outcome="timeout",
           doc="episodes that ran out of time"),
    Metric("speed", "Speed (m/s)", "mean", True, unit="m/s", paper_column=True, per_episode=_per_step("speed"),
           doc="average speed over the episode's steps (trapezoid per step)"),
    Metric("jerk", "Jerk (m/s^3)", "mean", False, unit="m/s^3", latex=r"Jerk (m/s$^{3}$)", paper_column=True,
           per_episode=_per_step("jerk"), doc="average absolute change of acceleration per second"),
    Metric("ade", "ADE (m)", "mean", False, unit="m", paper_column=True, per_episode=_per_prediction("ade"),
           doc="predictions' average displacement error against the realised futures (NaN: nobody observed)"),
    Metric("fde", "FDE (m)", "mean", False, unit="m", per_episode=_per_prediction("fde"),
           doc="predictions' final displacement error against the realised futures"),
    Metric("control_error", "Control Error", "mean", False, unit="m/s^2", paper_column=True,
           per_episode=lambda ep: ep.totals["control_error"] / max(ep.totals["control_steps"], 1.0),
           doc="|pi(y) - pi(yhat)|: planner control from the predictions against from the realised futures"),
    Metric("planner_fallbacks", "Planner fallbacks", "sum", False, per_episode=_count("planner_fallbacks"),
           dtype=int, digits=0, default=0,
           doc="steps braked by the safety net (planner raised, NaN or out of bounds)"),
    Metric("prediction_fallbacks", "Prediction fallbacks", "sum", False, per_episode=_count("prediction_fallbacks"),
           dtype=int, digits=0, default=0,
           doc="observed agents whose predictions were replaced (NaN or a raising predictor)"),
    Metric("planner_ms", "Planner (ms/step)", "mean", False, unit="ms", shown=True,
           per_episode=lambda ep: 1000.0 * ep.totals["planner_s"] / max(ep.totals["steps"], 1.0),
           doc="wall time of the planner call that produced the applied control, ms per planning step; the "
               "episodes run in lockstep, so a batched call's time is divided evenly among its scenes "
               "(an amortised per-scene cost). A timing, not a result: it varies from run to run"),
)

METRICS = MetricTable(BUILTIN_METRICS)


def episode_fields() -> tuple[tuple[str, type], ...]:
    """The keys of an evaluation row and the store's episode columns, with their types, in order."""
    out = dict(BASE_FIELDS)
    for m in METRICS:
        out.setdefault(m.field, m.dtype)  # type: ignore[arg-type]
    return tuple(out.items())


def episode_defaults() -> dict[str, Any]:
    """Per field, the value of a row that lacks it (fields without a default are absent)."""
    return {m.field: m.default for m in METRICS if m.default is not None}  # type: ignore[misc]


def episode_row(record: EpisodeRecord) -> dict[str, Any]:
    """One evaluation row: the base fields, then every metric's per-episode value."""
    row: dict[str, Any] = {"episode_seed": int(record.seed), "outcome": record.outcome, "steps": int(record.steps),
                           "distance": float(record.distance)}
    for m in METRICS:
        if m.per_episode is not None:
            row[m.field] = m.dtype(m.per_episode(record))  # type: ignore[index]
    return row


def mean_se(values: Iterable[float | None]) -> tuple[float, float]:
    """Mean and standard error of the finite values (NaN, NaN when there are none)."""
    xs = [v for v in values if v is not None and math.isfinite(v)]
    if not xs:
        return float("nan"), float("nan")
    m = sum(xs) / len(xs)
    if len(xs) < 2:
        return m, float("nan")
    var = sum((x - m) ** 2 for x in xs) / (len(xs) - 1)
    return m, math.sqrt(var / len(xs))


def summarize(rows: Sequence[Mapping[str, Any]]) -> dict[str, float | int]:
    """Aggregate episode rows into every metric of :data:`METRICS` (with standard errors).

    Keys: ``episodes``, then per metric :meth:`Metric.summary_keys` (success_rate a
    percentage; collisions and timeouts counts whose ``_se`` is the binomial standard
    error of the count; fallbacks totals).
    """
    if not rows:
        raise ValueError("no episode rows to summarize")
    out: dict[str, float | int] = {"episodes": len(rows)}
    for m in METRICS:
        out.update(m.aggregate_rows(rows))
    return out


# ----------------------------------------------------------------------------- typed record fields

@dataclass(frozen=True)
class FieldInfo:
    """How one field of a typed record is shown.

    ``key``: the field's name, also its key in the record's stored JSON form. ``label``: the
    words printed in a table (``latex``: the same in LaTeX, None escapes ``label``; ``short``:
    a narrow header, e.g. a terminal column, None uses ``label``). ``unit``: the physical unit
    of the stored value ("" for a count or a ratio; "%" for a share stored as a fraction,
    printed ``scale`` = 100 times with a ``%``). ``digits``: decimals when printed in a table;
    ``fmt``: the format spec of the terminal (width included, ``"d"`` for an integer; None:
    ``digits`` decimals). ``higher_is_better``: the preferred direction (None: none, e.g. a
    count or a setting). ``doc``: one line on what it is.
    """

    key: str
    label: str
    latex: str | None = None
    short: str | None = None
    unit: str = ""
    scale: float = 1.0
    digits: int = 2
    fmt: str | None = None
    higher_is_better: bool | None = None
    doc: str = ""

    @property
    def header(self) -> str:
        """The narrow header (``short``, else ``label``)."""
        return self.short or self.label

    def format(self, value: float | int | None) -> str:
        """One stored value as printed (``fmt``, else ``digits`` decimals of ``scale`` x value, ``%`` for a
        share); ``n/a`` for a missing or NaN value."""
        if value is None or (isinstance(value, float) and math.isnan(value)):
            return "n/a"
        if self.fmt is not None:
            return format(int(value) if self.fmt.endswith("d") else float(value), self.fmt)
        text = f"{self.scale * float(value):.{self.digits}f}"
        return text + "%" if self.unit == "%" else text


def field_info(label: str, *, default: Any = dataclasses.MISSING, default_factory: Any = dataclasses.MISSING,
               metadata: Mapping[str, Any] | None = None, **info: Any) -> Any:
    """A dataclass field whose display info is ``FieldInfo(<its name>, label, **info)``.

    ``default`` / ``default_factory`` as in :func:`dataclasses.field` (neither: a required field);
    ``metadata``: entries a record needs for itself, kept beside the info.
    """
    return dataclasses.field(default=default, default_factory=default_factory,
                             metadata={"info": FieldInfo("", label, **info), **(metadata or {})})


def record_fields(record_type: type) -> tuple[FieldInfo, ...]:
    """The :class:`FieldInfo` of every field of a record dataclass declared with :func:`field_info`, in order."""
    return tuple(dataclasses.replace(f.metadata["info"], key=f.name) for f in dataclasses.fields(record_type)
                 if "info" in f.metadata)
