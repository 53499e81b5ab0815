"""The premise gate of the highway scenario (issue 23): the share of observed vehicles that enter the ego's
lane ahead of it within the prediction horizon (idm driving on constant-velocity predictions, 100 episodes
of evaluation seed 0).

    python scripts/highway_premise.py train     # or test; a third word picks the version (default: 2)
    python scripts/highway_premise.py test 1

A vehicle-step counts when the vehicle is observed, not in the ego's band (|y - lane centre| below the
two half widths) now, and its realised future enters the band ahead of the ego's front bumper.
"""

from __future__ import annotations

import sys

import torch

from capo.evaluate import episode_seeds, observation_batch, road_spec
from capo.predictors.constant_velocity import ConstantVelocityPredictor
from capo.registry import make_planner
from planners.base import PlannerInput
from scenarios.highway import DEFAULT_VERSION, highway_config


def entering_share(split: str, version: int = DEFAULT_VERSION, episodes: int = 100,
                   max_steps: int = 400) -> tuple[int, float]:
    """(observed vehicle-steps, % of them entering the ego's lane ahead within the horizon)."""
    cfg = highway_config(split, version=version)
    road = road_spec(cfg)
    sim = cfg.simulation(episode_seeds(0, episodes))
    planner, predictor = make_planner("idm"), ConstantVelocityPredictor(cfg)
    half = 0.5 * (cfg.ego_width + cfg.traffic.idm.width)
    horizon = cfg.future_steps
    records = []
    for t in range(max_steps):
        if not bool(sim.active.any()):
            break
        obs = sim.observe()
        futures = predictor.sample(observation_batch(obs, road, torch.arange(episodes)), 1)
        records.append((t, obs.mask & obs.active[:, None], obs.agents_past[:, :, -1].clone(), obs.ego[:, 0].clone()))
        sim.step(planner.plan(PlannerInput(obs.ego, obs.agents_past[:, :, -1], futures, obs.mask, road)))
    for _ in range(horizon):
        sim.step_world()
    seen = entering = 0
    for t, mask, now, ego_x in records:
        future = sim.realised_futures(t)  # [E, M, T, 2]
        beside_now = (now[..., 1] - cfg.lane_center).abs() < half
        enters = (((future[..., 1] - cfg.lane_center).abs() < half) & (future[..., 0] > ego_x[:, None, None])).any(-1)
        seen += int(mask.sum())
        entering += int((enters & ~beside_now & mask).sum())
    return seen, 100.0 * entering / max(seen, 1)


if __name__ == "__main__":
    split = sys.argv[1] if len(sys.argv) > 1 else "test"
    version = int(sys.argv[2]) if len(sys.argv) > 2 else DEFAULT_VERSION
    seen, share = entering_share(split, version)
    print(f"highway@{version} {split}: {seen} observed vehicle-steps, {share:.2f} % enter the ego's lane ahead "
          "within the horizon")
