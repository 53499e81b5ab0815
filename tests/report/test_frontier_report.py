"""The frontier's report pieces (capo.report.frontier) on the hand-built curves of tests/test_frontier_stats.py.

Known answers there: cf_max − nll collisions at 12 m/s is -1.5 pp, at 13.6 m/s -2.3 pp (the default
targets); cf_max reaches nll's 4 % at 15 m/s (+3 m/s) and never reaches nll's 5.6 %. Beside the
headline, the fitted linear adjustment of stores whose cells lie on a known line, or do not
determine one.
"""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from rich.console import Console
from test_frontier_stats import CRUISE, E, apart, arm_rows, cf_rate, nll_rate, scene

from capo.frontier_stats import FrontierAnalysis, analyse_frontier
from capo.report import Report, build_report, to_json, to_latex, to_markdown, to_terminal, write_tables
from capo.report.frontier import (
    frontier_csv,
    frontier_json,
    frontier_latex,
    frontier_markdown,
    frontier_sections,
    seed_curves_csv,
    write_frontier_plots,
    write_frontier_tables,
)
from capo.report.speed import adjusted, speed_adjusted_lines
from capo.store import ResultStore


@pytest.fixture(scope="module")
def analysis() -> FrontierAnalysis:
    return analyse_frontier(scene(), resamples=200)


def test_markdown_has_the_protocol_the_headline_and_what_was_left_out(analysis: FrontierAnalysis) -> None:
    md = frontier_markdown(analysis)
    assert "| idm: cruise speeds (m/s) | 12, 16, 20 |" in md
    assert "| idm: training seeds | 0, 1, 2 |" in md and "| idm: K at test | 1, 5 |" in md
    assert "#### Planner idm, K = 1: collisions against R2P2 Gain_y at matched mean speed" in md
    rows = [line for line in md.splitlines() if line.startswith("| R2P2 Weight_pik, K = 1 | 1")]
    assert [r.split(" | ")[1] for r in rows[:2]] == ["12.00 m/s", "13.60 m/s"]
    assert rows[0].split(" | ")[4].startswith("-1.50 [") and rows[1].split(" | ")[4].startswith("-2.30 [")
    assert rows[0].endswith("| 0 / 200 | 0 | joint |")  # the targets inside every compared arm's curves
    # The speed at nll's 5.6 %: past cf_max's curve, said so under the table, not extrapolated.
    assert "| R2P2 Weight_pik, K = 1 | 5.60 % collision | n/a |" in md
    assert ("*cf_max (K = 1) at 5.60 % collision: outside the curve of cf_max (mean curve: below that rate "
            "throughout); not extrapolated*") in md
    assert "value of foresight, Constant velocity − Oracle distribution" in md
    assert "| Oracle distribution, K = 5 | 9.20 m/s |" in md


def test_latex_escapes_names_and_units(analysis: FrontierAnalysis) -> None:
    tex = frontier_latex(analysis)
    assert r"Collisions (\%)" in tex and r"$\Delta$ pp [95\% CI]" in tex and r"4.00 \% collision" in tex
    assert r"R2P2 Gain\_y" in tex and "cf_max" not in tex.replace(r"cf\_max", "")


def test_csv_and_json_are_in_printed_units(analysis: FrontierAnalysis) -> None:
    rows = list(csv.DictReader(io.StringIO(frontier_csv(analysis))))
    assert len(rows) == len(analysis.headline) + len(analysis.matched_rate) + len(analysis.foresight)
    head = [r for r in rows if r["section"] == "matched_speed"]
    assert [(float(r["target"]), r["target_unit"], r["diff_unit"]) for r in head] == [
        (pytest.approx(12.0), "m/s", "pp"), (pytest.approx(13.6), "m/s", "pp")]
    assert [float(r["diff"]) for r in head] == [pytest.approx(-1.5), pytest.approx(-2.3)]
    rate = [r for r in rows if r["section"] == "matched_rate"]
    assert float(rate[0]["target"]) == pytest.approx(4.0) and float(rate[0]["diff"]) == pytest.approx(3.0)
    assert rate[1]["diff"] == "nan" and rate[1]["outside"] == "cf_max (mean curve: below that rate throughout)"
    assert int(rate[1]["dropped"]) + int(rate[1]["replicates"]) == 200
    data = json.loads(json.dumps(frontier_json(analysis), allow_nan=False))
    assert data["matched_rate"][1]["diff"] is None and data["matched_speed"][0]["diff"] == pytest.approx(-1.5)
    assert data["targets"]["matched_speed"][0]["speeds"] == [pytest.approx(12.0), pytest.approx(13.6)]
    assert len(data["curves"]) == 5 * len(CRUISE) and data["resamples"] == 200


