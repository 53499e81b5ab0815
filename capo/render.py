"""Render one closed-loop episode to an animated GIF (road, ego, agents, predictions)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from torch import Tensor

from capo.batch import SceneBatch
from capo.evaluate import episode_seeds, run_episodes
from capo.predictors.base import Predictor
from capo.predictors.build import build_predictor, default_k
from capo.registry import make_planner
from capo.scenarios import DEFAULT_SCENARIO, get_scenario, scenario_config
from scenarios.base import Simulation, save_gif


class NoRendererError(ValueError):
    """The scenario has no renderer (an optional capability): ``capo render`` reports it in one line."""


class _Tape(Predictor):
    """Passes predictions through and keeps them, for drawing."""

    def __init__(self, inner: Predictor) -> None:
        super().__init__(horizon=inner.horizon)
        self.inner = inner
        self.predictions: list[Tensor] = []

    def sample(self, batch: SceneBatch, k: int) -> Tensor:
        out = self.inner.sample(batch, k)
        self.predictions.append(out[0].detach().clone())
        return out


class _Frames:
    """Ego state and every agent's position at each step of episode 0."""

    def __init__(self) -> None:
        self.states: list[tuple[float, float, np.ndarray, np.ndarray, int]] = []

    def record(self, sim: Simulation, idx: Tensor, batch: SceneBatch) -> None:
        self.states.append((float(sim.x[0]), float(sim.v[0]), batch.agents_past[0, :, -1].numpy().copy(),
                            batch.mask[0].numpy().copy(), sim.t))

    def finish(self, sim: Simulation) -> None:
        agents = sim.observe().agents_past[0, :, -1].numpy().copy()
        self.final = (float(sim.x[0]), float(sim.v[0]), agents)


def render_episode(planner_name: str, predictor_spec: str, seed: int, out: Path, split: str = "test",
                   k: int | None = None, max_steps: int | None = None, scenario: str = DEFAULT_SCENARIO) -> Path:
    """Run test episode ``seed`` (episode seed list of ``capo eval --seed seed``, first one) and write a GIF."""
    world = get_scenario(scenario)
    cfg = scenario_config(scenario, split)  # "name@version" picks a version
    try:
        renderer = world.renderer(cfg)
    except NotImplementedError as err:
        raise NoRendererError(f"cannot render scenario {scenario!r}: {err} (a renderer is an optional part of a "
                              "scenario; see docs/scenarios.md)") from err
    planner = make_planner(planner_name)
    tape = _Tape(build_predictor(predictor_spec, cfg, seed=seed))
    frames = _Frames()
    rows = run_episodes(cfg, planner, tape, episode_seeds(seed, 1), k or default_k(predictor_spec), recorder=frames)
    images = []
    steps = frames.states if max_steps is None else frames.states[:max_steps]
    for (x, v, agents, mask, t), pred in zip(steps, tape.predictions):
        text = f"{planner_name} / {Path(predictor_spec).name}   t = {t * cfg.dt:4.1f} s"
        images.append(renderer.frame(x, v, agents, pred.numpy(), mask, text=text))
    x, v, agents = frames.final
    images.append(renderer.frame(x, v, agents, None, None, text=f"outcome: {rows[0]['outcome']}"))
    return save_gif(images, out, fps=1.0 / cfg.dt)


__all__ = ["NoRendererError", "render_episode"]
