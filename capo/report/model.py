"""The report model: per (planner, objective) a pooled row, its paired comparison, weights, diagnostics.

:func:`build_report` pools a grid's episode rows per (planner, objective) over training
seeds with :func:`capo.metrics.summarize`; the ``±`` of every table cell is the standard
error of the cell's mean over its (training seed, test episode) rows *clustered by test
episode* (:func:`capo.stats.clustered_se`): every seed replays the same test episodes, so
its rows are not independent draws. It compares every objective (and baseline predictor)
with the reference objective (``nll``, the paper's R2P2 Gain_y) on the *same* test
episodes (:func:`capo.report.paired.compare_arms`). With the cells' run configs it states
the protocol (:mod:`capo.report.protocol`), with their training logs the weighted
objectives' weight statistics and degenerate rows, with their open-loop diagnostics the
diagnostic columns and their rank correlations with driving (:mod:`capo.report.summaries`).
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

from capo.plugin_info import DisplayInfo, display_info, order_key
from capo.report.columns import paired_columns
from capo.report.paired import PairedComparison, arm_rows, compare_arms, pairing_notes
from capo.report.protocol import protocol_of
from capo.report.summaries import (
    DEGENERATE_MARK,
    DEGENERATE_TEXT,
    MetricCorrelation,
    clustered_summary,
    diagnostic_summary,
    metric_correlations,
    weight_summary,
    weights_note,
)

REFERENCE_OBJECTIVE = "nll"


@dataclass(frozen=True)
class RowSummary:
    """The pooled summary of one (planner, objective): all its training seeds' episodes.

    ``summary`` is :func:`capo.metrics.summarize` with every ``_se`` replaced by the
    standard error clustered by test episode. ``test_episodes``: distinct test episodes;
    ``kind``: ``trained`` or ``baseline`` (a predictor evaluated once, seed-independent);
    ``protocol``: the cell's settings as text (protocol keys; empty without run configs).
    """

    planner: str
    objective: str
    seeds: tuple[int, ...]
    summary: Mapping[str, float | int]
    test_episodes: int = 0
    kind: str = "trained"
    protocol: Mapping[str, str] = field(default_factory=dict)
    weights: Mapping[str, float] = field(default_factory=dict)  # weight column key -> mean over seeds
    weight_seeds: int = 0  # seeds whose training log gave the weight statistics
    degenerate: bool = False  # every scoring of every seed had all-zero weights: the objective trained nothing
    # Open-loop diagnostics (the grid's diagnose stage): diagnose key -> mean over the row's diagnosed
    # cells, key + "_se" -> standard error over them (NaN with one cell); empty without any.
    diagnostics: Mapping[str, float] = field(default_factory=dict)
    diagnostic_cells: int = 0  # cells (training seeds) the diagnostics average

    @property
    def info(self) -> DisplayInfo:
        return display_info(self.objective)

    @property
    def episodes(self) -> int:
        return int(self.summary["episodes"])


@dataclass(frozen=True)
class Report:
    """Everything the renderers show; build it with :func:`build_report`.

    ``planners`` are table keys: the planner name, prefixed ``scenario/`` when the rows
    span several scenarios. ``rows[planner]`` is in display order. ``protocol``: the
    distinct values per protocol key over the run configs (None when the report was built
    without them). ``scenarios``: the scenarios of the episode rows.
    """

    planners: tuple[str, ...]
    rows: Mapping[str, tuple[RowSummary, ...]]
    paired: Mapping[str, tuple[PairedComparison, ...]]
    notes: tuple[str, ...] = ()
    reference: str = REFERENCE_OBJECTIVE
    level: float = 0.95
    resamples: int = 2000
    bootstrap_seed: int = 0
    protocol: Mapping[str, tuple[str, ...]] | None = None
    weights_note: str = ""  # how the weight columns were computed; empty: no row has weight statistics
    # planner -> one rank correlation per open-loop metric against driving (empty without diagnostics)
    correlations: Mapping[str, tuple[MetricCorrelation, ...]] = field(default_factory=dict)
    scenarios: tuple[str, ...] = ()
    # The frontier stage's curves and matched-speed comparisons (capo.frontier_stats.FrontierAnalysis);
    # None when the store has no frontier points
    frontier: Any = None
    # Beside the frontier's headline, the fitted linear adjustment of each trained arm against the reference
    # (capo.report.speed.arm_fits of the rows: ArmKey at the cells' K -> SpeedFit); None without a frontier
    # or without run configs (they give the cells' K)
    frontier_fits: Mapping[Any, Any] | None = None

    @property
    def has_diagnostics(self) -> bool:
        """Whether some row has open-loop diagnostics (the report then shows their tables)."""
        return any(r.diagnostics for rs in self.rows.values() for r in rs)

    @property
    def has_weights(self) -> bool:
        """Whether the planner tables show the weight columns (some row has statistics or is degenerate)."""
        return any(r.weights or r.degenerate for rs in self.rows.values() for r in rs)

    @property
    def has_degenerate(self) -> bool:
        return any(r.degenerate for rs in self.rows.values() for r in rs)

    def row(self, planner: str, objective: str) -> RowSummary | None:
        return next((r for r in self.rows.get(planner, ()) if r.objective == objective), None)

    @property
    def objectives(self) -> tuple[str, ...]:
        """Every objective present under any planner, in display order."""
        return tuple(sorted({r.objective for rs in self.rows.values() for r in rs}, key=order_key))


def _load_rows(source: Any) -> list[Mapping[str, Any]]:
    # Duck-typed so any store with ResultStore.episodes() works, not only ours.
    return list(source.episodes()) if hasattr(source, "episodes") else list(source)


def _load_configs(source: Any, runs: Iterable[Mapping[str, Any]] | None) -> list[Mapping[str, Any]] | None:
    """Cell configs from ``runs`` (store run dicts with ``config``, or configs), else from a store's done runs."""
    if runs is None:
        if not hasattr(source, "runs"):
            return None
        runs = source.runs(status="done")
    return [r["config"] if isinstance(r.get("config"), Mapping) else r for r in runs]


