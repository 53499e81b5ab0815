"""Find oracle timeout episodes and print what is ahead of the stopped ego."""
import sys, json, warnings
import torch
warnings.filterwarnings("ignore")
torch.set_num_threads(1)
from capo.evaluate import episode_seeds, run_episodes, road_spec, observation_batch
from capo.registry import PREDICTORS, make_planner
from scenarios.jaywalk import JaywalkScenario, JaywalkSim
from planners.base import conflict_gaps

planner_name = sys.argv[1]
n = int(sys.argv[2])
seeds_given = json.loads(sys.argv[3]) if len(sys.argv) > 3 else None
cfg = JaywalkScenario().config("test")
if seeds_given is None:
    rows = run_episodes(cfg, make_planner(planner_name), PREDICTORS.create("oracle", scenario=cfg, seed=0), episode_seeds(0, n), 5)
    to = [r["episode_seed"] for r in rows if r["outcome"] == "timeout"]
    print("timeouts", to, flush=True)
else:
    to = seeds_given
road = road_spec(cfg)
for s in to[:6]:
    planner = make_planner(planner_name)
    pred = PREDICTORS.create("oracle", scenario=cfg, seed=0)
    sim = JaywalkSim(cfg, [s])
    stopped = 0
    printed = 0
    while sim.active.any():
        obs = sim.observe()
        idx = torch.tensor([0])
        batch = observation_batch(obs, road, idx)
        fut = pred.sample(batch, 5)
        inp = batch.planner_input(fut)
        a = planner.plan(inp)
        stopped = stopped + 1 if sim.v[0] < 0.3 else 0
        if stopped in (50, 200, 400) :
            x = float(sim.x[0])
            g = conflict_gaps(inp, 0.3)[0]  # N,K,T+1
            fp = sim.ego_footprints(cfg.pedestrian_clearance)[0]
            gm = g.flatten(1).min(1).values
            j = int(gm.argmin())
            p = sim.peds
            print(f"seed {s} t={sim.t*0.1:.1f}s x={x:.1f} v={float(sim.v[0]):.2f} a={float(a[0]):.2f} closest gap {float(gm[j]):.2f} by ped {j}")
            for m in range(p.pos.shape[1]):
                px, py = p.pos[0, m].tolist()
                if x - 8 < px < x + 25 and -1.5 < py < 8.5:
                    inside = fp[0] - 0.3 < px < fp[1] + 0.3 and fp[2] - 0.3 < py < fp[3] + 0.3
                    frac = float((g[m].min(-1).values < 1e4).float().mean())
                    print(f"   ped {m} pos=({px-x:+.2f} rel, {py:.2f}) mode={int(p.mode[0,m])} side={int(p.side[0,m])} kind={int(p.kind[0,m])} timer={float(p.timer[0,m]):.1f} vel={[round(v,2) for v in p.vel[0,m].tolist()]} gapmin={float(gm[m]):.2f} frac_samples_conflict={frac:.1f} near_fp={inside}")
        sim.step(a)
    print("seed", s, "outcome", int(sim.outcome[0]), "x", float(sim.x[0]), flush=True)
