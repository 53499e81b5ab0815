"""Committed checkpoints reload with bit-identical outputs.

``data/committed_checkpoints_reference.safetensors`` holds a fixed scene batch and the outputs
(log-densities, samples from torch's RNG and from the closed-loop common random numbers, the
attention weights) that two committed ``results/paper`` checkpoints gave on it with the code before
the road features went through the scenario protocol. Any change to the features, the checkpoint
format or the models' numerics shows up here as a mismatch.
"""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from safetensors import safe_open

from capo.batch import SceneBatch
from capo.predictors.checkpoint import load_predictor
from planners.base import RoadSpec

ROOT = Path(__file__).resolve().parents[2]
REFERENCE = Path(__file__).parent / "data" / "committed_checkpoints_reference.safetensors"


@pytest.fixture(scope="module")
def reference() -> tuple[dict[str, torch.Tensor], dict[str, str]]:
    with safe_open(str(REFERENCE), framework="pt") as f:
        return {k: f.get_tensor(k) for k in f.keys()}, f.metadata()


def _batches(ref: dict[str, torch.Tensor], meta: dict[str, str]) -> tuple[SceneBatch, SceneBatch]:
    """(the training-style batch with futures, the closed-loop batch with noise seeds)."""
    common = dict(ego=ref["batch.ego"], ego_past=ref["batch.ego_past"], agents_past=ref["batch.agents_past"],
                  mask=ref["batch.mask"], road=RoadSpec(dt=float(meta["dt"])))
    return (SceneBatch(**common, agents_future=ref["batch.agents_future"], ego_future=ref["batch.ego_future"]),
            SceneBatch(**common, noise_seed=ref["batch.noise_seed"], noise_step=int(meta["noise_step"])))


def _same(name: str, got: torch.Tensor, ref: dict[str, torch.Tensor]) -> None:
    want = ref[name]
    assert got.shape == want.shape, name
    assert torch.equal(got, want), f"{name}: max |diff| {(got - want).abs().max().item():.3g}"


def _close(name: str, got: torch.Tensor, ref: dict[str, torch.Tensor], atol: float) -> None:
    want = ref[name]
    assert got.shape == want.shape, name
    assert torch.allclose(got, want, rtol=0.0, atol=atol), f"{name}: max |diff| {(got - want).abs().max().item():.3g}"


def test_r2p2_checkpoint_outputs_are_bit_identical(reference):
    ref, meta = reference
    model = load_predictor(ROOT / meta["r2p2"])
    batch, closed = _batches(ref, meta)
    with torch.no_grad():
        _same("r2p2.log_prob", model.log_prob(batch), ref)
        torch.manual_seed(0)
        # R2P2's samples go through torch's vectorised transcendental kernels, whose code differs by
        # CPU: on an AMD EPYC (AVX-512) they differ from the reference by one float32 ulp of a
        # position (7.6e-6 m at 92 m), also at the commit that passed CI on another machine. So
        # samples are compared at 1e-4 m; on one machine every path is bit for bit
        # (tests/test_evaluate.py, tests/predictors/test_native_kernels.py).
        _close("r2p2.sample_rng", model.sample(batch, 3), ref, atol=1e-4)
        _close("r2p2.sample_crn", model.sample(closed, 3), ref, atol=1e-4)
    torch.manual_seed(1)
    samples, logq = model.sample_with_log_prob(batch, 2)  # under autograd: the road_features path
    _same("r2p2.grad_sample", samples.detach(), ref)
    _same("r2p2.grad_logq", logq.detach(), ref)


def test_attention_checkpoint_outputs_are_bit_identical(reference):
    ref, meta = reference
    model = load_predictor(ROOT / meta["attention"])
    batch, closed = _batches(ref, meta)
    with torch.no_grad():
        _same("attention.log_prob", model.log_prob(batch), ref)
        _same("attention.ego_log_prob", model.ego_log_prob(batch), ref)
        _same("attention.alpha", model(batch).alpha, ref)
        _same("attention.sample_crn", model.sample(closed, 3), ref)
