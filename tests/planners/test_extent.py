"""Agents with extent (issue 23): every registered planner sees a vehicle as a box, a pedestrian as a disc."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest
import torch

from capo.evaluate import road_spec
from capo.registry import PLANNERS, make_planner
from planners.base import NO_CONFLICT, PlannerInput, RoadSpec, conflict_gaps

DISC = RoadSpec()
# a highway: 5 m x 2 m vehicles, no disc around them
BOX = RoadSpec(lane_center=0.0, ego_length=5.0, ego_width=2.0, agent_radius=0.0, speed_limit=30.0, dt=0.1,
               agent_length=5.0, agent_width=2.0)


def one_agent(x: float, y: float, v_ego: float, road: RoadSpec, agent_speed: float = 0.0) -> PlannerInput:
    """One agent at (x, y) driving at ``agent_speed`` along x for 30 steps; the ego at x = 0."""
    steps = torch.arange(1, 31, dtype=torch.float32) * road.dt
    agents = torch.tensor([[[x, y]]])
    futures = agents[:, :, None, None, :].repeat(1, 1, 1, 30, 1)
    futures[..., 0] += agent_speed * steps
    return PlannerInput(ego=torch.tensor([[0.0, v_ego, 0.0]]), agents=agents, futures=futures,
                        mask=torch.ones(1, 1, dtype=torch.bool), road=road)


@pytest.mark.parametrize("name", PLANNERS.names())
@pytest.mark.parametrize("x, speed", [(35.0, 0.0), (60.0, 0.0), (30.0, 10.0)])
def test_a_box_plans_as_a_disc_at_its_rear_edge(name, x, speed):
    planner = make_planner(name)
    flat = replace(BOX, agent_length=0.0)
    box = planner.plan(one_agent(x, 0.0, 12.0, BOX, speed))
    rear = planner.plan(one_agent(x - 2.5, 0.0, 12.0, flat, speed))
    torch.testing.assert_close(box, rear, atol=1e-5, rtol=0)
    assert float(box) <= float(planner.plan(one_agent(x, 0.0, 12.0, flat, speed)))  # nearer: never less braking


@pytest.mark.parametrize("name", PLANNERS.names())
def test_a_vehicle_half_in_the_lane_conflicts_by_its_width(name):
    planner = make_planner(name)
    margin = planner.config.lateral_margin
    edge = 0.5 * BOX.ego_width + 0.5 * BOX.agent_width + margin  # the band's half width
    inside, outside = one_agent(25.0, edge - 0.05, 15.0, BOX), one_agent(25.0, edge + 0.05, 15.0, BOX)
    empty = replace(inside, mask=torch.zeros(1, 1, dtype=torch.bool))
    assert float(planner.plan(inside)) < float(planner.plan(empty)) - 0.1
    torch.testing.assert_close(planner.plan(outside), planner.plan(empty))
    # without its width, the same offset is outside the band
    narrow = replace(BOX, agent_width=0.0)
    torch.testing.assert_close(planner.plan(replace(inside, road=narrow)), planner.plan(empty))


def test_the_gap_is_to_the_rear_edge_and_never_negative():
    inp = one_agent(1.0, 0.0, 10.0, BOX)  # centre 1 m ahead of the bumper: the rear overlaps it
    gaps = conflict_gaps(inp, 0.0)
    assert float(gaps[0, 0, 0, 0]) == 0.0
    assert float(conflict_gaps(one_agent(12.0, 0.0, 10.0, BOX), 0.0)[0, 0, 0, 0]) == pytest.approx(9.5)
    behind = conflict_gaps(one_agent(-1.0, 0.0, 10.0, BOX), 0.0)  # centre behind the bumper: beside the ego
    assert float(behind[0, 0, 0, 0]) == NO_CONFLICT


def test_a_disc_world_is_unchanged_bit_for_bit():
    g = torch.Generator().manual_seed(0)
    agents = torch.rand(8, 5, 2, generator=g) * torch.tensor([60.0, 8.0])
    futures = agents[:, :, None, None, :] + torch.randn(8, 5, 3, 30, 2, generator=g).cumsum(3) * 0.1
    inp = PlannerInput(ego=torch.rand(8, 3, generator=g) * 10, agents=agents, futures=futures,
                       mask=torch.ones(8, 5, dtype=torch.bool), road=DISC)
    lo, hi = DISC.band(0.3)
    half = 0.5 * DISC.ego_width + DISC.agent_radius + 0.3
    assert (lo, hi) == (DISC.lane_center - half, DISC.lane_center + half)
    gaps = conflict_gaps(inp, 0.3)
    points = torch.cat([agents[:, :, None, None, :].expand(-1, -1, 3, 1, 2), futures], dim=3)
    raw = points[..., 0] - inp.ego[:, 0, None, None, None]
    valid = (points[..., 1] >= lo) & (points[..., 1] <= hi) & (raw >= 0)
    assert torch.equal(gaps, torch.where(valid, raw, torch.full_like(raw, NO_CONFLICT)))


@pytest.mark.parametrize("field", ["agent_length", "agent_width"])
@pytest.mark.parametrize("bad", [-1.0, math.nan, math.inf])
def test_road_refuses_an_extent_that_is_no_length(field, bad):
    with pytest.raises(ValueError, match=field):
        replace(BOX, **{field: bad})


def test_a_scenario_road_may_leave_the_extent_out():
    class Config:
        def road(self):
            return {"lane_center": 1.75, "ego_length": 4.5, "ego_width": 1.8, "agent_radius": 0.3,
                    "speed_limit": 20.0, "dt": 0.1}

    road = road_spec(Config())
    assert (road.agent_length, road.agent_width) == (0.0, 0.0)
