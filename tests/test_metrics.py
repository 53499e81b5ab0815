"""The metric table: adding a metric is one entry plus its per-episode computation.

The fixture registers two metrics the framework has never heard of; every reader of
:data:`capo.metrics.METRICS` (evaluation rows, the store, summaries, the report's tables,
rankings and exports, the plots, ``capo eval``'s summary) must pick them up.
"""

from __future__ import annotations

import csv
import io
import math
import sqlite3
from pathlib import Path
from typing import Any, Iterator

import pytest

from capo.cli import format_summary
from capo.evaluate import episode_seeds, run_episodes
from capo.metrics import METRICS, EpisodeRecord, Metric, episode_fields, summarize
from capo.predictors.constant_velocity import ConstantVelocityPredictor
from capo.report import build_report, ranks, to_csv, to_json, to_latex, to_markdown
from capo.store import ResultStore
from planners.idm import IDMPlanner
from scenarios.jaywalk import jaywalk_config

CFG = jaywalk_config("test", max_time=6.0)


def _min_speed(ep: EpisodeRecord) -> float:
    return float(ep.trace["speed"].min()) if ep.steps else float("nan")


def _stopped(ep: EpisodeRecord) -> int:
    return int(ep.steps > 0 and float(ep.trace["speed"].min()) < 0.5)


@pytest.fixture
def extra_metrics() -> Iterator[tuple[Metric, Metric]]:
    added = (Metric("min_speed", "Min speed (m/s)", "mean", True, unit="m/s", paper_column=True,
                    per_episode=_min_speed, doc="lowest speed of the episode"),
             Metric("stop_rate", "Stopped", "rate", None, unit="%", digits=1, se_digits=1, shown=True,
                    field="stopped", per_episode=_stopped, dtype=int, doc="episodes that came to a near stop"))
    for m in added:
        METRICS.register(m)
    try:
        yield added
    finally:
        for m in added:
            METRICS.unregister(m.name)


def _cfg(objective: str) -> dict[str, Any]:
    return {"scenario": "jaywalk", "planner": "idm", "objective": objective, "seed": 0}


def test_a_registered_metric_reaches_every_reader(extra_metrics: tuple[Metric, Metric], tmp_path: Path) -> None:
    # evaluation rows
    rows = run_episodes(CFG, IDMPlanner(), ConstantVelocityPredictor(CFG), episode_seeds(0, 3), k=1)
    for r in rows:
        assert 0.0 <= r["min_speed"] <= r["speed"] + 1e-6 and r["stopped"] in (0, 1)
    assert [n for n, _ in episode_fields()][-2:] == ["min_speed", "stopped"]

    # the store: an existing file gains the columns, rows round-trip
    db = tmp_path / "r.sqlite"
    with ResultStore(db) as store:
        for obj, scale in (("nll", 1.0), ("cf_max", 2.0)):
            store.finish(_cfg(obj), [{**r, "min_speed": scale * r["min_speed"]} for r in rows])
        stored = store.episodes(objective="nll")
        assert [r["min_speed"] for r in stored] == pytest.approx([r["min_speed"] for r in rows])
        assert [r["stopped"] for r in stored] == [r["stopped"] for r in rows]
        report = build_report(store)
    columns = {r[1] for r in sqlite3.connect(db).execute("PRAGMA table_info(episodes)")}
    assert {"min_speed", "stopped", "planner_ms"} <= columns

    # summaries
    s = summarize(rows)
    assert s["min_speed"] == pytest.approx(sum(r["min_speed"] for r in rows) / 3) and "min_speed_se" in s
    assert s["stop_rate"] == pytest.approx(100 * sum(r["stopped"] for r in rows) / 3) and "stop_rate_se" in s

    # report: column, direction-aware ranking (higher is better: cf_max's doubled speeds win), exports
    md = to_markdown(report)
    assert "Min speed (m/s) ↑" in md and "| Stopped |" in md
    assert ranks(report, "idm")["cf_max"]["min_speed"] == 1 and ranks(report, "idm")["nll"]["min_speed"] == 2
    assert "stop_rate" not in ranks(report, "idm")["cf_max"]  # no direction: not ranked
    assert r"Min speed (m/s) $\uparrow$" in to_latex(report)
    header = next(csv.reader(io.StringIO(to_csv(report))))
    assert {"min_speed", "min_speed_se", "stop_rate", "stop_rate_se"} <= set(header)
    assert to_json(report)["tables"]["idm"]["nll"]["min_speed"] == pytest.approx(s["min_speed"])

    # capo eval's summary
    text = format_summary("idm", "constant_velocity", s)
    assert "Min speed (m/s)" in text and "Stopped" in text

    # plots: the mean metric gets a panel in metrics.png (one more panel, a taller figure)
    from capo.report.plots import write_plots

    tall = write_plots(report, tmp_path / "with")
    METRICS.unregister("min_speed")
    short = write_plots(report, tmp_path / "without")
    METRICS.register(extra_metrics[0])
    def height(paths: list[Path]) -> int:  # pixel height from the PNG's IHDR chunk
        return int.from_bytes(next(p for p in paths if p.name == "metrics.png").read_bytes()[20:24], "big")

    assert height(tall) > height(short)


def test_unregistered_metric_is_gone(extra_metrics: tuple[Metric, Metric]) -> None:
    METRICS.unregister("min_speed")
    METRICS.unregister("stop_rate")
    assert "min_speed" not in METRICS and "min_speed" not in {n for n, _ in episode_fields()}
    rows = run_episodes(CFG, IDMPlanner(), ConstantVelocityPredictor(CFG), episode_seeds(0, 1), k=1)
    assert "min_speed" not in rows[0] and "min_speed" not in summarize(rows)


def test_registry_refuses_duplicates_and_bad_definitions() -> None:
    with pytest.raises(ValueError, match="already registered"):
        METRICS.register(Metric("speed", "Speed again", "mean"))
    with pytest.raises(ValueError, match="already computed"):
        METRICS.register(Metric("speed_again", "Speed", "mean", field="speed", per_episode=lambda ep: 0.0))
    with pytest.raises(ValueError, match="aggregate"):
        Metric("x", "X", "median")  # type: ignore[arg-type]
    with pytest.raises(KeyError, match="unknown metric"):
        METRICS["nope"]


def test_builtin_table() -> None:
    names = METRICS.names()
    assert names[:8] == ["success_rate", "collisions", "timeouts", "speed", "jerk", "ade", "fde", "control_error"]
    paper = [m.name for m in METRICS if m.paper_column]
    assert paper == ["success_rate", "collisions", "speed", "jerk", "ade", "control_error"]  # Table III
    assert [m.name for m in METRICS.table()] == [*paper, "planner_ms"]
    ms = METRICS["planner_ms"]
    assert ms.name.endswith("_ms") and not ms.ranked and ms.higher_is_better is False and ms.unit == "ms"
    assert METRICS["success_rate"].format(95.0) == "95.0%" and METRICS["collisions"].format(3) == "3"
    assert METRICS["ade"].format(float("nan")) == "n/a"
    s = summarize([{"outcome": "success", "speed": 2.0}, {"outcome": "collision", "speed": 4.0}])
    assert s["success_rate"] == 50.0 and s["collisions"] == 1 and s["speed"] == 3.0
    assert s["planner_fallbacks"] == 0 and math.isnan(s["planner_ms"])  # missing fields: default or NaN
    assert METRICS["collisions"].hits(s, 2) == 1 and METRICS["success_rate"].hits(s, 2) == 1
