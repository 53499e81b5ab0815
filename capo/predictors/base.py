"""Predictor protocol: ``sample`` futures and, where the model has one, ``log_prob``."""

from __future__ import annotations

import math
from typing import Any, ClassVar

import torch
from torch import Tensor, nn

from capo.batch import SceneBatch


class Predictor(nn.Module):
    """A trajectory predictor for every agent of a scene.

    Subclasses are built as ``cls(scenario=ScenarioConfig, seed=int, **options)``, the
    configuration of any scenario (:class:`scenarios.base.ScenarioConfig`; ``None`` means the
    default scenario's training split). What a model needs of the road it reads from
    ``scenario.road_layout()``; its horizon ``T`` is ``scenario.future_steps``. A model that keeps
    the configuration as ``self.scenario`` is checkpointed with it (``capo.predictors.checkpoint``).

    - ``sample(batch, k) -> [B, N, K, T, 2]`` futures in the road frame (metres);
    - ``log_prob(batch) -> [B, N]`` log-density of ``batch.agents_future`` (nats),
      only where ``has_likelihood``.
    """

    name: ClassVar[str] = "predictor"
    has_likelihood: ClassVar[bool] = False
    trainable: ClassVar[bool] = False
    default_k: ClassVar[int] = 1  # [samples] per agent at test time unless the caller says otherwise
    # How tables show it when it is an arm of its own (an untrained reference row, capo.plugin_info)
    label: ClassVar[str | None] = None
    latex: ClassVar[str | None] = None
    group: ClassVar[str] = "reference"
    order: ClassVar[float] = float("inf")

    def __init__(self, horizon: int) -> None:
        super().__init__()
        self.horizon = horizon

    def sample(self, batch: SceneBatch, k: int) -> Tensor:
        raise NotImplementedError

    def log_prob(self, batch: SceneBatch) -> Tensor:
        raise NotImplementedError(f"predictor {self.name!r} has no likelihood")

    def config_dict(self) -> dict[str, Any]:
        """JSON-serialisable constructor options (for checkpoints)."""
        return {}


_PREDICTION_SALT = 0x5EED_CA90  # keeps prediction noise apart from the world's noise of the same episode
_PREDICTION_STREAM = 1 << 20  # stream ids far from the world's (a handful of small integers)


def standard_normal(batch: SceneBatch, k: int, horizon: int, dtype: torch.dtype = torch.float32,
                    fast: bool = False) -> Tensor:
    """Base noise ``[B, N, K, T, 2]`` for a predictor's samples.

    Common random numbers: when the batch carries ``noise_seed`` (closed-loop evaluation),
    every number is a counter-based hash of (episode seed, step, agent slot, sample, time,
    coordinate), so two cells on the same test episode draw the same noise and differ only
    by their models. Otherwise (training) it comes from torch's global RNG. ``fast``: the hash
    through :func:`capo.predictors.native.counter_uniform` where it can run (the same numbers).
    """
    b, n = batch.mask.shape
    if batch.noise_seed is None:
        return torch.randn(b, n, k, horizon, 2, dtype=dtype)
    shape = (n, k, horizon, 2)
    return _keyed_normal(batch, None, None, shape, fast).to(dtype).reshape(b, *shape)


def standard_normal_rows(batch: SceneBatch, index: Tensor, k: int, horizon: int,
                         dtype: torch.dtype = torch.float32) -> Tensor:
    """``standard_normal(batch, k, horizon, dtype).flatten(0, 1)[index]``: [V, K, T, 2], drawn for the agent
    slots ``index`` [V] (into the flattened ``B * N``) alone, the same numbers bit for bit.

    Needs ``batch.noise_seed`` (the closed loop). Every number is its counter's hash, so only the counters
    change: slot ``s`` of episode ``e`` holds counters ``s * K * T * 2 ...`` of ``e``'s stream, as in the
    ``[N, K, T, 2]`` block that :class:`scenarios.noise.CounterNoise` draws. ``log``, ``cos`` and ``sqrt`` of
    torch round alike wherever an element lies in its tensor, and the rest is exact arithmetic. The hash
    runs through :func:`capo.predictors.native.counter_uniform` where it can.
    """
    if batch.noise_seed is None:
        raise ValueError("standard_normal_rows needs batch.noise_seed (closed-loop noise)")
    n = batch.mask.shape[1]
    episode = torch.div(index, n, rounding_mode="floor")
    z = _keyed_normal(batch, episode, index - episode * n, (k, horizon, 2), True)
    return z.to(dtype).reshape(-1, k, horizon, 2)