def test_a_store_without_frontier_rows_still_reports(tmp_path: Path) -> None:
    a = analyse_frontier([r for r in scene() if r["cruise_speed"] == CRUISE[-1]], resamples=20)
    md = frontier_markdown(a)
    assert "No matched comparison" in md and "fewer than two cruise speeds" in md
    assert frontier_csv(a).splitlines()[0].startswith("section,scenario,planner,objective,k,")  # the header alone
    assert len(frontier_csv(a).splitlines()) == 1
    assert [p.name for p in write_frontier_plots(a, tmp_path)] == ["frontier_idm.png"]  # one-point curves


def test_seed_curves_are_each_seeds_own_measured_points(analysis: FrontierAnalysis) -> None:
    rows = list(csv.DictReader(io.StringIO(seed_curves_csv(analysis))))
    # nll and cf_max: 3 seeds x 3 cruise speeds; the oracle (K = 1 and 5) and constant velocity: 1 seed x 3
    assert len(rows) == 2 * 3 * len(CRUISE) + 3 * len(CRUISE)
    nll = {(int(r["seed"]), float(r["cruise_speed"])): r for r in rows if r["objective"] == "nll"}
    seed1 = nll[(1, CRUISE[1])]  # nll's seed 1 lies 1 pp above nll_rate: at 12 m/s, 5 %
    assert float(seed1["speed"]) == pytest.approx(12.0)
    assert float(seed1["collision"]) == pytest.approx(100.0 * round((nll_rate(12.0) + 0.01) * E) / E)
    assert float(nll[(2, CRUISE[1])]["collision"]) == pytest.approx(100.0 * round((nll_rate(12.0) - 0.01) * E) / E)
    assert float(seed1["timeout"]) > 0.0 and seed1["k"] == "1" and seed1["kind"] == "trained"


def test_files_and_a_figure_per_planner(analysis: FrontierAnalysis, tmp_path: Path) -> None:
    paths = write_frontier_tables(analysis, tmp_path / "tables")
    assert sorted(p.name for p in paths) == ["frontier.csv", "frontier.json", "frontier.md", "frontier.tex",
                                             "frontier_curves.csv", "frontier_seed_curves.csv"]
    assert all(p.stat().st_size > 0 for p in paths)
    rows = scene() + [dict(r, scenario="other", cell_hash="o-" + r["cell_hash"]) for r in scene()
                      if r["objective"] in ("nll", "cf_max")]
    two = analyse_frontier(rows, resamples=20)
    figures = write_frontier_plots(two, tmp_path / "fig")
    assert [p.name for p in figures] == ["frontier_jaywalk_idm.png", "frontier_other_idm.png"]
    assert all(p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for p in figures)
    assert [t.title for t in frontier_sections(two).curves] == [
        "Planner jaywalk/idm: safety–speed curves (means over seeds)",
        "Planner other/idm: safety–speed curves (means over seeds)"]
    assert write_frontier_plots(analyse_frontier([], resamples=5), tmp_path / "none") == []


# -- the fitted linear adjustment beside the measured difference ------------------------------------

_RUN_KEYS = ("scenario", "planner", "objective", "kind", "seed", "cell_hash", "cruise_speed", "k")


def _cell_rows(speed: float, collision_pct: float) -> list[dict[str, Any]]:
    """A cell's E test episodes at ``speed`` [m/s], the first ``collision_pct`` % of them collisions."""
    hits = round(collision_pct / 100 * E)
    return [{"episode_seed": 1000 + e, "outcome": "collision" if e < hits else "success", "steps": 100,
             "distance": 200.0, "speed": speed} for e in range(E)]


