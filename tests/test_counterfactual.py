"""Counterfactual engine: equal to a plain loop of single-scene planner calls, de-duplication, counters."""

from __future__ import annotations

import math

import pytest
import torch
from scenes import PLANNER_NAMES, ROAD, make_batch

import capo.counterfactual as cf
from capo.batch import SceneBatch
from capo.counterfactual import counterfactual_controls, counterfactual_weights
from capo.registry import make_planner
from planners.base import PlannerInput


def noisy_samples(batch: SceneBatch, k: int, scale: float = 0.6, seed: int = 1) -> torch.Tensor:
    """True futures plus a random walk: [B, N, K, T, 2]."""
    g = torch.Generator().manual_seed(seed)
    y = batch.agents_future
    walk = torch.randn(*y.shape[:2], k, *y.shape[2:], generator=g).cumsum(dim=3) * scale / math.sqrt(y.shape[2])
    return y[:, :, None] + walk


def loop_reference(planner, batch: SceneBatch, samples: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(u [B], u_cf [B, N, K]) from one planner call per scene and per counterfactual."""
    b, n, k = samples.shape[:3]
    y = batch.agents_future
    u = torch.zeros(b, dtype=torch.float64)
    u_cf = torch.zeros(b, n, k, dtype=torch.float64)

    def one(i: int, fut: torch.Tensor) -> float:
        inp = PlannerInput(batch.ego[i:i + 1], batch.agents_now[i:i + 1], fut[None, :, None], batch.mask[i:i + 1], ROAD)
        return float(planner.plan(inp)[0])

    for i in range(b):
        u[i] = one(i, y[i])
        for j in range(n):
            for s in range(k):
                if batch.mask[i, j] and torch.isfinite(samples[i, j]).all():
                    fut = y[i].clone()
                    fut[j] = samples[i, j, s]
                    u_cf[i, j, s] = one(i, fut)
                else:
                    u_cf[i, j, s] = u[i]
    return u, u_cf


def tricky_samples(batch: SceneBatch, k: int) -> torch.Tensor:
    """Noisy samples with duplicates, a sample equal to the true future and one NaN agent."""
    s = noisy_samples(batch, k)
    s[:, :, 1] = s[:, :, 0]  # duplicate samples
    s[:, 1, 2] = batch.agents_future[:, 1]  # a counterfactual equal to the true scene
    s[0, 0, 0, 3, 1] = float("nan")  # agent (0, 0) is skipped entirely
    return s


@pytest.mark.parametrize("name", PLANNER_NAMES)
def test_engine_equals_plain_loop(name: str) -> None:
    planner = make_planner(name)
    batch = make_batch()
    samples = tricky_samples(batch, k=4)
    res = counterfactual_controls(planner, batch, samples, chunk_size=7)
    res.validate()
    u, u_cf = loop_reference(make_planner(name), batch, samples)
    tol = 2e-3 if name == "mpc" else 1e-5  # the MPC's warm start differs between call orders
    torch.testing.assert_close(res.u.double(), u, atol=tol, rtol=0)
    torch.testing.assert_close(res.u_cf.double(), u_cf, atol=tol, rtol=0)
    expect_w = (u_cf - u[:, None, None]).abs()
    torch.testing.assert_close(res.weights("max").double(), expect_w.amax(-1), atol=tol, rtol=0)
    torch.testing.assert_close(counterfactual_weights(planner, batch, samples, "mean").double(), expect_w.mean(-1),
                               atol=tol, rtol=0)
    assert res.nonfinite[0, 0] and not res.evaluated[0, 0] and res.weights()[0, 0] == 0
    assert (res.weights()[~batch.mask] == 0).all()
    valid = int(res.evaluated.sum())
    assert res.total_rows == batch.batch_size + 4 * valid
    true_copies = int(res.evaluated[:, 1].sum())  # agent 1's sample 2 is its true future
    assert res.unique_rows <= res.total_rows - valid - true_copies  # duplicates and true copies collapse
    assert res.planner_calls == math.ceil(res.unique_rows / 7)


def test_some_weights_nonzero_for_idm() -> None:
    batch = make_batch()
    w = counterfactual_weights(make_planner("idm"), batch, noisy_samples(batch, 4))
    assert (w[:, 0] > 0).all()  # the crossing agent matters in every scene


def test_identical_samples_collapse() -> None:
    batch = make_batch()
    b, valid = batch.batch_size, int(batch.mask.sum())
    const = noisy_samples(batch, 1).expand(-1, -1, 10, -1, -1)  # K identical samples (constant velocity)
    res = counterfactual_controls(make_planner("idm"), batch, const)
    assert res.total_rows == b + 10 * valid
    assert res.unique_rows == b + valid
    truth = batch.agents_future[:, :, None].expand(-1, -1, 10, -1, -1)
    res = counterfactual_controls(make_planner("idm"), batch, truth)
    assert res.unique_rows == b and (res.weights() == 0).all()


def test_duplicate_scenes_collapse_across_the_batch() -> None:
    one = make_batch(b=1)
    batch = one.index(torch.zeros(3, dtype=torch.long))
    samples = noisy_samples(one, 3).expand(3, -1, -1, -1, -1)
    res = counterfactual_controls(make_planner("idm"), batch, samples)
    assert res.unique_rows == 1 + 3 * int(one.mask.sum())


def test_hash_collisions_are_caught(monkeypatch: pytest.MonkeyPatch) -> None:
    batch = make_batch()
    samples = tricky_samples(batch, k=3)
    honest = counterfactual_controls(make_planner("idm"), batch, samples)
    monkeypatch.setattr(cf, "_row_keys", lambda rows: torch.zeros(rows.scene.shape[0], dtype=torch.int64))
    collided = counterfactual_controls(make_planner("idm"), batch, samples)
    torch.testing.assert_close(collided.u_cf, honest.u_cf)
    assert honest.unique_rows <= collided.unique_rows <= collided.total_rows


class _CountingPlanner:
    """IDM with a ``plan_many`` fast path that records the scenes it is given."""

    differentiable = False

    def __init__(self) -> None:
        self.inner = make_planner("idm")
        self.sizes: list[int] = []

    def plan(self, inp: PlannerInput) -> torch.Tensor:
        raise AssertionError("plan_many should be preferred")

    def plan_many(self, inp: PlannerInput) -> torch.Tensor:
        assert inp.futures.shape[2] == 1  # the engine only ever plans K = 1 problems
        self.sizes.append(inp.batch_size)
        return self.inner.plan(inp)


def test_fast_path_chunks_and_masked_agents() -> None:
    batch = make_batch()
    batch = SceneBatch(**{**batch.__dict__, "mask": torch.zeros_like(batch.mask)})
    planner = _CountingPlanner()
    res = counterfactual_controls(planner, batch, noisy_samples(batch, 5), chunk_size=2)
    assert sum(planner.sizes) == res.unique_rows <= batch.batch_size  # no agent row at all
    assert max(planner.sizes) <= 2 and res.planner_calls == len(planner.sizes)
    assert (res.weights() == 0).all()


def test_no_agents() -> None:
    batch = make_batch(n=1)
    empty = SceneBatch(**{**batch.__dict__, "agents_past": batch.agents_past[:, :0], "mask": batch.mask[:, :0],
                          "agents_future": batch.agents_future[:, :0]})
    res = counterfactual_controls(make_planner("idm"), empty, torch.zeros(batch.batch_size, 0, 3, 8, 2))
    assert res.u.shape == (batch.batch_size,) and res.weights().shape == (batch.batch_size, 0)
