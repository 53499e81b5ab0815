"""Jaywalk version 2: announced crossings, the hidden intent the oracle knows, no freezing ahead of the bumper."""

from __future__ import annotations

from dataclasses import replace

import pytest
import torch

from scenarios.jaywalk import jaywalk_config
from scenarios.jaywalk.pedestrians import APPROACH, CROSS, LOITER, WAIT, WALK, IntentPedestrianConfig, sample_futures
from scenarios.jaywalk.sim import JaywalkConfig, JaywalkV2Config

DT = 0.1


def _config(**intent: float) -> JaywalkV2Config:
    """Version 2 with many crossing decisions (so a short run sees some) and the given intent fields."""
    cfg = jaywalk_config("test", version=2)
    peds = replace(cfg.pedestrians, cross_rate=0.05, intent=replace(cfg.pedestrians.intent, **intent))
    return replace(cfg, pedestrians=peds)


def _run(cfg: JaywalkConfig, steps: int, episodes: int = 8) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Modes [S, E, M], positions [S, E, M, 2] and velocities [S, E, M, 2] of an ego-free world over ``steps``."""
    sim = cfg.simulation(list(range(episodes)))
    sim.x = torch.full((episodes,), -1000.0)  # the ego far behind: no pedestrian meets it
    modes, pos, vel = [], [], []
    for _ in range(steps):
        sim.step_world()
        modes.append(sim.peds.mode.clone())
        pos.append(sim.peds.pos.clone())
        vel.append(sim.peds.vel.clone())
    return torch.stack(modes), torch.stack(pos), torch.stack(vel)


def test_version_2_is_selectable_and_version_1_is_unchanged():
    assert type(jaywalk_config("test", version=2)) is JaywalkV2Config
    assert JaywalkV2Config.scenario_version == 2 and JaywalkConfig.scenario_version == 1
    v1 = jaywalk_config("test", version=1)
    assert type(v1) is JaywalkConfig and not isinstance(v1.pedestrians, IntentPedestrianConfig)
    with pytest.raises(ValueError, match="versions 1, 2"):
        jaywalk_config("test", version=3)


def test_announced_crossers_walk_to_the_kerb_wait_then_cross():
    cfg = _config(announce_share=1.0, balk_chance=0.0)
    geo, intent = cfg.geometry, cfg.pedestrians.intent
    modes, pos, vel = _run(cfg, 300)
    started = (modes[1:] == WAIT) & (modes[:-1] != WAIT)  # [S-1, E, M]: arrivals at the kerb
    assert started.sum() >= 10
    kerbs = {geo.y_curb_right - geo.pedestrian_radius, geo.y_curb_left + geo.pedestrian_radius}
    checked = 0
    for s, e, m in started.nonzero().tolist():
        s += 1
        y = float(pos[s, e, m, 1])
        assert min(abs(y - k) for k in kerbs) < 1e-4  # it stands on the kerb
        after = modes[s:, e, m]
        if not (after != WAIT).any():
            continue  # still waiting when the run ends
        wait_steps = int((after != WAIT).nonzero()[0])
        assert intent.wait_min - DT - 1e-6 <= wait_steps * DT <= intent.wait_max + DT + 1e-6
        assert torch.all(vel[s + 1:s + wait_steps, e, m] == 0)  # standing still (step s is its last stride)
        assert int(after[wait_steps]) == CROSS  # then it crosses, towards the road
        into_road = 1.0 if y < 1.0 else -1.0
        assert float(vel[s + wait_steps, e, m, 1]) == pytest.approx(into_road * cfg.pedestrians.cross_speed)
        checked += 1
    assert checked >= 5
    # Every announced crossing went through APPROACH first; the only sudden crossings are version 1's.
    assert ((modes[1:] == APPROACH) & (modes[:-1] == WALK)).sum() >= started.sum()


def test_balkers_wait_at_the_kerb_then_walk_on():
    cfg = _config(announce_share=1.0, balk_chance=1.0)
    modes, _, _ = _run(cfg, 300)
    assert (modes == LOITER).any()
    assert not (modes == WAIT).any()
    assert not ((modes[1:] == CROSS) & (modes[:-1] == LOITER)).any()
    assert ((modes[1:] == WALK) & (modes[:-1] == LOITER)).any()


def test_sudden_crossings_only_with_announce_share_zero():
    modes, _, _ = _run(_config(announce_share=0.0), 200)
    assert not (modes == APPROACH).any()
    assert (modes == CROSS).any()


def test_the_oracle_knows_a_waiting_pedestrians_crossing():
    """A pedestrian waiting at the kerb crosses when its hidden timer runs out; the oracle (one sample)
    predicts that future exactly, constant velocity predicts it standing still."""
    cfg = _config(announce_share=1.0, balk_chance=0.0)
    sim = cfg.simulation(list(range(8)))
    sim.x = torch.full((8,), -1000.0)
    for _ in range(400):
        sim.step_world()
        waiting = (sim.peds.mode == WAIT) & (sim.peds.timer > 1.0)
        if waiting.any():
            break
    e, m = waiting.nonzero()[0].tolist()
    futures = sample_futures(sim.peds, cfg.geometry, cfg.pedestrians, 1, cfg.future_steps,
                             torch.Generator().manual_seed(0))[e, m, 0]  # [T, 2]
    start = len(sim.ped_history)
    for _ in range(cfg.future_steps):
        sim.step_world()
    realised = torch.stack([h[e, m] for h in sim.ped_history[start:]])
    assert torch.allclose(futures, realised, atol=1e-5)
    assert float((realised[-1] - realised[0]).abs().max()) > 1.0  # it did step out within the horizon


@pytest.mark.parametrize("version, moves_along", [(1, "x"), (2, "y")])
def test_a_crosser_just_ahead_of_the_bumper(version: int, moves_along: str):
    """Version 1 walks a crosser blocked within the clearance ahead of the bumper round the car (which
    the oracle cannot foresee); version 2's keeps crossing (the car is the one that must stop)."""
    cfg = jaywalk_config("test", version=version)
    sim = cfg.simulation([0])
    sim.x = torch.tensor([50.0])
    peds = sim.peds.clone()
    peds.pos[0, 0] = torch.tensor([50.4, 0.4])  # 0.4 m ahead of the bumper, entering the ego's lane
    peds.mode[0, 0], peds.side[0, 0] = CROSS, 1
    sim.peds = peds
    sim.step_world()
    dx, dy = (sim.peds.pos[0, 0] - torch.tensor([50.4, 0.4])).tolist()
    step = cfg.pedestrians.cross_speed * cfg.dt
    expected = (step, 0.0) if moves_along == "x" else (0.0, step)
    assert (dx, dy) == pytest.approx(expected, abs=1e-4)