def _store(path: Path, cells: dict[tuple[str, int], tuple[float, float]], frontier: list[dict[str, Any]],
           k_learned: int = 1) -> Path:
    """A store with the trained ``cells`` ((objective, seed) -> (speed, collision %)), a baseline cell per
    baseline arm of ``frontier``, and every ``frontier`` row as a point of its arm's cell."""
    keys = {(r["objective"], r["seed"], r["kind"]) for r in frontier} | {(o, s, "trained") for o, s in cells}
    with ResultStore(path / "results.sqlite") as store:
        hashes = {}
        for objective, seed, kind in sorted(keys):
            config = {"scenario": "jaywalk", "planner": "idm", "objective": objective, "seed": seed, "kind": kind,
                      "eval": {"episodes": E, "k_learned": k_learned, "k_oracle": 5, "seed": 0}}
            rows = _cell_rows(*cells[(objective, seed)]) if kind == "trained" else _cell_rows(10.0, 1.0)
            hashes[(objective, seed)] = store.finish(config, rows)
        points: dict[tuple[str, int, float, int], list[dict[str, Any]]] = {}
        for r in frontier:
            points.setdefault((r["objective"], r["seed"], r["cruise_speed"], r["k"]), []).append(
                {k: v for k, v in r.items() if k not in _RUN_KEYS})
        for (objective, seed, cruise, k), rows in points.items():
            store.finish_frontier_point(hashes[(objective, seed)], cruise, k, {"episodes": E}, rows)
    return path


def _report(path: Path) -> Report:
    with ResultStore(path / "results.sqlite", read_only=True) as store:
        return build_report(store, resamples=100)


def _terminal(report: Report) -> str:
    console = Console(record=True, width=300)
    console.print(to_terminal(report))
    return console.export_text()


def _headline_rows(md: str, k: int = 1) -> list[list[str]]:
    """The cells of the Markdown headline table's lines at K = ``k``."""
    table = md.split(f"#### Planner idm, K = {k}: collisions against R2P2 Gain_y at matched mean speed")[1]
    table = table.split("####")[0]
    return [line.strip("| ").split(" | ") for line in table.splitlines() if line.startswith("| R2P2 Weight_pik")]


# Cells on one line of +1 pp per m/s, cf_max 3 pp below nll's at the same speed (but 2 pp below it raw).
KNOWN = {**{("nll", s): (v, v - 8.0) for s, v in enumerate((13.0, 14.0, 15.0))},
         **{("cf_max", s): (v, v - 11.0) for s, v in enumerate((14.0, 15.0, 16.0))}}


def test_the_fitted_column_is_the_cell_level_fit_in_every_format(tmp_path: Path) -> None:
    report = _report(_store(tmp_path, KNOWN, scene()))
    md = to_markdown(report)
    assert "| Fitted Δ pp ± SE (linear, cells) |" in md and "Fitted: pairwise cell-level" in md
    rows = _headline_rows(md)
    assert [(r[1], r[4][:5], r[5]) for r in rows] == [("12.00 m/s", "-1.50", "-3.00 ± 0.00 (6 cells)"),
                                                      ("13.60 m/s", "-2.30", "-3.00 ± 0.00 (6 cells)")]
    tex = to_latex(report)
    assert r"Fitted $\Delta$ pp $\pm$ SE (linear, cells)" in tex and r"-3.00 $\pm$ 0.00 (6 cells)" in tex
    data = json.loads(json.dumps(to_json(report), allow_nan=False))["frontier"]
    head = data["matched_speed"]
    assert [(r["fitted_diff"], r["fitted_slope"], r["fitted_cells"], r["fitted_dof"]) for r in head] == [
        (pytest.approx(-3.0), pytest.approx(1.0), 6, 3)] * 2
    assert all(r["fitted_diff"] is None and r["fitted_cells"] is None for r in data["matched_rate"] + data["foresight"])
    assert data["statistics"]["fitted"].startswith("pairwise cell-level")
    paths = write_tables(report, tmp_path / "tables")
    lines = list(csv.DictReader(io.StringIO((tmp_path / "tables" / "frontier.csv").read_text())))
    assert tmp_path / "tables" / "frontier.csv" in paths
    assert [(float(r["fitted_diff"]), r["fitted_cells"]) for r in lines if r["section"] == "matched_speed"] == [
        (pytest.approx(-3.0), "6")] * 2
    terminal = _terminal(report)
    assert "Fitted Δ" in terminal and terminal.count("-3.00 ± 0.00 (6 cells)") == 2