def _load_diagnostics(source: Any) -> dict[str, Mapping[str, Any]]:
    """cell hash -> metrics from a store's ``diagnostics()`` (done diagnoses); {} for anything else."""
    if not callable(getattr(source, "diagnostics", None)):
        return {}
    out = {}
    for h, d in source.diagnostics().items():
        metrics = d.get("metrics") if isinstance(d, Mapping) and "metrics" in d else d
        if isinstance(metrics, Mapping):
            out[h] = metrics
    return out


class _Groups:
    """The rows, configs and cell hashes of each (table key, objective) of a report."""

    def __init__(self, rows: Sequence[Mapping[str, Any]], configs: Sequence[Mapping[str, Any]] | None) -> None:
        self.multi = len({r.get("scenario") for r in rows}) > 1
        self.rows: dict[str, dict[str, list[Mapping[str, Any]]]] = defaultdict(lambda: defaultdict(list))
        for r in rows:
            self.rows[self.key(r)][str(r["objective"])].append(r)
        self.configs: dict[tuple[str, str], list[Mapping[str, Any]]] = defaultdict(list)
        for c in configs or ():
            if "planner" in c and "objective" in c:
                self.configs[(self.key(c), str(c["objective"]))].append(c)
        self.hashes: dict[tuple[str, str], set[str]] = defaultdict(set)
        for r in rows:
            if r.get("cell_hash"):
                self.hashes[(self.key(r), str(r["objective"]))].add(str(r["cell_hash"]))
        if any(self.configs.values()):
            from capo.store import cell_hash

            for k, cs in self.configs.items():
                for c in cs:
                    if "scenario" in c and "seed" in c:
                        self.hashes[k].add(cell_hash(c))

    def key(self, r: Mapping[str, Any]) -> str:
        # With several scenarios, pooling them would mix worlds: key tables by scenario too.
        return f"{r.get('scenario')}/{r['planner']}" if self.multi else str(r["planner"])

    def kind(self, planner: str, obj: str) -> str:
        kinds = {str(c["kind"]) for c in self.configs.get((planner, obj), ()) if "kind" in c}
        if kinds:
            return "baseline" if kinds == {"baseline"} else "trained"
        return "baseline" if display_info(obj).group == "reference" else "trained"

    def protocol(self, planner: str, obj: str) -> dict[str, str]:
        return {k: ", ".join(v) for k, v in protocol_of(self.configs.get((planner, obj), ())).items()}


