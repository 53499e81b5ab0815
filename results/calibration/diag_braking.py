"""Why does the ego brake? Attribute each braking step to the closest-conflict pedestrian's mode and type."""
import sys, json, warnings, dataclasses
import torch
warnings.filterwarnings("ignore"); torch.set_num_threads(1)
from capo.evaluate import road_spec, observation_batch, episode_seeds
from capo.registry import PREDICTORS, make_planner
from scenarios.jaywalk import JaywalkScenario, JaywalkSim, PedestrianConfig, PedestrianType
from planners.base import conflict_gaps
planner_name, predictor, n = sys.argv[1], sys.argv[2], int(sys.argv[3])
peds = json.loads(sys.argv[4]) if len(sys.argv) > 4 else {}
if "types" in peds: peds["types"] = tuple(PedestrianType(**t) for t in peds["types"])
cfg = JaywalkScenario().config("test", pedestrians=dataclasses.replace(PedestrianConfig(), **peds)); road = road_spec(cfg)
planner = make_planner(planner_name); pred = PREDICTORS.create(predictor, scenario=cfg, seed=0)
sim = JaywalkSim(cfg, episode_seeds(0, n)); k = 5 if predictor == "oracle" else 1
from collections import Counter
c = Counter(); steps = 0; crossings = Counter()
prev = sim.peds.mode.clone()
while sim.active.any():
    idx = sim.active.nonzero().squeeze(1)
    obs = sim.observe(); batch = observation_batch(obs, road, idx)
    inp = batch.planner_input(pred.sample(batch, k))
    acc = planner.plan(inp).float()
    g = conflict_gaps(inp, 0.3).flatten(2).min(2).values  # B,N
    j = g.argmin(1)
    mode = batch.sim_state.mode.gather(1, j[:, None])[:, 0]; kind = batch.sim_state.kind.gather(1, j[:, None])[:, 0]
    braking = acc < -0.5
    for mo, ki in zip(mode[braking].tolist(), kind[braking].tolist()): c[(mo, ki)] += 1
    steps += len(idx)
    a = torch.zeros(n); a[idx] = acc; sim.step(a)
    st = (sim.peds.mode == 2) & (prev != 2)
    for ki in sim.peds.kind[st].tolist(): crossings[ki] += 1
    prev = sim.peds.mode.clone()
print("steps", steps, "braking steps by (mode, kind):", sorted(c.items()), "crossing starts by kind", sorted(crossings.items()))
print("outcomes", Counter(sim.outcome.tolist()))
