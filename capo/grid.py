"""Planner x objective x seed grids: presets, cells, executors, resume.

A cell is a pure function from its fully resolved config to episode rows: collect
(shared by the cells of one planner, done first), train, evaluate on the test
configuration with common random numbers (the same episode seeds for every cell).
Only the driver writes the store; workers return results.
"""

from __future__ import annotations

import dataclasses
import time
import traceback
import typing
from dataclasses import asdict, dataclass, field, fields
from importlib import resources
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, Sequence

import tomllib

BASELINES = ("oracle", "constant_velocity")
# Every cell and collection runs single-threaded: torch's reductions depend on the thread
# count, and rows must not depend on the executor or the number of workers.
CELL_THREADS = 1


@dataclass(frozen=True)
class CollectOptions:
    """Expert data (see :class:`capo.data.CollectConfig`)."""

    episodes: int = 64  # training-configuration episodes
    oracle_k: int = 5  # [samples] the expert plans on the oracle with this many samples
    frame_stride: int = 2  # [steps]


@dataclass(frozen=True)
class TrainOptions:
    """Training (see :class:`capo.train.TrainConfig`)."""

    epochs: int = 20
    batch_size: int = 64
    lr: float = 1e-3
    holdout: float = 0.2
    patience: int = 3
    k: int = 10  # [samples] per agent for counterfactual / control-error objectives (paper: 10)
    max_frames: int = 0  # 0 = all frames
    hidden: int = 64  # model width


@dataclass(frozen=True)
class EvalOptions:
    """Closed-loop test episodes."""

    episodes: int = 100
    seed: int = 0  # episode-seed list (common to every cell)
    k_learned: int = 1  # [samples] learned predictors at test time (paper: 1 for R2P2)
    k_oracle: int = 5  # [samples] oracle at test time (paper: 5)


@dataclass(frozen=True)
class GridConfig:
    """A whole grid. Loaded from a preset TOML and ``key=value`` overrides."""

    name: str = "custom"
    scenario: str = "jaywalk"
    planners: tuple[str, ...] = ("idm", "stopper", "mpc")
    objectives: tuple[str, ...] = ("nll", "control_error", "grad_pred", "grad_true", "cf_mean", "cf_max",
                                   "attention", "attention_weight")
    baselines: tuple[str, ...] = BASELINES
    seeds: tuple[int, ...] = (0,)
    collect: CollectOptions = field(default_factory=CollectOptions)
    train: TrainOptions = field(default_factory=TrainOptions)
    eval: EvalOptions = field(default_factory=EvalOptions)

    def validate(self) -> None:
        from capo.registry import OBJECTIVES, PLANNERS, PREDICTORS, SCENARIOS

        for name in self.planners:
            PLANNERS.get(name)
        for name in self.objectives:
            OBJECTIVES.get(name)
        for name in self.baselines:
            PREDICTORS.get(name)
        SCENARIOS.get(self.scenario)
        if not self.seeds:
            raise ValueError("grid field 'seeds': at least one training seed is needed")
        if self.eval.episodes < 1:
            raise ValueError("grid field 'eval.episodes' must be >= 1")


# ----------------------------------------------------------------------------- config loading

class ConfigError(ValueError):
    """A malformed grid config; the message names the field."""


def _coerce(value: Any, tp: Any, where: str) -> Any:
    """Check ``value`` against the dataclass field type ``tp``; tuples accept lists."""
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, Mapping):
            raise ConfigError(f"field {where!r} must be a table, got {type(value).__name__}")
        return _build(tp, value, where)
    if origin is tuple:
        (inner, _ellipsis) = typing.get_args(tp)
        if isinstance(value, (str, int, float)) and not isinstance(value, bool):
            value = [value]
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"field {where!r} must be a list, got {type(value).__name__}")
        return tuple(_coerce(v, inner, f"{where}[{i}]") for i, v in enumerate(value))
    if tp is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if tp in (int, float, str, bool) and (type(value) is not tp):
        raise ConfigError(f"field {where!r} must be {tp.__name__}, got {type(value).__name__} {value!r}")
    return value


def _build(cls: Any, data: Mapping[str, Any], where: str = "") -> Any:
    hints = typing.get_type_hints(cls)
    known = {f.name for f in fields(cls)}
    unknown = sorted(set(data) - known)
    if unknown:
        name = f"{where}.{unknown[0]}" if where else unknown[0]
        raise ConfigError(f"unknown field {name!r}; known fields of {where or 'the grid'}: "
                          f"{', '.join(sorted(known))}")
    kwargs = {k: _coerce(v, hints[k], f"{where}.{k}" if where else k) for k, v in data.items()}
    return cls(**kwargs)


