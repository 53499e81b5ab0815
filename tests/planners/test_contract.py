"""Contract tests over every registered planner, plus the IDM analytic case."""

from __future__ import annotations

import math

import pytest
import torch

from capo.registry import PLANNERS, make_planner
from planners.base import NO_CONFLICT, PlannerInput, RoadSpec, closest_conflict
from planners.idm import IDMConfig, IDMPlanner

ROAD = RoadSpec()
PLANNER_NAMES = PLANNERS.names()


def scene(b: int = 6, n: int = 4, k: int = 3, t: int = 30, seed: int = 0) -> PlannerInput:
    """Random valid scenes: agents on sidewalks and in the road, some masked."""
    g = torch.Generator().manual_seed(seed)
    ego = torch.stack([torch.rand(b, generator=g) * 50, torch.rand(b, generator=g) * ROAD.speed_limit,
                       torch.randn(b, generator=g)], dim=-1)
    agents = torch.stack([ego[:, 0:1] + torch.rand(b, n, generator=g) * 60 - 5,
                          torch.rand(b, n, generator=g) * 14 - 4], dim=-1)
    steps = torch.arange(1, t + 1) * ROAD.dt
    vel = torch.randn(b, n, k, 1, 2, generator=g) * 1.5
    futures = agents[:, :, None, None, :] + vel * steps[:, None]
    mask = torch.rand(b, n, generator=g) > 0.25
    return PlannerInput(ego=ego, agents=agents, futures=futures, mask=mask, road=ROAD)


def static_agent(gap: float, v: float) -> PlannerInput:
    """One agent standing in the middle of the ego lane ``gap`` metres ahead."""
    ego = torch.tensor([[0.0, v, 0.0]])
    agents = torch.tensor([[[gap, ROAD.lane_center]]])
    futures = agents[:, :, None, None, :].expand(1, 1, 1, 30, 2).clone()
    return PlannerInput(ego=ego, agents=agents, futures=futures, mask=torch.ones(1, 1, dtype=torch.bool), road=ROAD)


def empty_road(v: float) -> PlannerInput:
    inp = static_agent(30.0, v)
    return PlannerInput(inp.ego, inp.agents, inp.futures, torch.zeros(1, 1, dtype=torch.bool), ROAD)


def rollout(planner, inp: PlannerInput, steps: int) -> tuple[float, float, float]:
    """Closed loop against a static scene; returns (final gap, final speed, min gap)."""
    x, v, a = 0.0, float(inp.ego[0, 1]), 0.0
    target = float(inp.agents[0, 0, 0])
    min_gap = math.inf
    for _ in range(steps):
        ego = torch.tensor([[x, v, a]])
        u = float(planner.plan(PlannerInput(ego, inp.agents, inp.futures, inp.mask, ROAD))[0])
        v_new = max(0.0, min(ROAD.speed_limit, v + u * ROAD.dt))
        a = (v_new - v) / ROAD.dt
        x += 0.5 * (v + v_new) * ROAD.dt
        v = v_new
        min_gap = min(min_gap, target - x)
    return target - x, v, min_gap


@pytest.fixture(params=PLANNER_NAMES)
def planner(request):
    return make_planner(request.param)


def test_every_builtin_is_registered():
    assert {"idm", "stopper", "mpc"} <= set(PLANNER_NAMES)


def test_shape_dtype_and_finite(planner):
    inp = scene()
    u = planner.plan(inp)
    assert u.shape == (inp.batch_size,)
    assert u.dtype == inp.futures.dtype
    assert torch.isfinite(u).all()
    assert isinstance(type(planner).differentiable, bool)


def test_batch_consistency(planner):
    inp = scene(b=5, seed=1)
    together = planner.plan(inp)
    alone = torch.stack([planner.plan(inp.index(slice(i, i + 1)))[0] for i in range(inp.batch_size)])
    torch.testing.assert_close(together, alone, atol=1e-4, rtol=0)


def test_no_nan_on_edge_inputs(planner):
    inp = scene(b=3, n=2, seed=2)
    stopped = PlannerInput(inp.ego * torch.tensor([1.0, 0.0, 0.0]), inp.agents, inp.futures, inp.mask, ROAD)
    nobody = PlannerInput(inp.ego, inp.agents, inp.futures, torch.zeros_like(inp.mask), ROAD)
    on_bumper = static_agent(0.0, 10.0)
    for case in (stopped, nobody, on_bumper):
        assert torch.isfinite(planner.plan(case)).all()


def test_stops_before_static_pedestrian(planner):
    gap, v, min_gap = rollout(planner, static_agent(60.0, ROAD.speed_limit), steps=150)
    assert v < 0.05, f"still moving at {v:.2f} m/s"
    assert min_gap > 0.3 + ROAD.agent_radius * 0, f"came within {min_gap:.2f} m of the pedestrian"


def test_drives_at_speed_limit_on_empty_road(planner):
    _, v, _ = rollout(planner, empty_road(12.0), steps=200)
    assert abs(v - ROAD.speed_limit) < 0.5


def test_idm_equilibrium_gap_is_min_gap():
    """At rest in front of a static obstacle IDM settles where s = s0 (zero acceleration)."""
    cfg = IDMConfig()
    planner = IDMPlanner(cfg)
    gap, v, _ = rollout(planner, static_agent(40.0, 10.0), steps=600)
    assert v < 1e-3
    assert gap == pytest.approx(cfg.min_gap, abs=0.15)
    # And the analytic acceleration at rest: a = a_max (1 - (s0 / s)^2).
    u = planner.plan(static_agent(4.0, 0.0))
    assert float(u) == pytest.approx(cfg.max_accel * (1 - (cfg.min_gap / 4.0) ** 2), rel=1e-6)


def test_idm_free_road_formula():
    cfg = IDMConfig()
    u = IDMPlanner(cfg).plan(empty_road(10.0))
    assert float(u) == pytest.approx(cfg.max_accel * (1 - (10.0 / ROAD.speed_limit) ** cfg.delta), rel=1e-6)


def test_idm_gradient_reaches_closest_conflict():
    inp = static_agent(25.0, 5.0)
    approaching = inp.futures - torch.arange(1, 31)[:, None] * torch.tensor([0.1, 0.0])  # walks towards the ego
    futures = approaching.clone().requires_grad_(True)
    u = IDMPlanner().plan(PlannerInput(inp.ego, inp.agents, futures, inp.mask, ROAD))
    u.sum().backward()
    assert futures.grad is not None and futures.grad[..., 0].abs().sum() > 0
    assert torch.isfinite(futures.grad).all()


def test_conflict_ignores_agents_beside_or_behind():
    inp = static_agent(-2.0, 10.0)  # beside the ego
    assert float(closest_conflict(inp, 0.3)) == NO_CONFLICT
    sidewalk = PlannerInput(inp.ego, torch.tensor([[[10.0, -2.0]]]),
                            torch.tensor([[[10.0, -2.0]]])[:, :, None, None].expand(1, 1, 1, 30, 2), inp.mask, ROAD)
    assert float(closest_conflict(sidewalk, 0.3)) == NO_CONFLICT
