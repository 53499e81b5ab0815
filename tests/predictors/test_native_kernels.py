"""The compiled kernels of closed-loop sampling give the reference path's numbers, bit for bit.

``capo.predictors.native`` replaces the arithmetic between torch's kernels (R2P2's decoder loop, the
GRU cells of both learned models) with C, and R2P2 draws its closed-loop noise for the valid agents
only. The committed stores reuse rows computed by the reference path, so not one bit may move: each
piece is compared with the torch code it replaces, on shapes that put rows in and out of the
vectorised body and the scalar tail of torch's kernels.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from pathlib import Path

import pytest
import torch

from capo.batch import SceneBatch
from capo.evaluate import episode_seeds, observation_batch, road_spec
from capo.predictors import native
from capo.predictors.base import sample_uniform, standard_normal, standard_normal_rows
from capo.predictors.checkpoint import load_predictor
from capo.predictors.r2p2 import CURB_SCALE, DOOR_SCALE, _scripted_decode_steps
from capo.scenarios import scenario_config

ROOT = Path(__file__).resolve().parents[2]
CHECKPOINTS = ROOT / "results" / "paper" / "checkpoints"
needs_compiler = pytest.mark.skipif(not native.available(), reason="no C compiler: the reference path runs")


@pytest.fixture
def one_thread() -> Iterator[None]:
    """One torch thread, as in a grid worker (the kernels equal torch's there)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def closed_loop_batches(episodes: int, steps: int, every: int = 15) -> list[SceneBatch]:
    """What run_episodes feeds a predictor: test episodes of jaywalk (the ego coasting), every ``every`` steps."""
    cfg = scenario_config("jaywalk@1", "test")  # the committed checkpoints' world
    seeds = episode_seeds(3, episodes)
    sim, road, keys = cfg.simulation(seeds), road_spec(cfg), torch.as_tensor(seeds)
    batches = []
    for _ in range(steps):
        batches.append(observation_batch(sim.observe(), road, sim.active.nonzero().squeeze(1), keys, sim.t))
        for _ in range(every):
            sim.step(torch.zeros(episodes))
    return batches


def _decoder_inputs(rows: int, seed: int, head: str) -> list[torch.Tensor]:
    """Decoder arguments; ``head``: "random" (e^s through cosh/sinh and cos/sin), "zero" (s = s0, the
    Taylor branch of expm2) or "checkpoint" (the committed R2P2 weights)."""
    g = torch.Generator().manual_seed(seed)
    h, t = 64, 30

    def rnd(*shape: int, scale: float = 1.0) -> torch.Tensor:
        return scale * torch.randn(*shape, generator=g)

    weights = [rnd(3 * h, 10, scale=0.3), rnd(3 * h, h, scale=0.2), rnd(3 * h, scale=0.1), rnd(3 * h, scale=0.1),
               rnd(6, h, scale=0.2), rnd(6, scale=0.1)]
    if head == "zero":
        weights[4:] = [torch.zeros(6, h), torch.zeros(6)]
    elif head == "checkpoint":
        model = load_predictor(next(CHECKPOINTS.glob("idm-nll-s0-*.safetensors")))
        gru = model.decoder
        weights = [gru.weight_ih_l0, gru.weight_hh_l0, gru.bias_ih_l0, gru.bias_hh_l0, model.head.weight,
                   model.head.bias]
    state = [rnd(rows, h, scale=0.5), rnd(rows, 2, scale=0.02), torch.zeros(rows, 2), rnd(rows, 2, scale=30.0),
             rnd(rows, t, 2)]
    return [*state, *(w.detach() for w in weights), math.log(0.005) * torch.eye(2)]


@needs_compiler
@pytest.mark.parametrize("rows", [1, 2, 15, 16, 17, 33, 313])
@pytest.mark.parametrize("head", ["random", "zero", "checkpoint"])
@pytest.mark.parametrize("landmark_spacing", [None, 12.0])
def test_native_decoder_equals_the_scripted_decoder(rows: int, head: str, landmark_spacing: float | None,
                                                    one_thread: None) -> None:
    tensors = _decoder_inputs(rows, seed=rows, head=head)
    numbers = (0.1, -3.5, 7.0, 2.0, landmark_spacing, 5.0, 2.0, 0.01, 5.0)
    with torch.no_grad():
        want, _ = _scripted_decode_steps()(*tensors, *numbers, True, False)
        got = native.decode_steps_native(*tensors, *numbers, CURB_SCALE, DOOR_SCALE)
    assert bool(torch.isfinite(want).all())
    assert torch.equal(got, want)


@needs_compiler
def test_native_decoder_takes_no_rows() -> None:
    tensors = _decoder_inputs(0, seed=0, head="random")
    with torch.no_grad():
        out = native.decode_steps_native(*tensors, 0.1, -3.5, 7.0, 2.0, 12.0, 5.0, 2.0, 0.01, 5.0, CURB_SCALE,
                                         DOOR_SCALE)
    assert out.shape == (0, 30, 2)


@needs_compiler
@pytest.mark.parametrize("rows,steps,features", [(1, 10, 10), (2, 1, 10), (17, 10, 10), (300, 30, 65), (7, 30, 65)])
def test_gru_sequence_equals_torch_gru(rows: int, steps: int, features: int, one_thread: None) -> None:
    g = torch.Generator().manual_seed(rows + steps)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(rows)
        gru = torch.nn.GRU(features, 64, batch_first=True)
    x, h0 = torch.randn(rows, steps, features, generator=g), 0.5 * torch.randn(rows, 64, generator=g)
    weights = (gru.weight_ih_l0, gru.weight_hh_l0, gru.bias_ih_l0, gru.bias_hh_l0)
    with torch.no_grad():
        out_zero, last_zero = gru(x)
        out, _ = gru(x, h0[None])
        assert torch.equal(native.gru_sequence(x, *weights, outputs=False), last_zero[0])
        assert torch.equal(native.gru_sequence(x, *weights), out_zero)
        assert torch.equal(native.gru_sequence(x, *weights, h0=h0), out)
        time_major = x.transpose(0, 1).contiguous()
        seq = native.gru_sequence(time_major, *weights, h0=h0, time_major=True)
        assert torch.equal(seq, out)
        # the documented way to apply a linear layer to it: torch.mm, then the bias
        head = torch.nn.Linear(64, 12)
        want = head(out)
        got = torch.mm(seq.flatten(0, 1), head.weight.t()).add_(head.bias).view(rows, steps, 12)
        assert torch.equal(got, want)


@needs_compiler
@pytest.mark.parametrize("rows", [1, 2, 4, 50, 313])
@pytest.mark.parametrize("chain", [True, False])
def test_context_gru_equals_torch_gru_on_the_built_inputs(rows: int, chain: bool, monkeypatch: pytest.MonkeyPatch,
                                                           one_thread: None) -> None:
    """The attention decoder's GRU: inputs [context, tau_t], the context's product computed once per row
    (``chain``) or the inputs built and projected whole (where torch's product is not that chain)."""
    if not chain:
        monkeypatch.setattr(native, "chain_matches_torch", lambda: False)
    g = torch.Generator().manual_seed(rows)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(rows)
        gru = torch.nn.GRU(65, 64, batch_first=True)
    ctx, h0 = torch.randn(rows, 64, generator=g), 0.5 * torch.randn(rows, 64, generator=g)
    tau = torch.linspace(0.0, 1.0, 30)
    inputs = torch.cat([ctx[:, None].expand(-1, 30, -1), tau[None, :, None].expand(rows, -1, 1)], dim=-1)
    with torch.no_grad():
        want, _ = gru(inputs, h0[None])
        got = native.gru_context_sequence(ctx, tau[:, None], gru.weight_ih_l0, gru.weight_hh_l0, gru.bias_ih_l0,
                                          gru.bias_hh_l0, h0=h0)
    assert torch.equal(got, want)


@needs_compiler
def test_the_chain_check_holds_where_it_says_so(one_thread: None) -> None:
    """Where chain_matches_torch is true, torch's one-thread product of 4 or more rows is chain_product's."""
    if not native.chain_matches_torch():
        pytest.skip("torch's matrix product is not a fused multiply-add chain here")
    lib, g = native._library(), torch.Generator().manual_seed(5)
    for rows, k in ((4, 10), (5, 64), (31, 65), (600, 64)):
        a, w = torch.randn(rows, k, generator=g), torch.randn(192, k, generator=g)
        got, wt = torch.empty(rows, 192), w.t().contiguous()  # wt held: the kernel reads its memory
        lib.chain_product(rows, k, 192, a.data_ptr(), k, wt.data_ptr(), got.data_ptr())
        assert torch.equal(got, torch.mm(a, w.t()))


@needs_compiler
@pytest.mark.parametrize("steps", [1, 7, 30])
def test_weighted_sums_equal_torch_products(steps: int) -> None:
    """The attention decoder's lag products: every entry as torch sums it, inf, NaN and signed zeros too."""
    if not native.tril_matches_torch():
        pytest.skip("torch's batched product does not sum in order here")
    lag = torch.arange(steps)[:, None] - torch.arange(steps)[None, :] + 1.0
    lag = torch.where(lag > 0, lag, torch.zeros_like(lag))
    raw = torch.randn(41, 3, steps, 4, generator=torch.Generator().manual_seed(steps))
    raw[0, 0, 0, 1], raw[1, 2, -1, 0], raw[2, 1, :, 0], raw[3, 1, :, 1] = float("inf"), float("nan"), 0.0, -0.0
    for weights, x in ((lag, raw[..., :2]), (lag.square(), raw[..., 2:].exp())):
        want, got = weights @ x, native.weighted_sums(weights, x)
        assert torch.equal(got.nan_to_num(7.0), want.nan_to_num(7.0))
        assert torch.equal(got.isnan(), want.isnan()) and torch.equal(got.signbit(), want.signbit())


def test_more_than_one_thread_keeps_the_torch_path() -> None:
    model = load_predictor(next(CHECKPOINTS.glob("idm-attention-s0-*.safetensors")))
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        with torch.no_grad():
            assert not model._fast()
            torch.set_num_threads(1)
            assert model._fast() == native.available()
    finally:
        torch.set_num_threads(threads)


@pytest.mark.parametrize("k", [1, 5])
@pytest.mark.parametrize("compiled", [True, False])
def test_noise_of_the_valid_agents_equals_the_whole_draw(k: int, compiled: bool,
                                                          monkeypatch: pytest.MonkeyPatch) -> None:
    batches = closed_loop_batches(episodes=6, steps=3)
    want = [standard_normal(batch, k, 30) for batch in batches]  # torch's hash
    if not compiled:
        monkeypatch.setattr(native, "_library", lambda: None)
    for batch, whole in zip(batches, want):
        index = batch.mask.flatten().nonzero().squeeze(1)
        assert index.numel() > 0
        assert torch.equal(standard_normal_rows(batch, index, k, 30), whole.flatten(0, 1)[index])
    none = standard_normal_rows(batch, index[:0], k, 30)
    assert none.shape == (0, k, 30, 2)


@needs_compiler
@pytest.mark.parametrize("k", [1, 3])
def test_compiled_hash_draws_torch_hash_noise(k: int) -> None:
    for batch in closed_loop_batches(episodes=5, steps=2):
        assert torch.equal(standard_normal(batch, k, 30, fast=True), standard_normal(batch, k, 30))
        assert torch.equal(sample_uniform(batch, k, fast=True), sample_uniform(batch, k))
    keys = torch.tensor([-(2**63), -1, 0, 1, 2**63 - 1])  # wrapping products and both kinds of shift
    from scenarios.noise import _GOLDEN, _TWO53, _shr, splitmix64

    start = torch.tensor([0, 7, 2**40, -5, 3])
    bits = _shr(splitmix64(keys[:, None] + (start[:, None] + torch.arange(9)) * _GOLDEN), 11).to(torch.float64)
    assert torch.equal(native.counter_uniform(keys, start, 9), ((bits + 0.5) / _TWO53).to(torch.float32))


@pytest.mark.parametrize("kind", ["nll", "attention"])
@pytest.mark.parametrize("k", [1, 5])
def test_fast_sampling_draws_the_reference_samples(kind: str, k: int, one_thread: None) -> None:
    model = load_predictor(next(CHECKPOINTS.glob(f"idm-{kind}-s0-*.safetensors")), scenario=scenario_config("jaywalk@1",
                                                                                                             "test"))
    with torch.no_grad():
        for batch in closed_loop_batches(episodes=8, steps=4):
            model.fast_sampling = False
            want = model.sample(batch, k)
            model.fast_sampling = True
            assert torch.equal(model.sample(batch, k), want)


def test_without_the_compiled_kernels_fast_sampling_falls_back(monkeypatch: pytest.MonkeyPatch,
                                                                one_thread: None) -> None:
    model = load_predictor(next(CHECKPOINTS.glob("idm-nll-s0-*.safetensors")))
    batch = closed_loop_batches(episodes=4, steps=1)[0]
    with torch.no_grad():
        model.fast_sampling = False
        want = model.sample(batch, 2)
        monkeypatch.setattr(native, "_library", lambda: None)
        assert not native.available()
        with pytest.raises(RuntimeError, match="not available"):
            native.gru_sequence(torch.zeros(1, 1, 10), *(torch.zeros(192, n) for n in (10, 64)), torch.zeros(192),
                                torch.zeros(192))
        model.fast_sampling = True
        assert torch.equal(model.sample(batch, 2), want)


@needs_compiler
def test_the_library_builds_in_a_fresh_cache(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setenv("CAPO_CACHE", str(tmp_path))
    native._library.cache_clear()
    try:
        assert native.available()
        assert len(list(tmp_path.glob("capo_native_*.so"))) == 1
        monkeypatch.setenv("CAPO_NATIVE", "0")
        native._library.cache_clear()
        assert not native.available()
    finally:
        native._library.cache_clear()
