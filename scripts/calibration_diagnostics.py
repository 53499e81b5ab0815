"""Closed-loop diagnostics of the jaywalk calibration (results/calibration.md): why episodes time out,
collide or brake, printed per event.

    python scripts/calibration_diagnostics.py timeouts --planner idm [--episodes 300] [--seeds 98,76]
    python scripts/calibration_diagnostics.py episode --planner idm --seed 76 [--every 10]
    python scripts/calibration_diagnostics.py collisions --planner idm [--predictor constant_velocity] [--episodes 300]
    python scripts/calibration_diagnostics.py braking --planner idm [--predictor constant_velocity] [--episodes 200]

Test split of the jaywalk scenario, evaluation seed 0 (``capo.evaluate.episode_seeds``), K from
the predictor's declared default (5 for the oracle). ``--peds JSON`` overrides fields of
``PedestrianConfig`` (``types`` as a list of ``PedestrianType`` keyword dicts), as the screening runs did;
``--planner-options JSON`` the planner's keyword arguments (e.g. ``'{"max_brake": 8}'`` for the IDM).

- ``timeouts``: runs the episodes with the oracle, lists the ones that time out, then replays up to
  six of them and prints every pedestrian near the ego after 5, 20 and 40 s at rest, with the share
  of the oracle's samples that put it in conflict.
- ``episode``: one episode with the oracle, a line every ``--every`` steps: ego state, the closest
  predicted conflict, that pedestrian's state and how many of the K samples conflict.
- ``collisions``: at each collision, the colliding pedestrian's position relative to the ego, mode,
  sidewalk, type, and where and at what ego speed its crossing began.
- ``braking``: braking steps (a < -0.5 m/s^2) counted by the (mode, type) of the pedestrian with the
  closest predicted conflict, and crossing starts by type.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import warnings
from collections import Counter
from collections.abc import Callable
from typing import Any

import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from capo.evaluate import episode_seeds, observation_batch, road_spec, run_episodes
from capo.plugin_info import default_k
from capo.predictors.build import build_predictor
from capo.registry import make_planner
from planners.base import Planner, PlannerInput, conflict_gaps
from scenarios.base import COLLISION
from scenarios.jaywalk import JaywalkScenario, JaywalkSim, PedestrianConfig, PedestrianType
from scenarios.jaywalk.pedestrians import CROSS

LATERAL_MARGIN = 0.3  # [m] the built-in planners' clearance beside the ego footprint
NO_CONFLICT = 1e4  # [m] conflict gaps at or above this mean "no conflict"


def test_config(peds: str | None, version: int = 1) -> Any:
    """The jaywalk test configuration, with ``peds`` (JSON) overriding ``PedestrianConfig`` fields."""
    overrides = json.loads(peds) if peds else {}
    if "types" in overrides:
        overrides["types"] = tuple(PedestrianType(**t) for t in overrides["types"])
    unknown = set(overrides) - {f.name for f in dataclasses.fields(PedestrianConfig)}
    if unknown:
        raise SystemExit(f"--peds: unknown PedestrianConfig fields {sorted(unknown)}")
    base = JaywalkScenario().config("train", version=version).pedestrians  # the test split scales its cross_rate
    return JaywalkScenario().config("test", version=version, pedestrians=dataclasses.replace(base, **overrides))


Before = Callable[[JaywalkSim, torch.Tensor, PlannerInput, torch.Tensor], None]
After = Callable[[JaywalkSim, torch.Tensor], None]


def planner(args: argparse.Namespace) -> Planner:
    """A fresh planner of ``--planner`` with the ``--planner-options`` (JSON) keyword arguments."""
    return make_planner(args.planner, **json.loads(args.planner_options or "{}"))


def closed_loop(cfg: Any, planner: Planner, predictor_name: str, seeds: list[int],
                before: Before | None = None, after: After | None = None) -> JaywalkSim:
    """Run ``len(seeds)`` episodes in lockstep to their end and return the simulation.

    Each step calls ``before(sim, idx, inp, accel)`` ahead of the world's step, with ``idx [B]``
    the running episodes, ``inp`` the planner input of their predictions (keyed prediction noise,
    as in an evaluation) and ``accel [B]`` (m/s^2) the planner's controls, then
    ``after(sim, idx)`` once the world has stepped.
    """
    sim = JaywalkSim(cfg, seeds)
    road = road_spec(cfg)
    predictor, k = build_predictor(predictor_name, cfg), default_k(predictor_name)
    keys = torch.as_tensor(seeds, dtype=torch.int64)
    while sim.active.any():
        idx = sim.active.nonzero().squeeze(1)
        batch = observation_batch(sim.observe(), road, idx, keys, sim.t)
        with torch.no_grad():
            inp = batch.planner_input(predictor.sample(batch, k).float())
            accel = planner.plan(inp).float()
        if before is not None:
            before(sim, idx, inp, accel)
        control = torch.zeros(len(seeds))
        control[idx] = accel
        sim.step(control)
        if after is not None:
            after(sim, idx)
    return sim


def closest_agent(inp: PlannerInput) -> tuple[torch.Tensor, torch.Tensor]:
    """Per agent slot, the closest predicted conflict gap over samples and steps ``[B, N]`` (m), and the
    number of the K samples that conflict at all ``[B, N]``."""
    gaps = conflict_gaps(inp, LATERAL_MARGIN)  # [B, N, K, T+1]
    return gaps.flatten(2).min(2).values, (gaps.min(-1).values < NO_CONFLICT).sum(-1)


def agent_state(sim: JaywalkSim, e: int, m: int) -> str:
    """Pedestrian ``m`` of episode ``e``: position relative to the ego, mode, sidewalk, type, velocity."""
    p, x = sim.peds, float(sim.x[e])
    return (f"rel=({float(p.pos[e, m, 0]) - x:+.2f},{float(p.pos[e, m, 1]):.2f}) mode={int(p.mode[e, m])} "
            f"side={int(p.side[e, m])} kind={int(p.kind[e, m])} vel={[round(v, 2) for v in p.vel[e, m].tolist()]}")


def timeouts(args: argparse.Namespace) -> None:
    cfg = test_config(args.peds, args.version)
    if args.seeds:
        seeds = [int(s) for s in args.seeds.split(",")]
    else:
        rows = run_episodes(cfg, planner(args), build_predictor("oracle", cfg),
                            episode_seeds(0, args.episodes), default_k("oracle"))
        seeds = [r["episode_seed"] for r in rows if r["outcome"] == "timeout"]
        print("timeouts", seeds, flush=True)
    for seed in seeds[:6]:
        at_rest = [0]  # steps at rest so far

        def show(sim: JaywalkSim, idx: torch.Tensor, inp: PlannerInput, accel: torch.Tensor, seed: int = seed,
                 at_rest: list[int] = at_rest) -> None:
            at_rest[0] = at_rest[0] + 1 if sim.v[0] < 0.3 else 0
            if at_rest[0] not in (50, 200, 400):  # 5, 20 and 40 s at rest
                return
            gap, conflicting = closest_agent(inp)
            j, x = int(gap[0].argmin()), float(sim.x[0])
            fp = sim.ego_footprints(cfg.pedestrian_clearance)[0]
            print(f"seed {seed} t={sim.t * cfg.dt:.1f}s x={x:.1f} v={float(sim.v[0]):.2f} a={float(accel[0]):.2f} "
                  f"closest gap {float(gap[0, j]):.2f} by ped {j}")
            for m in range(sim.peds.pos.shape[1]):
                px, py = sim.peds.pos[0, m].tolist()
                if x - 8 < px < x + 25 and -1.5 < py < 8.5:
                    near = bool(fp[0] - 0.3 < px < fp[1] + 0.3 and fp[2] - 0.3 < py < fp[3] + 0.3)
                    print(f"   ped {m} {agent_state(sim, 0, m)} timer={float(sim.peds.timer[0, m]):.1f} "
                          f"gapmin={float(gap[0, m]):.2f} "
                          f"samples_conflict={int(conflicting[0, m])}/{inp.futures.shape[2]} near_fp={near}")

        sim = closed_loop(cfg, planner(args), "oracle", [seed], before=show)
        print("seed", seed, "outcome", int(sim.outcome[0]), "x", float(sim.x[0]), flush=True)


def episode(args: argparse.Namespace) -> None:
    cfg = test_config(args.peds, args.version)

    def show(sim: JaywalkSim, idx: torch.Tensor, inp: PlannerInput, accel: torch.Tensor) -> None:
        if sim.t % args.every:
            return
        gap, conflicting = closest_agent(inp)
        j = int(gap[0].argmin())
        print(f"t={sim.t * cfg.dt:5.1f} x={float(sim.x[0]):6.1f} v={float(sim.v[0]):5.2f} a={float(accel[0]):5.2f} "
              f"gap={float(gap[0, j]):7.2f} ped {j} {agent_state(sim, 0, j)} "
              f"samples_conflict={int(conflicting[0, j])}/{inp.futures.shape[2]}")

    sim = closed_loop(cfg, planner(args), "oracle", [args.seed], before=show)
    print("outcome", int(sim.outcome[0]), float(sim.x[0]))


def collisions(args: argparse.Namespace) -> None:
    cfg = test_config(args.peds, args.version)
    seeds = episode_seeds(0, args.episodes)
    shape = (len(seeds), cfg.pedestrians.n_pedestrians)
    start_t = torch.full(shape, -1.0)  # [E, M] s, when the pedestrian's current crossing began
    start_rel_x = torch.zeros(shape)  # [E, M] m, its x minus the ego's then
    start_v = torch.zeros(shape)  # [E, M] m/s, the ego's speed then
    mode: list[torch.Tensor] = []  # [E, M] pedestrian modes before the step

    def remember(sim: JaywalkSim, idx: torch.Tensor, inp: PlannerInput, accel: torch.Tensor) -> None:
        mode[:] = [sim.peds.mode.clone()]

    def record(sim: JaywalkSim, idx: torch.Tensor) -> None:
        started = (sim.peds.mode == CROSS) & (mode[0] != CROSS)
        start_t.copy_(torch.where(started, torch.tensor(sim.t * cfg.dt), start_t))
        start_rel_x.copy_(torch.where(started, sim.peds.pos[..., 0] - sim.x[:, None], start_rel_x))
        start_v.copy_(torch.where(started, sim.v[:, None].expand(shape), start_v))
        mode[0] = sim.peds.mode.clone()
        collided = idx[sim.outcome[idx] == COLLISION]
        for e in collided.tolist():
            x = float(sim.x[e])
            for m in touching(sim, e).tolist():
                print(f"seed {seeds[e]} t={sim.t * cfg.dt:.1f} ego x={x:.1f} v={float(sim.v[e]):.1f} ped "
                      f"{agent_state(sim, e, m)} crossing since {sim.t * cfg.dt - float(start_t[e, m]):.1f}s "
                      f"started at rel x {float(start_rel_x[e, m]):+.1f} with ego v {float(start_v[e, m]):.1f}",
                      flush=True)

    sim = closed_loop(cfg, planner(args), args.predictor, seeds, before=remember, after=record)
    print("collisions", int((sim.outcome == COLLISION).sum()), "of", len(seeds))


def touching(sim: JaywalkSim, e: int) -> torch.Tensor:
    """Slots of the pedestrians of episode ``e`` that overlap the ego rectangle [n]."""
    hit = sim.collisions(sim.x[e:e + 1].expand(sim.peds.pos.shape[1]), sim.peds.pos[e][:, None])
    return hit.nonzero().squeeze(1)


def braking(args: argparse.Namespace) -> None:
    cfg = test_config(args.peds, args.version)
    seeds = episode_seeds(0, args.episodes)
    by_cause: Counter[tuple[int, int]] = Counter()  # braking steps by (mode, kind) of the closest conflict
    starts: Counter[int] = Counter()  # crossing starts by kind
    steps, mode = [0], [torch.empty(0)]  # planned steps; [E, M] pedestrian modes before the step

    def count_braking(sim: JaywalkSim, idx: torch.Tensor, inp: PlannerInput, accel: torch.Tensor) -> None:
        j = closest_agent(inp)[0].argmin(1)[:, None]  # [B, 1]
        state = sim.peds.select(idx)
        brakes = accel < -0.5
        by_cause.update(zip(state.mode.gather(1, j)[brakes, 0].tolist(), state.kind.gather(1, j)[brakes, 0].tolist()))
        steps[0] += len(idx)
        mode[0] = sim.peds.mode.clone()

    def count_starts(sim: JaywalkSim, idx: torch.Tensor) -> None:
        starts.update(sim.peds.kind[(sim.peds.mode == CROSS) & (mode[0] != CROSS)].tolist())

    sim = closed_loop(cfg, planner(args), args.predictor, seeds, before=count_braking, after=count_starts)
    print("steps", steps[0], "braking steps by (mode, kind):", sorted(by_cause.items()),
          "crossing starts by kind", sorted(starts.items()))
    print("outcomes", Counter(sim.outcome.tolist()))


def main() -> None:
    warnings.filterwarnings("ignore")
    torch.set_num_threads(1)
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="command", required=True)
    for name, fn in (("timeouts", timeouts), ("episode", episode), ("collisions", collisions), ("braking", braking)):
        p = sub.add_parser(name)
        p.set_defaults(fn=fn)
        p.add_argument("--planner", default="idm")
        p.add_argument("--planner-options", default=None, help='JSON keyword arguments, e.g. \'{"max_brake": 8}\'')
        p.add_argument("--peds", default=None, help="JSON overrides of PedestrianConfig fields")
        p.add_argument("--version", type=int, default=1, help="jaywalk version")
        if name in ("collisions", "braking"):
            p.add_argument("--predictor", default="constant_velocity")
        if name != "episode":
            p.add_argument("--episodes", type=int, default=300 if name != "braking" else 200)
    sub.choices["timeouts"].add_argument("--seeds", default="", help="comma-separated episode seeds to replay")
    sub.choices["episode"].add_argument("--seed", type=int, required=True, help="episode seed")
    sub.choices["episode"].add_argument("--every", type=int, default=10, help="print every this many steps")
    args = ap.parse_args()
    args.fn(args)


if __name__ == "__main__":
    main()
