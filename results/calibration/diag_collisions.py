"""Collision anatomy: batch run, at each collision print the colliding ped's state and history."""
import sys, json, warnings
import torch
warnings.filterwarnings("ignore"); torch.set_num_threads(1)
from capo.evaluate import road_spec, observation_batch, episode_seeds
from capo.registry import PREDICTORS, make_planner
from scenarios.jaywalk import JaywalkScenario, JaywalkSim
planner_name, predictor, n = sys.argv[1], sys.argv[2], int(sys.argv[3])
peds = json.loads(sys.argv[4]) if len(sys.argv) > 4 else {}
import dataclasses
from scenarios.jaywalk import PedestrianConfig
cfg = JaywalkScenario().config("test", pedestrians=dataclasses.replace(PedestrianConfig(), **peds)); road = road_spec(cfg)
planner = make_planner(planner_name); pred = PREDICTORS.create(predictor, scenario=cfg, seed=0)
seeds = episode_seeds(0, n)
sim = JaywalkSim(cfg, seeds)
cross_start = torch.full((n, cfg.pedestrians.n_pedestrians), -1.0)
cross_x_rel = torch.zeros((n, cfg.pedestrians.n_pedestrians))
ego_v_at_start = torch.zeros((n, cfg.pedestrians.n_pedestrians))
prev_mode = sim.peds.mode.clone()
k = 5 if predictor == "oracle" else 1
while sim.active.any():
    idx = sim.active.nonzero().squeeze(1)
    obs = sim.observe(); batch = observation_batch(obs, road, idx)
    a = torch.zeros(n); a[idx] = planner.plan(batch.planner_input(pred.sample(batch, k))).float()
    before = sim.active.clone()
    sim.step(a)
    mode = sim.peds.mode
    started = (mode == 2) & (prev_mode != 2)
    cross_start = torch.where(started, torch.tensor(sim.t * 0.1), cross_start)
    cross_x_rel = torch.where(started, sim.peds.pos[..., 0] - sim.x[:, None], cross_x_rel)
    ego_v_at_start = torch.where(started, sim.v[:, None].expand_as(cross_x_rel), ego_v_at_start)
    prev_mode = mode.clone()
    newly = before & (sim.outcome == 2)
    for e in newly.nonzero().squeeze(1).tolist():
        x = float(sim.x[e]); p = sim.peds
        lo, hi = cfg.geometry.ego_band
        d = []
        for m in range(p.pos.shape[1]):
            px, py = p.pos[e, m].tolist()
            dx = min(max(px, x - 4.5), x) - px; dy = min(max(py, lo), hi) - py
            if dx*dx + dy*dy < 0.09:
                print(f"seed {seeds[e]} t={sim.t*0.1:.1f} ego x={x:.1f} v={float(sim.v[e]):.1f} ped rel=({px-x:+.2f},{py:.2f}) mode={int(p.mode[e,m])} side(target)={int(p.side[e,m])} kind={int(p.kind[e,m])} crossing since {sim.t*0.1-float(cross_start[e,m]):.1f}s started at rel x {float(cross_x_rel[e,m]):+.1f} with ego v {float(ego_v_at_start[e,m]):.1f}", flush=True)
print("collisions", int((sim.outcome == 2).sum()), "of", n)
