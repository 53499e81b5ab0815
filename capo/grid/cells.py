"""Cells and the one pipeline that runs them: collect -> train -> evaluate.

A cell is (scenario, planner, objective or baseline, seed) with the fully resolved
collect / train / eval configs; it is a frozen dataclass hashed from its canonical JSON.
``capo grid`` and ``capo train`` / ``capo eval`` go through the same functions here.
"""

from __future__ import annotations

import contextlib
import json
import logging
import time
import traceback
from dataclasses import asdict, dataclass, field, replace
from functools import cached_property
from pathlib import Path
from typing import Any, Callable, Literal

from capo.data import CollectConfig
from capo.grid.config import EvalConfig, GridConfig
from capo.train import EpochRecord, TensorBoardLog, TrainConfig
from planners.base import Planner

# Every cell and collection runs single-threaded: torch's reductions depend on the thread
# count, and rows must not depend on the executor or the number of workers.
CELL_THREADS = 1
log = logging.getLogger("capo")


# Fields added after stores were written: left out of a cell's dict (and hash) at their default,
# so a store of the default protocol keeps its hashes.
_LATER_FIELDS = {"control_error_every": 1, "weight_refresh": 1, "predict_every": 1}


def _without_defaults(config: Any, later: dict[str, Any]) -> dict[str, Any]:
    """``asdict(config)`` without the ``later`` fields that hold their default value."""
    return {k: v for k, v in asdict(config).items() if not (k in later and v == later[k])}


@dataclass(frozen=True)
class Cell:
    """One grid cell. ``kind="baseline"`` cells evaluate a registered predictor; ``"trained"`` cells train one."""

    scenario: str
    planner: str
    planner_spec_json: str  # the planner's picklable spec() as canonical JSON (rebuilds it in a worker)
    objective: str  # objective name, or the baseline predictor's name
    seed: int
    kind: Literal["baseline", "trained"]
    eval: EvalConfig
    collect: CollectConfig | None = None
    train: TrainConfig | None = None
    objective_options_json: str = "{}"  # the objective's options as canonical JSON ({} = its defaults)
    # Write the training records as TensorBoard scalars under <root>/tensorboard (GridConfig.tensorboard);
    # how a cell is watched, not what it computes: not in to_dict, so not in the hash
    tensorboard: bool = False

    @property
    def objective_options(self) -> dict[str, Any]:
        return json.loads(self.objective_options_json)

    @property
    def planner_spec(self) -> dict[str, Any]:
        return json.loads(self.planner_spec_json)

    def to_dict(self) -> dict[str, Any]:
        """JSON-able form, as stored in the result store (``planner_spec`` decoded)."""
        from capo.scenarios import stored_scenario_name

        # A scenario's first version is stored (and hashed) under its bare name, as before versions existed.
        out: dict[str, Any] = {"scenario": stored_scenario_name(self.scenario), "planner": self.planner,
                               "planner_spec": self.planner_spec,
                               "objective": self.objective, "seed": self.seed, "kind": self.kind,
                               "eval": _without_defaults(self.eval, _LATER_FIELDS)}
        if self.kind == "trained":
            out["collect"], out["train"] = asdict(self.collect), _without_defaults(self.train, _LATER_FIELDS)
            if self.objective_options:  # absent when default, so older stores keep their hashes
                out["objective_options"] = self.objective_options
        return out

    @cached_property
    def hash(self) -> str:
        from capo.store import cell_hash

        return cell_hash(self.to_dict())

    @property
    def label(self) -> str:
        return f"{self.planner}/{self.objective}/s{self.seed}"


def planner_spec_json(name: str, options: dict[str, Any] | None = None) -> str:
    """The canonical JSON spec of the registered planner ``name`` with ``options`` (default: its defaults)."""
    from capo.registry import make_planner

    return json.dumps(make_planner(name, **(options or {})).spec(), sort_keys=True)


def make_cell(cfg: GridConfig, planner: str, objective: str, seed: int, spec_json: str | None = None) -> Cell:
    """The trained cell (planner, objective, seed) of a grid config."""
    # Independent data per seed: the collection seed is the training seed.
    spec_json = spec_json or planner_spec_json(planner, cfg.planner_options.get(planner))
    return Cell(scenario=cfg.scenario, planner=planner, planner_spec_json=spec_json,
                objective=objective, seed=seed, kind="trained", eval=cfg.eval, collect=replace(cfg.collect, seed=seed),
                train=replace(cfg.train, seed=seed),
                objective_options_json=json.dumps(cfg.objective_options.get(objective, {}), sort_keys=True),
                tensorboard=cfg.tensorboard)


