"""docs/scenarios.md documents every member of the protocol it describes, and the pointers to it resolve."""

from __future__ import annotations

import re
from dataclasses import fields
from pathlib import Path

from planners.base import BUILTIN_CONTROL_RANGE, RoadSpec
from scenarios import base
from scenarios.base import RoadLayout, ScenarioConfig, Simulation

ROOT = Path(__file__).resolve().parents[2]
DOC = (ROOT / "docs" / "scenarios.md").read_text()


def table_rows(section: str) -> set[str]:
    """The names in backticks (`name`, `name(...)`) in the first column of the tables under heading ``section``."""
    body = DOC.split(f"## {section}", 1)[1].split("\n## ", 1)[0]
    cells = re.findall(r"^\| ([^|]*) \|", body, flags=re.MULTILINE)
    return {name for cell in cells for name in re.findall(r"`([A-Za-z_]+)", cell)}


def protocol_members(proto: type) -> set[str]:
    """The annotated attributes, methods and properties a Protocol class declares."""
    names = set(proto.__annotations__) | {k for k, v in vars(proto).items() if callable(v) or isinstance(v, property)}
    return {name for name in names if not name.startswith("_")}


def test_every_roadspec_and_roadlayout_field_is_documented():
    assert {f.name for f in fields(RoadSpec)} <= table_rows("RoadSpec")
    assert {f.name for f in fields(RoadLayout)} <= table_rows("RoadLayout")


def test_every_config_and_simulation_member_is_documented():
    assert protocol_members(ScenarioConfig) <= table_rows("The configuration")
    assert protocol_members(Simulation) <= table_rows("The simulation")


def test_the_documented_control_range_is_the_checked_one():
    lo, hi = BUILTIN_CONTROL_RANGE
    assert f"BUILTIN_CONTROL_RANGE = [{lo:g}, {hi:g}]" in DOC
    assert f"accel_min <= {lo:g}" in DOC and f"accel_max >= {hi:g}" in DOC


def test_the_protocol_points_to_files_that_exist():
    doc = base.__doc__ or ""
    assert "ARCHITECTURE" not in doc
    for path in re.findall(r"``((?:docs|tests)/[\w/.]+)``", doc):
        assert (ROOT / path).exists(), path
    assert "docs/scenarios.md" in doc and "tests/plugins/capo_crossing_scenario" in doc