def test_the_fitted_column_carries_the_fit_s_standard_error(tmp_path: Path) -> None:
    # Off the line: the fit has residuals, so a standard error; the column is capo speed-adjusted's fit.
    cells = {("nll", 0): (13.0, 5.0), ("nll", 1): (14.0, 7.0), ("nll", 2): (15.0, 7.0),
             ("cf_max", 0): (14.0, 3.0), ("cf_max", 1): (15.0, 4.0), ("cf_max", 2): (16.0, 6.5)}
    report = _report(_store(tmp_path, cells, scene()))
    # Ordinary least squares by hand: coefficients (1, speed, [cf_max]), covariance s^2 (X'X)^-1 with 3 dof.
    x = np.array([[1.0, v, float(o == "cf_max")] for (o, _), (v, _) in cells.items()])
    y = np.array([c for _, c in cells.values()])
    beta = np.linalg.solve(x.T @ x, x.T @ y)
    se = np.sqrt(np.diag(np.sum((y - x @ beta) ** 2) / 3 * np.linalg.inv(x.T @ x)))
    assert se[2] > 0.1
    head = json.loads(json.dumps(to_json(report), allow_nan=False))["frontier"]["matched_speed"]
    assert head[0]["fitted_diff"] == pytest.approx(beta[2]) and head[0]["fitted_diff_se"] == pytest.approx(se[2])
    assert head[0]["fitted_slope_se"] == pytest.approx(se[1])
    assert _headline_rows(to_markdown(report))[0][5] == f"{beta[2]:+.2f} ± {se[2]:.2f} (6 cells)"
    assert speed_adjusted_lines(tmp_path)[1].endswith(f"{beta[2]:+.2f} ± {se[2]:.2f} pp at matched speed")


def test_the_fitted_column_is_a_dash_where_the_fit_is_undefined(tmp_path: Path) -> None:
    # The cells are the curves' own limit points: every nll cell at 14 m/s, every cf_max cell at 15 m/s, so
    # speed and objective are the same regressor and the cells do not determine the slope.
    limit = {(r["objective"], r["seed"]): (r["speed"], 0.0) for r in scene() if r["cruise_speed"] == CRUISE[-1]
             and r["kind"] == "trained"}
    limit = {key: (v, 6.0 if key[0] == "nll" else 4.0) for key, (v, _) in limit.items()}
    beta, se, _ = adjusted([(o, c, v) for (o, _), (v, c) in limit.items()], ["nll", "cf_max"])
    assert np.isnan(beta).all() and np.isnan(se).all()
    report = _report(_store(tmp_path / "flat", limit, scene()))
    assert [r[5] for r in _headline_rows(to_markdown(report))] == ["– (6 cells)"] * 2
    head = json.loads(json.dumps(to_json(report), allow_nan=False))["frontier"]["matched_speed"]
    assert [(r["fitted_diff"], r["fitted_diff_se"], r["fitted_cells"]) for r in head] == [(None, None, 6)] * 2
    assert "-- (6 cells)" in to_latex(report)
    assert speed_adjusted_lines(tmp_path / "flat") == [
        "idm: not enough cells (cf_max, nll): 6 cells do not determine the fit"]
    # One seed per arm: two cells for three coefficients.
    one = {("nll", 0): (13.0, 5.0), ("cf_max", 0): (14.0, 3.0)}
    report = _report(_store(tmp_path / "one", one, scene(seeds=(0,))))
    rows = _headline_rows(to_markdown(report))
    assert rows and all(r[5] == "– (2 cells)" for r in rows)
    # No run configs: the cells' K is unknown, so nothing is fitted.
    rows_only = build_report([dict(r, scenario="jaywalk", planner="idm", objective=o, seed=s)
                              for (o, s), cell in KNOWN.items() for r in _cell_rows(*cell)],
                             frontier_rows=scene(), resamples=50)
    md = to_markdown(rows_only)
    assert all(r[5] == "–" for r in _headline_rows(md)) and "*Fitted: not computed" in md
    data = json.loads(json.dumps(to_json(rows_only), allow_nan=False))["frontier"]
    assert all(r["fitted_diff"] is None and r["fitted_cells"] is None for r in data["matched_speed"])


