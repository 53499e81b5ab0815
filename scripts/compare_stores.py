"""Are the rows of two result stores the same? Cell by cell, for the cells both have done.

    python scripts/compare_stores.py results/paper/results.sqlite /work/budget/results.sqlite [--planner mpc]

A rerun of a preset into a fresh store (e.g. the budget measurement of ``benchmarks/grid.py``)
gives cells with the same hashes as the original; this says whether they reproduced it:
per common done cell, the episode rows (every column except ``planner_ms``, which is a
timing) must be equal, and the datasets and checkpoints the cell wrote must have the same
SHA-256 or, failing that, the same content: safetensors files with equal metadata and
bitwise-equal tensors count as the same (the safetensors writer orders the metadata keys of
its header differently from process to process, so equal checkpoints can hash differently).
Files are looked up at their recorded path, else under the store's folder. Prints one line
per cell that differs (the columns and their largest difference) and a summary; the exit
status is 0 when every common cell is identical, 1 otherwise, 2 when the stores have no done
cell in common. Read-only on both stores.
"""

from __future__ import annotations

import argparse
import functools
import math
import sqlite3
import sys
from pathlib import Path

COLUMNS = ("outcome", "steps", "distance", "speed", "jerk", "ade", "fde", "control_error",
           "planner_fallbacks", "prediction_fallbacks")  # every episode column but the timing


def connect(path: str) -> sqlite3.Connection:
    if not Path(path).is_file():
        raise SystemExit(f"no result store at {path}")
    return sqlite3.connect(f"file:{path}?mode=ro", uri=True)


def done_cells(con: sqlite3.Connection, planner: str | None) -> dict[str, str]:
    """cell hash -> 'planner/objective/sN' of the done cells."""
    rows = con.execute("SELECT cell_hash, planner, objective, seed FROM runs WHERE status = 'done'"
                       + (" AND planner = ?" if planner else ""), (planner,) if planner else ())
    return {h: f"{p}/{o}/s{s}" for h, p, o, s in rows}


def episodes(con: sqlite3.Connection, cell: str) -> dict[int, tuple]:
    query = f"SELECT episode_seed, {', '.join(COLUMNS)} FROM episodes WHERE cell_hash = ?"
    return {row[0]: row[1:] for row in con.execute(query, (cell,))}


def artifacts(con: sqlite3.Connection, cell: str) -> dict[tuple[str, str], tuple[str, str]]:
    """(kind, file name) -> (sha256, recorded path); the directory differs between stores, the name does not."""
    return {(kind, Path(path).name): (sha, path) for kind, path, sha in
            con.execute("SELECT kind, path, sha256 FROM artifacts WHERE cell_hash = ?", (cell,))}


@functools.cache
def _files_under(folder: Path) -> dict[str, Path]:
    """File name -> path of every file in ``folder``'s tree (the first in sorted order), listed once."""
    index: dict[str, Path] = {}
    for path in sorted(folder.rglob("*")):
        index.setdefault(path.name, path)
    return index


def locate(recorded: str, store: str) -> Path | None:
    """The artifact file: at its recorded path, else in the store's folder tree by name."""
    if Path(recorded).is_file():
        return Path(recorded)
    return _files_under(Path(store).resolve().parent).get(Path(recorded).name)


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


def differences(a: dict[int, tuple], b: dict[int, tuple]) -> list[str]:
    """What differs between two cells' episode rows, one phrase per column (empty: identical)."""
    out = []
    if a.keys() != b.keys():
        out.append(f"episode seeds differ ({len(a.keys() ^ b.keys())} not in both)")
    common = sorted(a.keys() & b.keys())
    for j, name in enumerate(COLUMNS):
        pairs = [(a[e][j], b[e][j]) for e in common if not _equal(a[e][j], b[e][j])]
        if not pairs:
            continue
        numeric = [abs(x - y) for x, y in pairs if isinstance(x, (int, float)) and isinstance(y, (int, float))]
        worst = f", largest difference {max(numeric):.3g}" if numeric else ""
        out.append(f"{name} in {len(pairs)} episodes{worst}")
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("first")
    ap.add_argument("second")
    ap.add_argument("--planner", default=None, help="compare this planner's cells only")
    args = ap.parse_args(argv)
    a, b = connect(args.first), connect(args.second)
    cells_a, cells_b = done_cells(a, args.planner), done_cells(b, args.planner)
    common = sorted(cells_a.keys() & cells_b.keys(), key=cells_a.get)
    if not common:
        print(f"no done cell in common ({len(cells_a)} and {len(cells_b)} done cells)")
        return 2
    differing = 0
    for cell in common:
        problems = differences(episodes(a, cell), episodes(b, cell))
        files_a, files_b = artifacts(a, cell), artifacts(b, cell)
        changed = sorted(key[1] for key in files_a.keys() & files_b.keys() if files_a[key][0] != files_b[key][0]
                         and not same_content(locate(files_a[key][1], args.first),
                                              locate(files_b[key][1], args.second)))
        if changed:
            problems.append("files differ: " + ", ".join(changed))
        if problems:
            differing += 1
            print(f"{cells_a[cell]}: " + "; ".join(problems))
    only = len(cells_a.keys() ^ cells_b.keys())
    print(f"{len(common)} common done cells: {len(common) - differing} identical, {differing} differ"
          f" ({only} cells done in one store only)")
    return 1 if differing else 0


if __name__ == "__main__":
    sys.exit(main())
