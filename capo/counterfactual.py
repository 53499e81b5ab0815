r"""Counterfactual engine: the planner's control when one agent's future is swapped for another.

Paper eqs. (whatif-upred)-(whatif-weight), Section IV-C:

.. math::
    u = \pi(y), \qquad
    \hat u_{nk} = \pi(\{\hat y^k_n\} \cup y \setminus \{y_n\}), \qquad
    w_n = \max_k |u - \hat u_{nk}| \;\text{(cf\_max; cf\_mean takes the mean over } k).

The planner is a black box: the engine only ever calls ``Planner.plan_many`` (the
planner's fast path, ``plan`` by default) on ``PlannerInput`` with ``K = 1``.
Speed comes from

- one big set of rows (a row = one planning problem: a scene's base futures with at most
  one agent's future replaced), evaluated in chunks of ``chunk_size`` scenes;
- skipping masked agents (and agents with a non-finite replacement): no row, weight 0;
- dropping padding: masked agent slots after the last valid agent of every scene of a
  chunk (rows are grouped by that width), since masked agents are padding in the planner
  protocol;
- evaluating exact duplicates once. Two rows are duplicates when every bit of the
  planner's input (ego, agents, mask, all futures) is equal. Rows are grouped by a
  62-bit modular hash that is linear in the 16-bit words of the input, so a row's hash
  costs ``O(T)`` (its scene's hash minus the replaced agent's share plus the
  replacement's share) instead of ``O(N T)``, computed exactly as one float64 matmul;
  every grouped row is then compared with its group's representative bit for bit, so a
  hash collision only costs de-duplication, never a wrong control.

Example:
    >>> samples = model.sample(batch, k=10)  # [B, N, 10, T, 2]
    >>> res = counterfactual_controls(planner, batch, samples)
    >>> w = res.weights("max")  # [B, N], 0 for masked agents
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Literal

import torch
from torch import Tensor

from capo.batch import SceneBatch
from planners.base import Planner, PlannerInput, as_planner

Reduce = Literal["max", "mean"]

_PRIMES = (2147483629, 2147483587)  # two primes < 2^31: products of two residues stay < 2^62
DEFAULT_CHUNK = 2048  # [scenes] per planner call: on CPU, IDM runs ~20% faster than at 8192 (cache)
_HASH_CHUNK = 32768  # [rows] hashed or compared at once; bounds the word buffers to ~30 MB


@dataclass(frozen=True)
class CounterfactualResult:
    """Controls of the base scenes and of every counterfactual, with the engine's counters.

    ``u_cf[b, n, k]`` is ``u[b]`` wherever agent ``n`` was not evaluated (masked, or one of
    its replacements was not finite), so such agents have zero discrepancy.
    """

    u: Tensor  # [B] m/s^2, plan of the base futures
    u_cf: Tensor  # [B, N, K] m/s^2, plan with agent n's future := replacement k
    evaluated: Tensor  # [B, N] bool, agent n got counterfactual rows
    nonfinite: Tensor  # [B, N] bool, valid agent skipped because a replacement was NaN/inf
    planner_calls: int  # plan_many() invocations
    unique_rows: int  # distinct planning problems after de-duplication = scenes sent to the planner
    total_rows: int  # rows before de-duplication: B + K * evaluated.sum()

    def validate(self) -> None:
        """Raise ``ValueError`` naming the first field with a wrong shape."""
        b = self.u.shape[0]
        if self.u_cf.dim() != 3 or self.u_cf.shape[0] != b:
            raise ValueError(f"u_cf must be [B={b}, N, K], got {tuple(self.u_cf.shape)}")
        for name in ("evaluated", "nonfinite"):
            if tuple(getattr(self, name).shape) != tuple(self.u_cf.shape[:2]):
                raise ValueError(f"{name} must be [B, N] = {tuple(self.u_cf.shape[:2])}")

    def discrepancy(self) -> Tensor:
        """``|u - u_nk|`` [B, N, K] (m/s^2); 0 where not evaluated, NaN where the planner returned NaN."""
        return (self.u_cf - self.u[:, None, None]).abs()

    def weights(self, reduce: Reduce = "max") -> Tensor:
        """``w_n`` [B, N]: max (paper eq. whatif-weight) or mean over ``k`` of the discrepancy."""
        d = self.discrepancy()
        if d.shape[-1] == 0:
            return torch.zeros(d.shape[:2], dtype=d.dtype)
        if reduce == "max":
            w = d.amax(dim=-1)
        elif reduce == "mean":
            w = d.mean(dim=-1)
        else:
            raise ValueError(f"reduce must be 'max' or 'mean', got {reduce!r}")
        return torch.where(self.evaluated, w, torch.zeros_like(w))


def plan_in_chunks(planner: Planner, make_input: Callable[[Tensor], PlannerInput], rows: int,
                   chunk_size: int) -> tuple[Tensor, int]:
    """Plan ``rows`` problems with ``planner.plan_many``, ``chunk_size`` at a time; ``make_input(idx)`` builds one.

    Returns (controls [rows] detached, number of planner calls).
    """
    if chunk_size < 1:
        raise ValueError(f"chunk_size must be >= 1, got {chunk_size}")
    planner = as_planner(planner)
    outs, calls = [], 0
    for start in range(0, rows, chunk_size):
        idx = torch.arange(start, min(rows, start + chunk_size))
        outs.append(planner.plan_many(make_input(idx)).detach())  # [C]: Planner checks the shape
        calls += 1
    return (torch.cat(outs) if outs else torch.empty(0)), calls


# --- hashing ---------------------------------------------------------------------------------


def _words(x: Tensor, lead: int) -> Tensor:
    """Bit pattern of ``x`` as signed 16-bit words ``[*x.shape[:lead], W]``: equal bits <=> equal words."""
    x = x.detach()
    if x.dtype == torch.bool or x.element_size() == 1:
        x = x.to(torch.int16)
    size = 1
    for d in x.shape[lead:]:
        size *= d
    flat = x.contiguous().reshape(*x.shape[:lead], size)  # explicit size: -1 is ambiguous when empty
    return flat.view(torch.int16)


def _coefficients(width: int, salt: int) -> Tensor:
    """Fixed pseudo-random coefficients ``[width, 2]`` in [1, 2^20), float64 (one column per prime)."""
    g = torch.Generator().manual_seed(0x5EED + salt)
    return torch.randint(1, 2**20, (width, 2), generator=g, dtype=torch.int64).to(torch.float64)


def _hash(words: Tensor, coeff: Tensor) -> Tensor:
    """``words [..., W] @ coeff [W, 2]`` modulo each prime -> ``[..., 2]`` int64.

    Exact: |word| <= 2^15 and coefficient < 2^20, so for W < 2^17 every partial sum is an
    integer below 2^52, which float64 (a BLAS matmul, the fast path) represents exactly.
    """
    if words.shape[-1] >= 2**17:
        raise ValueError(f"rows of {words.shape[-1]} words are too wide to hash exactly")
    return (words.to(torch.float64) @ coeff).to(torch.int64) % _primes()


def _primes() -> Tensor:
    return torch.tensor(_PRIMES, dtype=torch.int64)


def _combine(h: Tensor) -> Tensor:
    """``[..., 2]`` hash pair -> ``[...]`` int64 key (< 2^62)."""
    return h[..., 0] * (1 << 31) + h[..., 1]


@dataclass(frozen=True)
class _Rows:
    """Row ``i`` is scene ``scene[i]``'s base futures with agent ``slot[i]`` := ``table[rep[i]]`` (slot -1: none)."""

    base: PlannerInput  # K = 1
    table: Tensor  # [V, T, 2] replacements, base dtype
    scene: Tensor  # [R] long
    slot: Tensor  # [R] long
    rep: Tensor  # [R] long

    def futures(self, idx: Tensor) -> Tensor:
        """Materialised futures ``[len(idx), N, T, 2]`` of rows ``idx``."""
        fut = self.base.futures[self.scene[idx], :, 0]  # advanced indexing copies
        swap = (self.slot[idx] >= 0).nonzero().squeeze(1)
        fut[swap, self.slot[idx][swap]] = self.table[self.rep[idx][swap]]
        return fut

    def planner_input(self, idx: Tensor, width: int | None = None) -> PlannerInput:
        """Rows ``idx`` as one planner batch; ``width`` keeps only the first agent slots."""
        s = self.scene[idx]
        b = self.base
        w = slice(None) if width is None else slice(0, width)
        return PlannerInput(ego=b.ego[s], agents=b.agents[s, w], futures=self.futures(idx)[:, w, None],
                            mask=b.mask[s, w], road=b.road)

    def widths(self) -> Tensor:
        """[B] one past each scene's last valid agent slot (1 if it has none, 0 without slots)."""
        mask = self.base.mask
        if mask.shape[1] == 0:
            return torch.zeros(mask.shape[0], dtype=torch.int64)
        slots = torch.arange(1, mask.shape[1] + 1).expand_as(mask)
        return torch.where(mask, slots, torch.ones_like(slots)).amax(dim=1)

    def context_words(self) -> Tensor:
        """[B, Wc] words of everything but the futures."""
        b = self.base
        return torch.cat([_words(b.ego, 1), _words(b.agents, 1), _words(b.mask, 1)], dim=1)


