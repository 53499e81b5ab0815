"""Episode-seed spaces: test, collection and diagnostic episodes are disjoint by construction.

Every episode list is ``base + seed * STRIDE + i`` with ``0 <= i < STRIDE`` and
``0 <= seed < MAX_SEED``, so a list lies inside ``[base, base + 2**40)``; the bases are
multiples of ``2**40``. Test episodes keep base 0 (the seeds ``capo eval --seed S`` has always
used), training collection uses base ``2**40`` and held-out diagnostic frames ``2**41``.
The simulation's counter-based noise takes any int64 seed.
"""

from __future__ import annotations

STRIDE = 1_000_003  # [episodes] at most this many per list
MAX_SEED = 1 << 20  # seeds per space; MAX_SEED * STRIDE < 2**40
SPACE = 1 << 40
BASES = {"test": 0, "collect": SPACE, "diagnose": 2 * SPACE}


def episode_list(space: str, seed: int, episodes: int) -> list[int]:
    """The ``episodes`` episode seeds of ``seed`` in ``space`` (``test``, ``collect`` or ``diagnose``)."""
    if space not in BASES:
        raise ValueError(f"unknown seed space {space!r}; known: {', '.join(BASES)}")
    if not 0 <= seed < MAX_SEED:
        raise ValueError(f"seed must be in [0, {MAX_SEED}), got {seed}")
    if not 0 <= episodes <= STRIDE:
        raise ValueError(f"episodes must be in [0, {STRIDE}], got {episodes}")
    return [BASES[space] + seed * STRIDE + i for i in range(episodes)]


def space_of(episode_seed: int) -> str:
    """Which space an episode seed belongs to."""
    for name, base in BASES.items():
        if base <= episode_seed < base + SPACE:
            return name
    raise ValueError(f"episode seed {episode_seed} is in no known space")


def assert_disjoint(test: list[int], *others: list[int]) -> None:
    """Raise if a test-episode seed also appears in a collection / diagnostic list."""
    shared = set(test) & set().union(*others)
    if shared:
        raise AssertionError(f"{len(shared)} test episode seeds are also training/diagnostic seeds, "
                             f"e.g. {sorted(shared)[:3]}")


__all__ = ["STRIDE", "MAX_SEED", "SPACE", "BASES", "episode_list", "space_of", "assert_disjoint"]
