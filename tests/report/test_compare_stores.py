"""``capo compare-stores`` (capo.report.compare_stores): two stores' common cells are identical, or it says
what differs."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from capo.cli import main
from capo.report.compare_stores import compare_stores
from capo.store import ResultStore


def _cfg(objective: str, seed: int = 0) -> dict[str, Any]:
    return {"scenario": "jaywalk", "planner": "idm", "objective": objective, "seed": seed, "train": {"steps": 2}}


def _row(ep: int, **kw: Any) -> dict[str, Any]:
    row = {"episode_seed": ep, "outcome": "success", "steps": 100 + ep, "distance": 200.0, "speed": 10.0 + ep,
           "jerk": 8.0, "ade": float("nan"), "fde": 3.0, "control_error": 0.6, "planner_fallbacks": 0,
           "prediction_fallbacks": 0, "planner_ms": 1.0}
    return {**row, **kw}


def _store(path: Path, cells: dict[str, list[dict[str, Any]]], weights: bytes = b"w") -> Path:
    path.mkdir()
    ckpt = path / "model.safetensors"
    ckpt.write_bytes(weights)
    with ResultStore(path / "results.sqlite") as store:
        for objective, rows in cells.items():
            store.finish(_cfg(objective), rows, artifacts={"checkpoint": ckpt})
    return path / "results.sqlite"


def test_identical_cells_pass_and_timing_is_ignored(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    a = _store(tmp_path / "a", {"nll": [_row(0), _row(1)], "cf_max": [_row(0)]})
    b = _store(tmp_path / "b", {"nll": [_row(0, planner_ms=9.0), _row(1)]})  # NaN ADE equals NaN
    assert main(["compare-stores", str(a), str(b)]) == 0
    assert "1 common done cells: 1 identical, 0 differ (1 cells done in one store only)" in capsys.readouterr().out
    assert compare_stores(a.parent, b.parent).status == 0  # a store's directory names it too


def test_a_changed_row_or_checkpoint_is_reported(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    a = _store(tmp_path / "a", {"nll": [_row(0), _row(1)]})
    b = _store(tmp_path / "b", {"nll": [_row(0), _row(1, speed=11.5, outcome="collision")]}, weights=b"v")
    assert main(["compare-stores", str(a), str(b)]) == 1
    out = capsys.readouterr().out
    assert "idm/nll/s0:" in out and "outcome in 1 episodes" in out
    assert "speed in 1 episodes, largest difference 0.5" in out and "files differ: model.safetensors" in out


def test_no_common_cell_and_missing_store(tmp_path: Path) -> None:
    a = _store(tmp_path / "a", {"nll": [_row(0)]})
    b = _store(tmp_path / "b", {"cf_max": [_row(0)]})
    assert compare_stores(a, b).lines() == ["no done cell in common (1 and 1 done cells)"]
    assert main(["compare-stores", str(a), str(b)]) == 2
    with pytest.raises(FileNotFoundError, match="no result store"):
        compare_stores(a, tmp_path / "missing.sqlite")
    assert main(["compare-stores", str(a), str(tmp_path / "missing.sqlite")]) == 2


def _safetensors(metadata_order: list[str]) -> bytes:
    """A one-tensor safetensors file whose header lists the metadata keys in ``metadata_order``."""
    import json
    import struct

    values = {"format_version": "1", "predictor": "r2p2"}
    header = {"__metadata__": {k: values[k] for k in metadata_order},
              "w": {"dtype": "F32", "shape": [2], "data_offsets": [0, 8]}}
    blob = json.dumps(header, separators=(",", ":")).encode()
    blob += b" " * (-len(blob) % 8)
    return struct.pack("<Q", len(blob)) + blob + struct.pack("<2f", 1.0, 2.0)


def test_checkpoints_equal_up_to_header_order_are_the_same(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """The safetensors writer orders metadata keys per process: equal tensors and metadata still match."""
    a = _store(tmp_path / "a", {"nll": [_row(0)]}, weights=_safetensors(["format_version", "predictor"]))
    b = _store(tmp_path / "b", {"nll": [_row(0)]}, weights=_safetensors(["predictor", "format_version"]))
    assert (tmp_path / "a" / "model.safetensors").read_bytes() != (tmp_path / "b" / "model.safetensors").read_bytes()
    assert main(["compare-stores", str(a), str(b)]) == 0
    assert "1 identical, 0 differ" in capsys.readouterr().out