def _row_keys(rows: _Rows) -> Tensor:
    """[R] int64 hash keys; equal inputs always get equal keys (exact modular arithmetic).

    ``key(row) = h_ctx(b) + sum_m g_m h(y_bm)`` modulo two primes, with ``h`` one hash of a
    ``[T, 2]`` future shared by all slots and ``g_m`` a random multiplier per agent slot;
    a row that swaps slot ``n`` for ``r`` is ``key(b) - g_n h(y_bn) + g_n h(r)``.
    """
    n = rows.base.mask.shape[1]
    primes = _primes()
    ctx = rows.context_words()
    h_ctx = _hash(ctx, _coefficients(ctx.shape[1], salt=1))  # [B, 2]
    fut = _words(rows.base.futures[:, :, 0], 2)  # [B, N, Wf]
    c_fut = _coefficients(fut.shape[-1], salt=2)
    g = torch.randint(1, _PRIMES[1], (n, 2), generator=torch.Generator().manual_seed(0x5EED + 3))
    h_slot = _hash(fut, c_fut) * g % primes  # [B, N, 2], each < 2^31 so the product stays < 2^62
    h_scene = (h_ctx + h_slot.sum(dim=1)) % primes  # [B, 2]
    keys = torch.empty(rows.scene.shape[0], dtype=torch.int64)
    for start in range(0, keys.shape[0], _HASH_CHUNK):
        i = torch.arange(start, min(keys.shape[0], start + _HASH_CHUNK))
        s, slot, rep = rows.scene[i], rows.slot[i], rows.rep[i]
        h = h_scene[s]
        swap = (slot >= 0).nonzero().squeeze(1)
        if swap.numel():
            ns = slot[swap]
            new = _hash(_words(rows.table[rep[swap]], 1), c_fut) * g[ns] % primes  # [S, 2]
            h[swap] = (h[swap] - h_slot[s[swap], ns] + new) % primes
        keys[i] = _combine(h)
    return keys