def _set_dotted(data: dict[str, Any], key: str, value: Any) -> None:
    parts = key.split(".")
    node = data
    for p in parts[:-1]:
        node = node.setdefault(p, {})
        if not isinstance(node, dict):
            raise ConfigError(f"field {key!r}: {p!r} is not a table")
    node[parts[-1]] = value


def parse_override(text: str) -> tuple[str, Any]:
    """``a.b=VALUE`` with VALUE a TOML literal (bare words are strings)."""
    if "=" not in text:
        raise ConfigError(f"override {text!r} must look like field=value (e.g. eval.episodes=20)")
    key, raw = text.split("=", 1)
    key, raw = key.strip(), raw.strip()
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw  # a bare word, e.g. planners=idm
    return key, value


def preset_names() -> list[str]:
    return sorted(p.name[:-5] for p in resources.files("capo.presets").iterdir() if p.name.endswith(".toml"))


def load_grid_config(preset: str = "quick", overrides: Sequence[str] = ()) -> GridConfig:
    """A preset name (or a path to a TOML file) plus ``key=value`` overrides."""
    if preset.endswith(".toml"):
        path = Path(preset)
        if not path.exists():
            raise FileNotFoundError(f"grid config {preset} does not exist")
        text = path.read_text()
    else:
        names = preset_names()
        if preset not in names:
            raise ConfigError(f"unknown preset {preset!r}; known presets: {', '.join(names)}")
        text = resources.files("capo.presets").joinpath(f"{preset}.toml").read_text()
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"preset {preset}: {exc}") from exc
    for item in overrides:
        key, value = parse_override(item)
        _set_dotted(data, key, value)
    cfg = _build(GridConfig, data)
    cfg.validate()
    return cfg


# ----------------------------------------------------------------------------- cells

def cell_configs(cfg: GridConfig) -> list[dict[str, Any]]:
    """Every cell of the grid as a fully resolved, JSON-able config dict."""
    from capo.registry import make_planner

    cells = []
    base = {"scenario": cfg.scenario, "eval": asdict(cfg.eval)}
    for planner in cfg.planners:
        instance = make_planner(planner)
        spec = instance.spec() if hasattr(instance, "spec") else {"name": planner, "config": {}}
        for name in cfg.baselines:
            cells.append({**base, "planner": planner, "planner_spec": spec, "objective": name, "seed": 0,
                          "kind": "baseline"})
        for seed in cfg.seeds:
            for objective in cfg.objectives:
                cells.append({**base, "planner": planner, "planner_spec": spec, "objective": objective, "seed": seed,
                              "kind": "trained", "collect": asdict(cfg.collect), "train": asdict(cfg.train)})
    return cells


def _collect_config(cell: Mapping[str, Any]) -> Any:
    from capo.data import CollectConfig

    c = cell["collect"]
    return CollectConfig(episodes=c["episodes"], seed=0, oracle_k=c["oracle_k"], frame_stride=c["frame_stride"])


def dataset_path(cell: Mapping[str, Any], root: Path) -> Path:
    """Where the dataset of this cell's planner lives (shared by its objectives)."""
    from capo.data import dataset_key
    from scenarios.jaywalk import jaywalk_config

    key = dataset_key(jaywalk_config("train"), cell["planner_spec"], _collect_config(cell))
    return root / "datasets" / f"{cell['planner']}-{key}.safetensors"


def collect_task(cell: Mapping[str, Any], root: str) -> str:
    """Collect (or reuse) the dataset of a cell's planner. Returns its path."""
    import torch

    from capo.data import load_or_collect

    torch.set_num_threads(CELL_THREADS)
    from capo.registry import planner_from_spec
    from scenarios.jaywalk import jaywalk_config

    _, path = load_or_collect(jaywalk_config("train"), planner_from_spec(cell["planner_spec"]),
                              cell["planner_spec"], _collect_config(cell), Path(root) / "datasets")
    return str(path)


@dataclass
class CellResult:
    config: dict[str, Any]
    rows: list[dict[str, Any]]
    train_log: list[dict[str, Any]]
    artifacts: dict[str, str]
    wall_s: float
    error: str | None = None


def run_cell(cell: dict[str, Any], root: str, threads: int = CELL_THREADS,
             on_episode_done: Callable[[int], None] | None = None) -> CellResult:
    """Run one cell end to end. Never raises: a failure comes back as ``error``."""
    import torch

    from capo.evaluate import episode_seeds, run_episodes
    from capo.predictors.build import build_predictor
    from capo.registry import planner_from_spec
    from capo.store import cell_hash
    from scenarios.jaywalk import jaywalk_config

    if threads:
        torch.set_num_threads(threads)
    start = time.perf_counter()
    try:
        planner = planner_from_spec(cell["planner_spec"])
        test_cfg = jaywalk_config("test")
        ev = cell["eval"]
        seeds = episode_seeds(ev["seed"], ev["episodes"])
        log: list[dict[str, Any]] = []
        artifacts: dict[str, str] = {}
        if cell["kind"] == "baseline":
            predictor = build_predictor(cell["objective"], test_cfg, seed=cell["seed"])
            k = ev["k_oracle"] if cell["objective"] == "oracle" else ev["k_learned"]
        else:
            predictor, log, artifacts = train_cell(cell, Path(root), planner, cell_hash(cell))
            k = ev["k_learned"]
        rows = run_episodes(test_cfg, planner, predictor, seeds, k, on_episode_done=on_episode_done)
        return CellResult(cell, rows, log, artifacts, time.perf_counter() - start)
    except Exception:  # noqa: BLE001 - one failing cell must not end the grid; it is recorded
        return CellResult(cell, [], [], {}, time.perf_counter() - start, error=traceback.format_exc())


