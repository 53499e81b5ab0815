"""MPC ``control_gradient`` (active-set KKT sensitivity): against central differences of ``plan``, zeros, fallbacks."""

from __future__ import annotations

import math
import pickle

import numpy as np
import torch

from planners.base import PlannerInput, RoadSpec
from planners.mpc import MPCPlanner

ROAD = RoadSpec()
T = 30
STEPS = np.arange(1, T + 1) * ROAD.dt
H = 1e-3  # [m] central-difference step


def scene(ego: list[float], agents: np.ndarray, futures: np.ndarray, mask: list[bool] | None = None) -> PlannerInput:
    """One scene: ``agents [N, 2]``, ``futures [N, K, T, 2]``."""
    n = agents.shape[0]
    return PlannerInput(
        torch.tensor([ego], dtype=torch.float64),
        torch.as_tensor(agents, dtype=torch.float64).reshape(1, n, 2),
        torch.as_tensor(futures, dtype=torch.float64).reshape(1, n, *futures.shape[1:]),
        torch.tensor([mask if mask is not None else [True] * n]),
        ROAD,
    )


def pad(s: PlannerInput, n: int, k: int) -> PlannerInput:
    """Pad to ``n`` agents (masked) and ``k`` samples (beside the lane: never in conflict)."""
    fut = s.futures
    if fut.shape[2] < k:
        extra = fut[:, :, :1].expand(-1, -1, k - fut.shape[2], -1, -1).clone()
        extra[..., 1] = 9.0
        fut = torch.cat([fut, extra], dim=2)
    m = n - fut.shape[1]
    b = s.batch_size
    return PlannerInput(
        s.ego,
        torch.cat([s.agents, torch.zeros(b, m, 2, dtype=s.agents.dtype)], dim=1),
        torch.cat([fut, torch.zeros(b, m, *fut.shape[2:], dtype=fut.dtype)], dim=1),
        torch.cat([s.mask, torch.zeros(b, m, dtype=torch.bool)], dim=1),
        ROAD,
    )


def cat(scenes: list[PlannerInput]) -> PlannerInput:
    n = max(s.futures.shape[1] for s in scenes)
    k = max(s.futures.shape[2] for s in scenes)
    scenes = [pad(s, n, k) for s in scenes]
    fields = ("ego", "agents", "futures", "mask")
    return PlannerInput(*(torch.cat([getattr(s, f) for s in scenes]) for f in fields), ROAD)


def in_lane(x0: float, vx: float, k: int, rng: np.random.Generator, jitter: float = 0.03) -> np.ndarray:
    """``[K, T, 2]``: an agent in the ego lane at ``vx`` (< 0: towards the ego), samples 0.5 m apart, jittered."""
    x = x0 + 0.5 * np.arange(k)[:, None] + vx * STEPS + rng.normal(0.0, jitter, (k, T))
    y = ROAD.lane_center + rng.normal(0.0, 0.1, (k, T))
    return np.stack([x, y], axis=-1)


def active_scenes() -> list[PlannerInput]:
    """Six scenes whose stop rows bind (the gradient is nonzero), one of them on several rows."""
    rng = np.random.default_rng(0)
    out = []
    for x0, v, vx, a in [(40.0, 17.0, -1.0, -1.5), (50.0, 19.0, -1.5, 0.0), (55.0, 19.0, -3.0, -0.5)]:
        # a slow agent in the lane 30-60 m ahead, two samples, plus one beside the lane (never in conflict)
        fut = np.stack([in_lane(x0, vx, 2, rng), np.tile([[[x0 - 10.0, 7.0]]], (2, T, 1))])
        out.append(scene([0.0, v, a], np.array([[x0, 1.75], [x0 - 10.0, 7.0]]), fut))
    # a head-on agent: several stop rows bind, each attained by its own future point
    out.append(scene([0.0, 18.0, -1.2], np.array([[38.1, 1.75]]), in_lane(37.1, -5.5, 1, rng)[None]))
    # two agents in the lane: which one (and which sample) is closest changes along the horizon
    fut = np.stack([in_lane(40.0, -0.2, 3, rng, 0.3), in_lane(42.0, -2.0, 3, rng, 0.3)])
    out.append(scene([0.0, 16.0, 0.0], np.array([[40.0, 1.75], [42.0, 1.75]]), fut))
    # a pedestrian stepping into the lane 25 m ahead at 12 m/s (its current position is beside the lane)
    y = -2.0 + 1.5 * STEPS
    fut = np.stack([25.0 + rng.normal(0.0, 0.03, T), y], axis=-1)[None, None]
    out.append(scene([0.0, 12.0, 0.0], np.array([[25.0, -2.0]]), fut))
    return out


