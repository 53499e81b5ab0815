"""The pedestrian model and the batched simulation."""

from __future__ import annotations

from dataclasses import replace

import torch

from scenarios.jaywalk import COLLISION, CROSS_MODE, JaywalkSim, PedestrianState, jaywalk_config, sample_futures, step
from scenarios.noise import CounterNoise, GeneratorNoise

CFG = jaywalk_config("train", version=1)  # version 1's pedestrian model (version 2: test_jaywalk_v2.py)
GEO = CFG.geometry


def run(sim: JaywalkSim, steps: int) -> None:
    for _ in range(steps):
        sim.step(torch.zeros(sim.n))


def test_counter_noise_is_batch_independent():
    a = CounterNoise(torch.tensor([5, 7, 9]), step=3).uniform(1, (4,))
    b = CounterNoise(torch.tensor([7]), step=3).uniform(1, (4,))
    torch.testing.assert_close(a[1], b[0])
    u = CounterNoise(torch.arange(200), step=0).uniform(0, (50,))
    assert 0.0 < float(u.min()) and float(u.max()) < 1.0
    assert abs(float(u.mean()) - 0.5) < 0.01


def test_episode_does_not_depend_on_batch_composition():
    together = JaywalkSim(CFG, [11, 12, 13])
    alone = JaywalkSim(CFG, [12])
    run(together, 40)
    run(alone, 40)
    torch.testing.assert_close(together.peds.pos[1], alone.peds.pos[0])


def test_oracle_is_the_simulation_step():
    """K = 1, one step of the oracle equals one call of ``step`` with the same generator stream."""
    sim = JaywalkSim(CFG, [1, 2])
    state = sim.peds
    g1, g2 = torch.Generator().manual_seed(4), torch.Generator().manual_seed(4)
    oracle = sample_futures(state, GEO, CFG.pedestrians, k=1, horizon=1, generator=g1)
    direct = step(state, GEO, CFG.pedestrians, GeneratorNoise(2, g2))
    torch.testing.assert_close(oracle[:, :, 0, 0], direct.pos)


def test_walkers_stay_on_sidewalks_and_crossers_go_straight_at_2mps():
    peds = replace(CFG.pedestrians, cross_rate=0.05)
    sim = JaywalkSim(replace(CFG, pedestrians=peds), list(range(8)))
    saw_crossing = False
    for _ in range(80):
        run(sim, 1)
        s = sim.peds
        walking = s.mode == 0
        y = s.pos[..., 1]
        on_sidewalk = (y <= GEO.y_curb_right) | (y >= GEO.y_curb_left)
        assert on_sidewalk[walking].all()
        crossing = s.mode == CROSS_MODE
        if crossing.any():
            saw_crossing = True
            v = s.vel[crossing]
            moving = v.norm(dim=-1) > 0  # a crosser may wait beside the ego
            # Straight across (vx = 0), or, blocked in front of the ego's bumper, round its front (vy = 0).
            v = v[moving]
            assert ((v[:, 0] == 0) | (v[:, 1] == 0)).all()
            torch.testing.assert_close(v.norm(dim=-1), torch.full_like(v[:, 0], peds.cross_speed))
    assert saw_crossing


def test_test_configuration_crosses_more():
    def crossings(cfg) -> int:
        sim = JaywalkSim(cfg, list(range(64)))
        count = 0
        for _ in range(60):
            before = sim.peds.mode.clone()
            run(sim, 1)
            count += int(((sim.peds.mode == CROSS_MODE) & (before != CROSS_MODE)).sum())
        return count

    assert jaywalk_config("test", version=1).pedestrians.cross_rate > CFG.pedestrians.cross_rate
    assert crossings(jaywalk_config("test", version=1)) > 1.5 * crossings(CFG)
    assert crossings(jaywalk_config("test")) > 1.5 * crossings(jaywalk_config("train"))  # version 2 too


def test_collision_geometry():
    sim = JaywalkSim(CFG, [0])
    lo, hi = GEO.ego_band
    r = GEO.pedestrian_radius
    x = torch.tensor([50.0])
    touching = torch.tensor([[[50.0 + r * 0.9, 0.5 * (lo + hi)]]])
    clear_ahead = torch.tensor([[[50.0 + r * 1.1, 0.5 * (lo + hi)]]])
    beside = torch.tensor([[[48.0, hi + r * 0.9]]])
    clear_beside = torch.tensor([[[48.0, hi + r * 1.1]]])
    assert sim.collisions(x, touching).item() and sim.collisions(x, beside).item()
    assert not sim.collisions(x, clear_ahead).item() and not sim.collisions(x, clear_beside).item()


def test_outcomes_success_and_collision():
    sim = JaywalkSim(CFG, [0, 1])
    run(sim, 120)  # 20 m/s x 12 s > 200 m
    assert set(sim.outcome.tolist()) <= {1, COLLISION}
    assert (sim.x >= GEO.route_length).any() or (sim.outcome == COLLISION).all()


def test_state_select_and_repeat():
    s = JaywalkSim(CFG, [0, 1, 2]).peds
    assert isinstance(s.select(torch.tensor([2])), PedestrianState)
    assert s.repeat(4).pos.shape == (12, CFG.pedestrians.n_pedestrians, 2)
    torch.testing.assert_close(s.repeat(4).pos[4:8], s.pos[1:2].expand(4, -1, -1))


def test_crosser_blocked_in_front_of_the_bumper_walks_round_it():
    """A crosser stopped just ahead of a standing ego walks round it instead of waiting forever (deadlock)."""
    sim = JaywalkSim(CFG, [3])
    sim.x[:] = 80.0
    sim.v[:] = 0.0
    s = sim.peds
    s.pos[0, 0] = torch.tensor([80.33, -0.10])  # at the curb, 0.33 m ahead of the front bumper
    s.mode[0, 0], s.side[0, 0] = CROSS_MODE, 1  # crossing to the left sidewalk
    s.pos[0, 1:, 0] = -1.0e3  # everybody else far away
    for _ in range(35):  # 3.5 s: round the bumper (~0.3 s), then across, not yet arrived
        run(sim, 1)
    assert float(sim.peds.pos[0, 0, 1]) > GEO.ego_band[1] + GEO.pedestrian_radius  # it has crossed in front
    assert float(sim.peds.pos[0, 0, 0]) >= 80.0 + CFG.pedestrian_clearance  # ... once clear of the bumper
    assert sim.outcome[0].item() == 0  # running, no collision