def cell_configs(cfg: GridConfig) -> list[Cell]:
    """Every cell of the grid: per planner, its baselines (seed-independent) then objectives x seeds."""
    from capo.seeds import assert_disjoint, episode_list

    assert_disjoint(episode_list("test", cfg.eval.seed, cfg.eval.episodes),
                    *(episode_list("collect", seed, cfg.collect.episodes) for seed in cfg.seeds))
    cells = []
    for planner in cfg.planners:
        spec = planner_spec_json(planner, cfg.planner_options.get(planner))
        for name in cfg.baselines:
            cells.append(Cell(scenario=cfg.scenario, planner=planner, planner_spec_json=spec, objective=name, seed=0,
                              kind="baseline", eval=cfg.eval))
        for seed in cfg.seeds:
            for objective in cfg.objectives:
                cells.append(make_cell(cfg, planner, objective, seed, spec))
    return cells


# ----------------------------------------------------------------------------- pipeline

def dataset_path(cell: Cell, root: Path) -> Path:
    """Where the dataset of this cell's planner lives (shared by its objectives)."""
    from capo.data import dataset_key
    from capo.scenarios import scenario_config

    key = dataset_key(scenario_config(cell.scenario, "train"), cell.planner_spec, cell.collect)
    return Path(root) / "datasets" / f"{cell.planner}-{key}.safetensors"


def collect_task(cell: Cell, root: str, on_episode_done: Callable[[int], None] | None = None) -> str:
    """Collect (or reuse) the dataset of a trained cell's planner. Returns its path."""
    import torch

    from capo.data import load_or_collect
    from capo.registry import planner_from_spec
    from capo.scenarios import scenario_config

    torch.set_num_threads(CELL_THREADS)
    _, path = load_or_collect(scenario_config(cell.scenario, "train"), planner_from_spec(cell.planner_spec),
                              cell.planner_spec, cell.collect, Path(root) / "datasets",
                              on_episode_done=on_episode_done)
    return str(path)


def pretrain_path(cell: Cell, root: Path) -> Path:
    """Where the shared NLL pretraining of this cell's (planner, seed, model family) lives."""
    from capo.plugin_info import model_family
    from capo.store import cell_hash

    family = model_family(cell.objective)
    t = cell.train
    key = cell_hash({"dataset": dataset_path(cell, root).name, "family": family, "seed": t.seed,
                     "steps": t.pretrain_steps, "batch_size": t.batch_size, "lr": t.lr, "hidden": t.hidden,
                     "holdout": t.holdout, "max_frames": t.max_frames, "grad_clip": t.grad_clip,
                     "weight_decay": t.weight_decay})
    return Path(root) / "pretrained" / f"{cell.planner}-{family}-s{t.seed}-{key}.safetensors"


def timed(task: Callable[[Cell, str], str], cell: Cell, root: str) -> tuple[str, float]:
    """``task(cell, root)`` and its wall time [s] (a module-level function, so workers can run it)."""
    start = time.perf_counter()
    return task(cell, root), time.perf_counter() - start


def pretrain_task(cell: Cell, root: str) -> str:
    """Train (or reuse) the NLL pretraining every arm of ``cell``'s (planner, seed, family) starts from."""
    import torch

    from capo.data import FrameDataset
    from capo.objectives import build_objective
    from capo.plugin_info import model_family, pretrain_objective
    from capo.predictors.checkpoint import save_predictor
    from capo.registry import PREDICTORS, planner_from_spec
    from capo.scenarios import scenario_config
    from capo.train import train

    torch.set_num_threads(CELL_THREADS)
    path = pretrain_path(cell, Path(root))
    if path.exists():
        return str(path)
    data_path = dataset_path(cell, Path(root))
    if not data_path.exists():
        collect_task(cell, root)
    family = model_family(cell.objective)
    objective = build_objective(pretrain_objective(family), planner_from_spec(cell.planner_spec))
    model = PREDICTORS.create(family, scenario=scenario_config(cell.scenario, "train"), seed=cell.seed,
                              hidden=cell.train.hidden)
    cfg = replace(cell.train, steps=cell.train.pretrain_steps, select_on="last", init="scratch", pretrain_steps=0)
    train(objective, model, FrameDataset.load(data_path), cfg)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.stem + ".partial.safetensors")
    save_predictor(model, tmp)
    tmp.with_suffix(".json").replace(path.with_suffix(".json"))
    tmp.replace(path)  # the weights last: their presence means the sidecar is there too
    return str(path)


@dataclass
class CellResult:
    cell: Cell
    rows: list[dict[str, Any]]
    train_log: list[dict[str, Any]] = field(default_factory=list)
    artifacts: dict[str, str] = field(default_factory=dict)
    wall_s: float = 0.0
    error: str | None = None
    train_s: float = 0.0  # [s] training (0 for baselines)
    eval_s: float = 0.0  # [s] closed-loop test episodes


@dataclass
class Trained:
    """A trained cell's model, its log as stored (notes ``{"note": ...}`` first, then each
    :meth:`capo.train.EpochRecord.as_dict`) and artifact paths."""

    model: Any
    log: list[dict[str, Any]]
    artifacts: dict[str, str]


