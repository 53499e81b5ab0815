"""Grid configuration: one frozen dataclass per concern, loaded from a preset TOML plus overrides.

The grid holds the collection, training and evaluation configs themselves
(:class:`capo.data.CollectConfig`, :class:`capo.train.TrainConfig`, :class:`EvalConfig`);
nothing is mirrored field by field. A malformed field is a :class:`ConfigError` that names
it, raised when the grid is loaded, not when a cell fails.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from dataclasses import dataclass, field, fields
from importlib import resources
from pathlib import Path
from typing import Any, Literal, Mapping, Sequence

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

from capo.data import CollectConfig
from capo.plugin_info import default_k, default_objectives
from capo.train import TrainConfig

BASELINES = ("oracle", "constant_velocity")


class ConfigError(ValueError):
    """A malformed grid config; the message names the field."""


@dataclass(frozen=True)
class EvalConfig:
    """Closed-loop test episodes, common to every cell (common random numbers)."""

    episodes: int = 100  # [episodes] per cell
    seed: int = 0  # evaluation seed: selects the test-episode seed list
    k_learned: int = 1  # [samples] per agent for trained models at test time (paper: 1 for R2P2)
    # [samples] per agent for the oracle at test time; by default the K its class declares
    # (capo.plugin_info.default_k: 5, the paper's). Resolved here, so a cell's hash holds the number.
    k_oracle: int = field(default_factory=lambda: default_k("oracle"))
    # [steps] the control error is scored on every this-many-th step (capo.evaluate.run_episodes):
    # 1 = every step; more saves the second planner call of the other steps (an unbiased subsample)
    control_error_every: int = 1
    # [steps] prediction refresh period (capo.evaluate.run_episodes): 1 = a prediction every step; more
    # replays an episode's last prediction, shifted, between refreshes (and on no step at which an agent
    # came into view), as a stack whose prediction runs slower than its planner: it changes the rows
    predict_every: int = 1

    def __post_init__(self) -> None:
        if self.episodes < 1:
            raise ValueError(f"episodes must be >= 1, got {self.episodes}")
        if self.control_error_every < 1:
            raise ValueError(f"control_error_every must be >= 1 step, got {self.control_error_every}")
        if self.predict_every < 1:
            raise ValueError(f"predict_every must be >= 1 step, got {self.predict_every}")
        if self.k_learned < 1 or self.k_oracle < 1:
            raise ValueError(f"k_learned and k_oracle must be >= 1, got {self.k_learned}, {self.k_oracle}")

    def k_for(self, predictor: str) -> int:
        """Samples per agent at test time of a baseline (a registered predictor name): ``k_oracle`` for
        the oracle, the ``default_k`` its class declares for any other (1 unless it says otherwise)."""
        return self.k_oracle if predictor == "oracle" else default_k(predictor)


@dataclass(frozen=True)
class DiagnoseGridConfig:
    """The grid's diagnose stage (``[diagnose]``): open-loop scores of every done cell on held-out frames.

    Not part of any cell's hash (:meth:`capo.grid.cells.Cell.to_dict`): switching it on, or
    changing it, reruns only the diagnostics, never a cell.
    """

    frames: int = 0  # [frames] diagnostic test-configuration frames per planner; 0 = stage off
    seed: int = 0  # diagnostic-episode seed list and the scored models' sampling seed
    # [episodes] recorded in lockstep at once (capo.diagnose.DiagnoseConfig.batch_episodes; part of the
    # frames' cache key): a few for a handful of frames, the default 16 for hundreds
    batch_episodes: int = 16

    def __post_init__(self) -> None:
        if self.frames < 0:
            raise ValueError(f"frames must be >= 0 (0 = off), got {self.frames}")
        if self.batch_episodes < 1:
            raise ValueError(f"batch_episodes must be >= 1, got {self.batch_episodes}")


def extra_speeds_key(key: str) -> tuple[str, str, int | None]:
    """``"planner/objective"`` or ``"planner/objective@K"`` -> (planner, arm, K or None: the arm's own K)."""
    arm_key, at, k_text = str(key).partition("@")
    planner, slash, arm = arm_key.partition("/")
    if not (slash and planner and arm) or (at and not k_text):
        raise ValueError(f"extra_speeds keys are 'planner/objective' or 'planner/objective@K', got {key!r}")
    if not at:
        return planner, arm, None
    try:
        k = int(k_text)
    except ValueError:
        k = 0
    if k < 1 or str(k) != k_text:
        raise ValueError(f"extra_speeds key {key!r}: K after '@' must be a whole number of samples >= 1")
    return planner, arm, k


@dataclass(frozen=True)
class FrontierGridConfig:
    """The grid's frontier stage (``[frontier]``): every chosen arm measured at several cruise speeds.

    A point is (cell, cruise speed, test-time K), its episodes the cell's own test episodes
    (common random numbers across arms, speeds and K). Not part of any cell's hash
    (:meth:`capo.grid.cells.Cell.to_dict`): switching it on, or adding speeds, runs only the
    missing points. The point at the road's limit with the cell's own K is the cell's rows.
    """

    # [m/s] cruise speeds (planners.base.RoadSpec.cruise_speed) besides the road's limit, each in
    # (0, the limit]; empty = stage off. The limit, the cells' own operating point, is always a point.
    cruise_speeds: tuple[float, ...] = ()
    episodes: int = 0  # [episodes] per point, the first of the cells' test episodes; 0 = eval.episodes
    objectives: tuple[str, ...] = ()  # trained arms measured; empty = every objective of the grid
    baselines: tuple[str, ...] = ()  # reference predictors measured; empty = every baseline of the grid
    # [samples] test-time K measured besides eval.k_learned for every trained arm, at extra_k_speeds
    extra_k_learned: tuple[int, ...] = ()
    # [m/s] where extra_k_learned is measured, each a cruise speed or the limit; empty = every one
    extra_k_speeds: tuple[float, ...] = ()
    extra_k_oracle: tuple[int, ...] = ()  # [samples] besides eval.k_oracle for the oracle, at every cruise speed
    # [m/s] more cruise speeds for one arm of one planner (``[frontier.extra_speeds]``): ``"idm/nll" =
    # [8.5]`` at the arm's own K, ``"idm/nll@5" = [8.5, 11]`` at test-time K = 5: an arm that drives much
    # faster than another needs points lower down for the two curves to share a speed range, without
    # measuring every arm there.
    extra_speeds: dict[str, tuple[float, ...]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        tidy = {}
        for key, speeds in self.extra_speeds.items():
            extra_speeds_key(key)  # raises on a malformed key
            if isinstance(speeds, (int, float)) and not isinstance(speeds, bool):
                speeds = [speeds]
            if not isinstance(speeds, (list, tuple)) or not all(
                    isinstance(v, (int, float)) and not isinstance(v, bool) for v in speeds):
                raise ValueError(f"extra_speeds[{key!r}] must be a list of speeds (m/s), got {speeds!r}")
            tidy[key] = tuple(float(v) for v in speeds)
        object.__setattr__(self, "extra_speeds", tidy)
        every_extra = [v for speeds in tidy.values() for v in speeds]
        for where, speeds in (("cruise_speeds", self.cruise_speeds), ("extra_k_speeds", self.extra_k_speeds),
                              ("extra_speeds", every_extra)):
            bad = [s for s in speeds if not (math.isfinite(s) and s > 0.0)]
            if bad:
                raise ValueError(f"{where} must be positive and finite (m/s), got {bad[0]!r}")
        if self.episodes < 0:
            raise ValueError(f"episodes must be >= 0 (0 = eval.episodes), got {self.episodes}")
        bad_k = [k for k in (*self.extra_k_learned, *self.extra_k_oracle) if k < 1]
        if bad_k:
            raise ValueError(f"extra_k_learned and extra_k_oracle must be >= 1 sample, got {bad_k[0]}")


@dataclass(frozen=True)
class GridConfig:
    """A whole grid: scenario x planners x (objectives x seeds + baselines)."""

    name: str = "custom"
    scenario: str = "jaywalk"
    planners: tuple[str, ...] = ("idm", "stopper", "mpc")
    # Every registered objective in table order by default (built-ins and entry-point plugins)
    objectives: tuple[str, ...] = field(default_factory=default_objectives)
    baselines: tuple[str, ...] = BASELINES
    seeds: tuple[int, ...] = (0,)
    collect: CollectConfig = field(default_factory=CollectConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    # Per-objective options (``[objective_options.grad_pred]`` in TOML), passed to the objective of
    # every trained cell with that name; part of those cells' hash. E.g. ``smooth_directions``.
    objective_options: dict[str, dict[str, Any]] = field(default_factory=dict)
    # Per-planner options (``[planner_options.mpc]`` in TOML): fields of the planner's config, e.g.
    # ``eps_refine``; part of the planner's spec, so of every cell of that planner's hash.
    planner_options: dict[str, dict[str, Any]] = field(default_factory=dict)
    # The diagnose stage after the cells (``[diagnose]``); not in any cell's hash.
    diagnose: DiagnoseGridConfig = field(default_factory=DiagnoseGridConfig)
    # The frontier stage after the diagnose stage (``[frontier]``); not in any cell's hash.
    frontier: FrontierGridConfig = field(default_factory=FrontierGridConfig)
    # Write every trained cell's epoch records (capo.train.EpochRecord) as TensorBoard scalars
    # under <out>/tensorboard/<planner>/<objective>/s<seed> (needs the tensorboard extra); not in any
    # cell's hash (a finished cell is not rerun to write them)
    tensorboard: bool = False
    # [s] wall-time limit of each task of a cell (its data collection, pretraining, training + test
    # episodes, diagnosis), past which the task's worker is killed and the cell fails; 0 = none.
    # Not in any cell's hash. The slowest cell measured (results/sweep) took under 2 h.
    cell_timeout_s: float = 6 * 3600.0

    def __post_init__(self) -> None:
        # "jaywalk" means the scenario's default version: the cells carry the explicit "jaywalk@2"
        # (capo.scenarios.canonical_scenario); a bad name or version is left for validate() to report.
        from capo.scenarios import canonical_scenario

        try:
            object.__setattr__(self, "scenario", canonical_scenario(self.scenario))
        except (KeyError, ValueError):
            pass

    def validate(self) -> None:
        """Every plugin name resolves; a bad one is a ``ConfigError`` listing the known names."""
        from capo.registry import OBJECTIVES, PLANNERS, PREDICTORS, SCENARIOS, UnknownNameError
        from capo.scenarios import canonical_scenario, parse_scenario_ref

        try:
            scenario_name = parse_scenario_ref(self.scenario)[0]
            SCENARIOS.get(scenario_name)
            canonical_scenario(self.scenario)
        except (UnknownNameError, ValueError) as exc:
            raise ConfigError(f"field 'scenario': {exc}") from None
        checks = [("planners", PLANNERS, self.planners), ("objectives", OBJECTIVES, self.objectives),
                  ("baselines", PREDICTORS, self.baselines)]
        for where, registry, names in checks:
            for name in names:
                try:
                    registry.get(name)
                except UnknownNameError as exc:
                    raise ConfigError(f"field {where!r}: {exc}") from None
        for name, options in self.objective_options.items():
            where = f"objective_options.{name}"
            try:  # a registered objective the grid does not run is fine (a narrowed preset keeps its options)
                OBJECTIVES.get(name)
            except UnknownNameError as exc:
                raise ConfigError(f"field {where!r}: {exc}") from None
            if not isinstance(options, Mapping):
                raise ConfigError(f"field {where!r} must be a table, got {type(options).__name__}")
            option_type = getattr(OBJECTIVES.get(name), "Options", None)
            known = {f.name for f in fields(option_type)} if option_type is not None else set()
            unknown = sorted(set(options) - known)
            if unknown:
                raise ConfigError(f"unknown field '{where}.{unknown[0]}'; known options of {name}: "
                                  f"{', '.join(sorted(known)) or '(none)'}")
            try:
                option_type(**options)
            except (ValueError, TypeError) as exc:
                raise ConfigError(f"field {where!r}: {exc}") from None
        self._validate_planner_options()
        self._validate_frontier()
        if not self.seeds:
            raise ConfigError("field 'seeds': at least one training seed is needed")
        if not self.planners:
            raise ConfigError("field 'planners': at least one planner is needed")
        if self.cell_timeout_s < 0:
            raise ConfigError(f"field 'cell_timeout_s' must be >= 0 s (0 = no limit), got {self.cell_timeout_s}")


    def _validate_planner_options(self) -> None:
        from capo.registry import PLANNERS, UnknownNameError

        for name, options in self.planner_options.items():
            where = f"planner_options.{name}"
            try:
                PLANNERS.get(name)
            except UnknownNameError as exc:
                raise ConfigError(f"field {where!r}: {exc}") from None
            if not isinstance(options, Mapping):
                raise ConfigError(f"field {where!r} must be a table, got {type(options).__name__}")
            checked_planner(name, options, f"field {where!r}")

    def _validate_frontier(self) -> None:
        from capo.registry import OBJECTIVES, PLANNERS, PREDICTORS, UnknownNameError

        f = self.frontier
        # A name the grid does not run is fine (a narrowed preset keeps its frontier); it must be registered.
        for where, registry, names in (("frontier.objectives", OBJECTIVES, f.objectives),
                                       ("frontier.baselines", PREDICTORS, f.baselines)):
            for name in names:
                try:
                    registry.get(name)
                except UnknownNameError as exc:
                    raise ConfigError(f"field {where!r}: {exc}") from None
        for key in f.extra_speeds:
            planner, arm, _ = extra_speeds_key(key)
            try:
                PLANNERS.get(planner)
                (PREDICTORS if arm in PREDICTORS.names() else OBJECTIVES).get(arm)
            except UnknownNameError as exc:
                raise ConfigError(f"field 'frontier.extra_speeds.{key}': {exc}") from None
        if f.cruise_speeds:
            from capo.evaluate import road_spec
            from capo.scenarios import scenario_config

            limit = road_spec(scenario_config(self.scenario, "test")).speed_limit
            for where, speeds in (("frontier.cruise_speeds", f.cruise_speeds),
                                  *((f"frontier.extra_speeds.{k}", v) for k, v in f.extra_speeds.items())):
                above = [s for s in speeds if s > limit]
                if above:
                    raise ConfigError(f"field {where!r}: {above[0]:g} m/s is above the road's limit "
                                      f"{limit:g} m/s (scenario {self.scenario!r})")
            stray = [s for s in f.extra_k_speeds if s not in f.cruise_speeds and s != limit]
            if stray:
                raise ConfigError(f"field 'frontier.extra_k_speeds': {stray[0]:g} m/s is neither a cruise speed "
                                  f"nor the road's limit {limit:g} m/s")
        if f.episodes > self.eval.episodes:
            raise ConfigError(f"field 'frontier.episodes': {f.episodes} is more than eval.episodes "
                              f"({self.eval.episodes}); a point runs the first of the cells' test episodes")


# ----------------------------------------------------------------------------- loading

def _coerce(value: Any, tp: Any, where: str) -> Any:
    """Check ``value`` against the dataclass field type ``tp``; tuples accept lists and scalars."""
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, Mapping):
            raise ConfigError(f"field {where!r} must be a table, got {type(value).__name__}")
        return build(tp, value, where)
    if origin in (typing.Union, types.UnionType):
        options = typing.get_args(tp)
        if value is None and type(None) in options:
            return None
        errors = []
        for option in (o for o in options if o is not type(None)):
            try:
                return _coerce(value, option, where)
            except ConfigError as exc:
                errors.append(str(exc))
        raise ConfigError(errors[0])
    if origin is Literal:
        allowed = typing.get_args(tp)
        if value not in allowed:
            raise ConfigError(f"field {where!r} must be one of {', '.join(map(repr, allowed))}, got {value!r}")
        return value
    if origin is dict:
        if not isinstance(value, Mapping):
            raise ConfigError(f"field {where!r} must be a table, got {type(value).__name__}")
        return {k: dict(v) if isinstance(v, Mapping) else v for k, v in value.items()}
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


def build(cls: Any, data: Mapping[str, Any], where: str = "") -> Any:
    """``cls(**data)`` with every field type-checked; errors name the dotted field."""
    hints = typing.get_type_hints(cls)
    known = {f.name for f in fields(cls) if f.init}
    unknown = sorted(set(data) - known)
    if unknown:
        name = f"{where}.{unknown[0]}" if where else unknown[0]
        raise ConfigError(f"unknown field {name!r}; known fields of {where or 'the grid'}: "
                          f"{', '.join(sorted(known))}")
    kwargs = {k: _coerce(v, hints[k], f"{where}.{k}" if where else k) for k, v in data.items()}
    try:
        return cls(**kwargs)
    except (ValueError, TypeError) as exc:  # the dataclass's own range checks
        raise ConfigError(f"field {where or 'the grid'!r}: {exc}") from None


def _set_dotted(data: dict[str, Any], key: str, value: Any) -> None:
    parts = key.split(".")
    node = data
    for p in parts[:-1]:
        node = node.setdefault(p, {})
        if not isinstance(node, dict):
            raise ConfigError(f"field {key!r}: {p!r} is not a table")
    node[parts[-1]] = value


def checked_planner(name: str, options: Mapping[str, Any], where: str) -> Any:
    """The planner ``name`` built with ``options``; a field it does not take (or a bad value) is a
    :class:`ConfigError` that starts with ``where`` (the field or flag the options came from)."""
    from capo.registry import make_planner

    try:
        return make_planner(name, **options)
    except (ValueError, TypeError) as exc:
        raise ConfigError(f"{where}: {exc}") from None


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
    """A preset name (or a path to a TOML file) plus ``key=value`` overrides, validated."""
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
    cfg = build(GridConfig, data)
    cfg.validate()
    return cfg


__all__ = ["BASELINES", "ConfigError", "checked_planner", "EvalConfig", "DiagnoseGridConfig", "FrontierGridConfig",
           "GridConfig", "build", "parse_override", "preset_names", "load_grid_config"]