def _same_rows(rows: _Rows, ctx: Tensor, i: Tensor, j: Tensor) -> Tensor:
    """Bitwise equality of rows ``i`` and ``j`` (paired) -> [M] bool."""
    out = torch.zeros(i.shape[0], dtype=torch.bool)
    for start in range(0, i.shape[0], _HASH_CHUNK):
        c = torch.arange(start, min(i.shape[0], start + _HASH_CHUNK))
        a, b = i[c], j[c]
        same = (ctx[rows.scene[a]] == ctx[rows.scene[b]]).all(dim=1)
        # Same scene and slot: only the replacements can differ (the common case, O(T)).
        fast = (rows.scene[a] == rows.scene[b]) & (rows.slot[a] == rows.slot[b]) & (rows.slot[a] >= 0)
        f = fast.nonzero().squeeze(1)
        same[f] &= (_words(rows.table[rows.rep[a[f]]], 1) == _words(rows.table[rows.rep[b[f]]], 1)).all(dim=1)
        g = (~fast).nonzero().squeeze(1)
        if g.numel():
            same[g] &= (_words(rows.futures(a[g]), 1) == _words(rows.futures(b[g]), 1)).all(dim=1)
        out[c] = same
    return out


def _dedup(rows: _Rows) -> tuple[Tensor, Tensor]:
    """-> (group [R] of each row, representative row [G] of each group), verified bit for bit."""
    r = rows.scene.shape[0]
    keys = _row_keys(rows)
    uniq, group = torch.unique(keys, return_inverse=True)
    arange = torch.arange(r)
    first = torch.full((uniq.shape[0],), r, dtype=torch.int64).scatter_reduce(0, group, arange, "amin")
    rep_of = first[group]
    dup = (rep_of != arange).nonzero().squeeze(1)
    if dup.numel():
        ok = _same_rows(rows, rows.context_words(), dup, rep_of[dup])
        bad = dup[~ok]
        if bad.numel():  # hash collision: those rows become groups of their own
            group = group.clone()
            group[bad] = first.shape[0] + torch.arange(bad.shape[0])
            first = torch.cat([first, bad])
    return group, first


