"""A store's done cells as the study tools read them: config, episode rows and artifacts per cell.

:func:`read_cells` opens a store read-only (a grid may be writing it; the file stays as it
was) and returns one :class:`StoredCell` per done cell. The sweep, the option-effect
comparison, the store comparison and the speed-adjusted fit all start from these cells.
"""

from __future__ import annotations

import os
from collections import defaultdict
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from capo.store import ResultStore


@dataclass(frozen=True)
class StoredCell:
    """A done cell of a store: its config, its episode rows (each with ``seed``) and artifacts."""

    store: str  # the store as named by the caller
    hash: str
    config: Mapping[str, Any]
    rows: tuple[Mapping[str, Any], ...]
    artifacts: Mapping[str, Mapping[str, str]]  # kind -> {"path", "sha256"}

    @property
    def planner(self) -> str:
        return str(self.config["planner"])

    @property
    def objective(self) -> str:
        return str(self.config["objective"])

    @property
    def seed(self) -> int:
        return int(self.config["seed"])

    @property
    def kind(self) -> str | None:
        """``trained`` or ``baseline`` as the config says (None in a config without it)."""
        kind = self.config.get("kind")
        return None if kind is None else str(kind)

    @property
    def label(self) -> str:
        return f"{self.planner}/{self.objective}/s{self.seed}"

    @property
    def max_frames(self) -> int:
        train = self.config.get("train")
        return int(train.get("max_frames", 0) or 0) if isinstance(train, Mapping) else 0


def store_file(path: str | os.PathLike[str]) -> Path:
    """The SQLite file of a store given as its directory or as the file itself."""
    p = Path(path)
    return p / "results.sqlite" if p.is_dir() else p


def read_cells(path: str | os.PathLike[str], *, objectives: Sequence[str] | None = None,
               planner: str | None = None) -> list[StoredCell]:
    """The done cells of a store (optionally of these ``objectives`` / this ``planner``), ordered by hash."""
    with ResultStore(store_file(path), read_only=True) as store:
        rows: dict[str, list[dict[str, Any]]] = defaultdict(list)
        for r in store.episodes(objective=list(objectives) if objectives is not None else None, planner=planner):
            rows[r["cell_hash"]].append(r)
        runs = [r for r in store.runs(status="done") if (objectives is None or r["objective"] in objectives)
                and (planner is None or r["planner"] == planner)]
        return [StoredCell(str(path), r["cell_hash"], r["config"], tuple(rows.get(r["cell_hash"], ())),
                           store.artifacts(r["cell_hash"])) for r in sorted(runs, key=lambda r: r["cell_hash"])]