def test_the_fit_stands_beside_the_headline_at_the_cells_own_k_only(tmp_path: Path) -> None:
    at_k5 = (arm_rows("nll", (10.0, 12.0, 14.0), nll_rate, seeds=(0, 1, 2), k=5)
             + arm_rows("cf_max", (9.0, 12.0, 15.0), cf_rate, seeds=(0, 1, 2), k=5))
    md = to_markdown(_report(_store(tmp_path, KNOWN, scene() + at_k5)))
    assert [r[5] for r in _headline_rows(md, 1)] == ["-3.00 ± 0.00 (6 cells)"] * 2
    assert [r[5] for r in _headline_rows(md, 5)] == ["–"] * 2
    assert "*Fitted: the cells were measured at K = 1, none at K = 5.*" in md


def test_speed_at_matched_collision_rate_is_in_every_format(tmp_path: Path) -> None:
    report = _report(_store(tmp_path, KNOWN, scene()))
    title = "Planner idm, K = 1: mean speed against R2P2 Gain_y at matched collision rate"
    assert f"#### {title}" in to_markdown(report)
    assert "% " + title.replace("_", r"\_") in to_latex(report)
    assert title in _terminal(report)
    rate = json.loads(json.dumps(to_json(report), allow_nan=False))["frontier"]["matched_rate"]
    assert rate[0]["target"] == pytest.approx(4.0) and rate[0]["diff"] == pytest.approx(3.0)
    assert [r["section"] for r in csv.DictReader(io.StringIO(frontier_csv(report.frontier)))].count(
        "matched_rate") == len(rate) == 2


# -- which rule gave each comparison's targets --------------------------------------------------------

@pytest.fixture(scope="module")
def pairwise() -> FrontierAnalysis:
    """cf_max and grad_pred overlap nll's curve, slow (5-7 m/s) does not: no joint target, pairwise ones."""
    return analyse_frontier(apart(), resamples=100)


def test_markdown_and_latex_name_the_rule_of_each_comparison_s_targets(pairwise: FrontierAnalysis) -> None:
    md = frontier_markdown(pairwise)
    head = md.split("#### Planner idm, K = 1: collisions against R2P2 Gain_y at matched mean speed")[1]
    head = head.split("####")[0]
    lines = [line.strip("| ").split(" | ") for line in head.splitlines() if line.startswith("| R2P2 Weight")]
    assert "| Ambiguous | Targets |" in head
    # Per arm its own pair's targets (cf_max: 12 and 13.6 m/s, grad_pred: 12 and 13.7 m/s), each marked pairwise.
    assert [(r[0], r[1], r[4][:5], r[-1]) for r in lines] == [
        ("R2P2 Weight_pik, K = 1", "12.00 m/s", "-1.50", "pairwise"),
        ("R2P2 Weight_pik, K = 1", "13.60 m/s", "-2.30", "pairwise"),
        ("R2P2 Weight_grad-yhat, K = 1", "12.00 m/s", "-1.00", "pairwise"),
        ("R2P2 Weight_grad-yhat, K = 1", "13.70 m/s", "+0.70", "pairwise")]
    assert "*No joint target (the seed curves share no mean speed (highest lowest 11.00 m/s > lowest highest " \
           "7.00 m/s)): targets pairwise, each arm with nll (K = 1) alone.*" in head
    assert "*Targets, pairwise with grad_pred (K = 1): common range 11.00-14.00 m/s (every seed curve of nll " \
           "(K = 1), grad_pred (K = 1)), inner 11.30-13.70 m/s" in head
    assert "*slow (K = 1): not compared, no pairwise target either (the seed curves share no mean speed" in head
    assert ("- idm K = 1: slow (K = 1) not compared at matched speed, no pairwise target either; measured: nll "
            "(K = 1) 10.00-14.00 m/s, slow (K = 1) 5.00-7.00 m/s (no common speed).") in md
    rate = md.split("at matched collision rate")[1].split("####")[0]
    assert [line.rstrip().endswith("| pairwise |") for line in rate.splitlines() if line.startswith("| R2P2")] == \
        [True] * 4
    tex = frontier_latex(pairwise)
    assert " & Targets " in tex and tex.count("& pairwise") == len(pairwise.headline) + len(pairwise.matched_rate)
    assert "% note: idm K = 1: slow (K = 1) not compared at matched speed" in tex


