import sys, json, warnings
import torch
warnings.filterwarnings("ignore"); torch.set_num_threads(1)
from capo.evaluate import road_spec, observation_batch
from capo.registry import PREDICTORS, make_planner
from scenarios.jaywalk import JaywalkScenario, JaywalkSim
from planners.base import conflict_gaps
planner_name, s = sys.argv[1], int(sys.argv[2])
every = int(sys.argv[3]) if len(sys.argv) > 3 else 10
cfg = JaywalkScenario().config("test"); road = road_spec(cfg)
planner = make_planner(planner_name); pred = PREDICTORS.create("oracle", scenario=cfg, seed=0)
sim = JaywalkSim(cfg, [s])
while sim.active.any():
    obs = sim.observe(); batch = observation_batch(obs, road, torch.tensor([0]))
    inp = batch.planner_input(pred.sample(batch, 5)); a = planner.plan(inp)
    if sim.t % every == 0:
        g = conflict_gaps(inp, 0.3)[0]; gm = g.flatten(1).min(1).values; j = int(gm.argmin()); x = float(sim.x[0]); p = sim.peds
        nk = int((g[j].min(-1).values < 1e4).sum())
        print(f"t={sim.t*0.1:5.1f} x={x:6.1f} v={float(sim.v[0]):5.2f} a={float(a[0]):5.2f} gap={float(gm[j]):7.2f} ped {j} rel=({float(p.pos[0,j,0])-x:+.2f},{float(p.pos[0,j,1]):.2f}) mode={int(p.mode[0,j])} side={int(p.side[0,j])} kind={int(p.kind[0,j])} vel={[round(v,2) for v in p.vel[0,j].tolist()]} samples_conflict={nk}/5")
    sim.step(a)
print("outcome", int(sim.outcome[0]), float(sim.x[0]))