def central_difference(planner: MPCPlanner, inp: PlannerInput, index: tuple[int, ...]) -> float:
    """``d plan / d futures[index]`` by central differences of step ``H``."""
    vals = []
    for step in (H, -H):
        fut = inp.futures.clone()
        fut[index] += step
        vals.append(float(planner.plan(PlannerInput(inp.ego, inp.agents, fut, inp.mask, inp.road))[index[0]]))
    return (vals[0] - vals[1]) / (2.0 * H)


def test_adjoint_matches_central_differences_on_active_stop_rows() -> None:
    batch = cat(active_scenes())
    scenes = [batch.index(slice(b, b + 1)) for b in range(batch.batch_size)]
    planner = MPCPlanner()
    grad = planner.control_gradient(batch)
    assert planner.stats().solves == len(scenes) and planner.stats().gradient_fallbacks == 0
    rng = np.random.default_rng(1)
    most = 0
    for b, s in enumerate(scenes):
        g = grad[b : b + 1]
        nonzero = [tuple(i) for i in torch.nonzero(g.abs() > 1e-6).tolist()]
        assert nonzero, f"scene {b}: no stop row binds"
        assert all(i[-1] == 0 for i in nonzero)  # only x coordinates
        most = max(most, len(nonzero))
        zeros = [tuple(int(rng.integers(d)) for d in g.shape[1:-1]) + (int(rng.integers(2)),) for _ in range(4)]
        for index in nonzero + [(0,) + z for z in zeros]:
            fd = central_difference(planner, s, index)
            assert abs(fd - float(g[index])) <= 1e-3 + 1e-2 * abs(fd), (b, index, fd, float(g[index]))
    assert most >= 3  # the chaining through several rows is exercised
    assert planner.stats().internal_fallbacks == 0 and planner.stats().gradient_fallbacks == 0


def test_matches_central_differences_where_osqp_adjoint_does_not() -> None:
    """A walker crossing into the lane ahead of a fast ego: OSQP's own adjoint gives 0.53 here, not 4."""
    start = np.array([27.4485461069877, 3.311572138306407])
    walk = start + STEPS[:, None] * np.array([-0.134989738539808, -0.6597043211746056])
    inp = scene([-1.027992766242714, 20.314563418181603, 2.6900508878232436], start[None], walk[None, None])
    planner = MPCPlanner()
    grad = planner.control_gradient(inp)
    index = (0, 0, 0, 26, 0)  # the future point attaining the binding D'_t
    assert torch.equal(torch.nonzero(grad.abs() > 1e-6), torch.tensor([index]))
    fd = central_difference(planner, inp, index)
    assert abs(fd - 4.0) < 1e-4 and abs(float(grad[index]) - fd) < 1e-4


def test_no_binding_constraint_gives_zero_gradient() -> None:
    planner = MPCPlanner()
    beside = scene([0.0, 15.0, 0.0], np.array([[20.0, 9.0]]), np.tile([[[[20.0, 9.0]]]], (1, 1, T, 1)))
    far = scene([0.0, 15.0, 0.0], np.array([[900.0, 1.75]]), in_lane(900.0, 0.0, 2, np.random.default_rng(2))[None])
    behind = scene([0.0, 15.0, 0.0], np.array([[-20.0, 1.75]]), in_lane(-20.0, 1.0, 1, np.random.default_rng(3))[None])
    none = PlannerInput(
        torch.tensor([[0.0, 15.0, 0.0]]), torch.zeros(1, 0, 2), torch.zeros(1, 0, 1, T, 2),
        torch.zeros(1, 0, dtype=torch.bool), ROAD,
    )  # fmt: skip
    batch = cat([beside, far, behind])
    grad = planner.control_gradient(batch)
    assert grad.shape == batch.futures.shape and torch.equal(grad, torch.zeros_like(grad))
    for s in [beside, far, behind]:  # the planner agrees: a small move changes nothing
        for index in [(0, 0, 0, 5, 0), (0, 0, 0, T - 1, 0), (0, 0, 0, 12, 1)]:
            assert abs(central_difference(planner, s, index)) < 1e-6
    assert planner.control_gradient(none).shape == (1, 0, 1, T, 2)
    assert planner.stats().gradient_fallbacks == 0


