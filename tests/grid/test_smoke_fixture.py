"""The smoke grid reproduces its committed table: a refactor must not change a result.

A change that is meant to move results (a recalibrated scenario, a new default) updates
``tests/fixtures/smoke_table.json`` on purpose:
``capo grid --preset smoke --out DIR --workers 1 && cp DIR/table.json tests/fixtures/smoke_table.json``.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

from capo.grid import cell_configs, load_grid_config, report_grid
from capo.report import to_json

FIXTURE = Path(__file__).parents[1] / "fixtures" / "smoke_table.json"
# Episode rows agree across CPUs to float32 round-off only (vectorised reductions differ by
# SIMD width); a bootstrap bound, a quantile of resampled means, moved by 5.6e-6 relative between
# two x86 machines on identical code. 1e-4 still catches any change of a result.
REL_TOL = 1e-4
# Fields that measure wall time, not results.
TIMING_SUFFIXES = ("_ms", "_ms_se", "wall_s")


def _strip_timing(node: Any) -> Any:
    if isinstance(node, dict):
        return {k: _strip_timing(v) for k, v in node.items() if not k.endswith(TIMING_SUFFIXES)}
    if isinstance(node, list):
        return [_strip_timing(v) for v in node]
    return node


def _assert_close(a: Any, b: Any, where: str = "table") -> None:
    if isinstance(a, dict) and isinstance(b, dict):
        assert sorted(a) == sorted(b), f"{where}: keys differ: {sorted(set(a) ^ set(b))}"
        for k in a:
            _assert_close(a[k], b[k], f"{where}.{k}")
    elif isinstance(a, list) and isinstance(b, list):
        assert len(a) == len(b), f"{where}: lengths {len(a)} != {len(b)}"
        for i, (x, y) in enumerate(zip(a, b)):
            _assert_close(x, y, f"{where}[{i}]")
    elif isinstance(a, float) or isinstance(b, float):
        assert a is not None and b is not None and math.isclose(a, b, rel_tol=REL_TOL, abs_tol=1e-9), \
            f"{where}: {a} != {b}"
    else:
        assert a == b, f"{where}: {a!r} != {b!r}"


def test_smoke_grid_reproduces_the_committed_table(smoke_store) -> None:
    """The shared smoke store is the docstring's command; its table.json and the report read back agree."""
    summary = smoke_store.summary
    assert not summary.failed, summary.failed
    assert summary.hashes == [c.hash for c in cell_configs(load_grid_config("smoke"))]
    expected = _strip_timing(json.loads(FIXTURE.read_text()))
    written = json.loads((smoke_store.path / "table.json").read_text())
    table = json.loads(json.dumps(to_json(report_grid(smoke_store.path, summary.hashes))))
    for got in (written, table):
        _assert_close(_strip_timing(got), expected)