def build_report(source: Any, *, runs: Iterable[Mapping[str, Any]] | None = None, scenario: str | None = None,
                 reference: str = REFERENCE_OBJECTIVE, resamples: int = 2000, level: float = 0.95,
                 seed: int = 0, train_logs: Mapping[str, Sequence[Mapping[str, Any]]] | None = None,
                 diagnostics: Mapping[str, Mapping[str, Any]] | None = None,
                 frontier_rows: Iterable[Mapping[str, Any]] | None = None) -> Report:
    """Aggregate episode rows (a :class:`capo.store.ResultStore` or an iterable of row dicts).

    Each row needs ``planner, objective, seed, episode_seed, outcome`` and the metric
    keys of :func:`capo.metrics.summarize`; ``scenario`` is optional (filtered on when
    given). ``runs``: the cells' run configs for the protocol and the arms' kinds —
    :meth:`capo.store.ResultStore.runs` dicts (their ``config``) or the config dicts
    themselves; read from ``source`` when it is a store and ``runs`` is None. Without
    configs, the reference predictors (group "reference") are taken for baselines.
    ``resamples``/``level``/``seed`` configure the cluster bootstrap. ``train_logs``: cell
    hash -> training log (:meth:`capo.store.ResultStore.train_log`), read from ``source``
    when it is a store and ``train_logs`` is None; a cell's hash is its episode rows'
    ``cell_hash`` or its config's :func:`capo.store.cell_hash`. Each row's weight statistics
    and degeneracy come from its seeds' logs (:func:`~capo.report.summaries.weight_summary`);
    a degenerate row is marked and not ranked. ``diagnostics``: cell hash -> open-loop
    metrics (:meth:`capo.store.ResultStore.diagnostics`), read from ``source`` when it is a
    store and ``diagnostics`` is None; each row shows their mean and standard error over its
    cells and each planner their rank correlations with its learned cells' collision and
    success rates. ``frontier_rows``: the frontier stage's episode rows
    (:meth:`capo.store.ResultStore.frontier_episodes`), read from ``source`` when it is a store
    and ``frontier_rows`` is None; the report's matched-speed section
    (:func:`capo.frontier_stats.analyse_frontier` against ``reference``, same bootstrap settings),
    with the fitted linear adjustment of each trained arm from the cells of ``rows`` and their
    configs beside it (:func:`capo.report.speed.arm_fits`).
    """
    rows = [r for r in _load_rows(source) if scenario is None or r.get("scenario") == scenario]
    configs = _load_configs(source, runs)
    if configs is not None and scenario is not None:
        configs = [c for c in configs if c.get("scenario") == scenario]
    groups = _Groups(rows, configs)
    if train_logs is None and callable(getattr(source, "train_log", None)):
        train_logs = {h: source.train_log(h) for hs in groups.hashes.values() for h in sorted(hs)}
    logs_of = train_logs or {}
    diag_of = _load_diagnostics(source) if diagnostics is None else dict(diagnostics)

    def row_diagnostics(planner: str, obj: str) -> tuple[dict[str, float], int]:
        found = [diag_of[h] for h in sorted(groups.hashes.get((planner, obj), ())) if h in diag_of]
        return (diagnostic_summary(found), len(found)) if found else ({}, 0)

    def row_weights(planner: str, obj: str) -> tuple[dict[str, float], int, bool]:
        hashes = sorted(groups.hashes.get((planner, obj), ()))
        if not any(h in logs_of for h in hashes):
            return {}, 0, False
        return weight_summary([logs_of.get(h, ()) for h in hashes])

    notes: list[str] = []
    selection: set[str] = set()
    tables: dict[str, tuple[RowSummary, ...]] = {}
    paired: dict[str, tuple[PairedComparison, ...]] = {}
    correlations: dict[str, tuple[MetricCorrelation, ...]] = {}
    for planner in sorted(groups.rows):
        by_obj = groups.rows[planner]
        kinds = {obj: groups.kind(planner, obj) for obj in by_obj}
        tables[planner] = tuple(
            RowSummary(planner, obj, tuple(sorted({int(r["seed"]) for r in by_obj[obj]})),
                       clustered_summary(by_obj[obj]), len({r["episode_seed"] for r in by_obj[obj]}), kinds[obj],
                       groups.protocol(planner, obj), *row_weights(planner, obj), *row_diagnostics(planner, obj))
            for obj in sorted(by_obj, key=order_key))
        learned = []
        for obj in by_obj:
            if kinds[obj] == "baseline":
                continue
            by_hash: dict[str, list[Mapping[str, Any]]] = defaultdict(list)
            for r in by_obj[obj]:
                if r.get("cell_hash"):
                    by_hash[str(r["cell_hash"])].append(r)
            learned += [(diag_of[h], cell_rows) for h, cell_rows in sorted(by_hash.items()) if h in diag_of]
        if learned:
            correlations[planner] = metric_correlations(learned)
        for r in tables[planner]:
            if r.degenerate:
                notes.append(f"{planner}/{r.objective}: {DEGENERATE_TEXT} in every scoring of seeds "
                             f"{', '.join(map(str, r.seeds))}; marked {DEGENERATE_MARK}, not ranked.")
            if r.weights:
                selection.update(str(c["train"]["select_on"]) for c in groups.configs.get((planner, r.objective), ())
                                 if isinstance(c.get("train"), Mapping) and c["train"].get("select_on"))
        counts = {r.episodes for r in tables[planner] if r.info.ranked}
        if len(counts) > 1:
            notes.append(f"{planner}: rows have different episode counts {sorted(counts)}; "
                         f"collisions are ranked by rate, not count.")
        paired[planner] = _pair_planner(planner, by_obj, kinds, reference, resamples, level, seed, notes)
    protocol = None if configs is None else protocol_of(configs)
    if configs is not None and not configs:
        notes.append("no run configs: the protocol is not recorded.")
    weighted = any(r.weights or r.degenerate for rs in tables.values() for r in rs)
    scenarios = tuple(sorted({str(r["scenario"]) for r in rows if r.get("scenario") is not None}))
    frontier = _frontier(source, frontier_rows, scenario, reference, resamples, level, seed)
    fits = None
    if frontier is not None and configs is not None:
        from capo.report.speed import arm_fits

        fits = arm_fits(rows, configs, reference)
    return Report(tuple(tables), tables, paired, tuple(notes), reference, level, resamples, seed, protocol,
                  weights_note(selection) if weighted else "", correlations, scenarios, frontier, fits)


