"""The IDM's moving-obstacle option: analytic cases (a standing agent, car-following equilibrium, a cut-in)."""

from __future__ import annotations

import math

import pytest
import torch

from planners.base import PlannerInput, RoadSpec
from planners.idm import IDMPlanner

BOX = RoadSpec(lane_center=0.0, ego_length=5.0, ego_width=2.0, agent_radius=0.0, speed_limit=30.0, dt=0.1,
               agent_length=5.0, agent_width=2.0)
T = 30


def lead(x0: float, y0: float, vx: float, vy: float, v_ego: float, x_ego: float = 0.0, road: RoadSpec = BOX,
         ) -> PlannerInput:
    """One agent at (x0, y0) moving at (vx, vy) for T steps; the ego's front at x_ego."""
    steps = torch.arange(1, T + 1, dtype=torch.float64)[:, None] * road.dt
    agents = torch.tensor([[[x0, y0]]], dtype=torch.float64)
    futures = (agents[:, :, None, None, :] + steps * torch.tensor([vx, vy], dtype=torch.float64))
    return PlannerInput(ego=torch.tensor([[x_ego, v_ego, 0.0]], dtype=torch.float64), agents=agents,
                        futures=futures, mask=torch.ones(1, 1, dtype=torch.bool), road=road)


def test_a_standing_agent_gives_the_papers_control():
    paper, moving = IDMPlanner(), IDMPlanner(moving_obstacles=True)
    for gap, v in ((20.0, 8.0), (45.0, 15.0), (80.0, 25.0)):
        inp = lead(gap + 2.5, 0.0, 0.0, 0.0, v)
        torch.testing.assert_close(moving.plan(inp), paper.plan(inp), atol=1e-9, rtol=0)


def test_it_follows_a_lead_at_the_idm_equilibrium_gap():
    planner = IDMPlanner(moving_obstacles=True)
    c = planner.config
    v_lead, x_lead, x, v = 15.0, 60.0, 0.0, 20.0
    for _ in range(1500):  # 150 s
        u = float(planner.plan(lead(x_lead, 0.0, v_lead, 0.0, v, x_ego=x))[0])
        v_new = max(0.0, v + u * BOX.dt)
        x += 0.5 * (v + v_new) * BOX.dt
        v = v_new
        x_lead += v_lead * BOX.dt
    # steady state: dv = 0, (s*/s)^2 = 1 - (v/v0)^delta with s* = s0 + v T
    expected = (c.min_gap + v_lead * c.time_headway) / math.sqrt(1.0 - (v_lead / BOX.speed_limit) ** c.delta)
    assert v == pytest.approx(v_lead, abs=0.02)
    assert x_lead - 2.5 - x == pytest.approx(expected, abs=0.1)
    # the paper's IDM keeps the gap it would need to stop for a standing car: far longer
    assert expected < 0.5 * (c.min_gap + v_lead * c.time_headway + v_lead ** 2 / (2 * math.sqrt(6.0)))


def test_a_cut_in_is_measured_where_it_enters_with_the_ego_carried_on():
    """A vehicle 4 m to the side moving over at 2 m/s enters the band (half width 2.3 m) at its 9th step."""
    planner = IDMPlanner(moving_obstacles=True)
    c = planner.config
    v, v_a, x0 = 20.0, 14.0, 40.0
    inp = lead(x0, 4.0, v_a, -2.0, v)
    band = 0.5 * BOX.ego_width + 0.5 * BOX.agent_width + c.lateral_margin
    tau = next(t for t in range(1, T + 1) if 4.0 - 2.0 * t * BOX.dt <= band)
    gap = x0 + v_a * tau * BOX.dt - 2.5 - v * tau * BOX.dt
    s_star = c.min_gap + v * c.time_headway + v * (v - v_a) / (2 * math.sqrt(c.max_accel * c.comfort_decel))
    expected = c.max_accel * (1 - (v / BOX.speed_limit) ** c.delta - (s_star / gap) ** 2)
    assert float(planner.plan(inp)[0]) == pytest.approx(max(expected, -c.max_brake), abs=1e-6)
    # nothing in the band: the free road
    away = lead(x0, 4.0, v_a, 0.0, v)
    assert float(planner.plan(away)[0]) == pytest.approx(c.max_accel * (1 - (v / BOX.speed_limit) ** c.delta))


def test_the_option_enters_the_spec_only_when_set():
    from capo.registry import planner_from_spec

    assert "moving_obstacles" not in IDMPlanner().spec()["config"]  # the committed stores' hashes stand
    spec = IDMPlanner(moving_obstacles=True).spec()
    assert spec["config"]["moving_obstacles"] is True
    assert planner_from_spec(spec).config.moving_obstacles is True
    assert planner_from_spec(IDMPlanner().spec()).config.moving_obstacles is False


def test_hostile_inputs_give_finite_controls_and_padding_changes_nothing():
    from dataclasses import replace

    g = torch.Generator().manual_seed(7)
    agents = torch.stack([torch.rand(5, 4, generator=g) * 60, torch.rand(5, 4, generator=g) * 8 - 4], dim=-1)
    steps = torch.arange(1, T + 1)[:, None] * BOX.dt
    futures = agents[:, :, None, None, :] + torch.randn(5, 4, 3, 1, 2, generator=g) * 5 * steps
    ego = torch.stack([torch.zeros(5), torch.rand(5, generator=g) * 30, torch.zeros(5)], dim=-1)
    inp = PlannerInput(ego, agents, futures, torch.rand(5, 4, generator=g) > 0.2, BOX)
    planner = IDMPlanner(moving_obstacles=True)
    assert torch.isfinite(planner.plan(inp)).all()
    assert planner.plan(replace(inp, mask=torch.zeros_like(inp.mask))).shape == (5,)
    mask = inp.mask.clone()
    mask[:, -1] = False
    futures, agents = inp.futures.clone(), inp.agents.clone()
    futures[:, -1], agents[:, -1] = math.nan, math.inf
    dirty = replace(inp, futures=futures, agents=agents, mask=mask)
    torch.testing.assert_close(planner.plan(dirty), planner.plan(replace(inp, mask=mask)))
    nobody = PlannerInput(inp.ego, inp.agents[:, :0], inp.futures[:, :0], inp.mask[:, :0], inp.road)
    assert torch.isfinite(planner.plan(nobody)).all()
