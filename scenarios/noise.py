"""Counter-based and generator noise sources shared by scenarios (and by capo for prediction noise).

The simulated world draws its randomness from a *counter-based* generator: every
number is a hash of (episode seed, step, stream, index). An episode's pedestrians
therefore evolve identically whatever else is in the batch and whatever the ego does,
which is what common random numbers across objectives need. The oracle draws from an
ordinary ``torch.Generator`` instead, through the same interface, so that its samples
are independent of the world it predicts while running the very same step code.
"""

from __future__ import annotations

import math
from typing import Protocol

import torch
from torch import Tensor

_GOLDEN = -7046029254386353131  # 0x9E3779B97F4A7C15 as signed int64
_MIX1 = -4658895280553007687  # 0xBF58476D1CE4E5B9
_MIX2 = -7723592293110705685  # 0x94D049BB133111EB
_TWO53 = float(2**53)


def _shr(x: Tensor, k: int) -> Tensor:
    """Logical right shift of int64 (torch's >> is arithmetic)."""
    return (x >> k) & ((1 << (64 - k)) - 1)


def splitmix64(x: Tensor) -> Tensor:
    """SplitMix64-style finaliser on an int64 tensor (wrapping arithmetic).

    The inner xor-shifts use torch's arithmetic shift, which saves a mask per shift
    (the cost of the pedestrian step is in these tensor ops) at the price of one bit
    of state; the last one is logical so every output bit stays uniform.
    """
    z = x + _GOLDEN
    z = (z ^ (z >> 30)) * _MIX1
    z = (z ^ (z >> 27)) * _MIX2
    return z ^ _shr(z, 31)


class Noise(Protocol):
    """What the pedestrian model needs: ``[E, *shape]`` uniforms in (0, 1) of a given stream."""

    def uniform(self, stream: int, shape: tuple[int, ...]) -> Tensor: ...


def box_muller(u1: Tensor, u2: Tensor) -> Tensor:
    """Standard normals from two independent uniforms in (0, 1)."""
    return torch.sqrt(-2.0 * torch.log(u1)) * torch.cos(2.0 * math.pi * u2)


class CounterNoise:
    """Counter-based noise: ``[E, *shape]`` numbers that depend only on (seed_e, step, stream, index).

    seeds: [E] int64 episode seeds. ``step`` is advanced by the caller.
    """

    def __init__(self, seeds: Tensor, step: int = 0) -> None:
        self.seed_keys = splitmix64(seeds.to(torch.int64))  # [E]
        self.step = step

    def _bits(self, stream: int, shape: tuple[int, ...]) -> Tensor:
        count = math.prod(shape)
        base = splitmix64(self.seed_keys ^ (self.step * 1_000_003 + stream * 7_919 + 1))  # [E]
        idx = torch.arange(count, dtype=torch.int64)
        return splitmix64(base[:, None] + idx[None, :] * _GOLDEN).reshape(-1, *shape)

    def uniform(self, stream: int, shape: tuple[int, ...]) -> Tensor:
        """[E, *shape] float32 in (0, 1)."""
        bits = _shr(self._bits(stream, shape), 11).to(torch.float64)
        return ((bits + 0.5) / _TWO53).to(torch.float32)


class GeneratorNoise:
    """Noise from a ``torch.Generator``: ``[E, *shape]`` with E fixed at construction."""

    def __init__(self, n_episodes: int, generator: torch.Generator) -> None:
        self.n_episodes = n_episodes
        self.generator = generator

    def uniform(self, stream: int, shape: tuple[int, ...]) -> Tensor:
        # rand can return exactly 0; keep the open interval Box-Muller needs.
        return torch.rand((self.n_episodes, *shape), generator=self.generator).clamp_min(1e-7)