def train_cell(cell: dict[str, Any], root: Path, planner: Any,
               h: str) -> tuple[Any, list[dict[str, Any]], dict[str, str]]:
    """Train the cell's predictor on its planner's dataset; returns (model, epoch log, artifact paths)."""
    import torch

    from capo.data import FrameDataset
    from capo.objectives import build_objective
    from capo.predictors.checkpoint import save_predictor
    from capo.registry import PREDICTORS
    from capo.train import TrainConfig, train
    from scenarios.jaywalk import jaywalk_config

    t = cell["train"]
    data_path = dataset_path(cell, root)
    if not data_path.exists():
        collect_task(cell, str(root))
    data = FrameDataset.load(data_path)
    if t["max_frames"] and len(data) > t["max_frames"]:
        data = data.subset(torch.randperm(len(data), generator=torch.Generator().manual_seed(0))[: t["max_frames"]])
    objective = build_objective(cell["objective"], planner)
    model = PREDICTORS.create(objective.predictor, scenario=jaywalk_config("train"), seed=cell["seed"],
                              hidden=t["hidden"])
    tcfg = TrainConfig(epochs=t["epochs"], batch_size=t["batch_size"], lr=t["lr"], holdout=t["holdout"],
                       patience=t["patience"], k=t["k"], seed=cell["seed"])
    result = train(objective, model, data, tcfg)
    ckpt = root / "checkpoints" / f"{cell['planner']}-{cell['objective']}-s{cell['seed']}-{h}.safetensors"
    ckpt.parent.mkdir(parents=True, exist_ok=True)
    save_predictor(result.model, ckpt)
    return result.model, list(result.log), {"checkpoint": str(ckpt), "dataset": str(data_path)}


# ----------------------------------------------------------------------------- executors

class LocalExecutor:
    """In-process for one worker (episode progress shown), else a spawn process pool."""

    def __init__(self, workers: int = 1) -> None:
        self.workers = max(1, workers)

    def map_unordered(self, fn: Callable[..., Any], items: Sequence[tuple[Any, ...]]) -> Iterable[Any]:
        if self.workers == 1:
            for args in items:
                yield fn(*args)
            return
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor, as_completed

        with ProcessPoolExecutor(max_workers=self.workers, mp_context=mp.get_context("spawn")) as pool:
            futures = [pool.submit(fn, *args) for args in items]
            for fut in as_completed(futures):
                yield fut.result()

    def close(self) -> None:
        return None


class RayExecutor:
    """Ray tasks on a local Ray started here, or on an existing cluster (``address``)."""

    def __init__(self, workers: int = 1, address: str | None = None) -> None:
        try:
            import ray
        except ImportError as exc:  # an optional extra
            raise ImportError('the Ray executor needs the ray extra: pip install -e ".[ray]"') from exc
        self.ray = ray
        self.started_here = not ray.is_initialized()
        if self.started_here:
            kwargs: dict[str, Any] = {"address": address} if address else {"num_cpus": max(1, workers)}
            root = str(Path(__file__).resolve().parent.parent)
            ray.init(include_dashboard=False, log_to_driver=False, configure_logging=False,
                     runtime_env={"env_vars": {"PYTHONPATH": root}}, **kwargs)

    def map_unordered(self, fn: Callable[..., Any], items: Sequence[tuple[Any, ...]]) -> Iterable[Any]:
        remote = self.ray.remote(num_cpus=1)(fn)
        pending = [remote.remote(*args) for args in items]
        while pending:
            done, pending = self.ray.wait(pending, num_returns=1)
            yield self.ray.get(done[0])

    def close(self) -> None:
        if self.started_here:
            self.ray.shutdown()


def make_executor(kind: str, workers: int, address: str | None = None) -> Any:
    if kind == "local":
        return LocalExecutor(workers)
    if kind == "ray":
        return RayExecutor(workers, address)
    raise ConfigError(f"unknown executor {kind!r}; known executors: local, ray")


# ----------------------------------------------------------------------------- driver