# --- engine ----------------------------------------------------------------------------------


@torch.no_grad()
def swap_controls(planner: Planner, base: PlannerInput, replacements: Tensor,
                  chunk_size: int = DEFAULT_CHUNK) -> CounterfactualResult:
    """Controls of ``base`` (K = 1 futures) and of ``base`` with agent ``n`` := ``replacements[:, n, k]``.

    Arguments:
        planner: a :class:`planners.base.Planner` (or a plain plugin object), a black box.
        base: the scenes, ``futures [B, N, 1, T, 2]``.
        replacements: ``[B, N, K, T, 2]`` alternative futures per agent (samples, or
            perturbations for finite differences).
        chunk_size: scenes per planner call.

    Masked agents, and valid agents with any non-finite replacement, get no rows.
    """
    b, n = base.mask.shape
    if base.futures.dim() != 5 or base.futures.shape[2] != 1:
        raise ValueError(f"base futures must be [B, N, 1, T, 2], got {tuple(base.futures.shape)}")
    if replacements.dim() != 5 or replacements.shape[:2] != (b, n) or replacements.shape[3:] != base.futures.shape[3:]:
        raise ValueError(f"replacements must be [B={b}, N={n}, K, T, 2] matching the base futures, "
                         f"got {tuple(replacements.shape)}")
    k = replacements.shape[2]
    finite = torch.isfinite(replacements).flatten(2).all(dim=-1)  # [B, N]
    evaluated = base.mask & finite
    nonfinite = base.mask & ~finite
    agent_b, agent_n = evaluated.nonzero(as_tuple=True)  # [V]
    v = agent_b.shape[0]
    table = replacements[agent_b, agent_n].to(base.futures.dtype).reshape(v * k, *replacements.shape[3:])
    arange_b = torch.arange(b)
    rows = _Rows(
        base=base,
        table=table,
        scene=torch.cat([arange_b, agent_b.repeat_interleave(k)]),
        slot=torch.cat([torch.full((b,), -1, dtype=torch.int64), agent_n.repeat_interleave(k)]),
        rep=torch.cat([torch.full((b,), -1, dtype=torch.int64), torch.arange(v * k)]),
    )
    group, reps = _dedup(rows)
    # Scenes with fewer agent slots in use are planned together, without their trailing padding.
    width = rows.widths()[rows.scene[reps]]
    order = torch.argsort(width, stable=True)
    ordered = reps[order]

    def chunk(idx: Tensor) -> PlannerInput:
        return rows.planner_input(ordered[idx], int(width[order[idx]].max()))

    u_sorted, calls = plan_in_chunks(planner, chunk, reps.shape[0], chunk_size)
    u_group = torch.empty_like(u_sorted)
    u_group[order] = u_sorted
    u_rows = u_group[group]
    u = u_rows[:b]
    u_cf = u[:, None, None].expand(b, n, k).clone()
    u_cf[agent_b, agent_n] = u_rows[b:].view(v, k)
    return CounterfactualResult(u=u, u_cf=u_cf, evaluated=evaluated, nonfinite=nonfinite, planner_calls=calls,
                                unique_rows=int(reps.shape[0]), total_rows=int(rows.scene.shape[0]))


def counterfactual_controls(planner: Planner, batch: SceneBatch, samples: Tensor,
                            chunk_size: int = DEFAULT_CHUNK) -> CounterfactualResult:
    """``u = pi(y)`` [B] and ``u_nk = pi(y with agent n := samples[:, n, k])`` [B, N, K].

    ``samples [B, N, K, T, 2]``; ``y`` = ``batch.agents_future``. Detached (no gradient).
    """
    return swap_controls(planner, batch.true_planner_input(), samples, chunk_size)


def counterfactual_weights(planner: Planner, batch: SceneBatch, samples: Tensor, reduce: Reduce = "max",
                           chunk_size: int = DEFAULT_CHUNK) -> Tensor:
    """``w_n = max_k |u - u_nk|`` (``reduce="max"``, cf_max) or the mean over ``k`` (cf_mean): [B, N]."""
    return counterfactual_controls(planner, batch, samples, chunk_size).weights(reduce)