def _keyed_normal(batch: SceneBatch, episode: Tensor | None, slot: Tensor | None, shape: tuple[int, ...],
                  fast: bool) -> Tensor:
    """Box-Muller of two keyed uniform streams: rows [episode] (None: every episode), slot ``s`` of a row at
    counters ``s * prod(shape) ...`` -> [rows, prod(shape)]."""
    from scenarios.noise import box_muller

    u1 = _keyed_uniform(batch, _PREDICTION_STREAM, episode, slot, shape, fast)
    u2 = _keyed_uniform(batch, _PREDICTION_STREAM + 1, episode, slot, shape, fast)
    return box_muller(u1, u2)


def _keyed_uniform(batch: SceneBatch, stream: int, episode: Tensor | None, slot: Tensor | None,
                   shape: tuple[int, ...], fast: bool) -> Tensor:
    """``CounterNoise(noise_seed ^ salt, step).uniform(stream, ...)`` at the counters of :func:`_keyed_normal`."""
    from capo.predictors import native
    from scenarios.noise import _GOLDEN, _TWO53, CounterNoise, _shr, splitmix64

    noise = CounterNoise(batch.noise_seed.to(torch.int64) ^ _PREDICTION_SALT, step=batch.noise_step)
    width = math.prod(shape)
    if episode is None and not (fast and native.available()):
        return noise.uniform(stream, shape).reshape(-1, width)
    # the key of each episode's stream, as CounterNoise._bits forms it
    keys = splitmix64(noise.seed_keys ^ (noise.step * 1_000_003 + stream * 7_919 + 1))
    if episode is not None:
        keys = keys[episode]
    start = torch.zeros_like(keys) if slot is None else slot.to(torch.int64) * width
    if fast and native.available():
        return native.counter_uniform(keys, start, width)
    counters = start[:, None] + torch.arange(width, dtype=torch.int64)
    bits = _shr(splitmix64(keys[:, None] + counters * _GOLDEN), 11).to(torch.float64)
    return ((bits + 0.5) / _TWO53).to(torch.float32)


def sample_uniform(batch: SceneBatch, k: int, fast: bool = False) -> Tensor:
    """Uniforms ``[B, N, K]`` in (0, 1) (e.g. a mixture component per sample), keyed like :func:`standard_normal`
    (``fast`` as there)."""
    b, n = batch.mask.shape
    if batch.noise_seed is None:
        return torch.rand(b, n, k).clamp_min(1e-7)
    return _keyed_uniform(batch, _PREDICTION_STREAM + 2, None, None, (n, k), fast).reshape(b, n, k)


def check_futures(futures: Tensor, batch: SceneBatch) -> tuple[Tensor, Tensor]:
    """Replace NaN/inf futures by the agent standing still.

    A standing agent is the conservative reading of "no usable prediction": a planner
    keeps away from where the agent is now. Returns (futures [B, N, K, T, 2],
    per-scene count [B] of masked agents whose prediction was replaced).
    """
    bad = ~torch.isfinite(futures).flatten(2).all(dim=-1)  # [B, N]
    counts = (bad & batch.mask).sum(dim=1)
    if not bad.any():
        return futures, counts
    still = batch.agents_now[:, :, None, None, :].expand_as(futures)
    fixed = torch.where(bad[:, :, None, None, None], still.to(futures.dtype), futures)
    return fixed, counts