@dataclass
class GridSummary:
    cells: int
    skipped: int
    ran: int
    failed: list[str]
    hashes: list[str]
    wall_s: float


def run_grid(cfg: GridConfig, out: Path, executor: str = "local", workers: int = 1, address: str | None = None,
             progress: bool = True, max_cells: int | None = None) -> GridSummary:
    """Run every cell not already done in ``out``'s store; write results as cells finish.

    ``max_cells`` stops after that many new cells (used to test resumption).
    """
    from capo.store import ResultStore, cell_hash

    out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    cells = cell_configs(cfg)
    hashes = [cell_hash(c) for c in cells]
    with ResultStore(out / "results.sqlite") as store:
        done = store.done_hashes()
        todo = [c for c, h in zip(cells, hashes) if h not in done]
        if max_cells is not None:
            todo = todo[:max_cells]
        skipped = sum(h in done for h in hashes)
        failed: list[str] = []
        ex = make_executor(executor, workers, address)
        try:
            with _GridProgress(progress, len(todo), sum(c["eval"]["episodes"] for c in todo), skipped) as bar:
                # Phase 1: one dataset per planner with trained cells to run.
                need = {c["planner"]: c for c in todo if c["kind"] == "trained"}
                missing = [c for c in need.values() if not dataset_path(c, out).exists()]
                for path in ex.map_unordered(collect_task, [(c, str(out)) for c in missing]):
                    bar.note(f"dataset {Path(path).name}")
                # Phase 2: the cells.
                for c in todo:
                    store.mark_running(c)
                in_process = isinstance(ex, LocalExecutor) and ex.workers == 1
                # Episode progress can only be reported from this process.
                args = [(c, str(out), CELL_THREADS, bar.episode) if in_process else (c, str(out)) for c in todo]
                for result in ex.map_unordered(run_cell, args):
                    if result.error is None:
                        store.finish(result.config, result.rows, result.train_log, result.artifacts, result.wall_s)
                    else:
                        store.mark_failed(result.config, result.error)
                        failed.append(f"{result.config['planner']}/{result.config['objective']}/"
                                      f"s{result.config['seed']}: {result.error.strip().splitlines()[-1]}")
                    bar.cell(result, counted_episodes=in_process)
        finally:
            ex.close()
    return GridSummary(len(cells), skipped, len(todo), failed, hashes, time.perf_counter() - start)


class _GridProgress:
    """Rich progress of cells and episodes, plus a line per finished cell."""

    def __init__(self, enabled: bool, cells: int, episodes: int, skipped: int) -> None:
        self.enabled = enabled
        self.cells, self.episodes, self.skipped = cells, episodes, skipped

    def __enter__(self) -> "_GridProgress":
        if not self.enabled:
            return self
        from rich.console import Console
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

        self.console = Console(stderr=True)
        self.console.print(f"[bold]grid[/]: {self.cells + self.skipped} cells, {self.skipped} already done "
                           f"(skipped), {self.cells} to run")
        self.p = Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                          console=self.console, transient=True)
        self.p.__enter__()
        self.t_cells = self.p.add_task("cells", total=self.cells)
        self.t_eps = self.p.add_task("episodes", total=self.episodes)
        return self

    def __exit__(self, *exc: object) -> None:
        if self.enabled:
            self.p.__exit__(*exc)

    def note(self, text: str) -> None:
        if self.enabled:
            self.console.print(f"  {text}")

    def episode(self, n: int) -> None:
        if self.enabled:
            self.p.advance(self.t_eps, n)

    def cell(self, result: CellResult, counted_episodes: bool) -> None:
        if not self.enabled:
            return
        self.p.advance(self.t_cells, 1)
        if not counted_episodes:
            self.p.advance(self.t_eps, result.config["eval"]["episodes"])
        c = result.config
        if result.error:
            self.console.print(f"  [red]failed[/] {c['planner']}/{c['objective']}/s{c['seed']}")
        else:
            coll = sum(r["outcome"] == "collision" for r in result.rows)
            self.console.print(f"  done {c['planner']}/{c['objective']}/s{c['seed']}: {coll} collisions in "
                               f"{len(result.rows)} episodes ({result.wall_s:.0f} s)")


def report_grid(out: Path, hashes: Sequence[str] | None = None) -> Any:
    """Build the report of a results directory (restricted to ``hashes`` if given)."""
    from capo.report import build_report
    from capo.store import ResultStore

    with ResultStore(out / "results.sqlite") as store:
        rows = store.episodes()
    if hashes is not None:
        keep = set(hashes)
        rows = [r for r in rows if r["cell_hash"] in keep]
    return build_report(rows)


__all__ = ["GridConfig", "CollectOptions", "TrainOptions", "EvalOptions", "ConfigError", "load_grid_config",
           "cell_configs", "run_cell", "run_grid", "report_grid", "preset_names"]
