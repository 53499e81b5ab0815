"""Grid stores shared by the tests (on the path through pytest's ``pythonpath = ["tests"]``).

``smoke_store`` (a session fixture in ``tests/conftest.py``) runs the smoke grid once; a test
that only reads it uses its folder, a test that writes copies it first (``copy_store``), and
a test that runs a grid of its own may start from its collected data sets and diagnostic
frames (``reuse_caches``): both are keyed by their content, so a grid that finds them uses
them exactly as a rerun of its own would.
"""

from __future__ import annotations

import contextlib
import io
import shutil
from dataclasses import dataclass
from pathlib import Path

import pytest

from capo.grid import GridSummary


@dataclass(frozen=True)
class SmokeStore:
    """The output folder of ``capo grid --preset smoke --out DIR --workers 1`` run once."""

    path: Path  # the store's folder: results.sqlite, tables, plots, datasets/, diagnose/, checkpoints/
    printed: str  # what the command printed
    summary: GridSummary  # what its run_grid call returned


def run_smoke_grid(out: Path) -> SmokeStore:
    """``capo grid --preset smoke --out out --workers 1 --quiet`` in this process; its output and summary."""
    import capo.grid
    from capo.cli import main

    summaries: list[GridSummary] = []
    real = capo.grid.run_grid

    def spy(*args, **kwargs) -> GridSummary:
        summaries.append(real(*args, **kwargs))
        return summaries[-1]

    printed = io.StringIO()
    with pytest.MonkeyPatch.context() as mp, contextlib.redirect_stdout(printed):
        mp.setattr(capo.grid, "run_grid", spy)  # cmd_grid imports it from capo.grid when called
        code = main(["grid", "--preset", "smoke", "--out", str(out), "--workers", "1", "--quiet"])
    assert code == 0 and len(summaries) == 1, printed.getvalue()
    return SmokeStore(out, printed.getvalue(), summaries[0])


def copy_store(store: SmokeStore | Path, dst: Path) -> Path:
    """A copy of the store's folder at ``dst`` (its checkpoints stay where the store's rows say)."""
    shutil.copytree(store.path if isinstance(store, SmokeStore) else store, dst)
    return dst


def reuse_caches(store: SmokeStore, out: Path, folders: tuple[str, ...] = ("datasets",)) -> Path:
    """Copy the store's content-keyed caches into ``out``: ``datasets`` (expert data), ``diagnose`` (frames)."""
    for name in folders:
        shutil.copytree(store.path / name, out / name, dirs_exist_ok=True)
    return out
