"""A predictor's safety-speed frontier: closed-loop evaluation at several cruise speeds.

One point per cruise speed (``planners.base.RoadSpec.cruise_speed``, the speed the ego aims for
on a free road; the simulation still enforces the road's limit). Every point runs the same
test episodes (:func:`capo.evaluate.episode_seeds`), whose seeds also key the predictors'
sampling noise, so points differ by the cruise speed alone (common random numbers across
speeds and across predictors). Each point's planner is built afresh from its spec, so a point
is the run ``capo eval`` makes at that speed, whatever state an optimiser keeps between calls.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any, Callable, Sequence

from capo.evaluate import episode_seeds, road_spec, run_episodes
from capo.metrics import summarize
from capo.predictors.base import Predictor
from scenarios.base import ScenarioConfig

__all__ = ["FrontierPoint", "format_frontier", "measure_frontier", "parse_cruise_speeds"]


@dataclass(frozen=True)
class FrontierPoint:
    """One cruise speed's closed-loop outcome (the keys of :func:`capo.metrics.summarize`)."""

    cruise_speed: float  # [m/s] the ego's desired speed (the road's limit at the default point)
    speed: float  # [m/s] mean over episodes of the episode's mean speed
    success_rate: float  # [%] episodes that reached the goal
    collisions: int  # episodes that ended in a collision
    timeouts: int  # episodes that ran out of time
    episodes: int

    @property
    def collision_rate(self) -> float:
        """[-] share of the episodes that ended in a collision."""
        return self.collisions / self.episodes

    def to_json(self) -> dict[str, Any]:
        return asdict(self)


def parse_cruise_speeds(text: str, option: str = "--cruise") -> list[float]:
    """``"10,13,16"`` -> ``[10.0, 13.0, 16.0]`` m/s; a clear ``ValueError`` (naming ``option``) for anything else."""
    speeds = []
    for part in text.split(","):
        try:
            speed = float(part)
        except ValueError:
            raise ValueError(f"{option} must be comma-separated speeds in m/s (e.g. 10,13,16), got {text!r}") from None
        if not math.isfinite(speed) or speed <= 0.0:
            raise ValueError(f"{option} speeds must be positive and finite (m/s), got {part.strip()!r} in {text!r}")
        speeds.append(speed)
    return speeds


def _checked(cfg: ScenarioConfig, cruise_speeds: Sequence[float | None]) -> list[float | None]:
    """The cruise speeds, each in (0, the road's limit]; None stands for the limit (the road unchanged)."""
    if not cruise_speeds:
        raise ValueError("a frontier needs at least one cruise speed")
    limit = road_spec(cfg).speed_limit
    for speed in cruise_speeds:
        if speed is not None and not 0.0 < speed <= limit:
            raise ValueError(f"cruise speed {speed:g} m/s is outside (0, {limit:g}] m/s, the road's speed limit "
                             f"({type(cfg).__name__}); the simulation never drives faster than the limit")
    return list(cruise_speeds)


def measure_frontier(cfg: ScenarioConfig, planner: str | dict[str, Any], predictor: Predictor, k: int,
                     cruise_speeds: Sequence[float | None], episodes: int, seed: int,
                     on_episode_done: Callable[[int], None] | None = None,
                     predict_every: int = 1) -> list[FrontierPoint]:
    """Evaluate ``predictor`` (``k`` samples per agent) with ``planner`` at each cruise speed.

    ``planner``: a registered name (default options) or a ``{"name", "config"}`` spec
    (``Planner.spec()``). ``cruise_speeds`` [m/s]: each in (0, the road's limit]; ``None``
    runs the road as the scenario gives it, i.e. the rows of ``capo eval``. ``episodes`` test
    episodes of evaluation seed ``seed``, the same list at every speed. Returns one point per
    speed, in the order given. ``predict_every``: the prediction refresh period of every point
    (``capo.evaluate.run_episodes``; 1, the default, predicts every step).
    """
    from capo.registry import planner_from_spec

    speeds = _checked(cfg, cruise_speeds)
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    spec = {"name": planner, "config": {}} if isinstance(planner, str) else planner
    seeds = episode_seeds(seed, episodes)
    limit = road_spec(cfg).speed_limit
    points = []
    for speed in speeds:
        rows = run_episodes(cfg, planner_from_spec(spec), predictor, seeds, k, on_episode_done=on_episode_done,
                            cruise_speed=speed, predict_every=predict_every)
        s = summarize(rows)
        points.append(FrontierPoint(cruise_speed=limit if speed is None else float(speed), speed=float(s["speed"]),
                                    success_rate=float(s["success_rate"]), collisions=int(s["collisions"]),
                                    timeouts=int(s["timeouts"]), episodes=int(s["episodes"])))
    return points


def format_frontier(points: Sequence[FrontierPoint]) -> str:
    """The points as a fixed-width table, one line per cruise speed."""
    lines = [f"{'cruise_speed':>12} {'speed':>7} {'success_rate':>12} {'collisions':>10} {'timeouts':>8} "
             f"{'episodes':>8}"]
    for p in points:
        lines.append(f"{p.cruise_speed:>12.2f} {p.speed:>7.2f} {p.success_rate:>12.1f} {p.collisions:>10d} "
                     f"{p.timeouts:>8d} {p.episodes:>8d}")
    return "\n".join(lines)
