"""Contract tests over every registered planner (hostile inputs too), the Planner base and plugins, IDM analytics."""

from __future__ import annotations

import math
import pickle
from dataclasses import replace

import pytest
import torch

from capo.registry import PLANNERS, make_planner, planner_from_spec, register_planner
from planners.base import (
    NO_CONFLICT,
    Planner,
    PlannerInput,
    PlannerStats,
    PluginPlanner,
    RoadSpec,
    as_planner,
    closest_conflict,
)
from planners.idm import IDMConfig, IDMPlanner

ROAD = RoadSpec()
PLANNER_NAMES = PLANNERS.names()
BOUND = 10.0  # [m/s^2] a control beyond this is no car's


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
    assert isinstance(planner, Planner) and isinstance(planner.differentiable, bool)


def finite_bounded(u: torch.Tensor, b: int) -> bool:
    return u.shape == (b,) and bool(torch.isfinite(u).all()) and bool((u.abs() <= BOUND).all())


def test_hostile_inputs_give_finite_bounded_controls(planner):
    inp = scene(b=4, n=3, seed=3)
    empty = planner.plan(inp.index(slice(0, 0)))
    assert empty.shape == (0,) and empty.dtype == inp.futures.dtype
    nobody = PlannerInput(inp.ego, inp.agents[:, :0], inp.futures[:, :0], inp.mask[:, :0], ROAD)  # N = 0
    all_masked = replace(inp, mask=torch.zeros_like(inp.mask))
    reverse = replace(inp, ego=inp.ego * torch.tensor([1.0, -1.0, 1.0]))  # negative speed
    f64 = PlannerInput(inp.ego.double(), inp.agents.double(), inp.futures.double(), inp.mask, ROAD)
    for case in (nobody, all_masked, reverse, f64):
        assert finite_bounded(planner.plan(case), inp.batch_size)
    assert planner.plan(f64).dtype == torch.float64
    torch.testing.assert_close(planner.plan(f64).float(), planner.plan(inp), atol=1e-3, rtol=0)
    # NaN / inf in masked agents (padding) change nothing
    mask = inp.mask.clone()
    mask[:, -1] = False
    clean = replace(inp, mask=mask)
    for bad in (math.nan, math.inf, -math.inf):
        futures, agents = inp.futures.clone(), inp.agents.clone()
        futures[:, -1], agents[:, -1] = bad, bad
        dirty = PlannerInput(inp.ego, agents, futures, mask, ROAD)
        u = planner.plan(dirty)
        assert finite_bounded(u, inp.batch_size)
        torch.testing.assert_close(u, planner.plan(clean), atol=1e-5, rtol=0)
        assert finite_bounded(planner.plan_many(dirty), inp.batch_size)


def test_malformed_inputs_raise_a_clear_value_error(planner):
    inp = scene(b=3, n=2, seed=4)
    cases = {
        "ego": replace(inp, ego=inp.ego[:, :2]),  # [B, 2]
        "agents": replace(inp, agents=inp.agents[:, :, :1]),
        "futures": replace(inp, futures=inp.futures[:, :, 0]),  # [B, N, T, 2]
        "mask": replace(inp, mask=inp.mask.float()),  # float mask
    }
    cases["mask "] = replace(inp, mask=inp.mask[:, :1])
    cases["ego "] = replace(inp, ego=inp.ego.long())
    cases["futures "] = replace(inp, futures=inp.futures[:, :, :0])  # K = 0
    cases["agents "] = replace(inp, agents=inp.agents[:2])  # B differs
    for field, case in cases.items():
        for call in (planner.plan, planner.plan_many, planner.plan_report):
            with pytest.raises(ValueError, match=field.strip()):
                call(case)
    with pytest.raises(ValueError, match="road"):
        planner.plan(replace(inp, road=None))


