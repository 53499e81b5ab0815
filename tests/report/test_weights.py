"""Weight statistics from the training logs in the report; degenerate rows marked and unranked."""

from __future__ import annotations

import csv
import io
import json
import math
from pathlib import Path
from typing import Any

from capo.grid.driver import report_grid
from capo.report import (
    DEGENERATE_MARK,
    build_report,
    format_weight,
    ranks,
    to_csv,
    to_json,
    to_latex,
    to_markdown,
    to_terminal,
    weight_summary,
    write_tables,
)
from capo.store import ResultStore

INF = math.inf


def _cfg(objective: str, seed: int, kind: str = "trained", select_on: str = "last") -> dict[str, Any]:
    cfg: dict[str, Any] = {"scenario": "jaywalk", "planner": "idm", "objective": objective, "seed": seed,
                           "kind": kind, "eval": {"episodes": 6, "seed": 100}}
    if kind == "trained":
        cfg["train"] = {"steps": 10, "lr": 1e-3, "select_on": select_on}
    return cfg


def _episode(ep: int, outcome: str) -> dict[str, Any]:
    return {"episode_seed": ep, "outcome": outcome, "steps": 100, "distance": 200.0, "speed": 10.0, "jerk": 8.0,
            "ade": 2.0, "fde": 3.0, "control_error": 0.6, "planner_fallbacks": 0, "prediction_fallbacks": 0}


def _row(degenerate: float, lift: float = 2.0, ess: float = 0.5, zero: float = 0.25) -> dict[str, Any]:
    return {"epoch": 1, "loss": 1.0, "w_zero_frac": zero, "w_ess": ess, "event_lift": lift,
            "degenerate": degenerate, "estimator": "autograd"}


# Logs per (objective, seed): cf_max is degenerate in every scoring of both seeds (all weights zero);
# cf_mean is healthy, its last rows carry event lifts 3 and 5 (mean 4); nll has no weight terms.
LOGS: dict[tuple[str, int], list[dict[str, Any]]] = {
    ("nll", 0): [{"note": "a note"}, {"epoch": 1, "loss": 1.0}],
    ("nll", 1): [{"epoch": 1, "loss": 1.0}],
    ("cf_mean", 0): [{"note": "n"}, _row(1.0, lift=math.nan, ess=0.0, zero=1.0), _row(0.0, lift=3.0, ess=0.4)],
    ("cf_mean", 1): [_row(0.0, lift=9.0), _row(0.0, lift=5.0, ess=0.6, zero=0.75), {"note": "trailing"}],
    ("cf_max", 0): [{"note": "n"}, _row(1.0, lift=math.nan, ess=0.0, zero=1.0)] * 2,
    ("cf_max", 1): [_row(1.0, lift=math.nan, ess=0.0, zero=1.0)],
}
# cf_max (degenerate) is the safest row: it would be best on collisions if it were ranked.
COLLISIONS = {"nll": 3, "cf_mean": 2, "cf_max": 0}


def _store(path: Path, select_on: str = "last") -> None:
    with ResultStore(path) as store:
        for (obj, seed), log in LOGS.items():
            rows = [_episode(ep, "collision" if ep < COLLISIONS[obj] else "success") for ep in range(6)]
            store.finish(_cfg(obj, seed, select_on=select_on), rows, train_log=log, wall_s=1.0)
        store.finish(_cfg("oracle", 0, kind="baseline"), [_episode(ep, "success") for ep in range(6)], wall_s=1.0)


def test_weight_summary_last_row_mean_inf_nan_and_degenerate() -> None:
    means, seeds, degenerate = weight_summary([LOGS[("cf_mean", 0)], LOGS[("cf_mean", 1)]])
    assert seeds == 2 and not degenerate
    assert means["event_lift"] == 4.0 and means["w_ess"] == 0.5 and means["w_zero_frac"] == 0.5
    means, _, degenerate = weight_summary([LOGS[("cf_max", 0)], LOGS[("cf_max", 1)]])
    assert degenerate and math.isnan(means["event_lift"]) and means["w_zero_frac"] == 1.0
    # inf wins the mean; NaN seeds are left out; a seed without scoring rows spoils degeneracy
    means, _, degenerate = weight_summary([[_row(0.0, lift=INF)], [_row(0.0, lift=2.0)]])
    assert means["event_lift"] == INF and not degenerate
    means, _, _ = weight_summary([[_row(1.0, lift=math.nan)], [_row(0.0, lift=2.0)]])
    assert means["event_lift"] == 2.0
    assert not weight_summary([LOGS[("cf_max", 0)], [{"note": "only a note"}]])[2]
    assert weight_summary([LOGS[("nll", 0)]]) == ({}, 0, False)
    assert [format_weight(v) for v in (INF, math.nan, None, 1.234)] == ["inf", "n/a", "–", "1.23"]