def test_csv_and_json_carry_the_target_scope(pairwise: FrontierAnalysis, analysis: FrontierAnalysis) -> None:
    rows = list(csv.DictReader(io.StringIO(frontier_csv(pairwise))))
    assert {(r["section"], r["target_scope"]) for r in rows} == {("matched_speed", "pairwise"),
                                                                 ("matched_rate", "pairwise"), ("foresight", "joint")}
    data = json.loads(json.dumps(frontier_json(pairwise), allow_nan=False))
    targets = data["targets"]["matched_speed"]
    assert [(t["scope"], t["arms"], t["speeds"]) for t in targets] == [
        ("joint", ["nll (K = 1)", "cf_max (K = 1)", "grad_pred (K = 1)", "slow (K = 1)"], []),
        ("pairwise", ["nll (K = 1)", "cf_max (K = 1)"], [pytest.approx(12.0), pytest.approx(13.6)]),
        ("pairwise", ["nll (K = 1)", "grad_pred (K = 1)"], [pytest.approx(12.0), pytest.approx(13.7)]),
        ("pairwise", ["nll (K = 1)", "slow (K = 1)"], [])]
    assert [(r["objective"], r["target"], r["target_scope"]) for r in data["matched_speed"]] == [
        ("cf_max", pytest.approx(12.0), "pairwise"), ("cf_max", pytest.approx(13.6), "pairwise"),
        ("grad_pred", pytest.approx(12.0), "pairwise"), ("grad_pred", pytest.approx(13.7), "pairwise")]
    # Where the joint rule has targets, every comparison is at them.
    joint = json.loads(json.dumps(frontier_json(analysis), allow_nan=False))
    assert [t["scope"] for t in joint["targets"]["matched_speed"]] == ["joint"]
    assert {r["target_scope"] for s in ("matched_speed", "matched_rate", "foresight") for r in joint[s]} == {"joint"}


def test_the_terminal_names_the_rule_and_the_arm_left_out() -> None:
    report = build_report([dict(r, scenario="jaywalk", planner="idm", objective=o, seed=s)
                           for (o, s), cell in KNOWN.items() for r in _cell_rows(*cell)],
                          frontier_rows=apart(), resamples=50)
    terminal = _terminal(report)
    assert "Targets, pairwise with grad_pred (K = 1)" in terminal
    assert "slow (K = 1): not compared, no pairwise target either" in terminal
    head = terminal.split("collisions against R2P2 Gain_y at matched mean speed")[1].split("mean speed against")[0]
    assert head.count("pairwise │") == len(report.frontier.headline) == 4


def test_capo_table_compares_only_the_named_frontier_objectives(tmp_path: Path, capsys: pytest.CaptureFixture[str]
                                                                ) -> None:
    from capo.cli import main

    # cf_mean drives at 5-7 m/s, below nll's curve: with it no joint target; without it, joint ones.
    rows = [dict(r, objective="cf_mean", cell_hash=r["cell_hash"].replace("slow", "cf_mean")) if r["objective"] ==
            "slow" else r for r in apart()]
    cells = {**KNOWN, **{(o, s): (12.0 + s, 3.0) for o in ("grad_pred", "cf_mean") for s in range(3)}}
    _store(tmp_path, cells, rows)

    def frontier(*extra: str) -> dict[str, Any]:
        assert main(["table", str(tmp_path), "--format", "json", *extra]) == 0
        return json.loads(capsys.readouterr().out)["frontier"]

    every = frontier()
    assert [t["scope"] for t in every["targets"]["matched_speed"]] == ["joint", "pairwise", "pairwise", "pairwise"]
    named = frontier("--frontier-objectives", "cf_max, grad_pred")
    (t,) = named["targets"]["matched_speed"]
    assert (t["scope"], t["arms"]) == ("joint", ["nll (K = 1)", "cf_max (K = 1)", "grad_pred (K = 1)"])
    assert t["speeds"] == [pytest.approx(12.0), pytest.approx(13.7)]  # the three share 11-14 m/s
    assert {(r["objective"], r["target_scope"]) for r in named["matched_speed"]} == {("cf_max", "joint"),
                                                                                     ("grad_pred", "joint")}
    only = frontier("--frontier-objectives", "cf_max")
    assert {r["objective"] for r in only["matched_speed"]} == {"cf_max"}
    assert [r["diff"] for r in only["matched_speed"]] == [r["diff"] for r in every["matched_speed"]
                                                          if r["objective"] == "cf_max"]  # the same pair
    assert main(["table", str(tmp_path), "--frontier-objectives", "cf_mx"]) == 2
    assert "unknown --frontier-objectives 'cf_mx'" in capsys.readouterr().err