def test_declared_capabilities_and_stats(planner):
    inp = scene(b=4, seed=5)
    planner.reset_stats()
    u = planner.plan(inp)
    torch.testing.assert_close(planner.plan_many(inp), u, atol=1e-5, rtol=0)
    report = planner.plan_report(inp)
    assert report.fallback.shape == (4,) and report.fallback.dtype == torch.bool
    planner.plan(inp.index(slice(0, 0)))
    stats = planner.stats()
    assert isinstance(stats, PlannerStats) and stats.calls == 4 and stats.problems == 12
    assert stats.wall_s > 0 and stats.ms_per_call > 0 and stats.internal_fallbacks == int(report.fallback.sum())
    planner.reset_stats()
    assert planner.stats().calls == 0
    spec = pickle.loads(pickle.dumps(planner.spec()))
    torch.testing.assert_close(planner_from_spec(spec).plan(inp), u, atol=1e-5, rtol=0)
    k1 = scene(b=3, k=1, seed=6)
    if planner.has_control_gradient:
        grad = planner.control_gradient(k1)
        assert grad.shape == k1.futures.shape and torch.isfinite(grad).all()
        assert planner.control_gradient(k1.index(slice(0, 0))).shape == (0, *k1.futures.shape[1:])
    else:
        with pytest.raises(NotImplementedError, match="control_gradient"):
            planner.control_gradient(k1)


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


# --- the Planner base and plain plugins --------------------------------------------------------


class _Brake:
    """A plain plugin: the documented minimum (differentiable and plan)."""

    differentiable = False

    def plan(self, inp: PlannerInput) -> torch.Tensor:
        return torch.full((inp.batch_size,), -1.0)


class _Capable(_Brake):
    """A plain plugin declaring the optional capabilities."""

    def __init__(self, decel: float = 1.0) -> None:
        self.decel = decel
        self.many = 0

    def plan(self, inp: PlannerInput) -> torch.Tensor:
        return torch.full((inp.batch_size,), -self.decel)

    def plan_many(self, inp: PlannerInput) -> torch.Tensor:
        self.many += 1
        return self.plan(inp)

    def control_gradient(self, inp: PlannerInput) -> torch.Tensor:
        return torch.ones_like(inp.futures)

    def spec(self) -> dict:
        return {"name": "capable", "config": {"decel": self.decel}}


def test_plain_plugin_is_wrapped_with_defaults():
    planner = as_planner(_Brake())
    assert isinstance(planner, PluginPlanner) and not planner.differentiable and not planner.has_control_gradient
    inp = scene(b=3)
    u = planner.plan(inp)
    assert u.shape == (3,) and u.dtype == inp.futures.dtype  # cast to the futures' dtype
    assert torch.equal(planner.plan_many(inp), u) and planner.stats().calls == 2
    with pytest.raises(NotImplementedError, match="no control_gradient"):
        planner.control_gradient(inp)
    with pytest.raises(NotImplementedError, match="spec"):
        planner.spec()
    assert as_planner(planner) is planner
    with pytest.raises(TypeError, match="plan"):
        as_planner(object())
    with pytest.raises(ValueError, match="ego"):  # validated before the plugin sees it
        planner.plan(replace(inp, ego=inp.ego[:, :2]))


def test_registered_plugin_with_capabilities():
    register_planner("capable", _Capable)
    register_planner("brake_plain", _Brake)
    try:
        planner = make_planner("capable", decel=2.0)
        assert isinstance(planner, Planner) and planner.has_control_gradient
        inp = scene(b=2, k=1)
        planner.plan_many(inp)
        assert planner.inner.many == 1 and float(planner.plan(inp)[0]) == -2.0
        assert torch.equal(planner.control_gradient(inp), torch.ones_like(inp.futures))
        assert planner.spec() == {"name": "capable", "config": {"decel": 2.0}}
        plain = make_planner("brake_plain")
        assert plain.spec() == {"name": "brake_plain", "config": {}}  # recorded by the registry
        assert float(planner_from_spec(plain.spec()).plan(inp)[0]) == -1.0
    finally:
        PLANNERS.unregister("capable")
        PLANNERS.unregister("brake_plain")


class _Failing(Planner):
    """Answers odd scenes with its own fallback."""

    def compute_plan(self, inp: PlannerInput) -> torch.Tensor:
        self.record(solves=inp.batch_size)
        self.record_fallbacks(torch.arange(1, inp.batch_size, 2))
        return torch.zeros(inp.batch_size)


def test_subclass_reports_fallbacks_and_safe_plan_flags_them():
    from capo.evaluate import safe_plan

    planner = _Failing()
    inp = scene(b=5)
    report = planner.plan_report(inp)
    assert report.fallback.tolist() == [False, True, False, True, False]
    stats = planner.stats()
    assert stats.solves == 5 and stats.internal_fallbacks == 2 and stats.calls == 1 and stats.problems == 5
    with pytest.raises(RuntimeError, match="inside compute_plan"):
        planner.record_fallbacks([0])
    with pytest.raises(KeyError, match="no field"):
        planner.record(iterations=1)
    safe = safe_plan(planner, inp, (-8.0, 2.0), -8.0)
    assert safe.fallback.tolist() == [False, True, False, True, False] and torch.equal(safe.control, torch.zeros(5))
    assert not planner.has_control_gradient


