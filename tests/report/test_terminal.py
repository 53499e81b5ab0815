"""The terminal table `capo grid` prints: whole where it fits, a compact column set in 80 columns (no header cut)."""

from __future__ import annotations

import io
from typing import Any

from rich.console import Console

from capo.report import build_report, to_terminal
from capo.report.tables import planner_table

OBJECTIVES = ("nll", "control_error", "grad_pred", "grad_true", "attention", "cf_mean", "cf_max", "attention_weight")
BASELINES = ("oracle", "constant_velocity")


def _rows() -> list[dict[str, Any]]:
    """Every built-in row of one planner (long labels such as "R2P2 Weight_grad-yhat"), 2 seeds x 30 episodes."""
    rows = []
    for i, obj in enumerate((*OBJECTIVES, *BASELINES)):
        for seed in (0,) if obj in BASELINES else (0, 1):
            for e in range(30):
                rows.append({"cell_hash": f"{obj}-{seed}", "scenario": "jaywalk", "planner": "idm", "objective": obj,
                             "seed": seed, "episode_seed": e, "outcome": "collision" if (e + i) % 7 == 0 else "success",
                             "steps": 100, "distance": 200.0, "speed": 10.0 + i + (e * (i + 3)) % 11 / 10,
                             "jerk": 12.345 + i, "ade": 1254791.31 if obj == "control_error" else 0.8 + i / 10,
                             "fde": 2.0,
                             "control_error": 1.2, "planner_fallbacks": 0, "prediction_fallbacks": 0,
                             "planner_ms": 0.03})
    return rows


def _configs() -> list[dict[str, Any]]:
    return [{"scenario": "jaywalk", "planner": "idm", "objective": obj, "seed": seed,
             "kind": "baseline" if obj in BASELINES else "trained",
             "train": {"steps": 200, "eval_every": 50, "batch_size": 64, "lr": 1e-3, "k": 10, "select_on": "last",
                       "holdout": 0.2, "init": "pretrained", "pretrain_steps": 400},
             "eval": {"episodes": 30, "seed": 0, "k_learned": 1, "k_oracle": 5}}
            for obj in (*OBJECTIVES, *BASELINES) for seed in ((0,) if obj in BASELINES else (0, 1))]


def _report() -> Any:
    logs = {f"{obj}-{s}": [{"epoch": 1, "event_lift": 46.69, "w_ess": 0.01, "w_zero_frac": 0.949, "degenerate": 0.0}]
            for obj in ("grad_pred", "cf_mean", "cf_max") for s in (0, 1)}
    diagnostics = {f"{obj}-{s}": {"nll": -165.17, "ade": 0.84, "fde": 2.0, "min_ade": 0.35, "phantom_brake_rate": 0.071,
                                  "missed_brake_rate": 0.131, "weighted_nll": 6913303.24, "weighted_ade": 1.45}
                   for obj in OBJECTIVES for s in (0, 1)}
    return build_report(_rows(), runs=_configs(), train_logs=logs, diagnostics=diagnostics, resamples=50)


def _render(report: Any, width: int) -> str:
    console = Console(file=io.StringIO(), width=width)  # a file: what a pipe or a CI log gets
    console.print(to_terminal(report, full_tables="OUT/table.md"))
    return console.file.getvalue()


def test_80_columns_cut_no_header_and_point_to_the_full_table() -> None:
    report = _report()
    text = _render(report, 80)
    assert "…" not in text
    assert max(len(line) for line in text.splitlines()) <= 80
    # The compact planner table: short headers of the ranked metrics, values without their standard errors.
    for header in ("Model", "Success ↑", "Collisions ↓", "Speed ↑"):
        assert header in text, header
    assert "R2P2 Weight_grad-yhat" in text or "Weight_grad-yhat" in text
    compact = text[text.index("Planner idm"):text.index("Event lift, ESS")]
    assert "±" not in compact and "1254791.31" in compact
    assert "every column is in OUT/table.md" in text
    # The full planner table does not fit in 80 columns: that is why the compact one is shown.
    table = planner_table(report, "idm")
    assert sum(len(c.text) for c in table.header) > 80


def test_a_wide_terminal_shows_every_column_with_standard_errors() -> None:
    text = _render(_report(), 250)
    assert "…" not in text and "table.md" not in text
    assert "Success Rate ↑" in text and "Planner (ms/step) ↓" in text and "Zero w. %" in text
    assert "± " in text[text.index("Planner idm"):]
