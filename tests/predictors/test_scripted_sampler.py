"""The closed loop's TorchScript R2P2 decoder gives the eager decoder's numbers, bit for bit.

The eager :func:`capo.predictors.r2p2.decode_steps` is what autograd runs (training) and what
``R2P2Predictor.scripted = False`` runs in closed loop; the scripted copy must not move a single
bit of the samples or of the episode rows built from them.
"""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch

from capo.evaluate import episode_seeds, run_episodes
from capo.predictors.checkpoint import load_predictor
from capo.predictors.r2p2 import _scripted_decode_steps, decode_steps
from capo.registry import make_planner
from capo.scenarios import scenario_config

ROOT = Path(__file__).resolve().parents[2]
CHECKPOINT = next((ROOT / "results" / "paper" / "checkpoints").glob("idm-nll-s0-*.safetensors"))


def _decoder_inputs(rows: int, horizon: int, hidden: int, seed: int) -> list[torch.Tensor]:
    g = torch.Generator().manual_seed(seed)

    def rnd(*shape: int, scale: float = 1.0) -> torch.Tensor:
        return scale * torch.randn(*shape, generator=g)

    return [rnd(rows, hidden, scale=0.5), rnd(rows, 2, scale=0.1), torch.zeros(rows, 2), rnd(rows, 2, scale=30.0),
            rnd(rows, horizon, 2), rnd(3 * hidden, 10, scale=0.3), rnd(3 * hidden, hidden, scale=0.2),
            rnd(3 * hidden, scale=0.1), rnd(3 * hidden, scale=0.1), rnd(6, hidden, scale=0.2), rnd(6, scale=0.1),
            math.log(0.005) * torch.eye(2)]


@pytest.mark.parametrize("step_wise", [True, False])
@pytest.mark.parametrize("landmark_spacing", [None, 12.0])
def test_scripted_decoder_equals_eager_bitwise(step_wise: bool, landmark_spacing: float | None) -> None:
    tensors = _decoder_inputs(rows=37, horizon=30, hidden=16, seed=3)
    numbers = (0.1, -3.5, 7.0, 2.0, landmark_spacing, 5.0, 2.0, 0.01, 5.0, step_wise, True)
    with torch.no_grad():
        eager_rel, eager_trace = decode_steps(*tensors, *numbers)
        script_rel, script_trace = _scripted_decode_steps()(*tensors, *numbers)
    assert eager_rel.shape == (37, 30, 2) and bool(torch.isfinite(eager_rel).all())
    assert torch.equal(script_rel, eager_rel)
    assert torch.equal(script_trace, eager_trace)
    assert not torch.equal(eager_trace, torch.zeros(37))  # the trace was formed, not left at zero


def _same_rows(a: list[dict], b: list[dict]) -> None:
    assert len(a) == len(b)
    for ra, rb in zip(a, b):
        assert ra.keys() == rb.keys()
        for key in ra:
            if key == "planner_ms":  # wall time
                continue
            x, y = ra[key], rb[key]
            same = x == y or (isinstance(x, float) and math.isnan(x) and isinstance(y, float) and math.isnan(y))
            assert same, f"episode {ra['episode_seed']} {key}: {x!r} != {y!r}"


@pytest.mark.parametrize("planner", ["idm", "stopper"])
def test_closed_loop_rows_are_bit_identical_with_the_scripted_decoder(planner: str) -> None:
    torch.set_num_threads(1)
    cfg = scenario_config("jaywalk@1", "test")  # the committed checkpoint's world
    model = load_predictor(CHECKPOINT, scenario=cfg)
    model.fast_sampling = False  # the decoders compared here, not the compiled kernels (test_native_kernels.py)
    seeds = episode_seeds(5, 10)
    model.scripted = False
    eager = run_episodes(cfg, make_planner(planner), model, seeds, 1)
    model.scripted = True
    scripted = run_episodes(cfg, make_planner(planner), model, seeds, 1)
    _same_rows(eager, scripted)
    assert any(math.isfinite(r["ade"]) for r in eager)  # the learned model's samples were scored
