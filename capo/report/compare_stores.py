"""Are the rows of two result stores the same? Cell by cell, for the cells both have done.

A rerun of a preset into a fresh store (e.g. the budget measurement of ``benchmarks/grid.py``)
gives cells with the same hashes as the original; this says whether they reproduced it: per
common done cell, the episode rows (every episode column except the timings, ``*_ms``) must
be equal, and the datasets and checkpoints the cell wrote must have the same SHA-256 or,
failing that, the same content: safetensors files with equal metadata and bitwise-equal
tensors count as the same (the safetensors writer orders the metadata keys of its header
differently from process to process, so equal checkpoints can hash differently). Files are
looked up at their recorded path, else under the store's folder. Read-only on both stores.
"""

from __future__ import annotations

import functools
import math
import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

from capo.metrics import episode_fields
from capo.report.stored import StoredCell, read_cells, store_file


def compared_columns() -> tuple[str, ...]:
    """Every episode column but the seed and the timings."""
    return tuple(name for name, _ in episode_fields() if name != "episode_seed" and not name.endswith("_ms"))


@functools.cache
def _files_under(folder: Path) -> dict[str, Path]:
    """File name -> path of every file in ``folder``'s tree (the first in sorted order), listed once."""
    index: dict[str, Path] = {}
    for path in sorted(folder.rglob("*")):
        index.setdefault(path.name, path)
    return index


def locate(recorded: str, store: str | os.PathLike[str]) -> Path | None:
    """The artifact file: at its recorded path, else in the store's folder tree by name."""
    if Path(recorded).is_file():
        return Path(recorded)
    return _files_under(store_file(store).resolve().parent).get(Path(recorded).name)


def same_content(first: Path | None, second: Path | None) -> bool:
    """Two safetensors files with equal metadata and bitwise-equal tensors (False if either is missing)."""
    if first is None or second is None or first.suffix != ".safetensors":
        return False
    import torch
    from safetensors import safe_open

    try:
        with safe_open(str(first), "pt") as a, safe_open(str(second), "pt") as b:
            if a.metadata() != b.metadata() or set(a.keys()) != set(b.keys()):
                return False
            return all(torch.equal(a.get_tensor(k), b.get_tensor(k)) for k in a.keys())
    except Exception:  # noqa: BLE001 - an unreadable file is not the same content
        return False


def _equal(a: object, b: object) -> bool:
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return a == b


def _episodes(cell: StoredCell) -> dict[int, tuple]:
    columns = compared_columns()
    return {int(r["episode_seed"]): tuple(r.get(c) for c in columns) for r in cell.rows}


def differences(a: Mapping[int, tuple], b: Mapping[int, tuple]) -> list[str]:
    """What differs between two cells' episode rows, one phrase per column (empty: identical)."""
    out = []
    if a.keys() != b.keys():
        out.append(f"episode seeds differ ({len(a.keys() ^ b.keys())} not in both)")
    common = sorted(a.keys() & b.keys())
    for j, name in enumerate(compared_columns()):
        pairs = [(a[e][j], b[e][j]) for e in common if not _equal(a[e][j], b[e][j])]
        if not pairs:
            continue
        numeric = [abs(x - y) for x, y in pairs if isinstance(x, (int, float)) and isinstance(y, (int, float))]
        worst = f", largest difference {max(numeric):.3g}" if numeric else ""
        out.append(f"{name} in {len(pairs)} episodes{worst}")
    return out


@dataclass(frozen=True)
class StoreComparison:
    """Two stores' common done cells: what differs per cell (label -> phrases), and the counts."""

    common: int
    only_one: int  # done cells in one store only
    done: tuple[int, int]  # done cells of each store
    differing: Mapping[str, tuple[str, ...]]

    @property
    def status(self) -> int:
        """0: every common cell identical; 1: some differ; 2: no cell in common."""
        return 2 if not self.common else int(bool(self.differing))

    def lines(self) -> list[str]:
        if not self.common:
            return [f"no done cell in common ({self.done[0]} and {self.done[1]} done cells)"]
        return [f"{label}: " + "; ".join(problems) for label, problems in self.differing.items()] + [
            f"{self.common} common done cells: {self.common - len(self.differing)} identical, "
            f"{len(self.differing)} differ ({self.only_one} cells done in one store only)"]


def compare_stores(first: str | os.PathLike[str], second: str | os.PathLike[str],
                   planner: str | None = None) -> StoreComparison:
    """Compare the common done cells of two stores (of one ``planner`` when given)."""
    cells_a = {c.hash: c for c in read_cells(first, planner=planner)}
    cells_b = {c.hash: c for c in read_cells(second, planner=planner)}
    common = sorted(cells_a.keys() & cells_b.keys(), key=lambda h: cells_a[h].label)
    differing: dict[str, tuple[str, ...]] = {}
    for h in common:
        a, b = cells_a[h], cells_b[h]
        problems = differences(_episodes(a), _episodes(b))
        files_a = {(kind, Path(v["path"]).name): v for kind, v in a.artifacts.items()}
        files_b = {(kind, Path(v["path"]).name): v for kind, v in b.artifacts.items()}
        changed = sorted(key[1] for key in files_a.keys() & files_b.keys()
                         if files_a[key]["sha256"] != files_b[key]["sha256"]
                         and not same_content(locate(files_a[key]["path"], first),
                                              locate(files_b[key]["path"], second)))
        if changed:
            problems.append("files differ: " + ", ".join(changed))
        if problems:
            differing[a.label] = tuple(problems)
    return StoreComparison(len(common), len(cells_a.keys() ^ cells_b.keys()), (len(cells_a), len(cells_b)),
                           differing)
