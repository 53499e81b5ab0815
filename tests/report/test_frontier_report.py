"""The frontier's report pieces (capo.report.frontier) on the hand-built curves of tests/test_frontier_stats.py.

Known answers there: cf_max − nll collisions at 12 m/s is -1.5 pp, at 13.6 m/s -2.3 pp (the default
targets); cf_max reaches nll's 4 % at 15 m/s (+3 m/s) and never reaches nll's 5.6 %.
"""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path

import pytest
from test_frontier_stats import CRUISE, scene

from capo.frontier_stats import FrontierAnalysis, analyse_frontier
from capo.report.frontier import (
    frontier_csv,
    frontier_json,
    frontier_latex,
    frontier_markdown,
    frontier_sections,
    write_frontier_plots,
    write_frontier_tables,
)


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
    assert rows[0].endswith("| 0 / 200 | 0 |")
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


def test_files_and_a_figure_per_planner(analysis: FrontierAnalysis, tmp_path: Path) -> None:
    paths = write_frontier_tables(analysis, tmp_path / "tables")
    assert sorted(p.name for p in paths) == ["frontier.csv", "frontier.json", "frontier.md", "frontier.tex",
                                             "frontier_curves.csv"]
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
