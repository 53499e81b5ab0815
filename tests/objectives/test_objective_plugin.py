"""Objectives are plugins: a third-party objective package declares its own facts (label, LaTeX label,
group, model family) and shows up in a grid and in every table under its own label, with no edit to capo/."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import pytest
from stores import reuse_caches

PLUGIN = Path(__file__).parent.parent / "plugins" / "capo_extra_objective"
NAME, LABEL, LATEX = "lane_nll", "R2P2 Weight_lane", r"R2P2 Weight$_{\mathrm{lane}}$"


def _run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, *args], capture_output=True, text=True)


@pytest.fixture(scope="module")
def extra_objective(install_plugin):
    install_plugin(PLUGIN.name)
    return NAME


def test_the_registry_reads_the_plugins_facts(extra_objective):
    code = ("import json\n"
            "from capo.grid import GridConfig\n"
            "from capo.plugin_info import default_objectives, display_info, model_family, order_key\n"
            f"info = display_info({extra_objective!r})\n"
            "print(json.dumps({'label': info.label, 'latex': info.latex, 'group': info.group,\n"
            f"                  'family': model_family({extra_objective!r}), 'defaults': default_objectives(),\n"
            "                  'grid': GridConfig().objectives}))\n")
    res = _run("-c", code)
    assert res.returncode == 0, res.stderr
    facts = json.loads(res.stdout)
    assert (facts["label"], facts["latex"], facts["group"], facts["family"]) == (LABEL, LATEX, "ours", "r2p2")
    # declared order 10: after every built-in; a grid without an objectives list runs it
    assert facts["defaults"][-1] == extra_objective and facts["defaults"][0] == "nll"
    assert facts["grid"] == facts["defaults"]


def test_a_smoke_grid_shows_it_in_every_table_under_its_own_label(extra_objective, smoke_store, tmp_path):
    # the smoke grid's expert data and diagnostic frames, found by key: its cells train, drive and are diagnosed here
    reuse_caches(smoke_store, tmp_path, ("datasets", "diagnose"))
    grid = _run("-m", "capo.cli", "grid", "--preset", "smoke", "--out", str(tmp_path), "--workers", "1", "--quiet",
                f'objectives=["nll", "{extra_objective}"]')
    assert grid.returncode == 0, grid.stdout + grid.stderr
    table = json.loads((tmp_path / "table.json").read_text())
    row = table["tables"]["idm"][extra_objective]
    assert (row["label"], row["group"], row["kind"]) == (LABEL, "ours", "trained")
    assert row["episodes"] == 3 and 0.0 <= row["success_rate"] <= 100.0
    markdown = (tmp_path / "table.md").read_text()
    assert any(line.startswith("|") and LABEL in line for line in markdown.splitlines())  # a table row of its own
    assert LATEX in (tmp_path / "table.tex").read_text()
    with (tmp_path / "table.csv").open() as f:
        assert LABEL in {r.get("label") for r in csv.DictReader(f)}


def test_display_facts_follow_registration_and_are_not_inherited():
    """A name shown before it is registered is shown with its facts after; a subclass that sets only its
    label does not take its base's LaTeX label or row position."""
    from capo.objectives.likelihood import NLLObjective
    from capo.plugin_info import display_info
    from capo.registry import OBJECTIVES, register_objective

    class ReweightedNLL(NLLObjective):
        label = "Reweighted NLL"

    assert display_info("reweighted_nll").group == "other"
    register_objective("reweighted_nll", ReweightedNLL)
    try:
        info = display_info("reweighted_nll")
        assert (info.label, info.latex, info.order) == ("Reweighted NLL", "Reweighted NLL", float("inf"))
        assert display_info("nll").latex == r"R2P2 Gain$_{\mathbf{y}}$" and display_info("nll").order == 0
    finally:
        OBJECTIVES.unregister("reweighted_nll")