def test_masked_and_non_conflicting_agents_get_zero_gradient() -> None:
    rng = np.random.default_rng(4)
    agents = np.array([[50.0, 1.75], [40.0, 1.75], [15.0, 6.0]])
    fut = np.stack([in_lane(50.0, -1.0, 2, rng), in_lane(40.0, -1.0, 2, rng), np.tile([[[15.0, 6.0]]], (2, T, 1))])
    masked = scene([0.0, 16.0, 0.0], agents, fut, [True, False, True])  # the closest one is masked
    planner = MPCPlanner()
    grad = planner.control_gradient(masked)[0]
    assert grad[0].abs().max() > 1e-3  # the valid agent in the lane gets the gradient
    assert torch.equal(grad[1:], torch.zeros_like(grad[1:]))
    assert torch.equal(grad[..., 1], torch.zeros_like(grad[..., 1]))  # y: zero almost everywhere
    unmasked = planner.control_gradient(scene([0.0, 16.0, 0.0], agents, fut))[0]
    assert unmasked[1].abs().max() > 1e-3 and torch.equal(unmasked[0], torch.zeros_like(unmasked[0]))


def test_shape_dtype_fallbacks_and_batching() -> None:
    batch = cat(active_scenes())
    scenes = [batch.index(slice(b, b + 1)) for b in range(batch.batch_size)]
    planner = MPCPlanner()
    grad = planner.control_gradient(batch)
    f32 = PlannerInput(batch.ego.float(), batch.agents.float(), batch.futures.float(), batch.mask, ROAD)
    g32 = planner.control_gradient(f32)
    assert g32.dtype == torch.float32 and g32.shape == f32.futures.shape and torch.isfinite(g32).all()
    torch.testing.assert_close(g32.double(), grad, atol=1e-4, rtol=1e-3)
    alone = torch.cat([MPCPlanner().control_gradient(s) for s in scenes])  # batching, warm start: no effect
    torch.testing.assert_close(grad, alone, atol=1e-7, rtol=1e-6)
    torch.testing.assert_close(MPCPlanner(condensed=True).control_gradient(batch), grad, atol=1e-5, rtol=1e-4)
    plain = MPCPlanner()
    accel = plain.plan(batch)
    plain.control_gradient(batch)
    assert torch.equal(plain.plan(batch), accel)  # plan is unchanged by gradient calls
    stats = plain.stats()
    # the second plan is answered from the memo; the gradient always solves (it needs the iterate)
    assert stats.solves == 2 * len(scenes) and stats.memo_hits == len(scenes)
    assert stats.internal_fallbacks == 0 and stats.gradient_fallbacks == 0

    assert planner.control_gradient(batch.index(slice(0, 0))).shape == (0, *batch.futures.shape[1:])
    bad = PlannerInput(batch.ego.clone(), batch.agents, batch.futures, batch.mask, ROAD)
    bad.ego[1, 1] = math.nan
    before = planner.stats().gradient_fallbacks
    g = planner.control_gradient(bad)
    assert planner.stats().gradient_fallbacks == before + 1 and torch.equal(g[1], torch.zeros_like(g[1]))
    torch.testing.assert_close(g[[0, 2, 3, 4, 5]], grad[[0, 2, 3, 4, 5]], atol=1e-7, rtol=1e-6)
    assert not torch.isnan(g).any()

    failing = MPCPlanner(max_iter=1, eps_abs=1e-12, eps_rel=1e-12, polish=False)  # every solve fails
    g = failing.control_gradient(batch)
    assert torch.equal(g, torch.zeros_like(g))
    stats = failing.stats()
    assert stats.gradient_fallbacks == len(scenes) and stats.solves == len(scenes) and stats.internal_fallbacks == 0
    clone = pickle.loads(pickle.dumps(failing))  # rebuilt from its config: statistics start at 0
    assert clone.config == failing.config and clone.stats().gradient_fallbacks == 0