def _frontier(source: Any, rows: Iterable[Mapping[str, Any]] | None, scenario: str | None, reference: str,
              resamples: int, level: float, seed: int, objectives: Sequence[str] | None = None) -> Any:
    """The frontier analysis of ``rows`` (a store's frontier rows when None); None without any.

    ``objectives``: the arms compared with the reference (None: every trained one).
    """
    if rows is None:
        reader = getattr(source, "frontier_episodes", None)
        rows = reader() if callable(reader) else ()
    rows = [r for r in rows if scenario is None or r.get("scenario") == scenario]
    if not rows:
        return None
    from capo.frontier_stats import analyse_frontier

    return analyse_frontier(rows, reference=reference, objectives=objectives, resamples=resamples, seed=seed,
                            level=level)


def with_frontier(report: Report, rows: Iterable[Mapping[str, Any]], objectives: Sequence[str] | None = None
                  ) -> Report:
    """``report`` with its matched-speed section analysed anew from the frontier ``rows``, comparing only
    ``objectives`` with the report's reference (None: every trained objective), at the report's bootstrap
    settings; the fitted column (``frontier_fits``, per arm) stands. E.g. ``capo table --frontier-objectives``."""
    frontier = _frontier(None, rows, None, report.reference, report.resamples, report.level, report.bootstrap_seed,
                         objectives)
    return replace(report, frontier=frontier)


def _pair_planner(planner: str, by_obj: Mapping[str, Sequence[Mapping[str, Any]]], kinds: Mapping[str, str],
                  reference: str, resamples: int, level: float, seed: int,
                  notes: list[str]) -> tuple[PairedComparison, ...]:
    """Every objective of one planner against ``reference`` (notes say what the pairings left out)."""
    if reference not in by_obj:
        notes.append(f"{planner}: no {reference} cell, so no paired statistics.")
        return ()
    ref = arm_rows(by_obj[reference], f"{planner}/{reference}", notes)
    columns = paired_columns()
    out = []
    for obj in sorted(by_obj, key=order_key):
        if obj == reference:
            continue
        mine = arm_rows(by_obj[obj], f"{planner}/{obj}", notes)
        pc = compare_arms(planner, obj, reference, mine, ref, columns, arm_per_seed=kinds[obj] != "baseline",
                          ref_per_seed=kinds[reference] != "baseline", resamples=resamples, level=level, seed=seed)
        notes += pairing_notes(f"{planner}/{obj} vs {reference}", pc, columns)
        if pc.episodes:
            out.append(pc)
    return tuple(out)