def test_report_marks_degenerate_row_and_shows_event_lift(tmp_path: Path) -> None:
    _store(tmp_path / "results.sqlite")
    report = report_grid(tmp_path)
    cf_max, cf_mean, nll = (report.row("idm", o) for o in ("cf_max", "cf_mean", "nll"))
    assert cf_max.degenerate and not cf_mean.degenerate and not nll.degenerate
    assert cf_mean.weights["event_lift"] == 4.0 and cf_mean.weight_seeds == 2 and nll.weights == {}
    assert report.row("idm", "oracle").weights == {}
    # the degenerate row is not ranked although its collision count is the lowest
    rk = ranks(report, "idm")
    assert rk["cf_max"]["collisions"] == 0 and rk["cf_mean"]["collisions"] == 1 and rk["nll"]["collisions"] == 2
    assert any("cf_max" in n and "degenerate (all weights zero)" in n for n in report.notes)
    # the same report straight from the store (logs read from it)
    with ResultStore(tmp_path / "results.sqlite") as store:
        direct = build_report(store)
    assert direct.row("idm", "cf_max").degenerate and direct.row("idm", "cf_mean").weights == cf_mean.weights

    md = to_markdown(report)
    cf_max_line = next(line for line in md.splitlines() if line.startswith("| R2P2 Weight_pik"))
    assert DEGENERATE_MARK in cf_max_line and "**" not in cf_max_line
    cf_mean_line = next(line for line in md.splitlines() if line.startswith("| R2P2 Weight_pi |"))
    assert "| 4.00 | 0.50 | 50.0 |" in cf_mean_line
    nll_line = next(line for line in md.splitlines() if line.startswith("| R2P2 Gain_y |"))
    assert nll_line.endswith("| – | – | – |")
    assert "degenerate (all weights zero)" in md and "Event lift" in md

    tex = to_latex(report)
    assert r"Weight$_{\pi k}$$^\dagger$" in tex and "4.00 & 0.50 & 50.0" in tex
    assert "degenerate (all weights zero)" in tex and r"\textbf{R2P2 Weight$_{\pi k}$" not in tex

    rows = {r["objective"]: r for r in csv.DictReader(io.StringIO(to_csv(report)))}
    assert rows["cf_max"]["degenerate"] == "1" and rows["cf_mean"]["degenerate"] == "0"
    assert float(rows["cf_mean"]["event_lift"]) == 4.0 and rows["cf_max"]["event_lift"] == "nan"
    assert rows["nll"]["event_lift"] == "" and rows["oracle"]["w_ess"] == ""

    js = json.loads(json.dumps(to_json(report), allow_nan=False))
    table = js["tables"]["idm"]
    assert table["cf_max"]["degenerate"] is True and table["cf_mean"]["degenerate"] is False
    assert table["cf_mean"]["weights"]["event_lift"] == 4.0 and table["cf_max"]["weights"]["event_lift"] is None
    assert table["nll"]["weights"] is None and js["degenerate_note"] and js["weights_note"]
    assert all(v == 0 for v in table["cf_max"]["rank"].values())

    from rich.console import Console

    console = Console(record=True, width=400)
    console.print(to_terminal(report))
    text = console.export_text()
    assert f"R2P2 Weight_pik {DEGENERATE_MARK}" in text and "4.00" in text and "Event lift" in text
    assert "degenerate (all weights zero)" in text
    assert len(write_tables(report, tmp_path / "tables")) == 4


def test_inf_lift_printed_and_selection_rule_said(tmp_path: Path) -> None:
    with ResultStore(tmp_path / "results.sqlite") as store:
        for seed in (0, 1):
            rows = [_episode(ep, "success") for ep in range(6)]
            store.finish(_cfg("nll", seed, select_on="auto"), rows, train_log=[{"epoch": 1, "loss": 1.0}])
            store.finish(_cfg("grad_pred", seed, select_on="auto"), rows, train_log=[_row(0.0, lift=INF)])
    report = report_grid(tmp_path)
    assert report.row("idm", "grad_pred").weights["event_lift"] == INF
    md = to_markdown(report)
    assert "| inf | 0.50 | 25.0 |" in md and "select on auto" in md
    js = json.loads(json.dumps(to_json(report), allow_nan=False))
    assert js["tables"]["idm"]["grad_pred"]["weights"]["event_lift"] == "inf"
    assert next(r for r in csv.DictReader(io.StringIO(to_csv(report))) if r["objective"] == "grad_pred")[
        "event_lift"] == "inf"
    assert "inf" in to_latex(report)


def test_no_weight_columns_without_weighted_logs(tmp_path: Path) -> None:
    with ResultStore(tmp_path / "results.sqlite") as store:
        store.finish(_cfg("nll", 0), [_episode(ep, "success") for ep in range(6)], train_log=[{"loss": 1.0}])
    report = report_grid(tmp_path)
    assert not report.has_weights and report.weights_note == ""
    assert "Event lift" not in to_markdown(report)
