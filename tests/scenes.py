"""Scene builders shared by the tests (on the path through pytest's ``pythonpath = ["tests"]``).

``make_batch`` builds small jaywalking-like scenes every planner reacts to; ``SCENARIO`` is
jaywalk with a short horizon (``T`` future, ``P`` past steps) for fast objective and
training tests; ``approaching_batch`` and ``tiny_dataset`` build on them.
"""

from __future__ import annotations

from dataclasses import replace

import torch

from capo.batch import SceneBatch
from capo.data import FrameDataset
from capo.registry import PLANNERS
from planners.base import RoadSpec
from scenarios.jaywalk import JaywalkConfig

ROAD = RoadSpec()
PLANNER_NAMES = [p for p in ("idm", "stopper", "mpc") if p in PLANNERS.names()]
T, P = 8, 3
SCENARIO = replace(JaywalkConfig(), future_steps=T, past_steps=P)


def make_batch(b: int = 5, n: int = 4, t: int = 8, p: int = 3, seed: int = 0) -> SceneBatch:
    """Scenes with pedestrians on the sidewalks, on the kerb and crossing the ego lane; some masked.

    Agent 0 crosses the lane 14-30 m ahead (every planner reacts to it), agent 1 stands on
    the kerb just outside the lane band, the others walk on the sidewalks.
    """
    g = torch.Generator().manual_seed(seed)
    dt = ROAD.dt
    ego = torch.stack([torch.rand(b, generator=g) * 20, 5 + torch.rand(b, generator=g) * 5,
                       torch.randn(b, generator=g)], dim=-1)
    x = ego[:, :1] + 5 + torch.rand(b, n, generator=g) * 40
    sidewalk = torch.rand(b, n, generator=g) < 0.5
    y = torch.where(sidewalk, -3.5 + 2.5 * torch.rand(b, n, generator=g), 8.0 + 2.0 * torch.rand(b, n, generator=g))
    vel = torch.randn(b, n, 2, generator=g) * torch.tensor([1.0, 0.2])
    x[:, 0] = ego[:, 0] + 14 + torch.rand(b, generator=g) * 16
    y[:, 0], vel[:, 0] = -0.5, torch.tensor([0.0, 2.0])
    if n > 1:
        y[:, 1], vel[:, 1] = 0.0, 0.0
    now = torch.stack([x, y], dim=-1)  # [B, N, 2]
    past = now[:, :, None] + vel[:, :, None] * (torch.arange(-p + 1, 1) * dt)[:, None]
    future = now[:, :, None] + vel[:, :, None] * (torch.arange(1, t + 1) * dt)[:, None]
    mask = torch.rand(b, n, generator=g) > 0.25
    mask[:, 0] = True
    ego_past = torch.stack([ego[:, :1] + ego[:, 1:2] * torch.arange(-p + 1, 1) * dt,
                            torch.full((b, p), ROAD.lane_center)], dim=-1)
    ego_future = torch.stack([ego[:, :1] + ego[:, 1:2] * torch.arange(1, t + 1) * dt,
                              torch.full((b, t), ROAD.lane_center)], dim=-1)
    return SceneBatch(ego=ego, ego_past=ego_past, agents_past=past, mask=mask, road=ROAD, agents_future=future,
                      ego_future=ego_future)


def approaching_batch(gaps: tuple[float, float, float]) -> SceneBatch:
    """Agent 0 walks towards the ego inside its lane (float64): a unique closest point per scene.

    (A pedestrian crossing at constant x has T tied closest points: autograd puts the whole
    derivative on one of them, central differences half of it on each, so the L1 norms differ.)
    """
    batch = make_batch(b=3, n=3, t=T, p=P)
    steps = torch.arange(-P + 1, T + 1, dtype=torch.float64) * ROAD.dt
    start = batch.ego[:, 0].double() + torch.tensor(gaps, dtype=torch.float64)
    track = torch.stack([start[:, None] - 1.5 * steps, torch.full((3, P + T), ROAD.lane_center, dtype=torch.float64)],
                        dim=-1)  # [B, P + T, 2]
    past, fut = batch.agents_past.double().clone(), batch.agents_future.double().clone()
    past[:, 0], fut[:, 0] = track[:, :P], track[:, P:]
    return replace(batch, ego=batch.ego.double(), agents_past=past, agents_future=fut)


def tiny_dataset(frames: int = 12) -> FrameDataset:
    b = make_batch(b=frames, n=3, t=T, p=P, seed=3)
    return FrameDataset(ego=b.ego, ego_past=b.ego_past, ego_future=b.ego_future, agents_past=b.agents_past,
                        agents_future=b.agents_future, mask=b.mask, episode=torch.arange(frames), road=b.road)