def _each(listeners: list[Callable[[EpochRecord], None]]) -> Callable[[EpochRecord], None] | None:
    """One callback calling every listener in turn (None for none)."""
    if not listeners:
        return None

    def call(record: EpochRecord) -> None:
        for listener in listeners:
            listener(record)
    return call


def tensorboard_run(cell: Cell, log_dir: Path) -> Path:
    """The TensorBoard run directory of ``cell`` under ``log_dir``: ``<planner>/<objective>/s<seed>``."""
    return Path(log_dir) / cell.planner / cell.objective / f"s{cell.seed}"


def train_cell(cell: Cell, root: Path, planner: Planner | None = None,
               on_epoch: Callable[[EpochRecord], None] | None = None, tensorboard: Path | None = None) -> Trained:
    """Train the cell's predictor on its planner's dataset and save the checkpoint.

    ``tensorboard``: a directory to write each epoch record to as TensorBoard scalars, in the
    cell's run :func:`tensorboard_run` (default: ``root/tensorboard`` when ``cell.tensorboard``,
    else none).
    """
    from capo.data import FrameDataset
    from capo.objectives import build_objective
    from capo.predictors.checkpoint import save_predictor
    from capo.registry import PREDICTORS, planner_from_spec
    from capo.scenarios import scenario_config
    from capo.train import train

    root = Path(root)
    if tensorboard is None and cell.tensorboard:
        tensorboard = root / "tensorboard"
    planner = planner if planner is not None else planner_from_spec(cell.planner_spec)
    data_path = dataset_path(cell, root)
    if not data_path.exists():
        collect_task(cell, str(root))
    data = FrameDataset.load(data_path)
    objective = build_objective(cell.objective, planner, **cell.objective_options)
    notes = [{"note": text} for text in objective.notes]
    if cell.train.init == "pretrained":
        from capo.predictors.checkpoint import load_predictor

        model = load_predictor(pretrain_task(cell, str(root)))
        notes.append({"note": f"started from the shared NLL pretraining {pretrain_path(cell, root).name}"})
    else:
        model = PREDICTORS.create(objective.predictor, scenario=scenario_config(cell.scenario, "train"),
                                  seed=cell.seed, hidden=cell.train.hidden)
    with contextlib.ExitStack() as stack:
        listeners = [] if on_epoch is None else [on_epoch]
        if tensorboard is not None:
            listeners.append(stack.enter_context(TensorBoardLog(tensorboard_run(cell, tensorboard))))
        result = train(objective, model, data, cell.train, on_epoch=_each(listeners))
    ckpt = root / "checkpoints" / f"{cell.planner}-{cell.objective}-s{cell.seed}-{cell.hash}.safetensors"
    ckpt.parent.mkdir(parents=True, exist_ok=True)
    save_predictor(result.model, ckpt)
    return Trained(result.model, notes + [r.as_dict() for r in result.log],
                   {"checkpoint": str(ckpt), "dataset": str(data_path)})


def run_cell(cell: Cell, root: str, threads: int = CELL_THREADS,
             on_episode_done: Callable[[int], None] | None = None,
             on_stage: Callable[[str], None] | None = None) -> CellResult:
    """Run one cell end to end. Never raises: a failure comes back as ``error``.

    ``on_stage("eval")`` is called when the test episodes start (after training, for a trained cell).
    """
    import torch

    from capo.evaluate import episode_seeds, run_episodes
    from capo.predictors.build import build_predictor
    from capo.registry import planner_from_spec
    from capo.scenarios import scenario_config

    if threads:
        torch.set_num_threads(threads)
    start = time.perf_counter()
    try:
        planner = planner_from_spec(cell.planner_spec)
        test_cfg = scenario_config(cell.scenario, "test")
        seeds = episode_seeds(cell.eval.seed, cell.eval.episodes)
        if cell.kind == "baseline":
            predictor = build_predictor(cell.objective, test_cfg, seed=cell.seed)
            trained = Trained(predictor, [], {})
            k = cell.eval.k_for(cell.objective)
        else:
            trained = train_cell(cell, Path(root), planner)
            k = cell.eval.k_learned
        trained_at = time.perf_counter()
        if on_stage is not None:
            on_stage("eval")
        rows = run_episodes(test_cfg, planner, trained.model, seeds, k, on_episode_done=on_episode_done,
                            control_error_every=cell.eval.control_error_every,
                            predict_every=cell.eval.predict_every)
        done = time.perf_counter()
        return CellResult(cell, rows, trained.log, trained.artifacts, done - start, train_s=trained_at - start,
                          eval_s=done - trained_at)
    except Exception:  # noqa: BLE001 - one failing cell must not end the grid; it is recorded
        return CellResult(cell, [], wall_s=time.perf_counter() - start, error=traceback.format_exc())


__all__ = ["CELL_THREADS", "Cell", "CellResult", "Trained", "make_cell", "cell_configs", "dataset_path",
           "collect_task", "pretrain_path", "pretrain_task", "timed", "tensorboard_run",
           "train_cell", "run_cell", "planner_spec_json"]