def test_mpc_failed_solve_is_reported_per_scene():
    if "mpc" not in PLANNER_NAMES:
        pytest.skip("no mpc")
    planner = make_planner("mpc", max_iter=1, eps_abs=1e-12, eps_rel=1e-12, polish=False)
    inp = static_agent(40.0, 15.0)
    stopped = replace(inp, ego=torch.tensor([[0.0, math.nan, 0.0]]))
    both = PlannerInput(*(torch.cat([getattr(inp, f), getattr(stopped, f)]) for f in ("ego", "agents", "futures",
                                                                                       "mask")), ROAD)
    report = planner.plan_report(both)
    assert report.fallback.tolist() == [True, True] and planner.stats().internal_fallbacks == 2
    assert planner.stats().solves == 1  # the NaN scene is not sent to OSQP


# --- the cruise speed (RoadSpec.cruise_speed) --------------------------------------------------


def mean_speed_on_empty_road(planner, road: RoadSpec, steps: int = 300) -> float:
    """Closed loop on an empty road from the limit (as the simulations start), speed capped at the limit: mean m/s."""
    x, v, a, total = 0.0, road.speed_limit, 0.0, 0.0
    agents, mask = torch.zeros(1, 1, 2), torch.zeros(1, 1, dtype=torch.bool)
    futures = torch.zeros(1, 1, 1, 30, 2)
    for _ in range(steps):
        u = float(planner.plan(PlannerInput(torch.tensor([[x, v, a]]), agents, futures, mask, road))[0])
        v_new = max(0.0, min(road.speed_limit, v + u * road.dt))
        a, x, total, v = (v_new - v) / road.dt, x + 0.5 * (v + v_new) * road.dt, total + 0.5 * (v + v_new), v_new
    return total / steps


def test_a_lower_cruise_speed_gives_a_lower_mean_speed_on_an_empty_road(planner):
    if not planner.honours_cruise_speed:
        pytest.skip(f"{type(planner).__name__} declares honours_cruise_speed = False")
    speeds = [mean_speed_on_empty_road(planner, replace(ROAD, cruise_speed=c)) for c in (8.0, 14.0)]
    speeds.append(mean_speed_on_empty_road(planner, ROAD))
    assert speeds[0] < speeds[1] < speeds[2], f"mean speeds at cruise 8, 14 m/s and the limit: {speeds}"
    assert speeds[0] < 8.0 + 0.5 * (ROAD.speed_limit - 8.0), "does not come down towards a cruise speed of 8 m/s"


def test_the_cruise_speed_at_the_limit_plans_what_the_unset_one_does(planner):
    inp = scene(b=6, seed=7)
    at_limit = replace(inp, road=replace(ROAD, cruise_speed=ROAD.speed_limit))
    assert torch.equal(planner.plan(at_limit), planner.plan(inp))


def test_builtins_honour_the_cruise_speed_and_plain_plugins_do_not_by_default():
    for name in ("idm", "stopper", "mpc"):
        assert make_planner(name).honours_cruise_speed
    assert not as_planner(_Brake()).honours_cruise_speed

    class _Cruising(_Brake):
        honours_cruise_speed = True

    assert as_planner(_Cruising()).honours_cruise_speed


@pytest.mark.parametrize("bad", [0.0, -1.0, ROAD.speed_limit + 0.1, math.nan])
def test_road_refuses_a_cruise_speed_outside_zero_to_the_limit(bad):
    with pytest.raises(ValueError, match="cruise_speed"):
        RoadSpec(cruise_speed=bad)
    assert RoadSpec().target_speed == ROAD.speed_limit and RoadSpec(cruise_speed=12).target_speed == 12.0


def test_the_stopper_slows_towards_a_cruise_speed_below_its_speed():
    stopper = make_planner("stopper")
    fast = replace(empty_road(15.0), road=replace(ROAD, cruise_speed=10.0))
    assert float(stopper.plan(fast)[0]) == -stopper.config.cruise_accel
    assert float(stopper.plan(replace(fast, road=ROAD))[0]) == stopper.config.cruise_accel  # below the limit
