"""Expert data: frames recorded while the planner drives the training configuration on oracle predictions.

A dataset is a set of frames (ego past/future, every observed agent's past and true
future, mask), stored as one safetensors file of arrays plus a JSON sidecar, keyed by
(scenario config, planner, episodes, seed) and reused when present.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Callable

import torch
from safetensors.torch import load_file, save_file
from torch import Tensor

from capo.batch import SceneBatch
from capo.evaluate import road_spec, run_episodes
from capo.predictors.oracle import OraclePredictor
from capo.seeds import episode_list
from planners.base import Planner, RoadSpec
from scenarios.base import ScenarioConfig, Simulation

FORMAT_VERSION = 2  # 2: frames carry their episode seed (split by episode)
FIELDS = ("ego", "ego_past", "ego_future", "agents_past", "agents_future", "mask", "episode")


@dataclass(frozen=True)
class CollectConfig:
    """How expert data is gathered."""

    episodes: int = 64  # training episodes rolled out
    seed: int = 0  # collection seed; the grid sets it to the training seed (capo.seeds "collect" space)
    oracle_k: int = 5  # [samples] the expert plans on this many oracle samples
    frame_stride: int = 2  # [steps] record every n-th step
    batch_episodes: int = 64  # episodes run in lockstep at once

    def __post_init__(self) -> None:
        for name in ("episodes", "oracle_k", "frame_stride", "batch_episodes"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")


@dataclass
class FrameDataset:
    """``F`` frames of ``N`` padded agents. Every tensor leads with ``[F]``."""

    ego: Tensor  # [F, 3]
    ego_past: Tensor  # [F, P, 2]
    ego_future: Tensor  # [F, T, 2]
    agents_past: Tensor  # [F, N, P, 2]
    agents_future: Tensor  # [F, N, T, 2]
    mask: Tensor  # [F, N] bool
    road: RoadSpec
    episode: Tensor | None = None  # [F] int64 seed of each frame's episode; None: every frame its own episode

    def __post_init__(self) -> None:
        if self.episode is None:
            self.episode = torch.arange(self.ego.shape[0], dtype=torch.int64)

    def __len__(self) -> int:
        return self.ego.shape[0]

    def batch(self, idx: Tensor | slice) -> SceneBatch:
        return SceneBatch(ego=self.ego[idx], ego_past=self.ego_past[idx], agents_past=self.agents_past[idx],
                          mask=self.mask[idx], road=self.road, agents_future=self.agents_future[idx],
                          ego_future=self.ego_future[idx])

    @property
    def episodes(self) -> Tensor:
        """Sorted distinct episode seeds."""
        return torch.unique(self.episode)

    def split(self, holdout: float, seed: int) -> tuple[FrameDataset, FrameDataset]:
        """Train / held-out split by *episode*: frames of one episode (0.2-0.4 s apart with 3 s
        futures, near-duplicates) never straddle the split. At least one episode is held out
        and one kept when there are two or more."""
        episodes = self.episodes
        n = len(episodes)
        if n < 2:
            raise ValueError(f"a train/held-out split by episode needs >= 2 episodes, got {n}")
        perm = torch.randperm(n, generator=torch.Generator().manual_seed(seed))
        held_out = episodes[perm[: min(n - 1, max(1, int(round(holdout * n))))]]
        is_held = torch.isin(self.episode, held_out)
        return self.subset(torch.nonzero(~is_held).squeeze(1)), self.subset(torch.nonzero(is_held).squeeze(1))

    def subset(self, idx: Tensor) -> "FrameDataset":
        return FrameDataset(**{f: getattr(self, f)[idx] for f in FIELDS}, road=self.road)

    def save(self, path: Path, meta: dict[str, Any]) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        save_file({f: getattr(self, f).contiguous() for f in FIELDS}, str(path))
        sidecar = {"format_version": FORMAT_VERSION, "road": asdict(self.road), **meta}
        path.with_suffix(".json").write_text(json.dumps(sidecar, indent=2, sort_keys=True))

    @classmethod
    def load(cls, path: Path) -> "FrameDataset":
        sidecar = json.loads(path.with_suffix(".json").read_text())
        if sidecar.get("format_version") != FORMAT_VERSION:
            raise ValueError(f"{path}: dataset format {sidecar.get('format_version')} != {FORMAT_VERSION}")
        arrays = load_file(str(path))
        missing = [f for f in FIELDS if f not in arrays]
        if missing:
            raise ValueError(f"{path}: dataset lacks arrays {missing}")
        return cls(**{f: arrays[f] for f in FIELDS}, road=RoadSpec(**sidecar["road"]))


class FrameRecorder:
    """Keeps observed agents of every ``stride``-th step; futures are cut from the history at the end.

    Frames: observed agents first (the rest is padding, dropped), only steps whose ego future
    lies inside the episode. A subclass adds per-step arrays with an agent axis through
    :meth:`extras` (e.g. the diagnose stage's oracle samples), cut like ``agents_past``.
    """

    def __init__(self, cfg: ScenarioConfig, stride: int, seeds: list[int]) -> None:
        self.cfg = cfg
        self.stride = stride
        self.seeds = torch.tensor(seeds, dtype=torch.int64)  # [E] of the batch being recorded
        self.items: list[tuple[int, Tensor, SceneBatch, Tensor, dict[str, Tensor]]] = []
        self.frames: list[dict[str, Tensor]] = []

    def extras(self, batch: SceneBatch) -> dict[str, Tensor]:
        """Arrays ``[E', N, ...]`` to keep with this step's frame, drawn at recording time (none here)."""
        return {}

    def record(self, sim: Simulation, idx: Tensor, batch: SceneBatch) -> None:
        if sim.t % self.stride:
            return
        order = torch.sort((~batch.mask).to(torch.int8), dim=1, stable=True).indices  # observed agents first
        width = int(batch.mask.sum(dim=1).max()) if batch.n_agents else 0
        self.items.append((sim.t, idx, batch, order[:, :width], self.extras(batch)))

    def finish(self, sim: Simulation) -> None:
        horizon = self.cfg.future_steps
        ego_x = torch.stack(sim.ego_history, dim=1)  # [E, P - 1 + steps + 1]
        lane_y = self.cfg.lane_center
        offset = self.cfg.past_steps - 1  # ego_history index of step 0
        for t, idx, batch, order, extras in self.items:
            keep = sim.steps_taken[idx] >= t + horizon
            if not keep.any():
                continue
            sel = keep.nonzero().squeeze(1)
            o = order[sel]
            fut_x = ego_x[idx[sel], offset + t + 1: offset + t + 1 + horizon]
            self.frames.append({
                "ego": batch.ego[sel], "ego_past": batch.ego_past[sel],
                "ego_future": torch.stack([fut_x, torch.full_like(fut_x, lane_y)], dim=-1),
                "agents_past": gather_agents(batch.agents_past[sel], o),
                "agents_future": gather_agents(sim.realised_futures(t)[idx][sel], o),
                "mask": gather_agents(batch.mask[sel], o),
                **{k: gather_agents(v[sel], o) for k, v in extras.items()},
                "episode": self.seeds[idx[sel]],
            })


def gather_agents(x: Tensor, order: Tensor) -> Tensor:
    """``x [B, N, ...]`` -> ``[B, W, ...]``: the agent slots ``order [B, W]``."""
    b, w = order.shape
    return x.gather(1, order.view(b, w, *([1] * (x.dim() - 2))).expand(b, w, *x.shape[2:]))


AGENT_FIELDS = ("agents_past", "agents_future", "mask")  # frame arrays with an agent axis


def pad_cat(frames: list[dict[str, Tensor]], agent_keys: tuple[str, ...] = AGENT_FIELDS) -> dict[str, Tensor]:
    """Concatenate frames (the keys of the first), padding the ``agent_keys`` arrays to the widest frame.

    Padding slots are masked; their other arrays copy the frame's first slot (zeros in a frame
    without agents), so they stay finite and inside the scene.
    """
    n = max(f["mask"].shape[1] for f in frames)
    out: dict[str, list[Tensor]] = {k: [] for k in frames[0]}
    for f in frames:
        pad = n - f["mask"].shape[1]
        for k in out:
            x = f[k]
            if pad and k in agent_keys:
                filler = x[:, :1].expand(-1, pad, *x.shape[2:]) if x.shape[1] else torch.zeros(
                    x.shape[0], pad, *x.shape[2:], dtype=x.dtype)
                x = torch.cat([x, torch.zeros_like(filler) if k == "mask" else filler], dim=1)
            out[k].append(x)
    return {k: torch.cat(v) for k, v in out.items()}


def collect(cfg: ScenarioConfig, planner: Planner, collect_cfg: CollectConfig,
            on_episode_done: Callable[[int], None] | None = None) -> FrameDataset:
    """Roll out ``cfg`` with ``planner`` on oracle predictions and record frames."""
    frames: list[dict[str, Tensor]] = []
    seeds = episode_list("collect", collect_cfg.seed, collect_cfg.episodes)  # never test seeds
    oracle = OraclePredictor(cfg, seed=collect_cfg.seed)
    for start in range(0, len(seeds), collect_cfg.batch_episodes):
        chunk = seeds[start:start + collect_cfg.batch_episodes]
        rec = FrameRecorder(cfg, collect_cfg.frame_stride, chunk)
        run_episodes(cfg, planner, oracle, chunk, collect_cfg.oracle_k,
                     on_episode_done=on_episode_done, recorder=rec)
        frames.extend(rec.frames)
    if not frames:
        raise ValueError("collection recorded no frame (episodes too short for the prediction horizon?)")
    arrays = pad_cat(frames)
    return FrameDataset(**arrays, road=road_spec(cfg))


def dataset_key(cfg: ScenarioConfig, planner_spec: dict[str, Any], collect_cfg: CollectConfig) -> str:
    """Content key of a dataset: the scenario config, planner spec and collection options."""
    blob = json.dumps({"scenario": asdict(cfg), "planner": planner_spec, "collect": asdict(collect_cfg),
                       "format": FORMAT_VERSION}, sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def load_or_collect(cfg: ScenarioConfig, planner: Planner, planner_spec: dict[str, Any], collect_cfg: CollectConfig,
                    root: Path, on_episode_done: Callable[[int], None] | None = None) -> tuple[FrameDataset, Path]:
    """The dataset for this key under ``root``, collected first if absent."""
    key = dataset_key(cfg, planner_spec, collect_cfg)
    path = Path(root) / f"{planner_spec.get('name', 'planner')}-{key}.safetensors"
    if path.exists() and path.with_suffix(".json").exists():
        return FrameDataset.load(path), path
    data = collect(cfg, planner, collect_cfg, on_episode_done=on_episode_done)
    tmp = path.with_name(path.stem + ".partial.safetensors")
    data.save(tmp, {"key": key, "planner": planner_spec, "collect": asdict(collect_cfg), "frames": len(data)})
    tmp.with_suffix(".json").replace(path.with_suffix(".json"))
    tmp.replace(path)  # the weights file last: its presence means the sidecar is there too
    return data, path
