"""Planner x objective x seed grids: config (:mod:`.config`), cells and their pipeline
(:mod:`.cells`), executors (:mod:`.executors`) and the resumable driver (:mod:`.driver`)."""

from capo.grid.cells import (
           CELL_THREADS,
           Cell,
           CellResult,
           cell_configs,
           collect_task,
           dataset_path,
           make_cell,
           run_cell,
           train_cell,
)
from capo.grid.config import BASELINES, ConfigError, EvalConfig, GridConfig, load_grid_config, preset_names
from capo.grid.driver import GridSummary, report_grid, run_grid
from capo.grid.executors import LocalExecutor, RayExecutor, TaskFailure, make_executor

__all__ = ["BASELINES", "CELL_THREADS", "Cell", "CellResult", "ConfigError", "EvalConfig", "GridConfig",
           "GridSummary", "LocalExecutor", "RayExecutor", "cell_configs", "collect_task", "dataset_path",
           "load_grid_config", "make_cell", "make_executor", "preset_names", "report_grid", "run_cell", "run_grid",
           "TaskFailure", "train_cell"]
