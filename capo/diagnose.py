r"""Control-aware evaluation of a predictor on held-out test-configuration frames (paper, Conclusions).

The paper proposes using its counterfactual weights "to define a weighted metric for
evaluating models". This module scores a predictor open-loop on frames recorded while
the planner drives the *test* configuration on oracle predictions (the expert), with
metrics that say how its errors reach the planner:

- ``nll``: mean ``-log q(y_n | x)`` over valid agents (nats per agent); NaN for a
  predictor without a likelihood (the oracle, an unfitted constant velocity);
- ``ade`` / ``fde``: mean / final displacement (m) of one sample (``K = 1``), per agent;
- ``min_ade``: the best of ``K = k_min_ade`` (10) samples' ADE (m), per agent;
- ``phantom_brake_rate``: share of frames where the plan from a sampled future
  (``K = k_plan`` samples per agent, 1 by default, as learned models drive) brakes at
  least ``brake_margin`` (1 m/s^2) harder than the plan from the true futures,
  ``u_hat <= u_true - margin``;
- ``missed_brake_rate``: the reverse, ``u_true <= u_hat - margin``: the plan from the
  true futures brakes that much harder (the dangerous error);
- ``weighted_nll`` / ``weighted_ade``: per-agent NLL / ADE (K = 1) weighted by the
  counterfactual weights :math:`w_n = \max_k |\pi(y) - \pi(y, y_n := \tilde y_n^k)|`
  (:func:`capo.counterfactual.counterfactual_weights`, ``reduce="max"``) computed with
  ``K = 10`` samples :math:`\tilde y^k` of the *oracle*, recorded with the frames. The
  weights belong to the scene and the planner, never to the scored model, so every
  predictor is scored on the same weights.

Normalisation of the weighted metrics: pooled over all frames,

.. math::
    \text{weighted\_x} = \frac{\sum_{f} \sum_{n \in \text{valid}(f)} w_{fn}\, x_{fn}}
                              {\sum_{f} \sum_{n \in \text{valid}(f)} w_{fn}},

so a frame whose weights are all zero (no agent could change the plan) contributes
nothing, and a frame counts in proportion to how much its agents matter. When every
weight of every frame is zero the weighted metrics are NaN. ``zero_weight_frames``
reports the share of frames whose weights are all zero. Non-finite weights (a planner
that returned NaN) count as 0.

Rates count frames with at least one valid agent whose two plans are finite
(``plan_failures`` counts the frames left out for a non-finite plan). Every diagnostic
frame has at least one valid agent (frames without one are not kept).

Frames come from :func:`diagnostic_frames`: closed-loop expert episodes (the planner on
``drive_k`` oracle samples) whose seeds lie in the ``"diagnose"`` space of
:mod:`capo.seeds`, disjoint from training-collection and test-episode seeds. The
oracle needs the simulator's hidden state, which stored frames do not keep, so its
``K = 10`` samples are drawn while recording and stored with the frames; the oracle is
scored on those stored samples. The frames, samples and weights are cached on disk
under ``root`` keyed by scenario config, planner spec and options, like
:func:`capo.data.load_or_collect`.

Example:
    >>> frames = diagnostic_frames(scenario_config("jaywalk", "test"), planner, 200, seed=0, root=root)
    >>> cv = fitted_constant_velocity("jaywalk", planner, planner.spec(), root=root / "datasets")
    >>> # or, per grid cell: diagnose_model(planner, planner.spec(), model, "jaywalk", root)
    >>> diagnose(planner, cv, frames)   # {"nll": ..., "ade": ..., "phantom_brake_rate": ..., ...}
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save_file
from torch import Tensor

from capo.batch import SceneBatch
from capo.counterfactual import counterfactual_weights
from capo.data import AGENT_FIELDS, FIELDS, CollectConfig, FrameDataset, FrameRecorder, load_or_collect, pad_cat
from capo.evaluate import road_spec, run_episodes
from capo.metrics import FieldInfo, field_info, record_fields
from capo.predictors.base import Predictor, check_futures
from capo.predictors.constant_velocity import ConstantVelocityPredictor
from capo.predictors.oracle import OraclePredictor
from capo.seeds import episode_list
from planners.base import Planner, as_planner
from scenarios.base import ScenarioConfig

__all__ = ["KEYS", "COUNT_KEYS", "DiagnosticMetrics", "DiagnoseConfig", "DiagnosticFrames", "diagnose",
           "diagnostic_frames", "record_frames", "oracle_weights", "fitted_constant_velocity", "diagnose_model",
           "run_diagnose", "diagnosis_json", "format_diagnosis"]

FORMAT_VERSION = 1
_NAN = float("nan")


def _metric(label: str, unit: str, digits: int, latex: str | None = None, doc: str = "") -> Any:
    """A :class:`DiagnosticMetrics` metric field (a grid column): lower is better, NaN when undefined."""
    return field_info(label, default=_NAN, latex=latex, unit=unit, scale=100.0 if unit == "%" else 1.0,
                      digits=digits, higher_is_better=False, metadata={"metric": True}, doc=doc)


def _count(label: str, default: float, doc: str) -> Any:
    """A :class:`DiagnosticMetrics` count field (how the diagnosis was made; no direction)."""
    return field_info(label, default=default, digits=0, metadata={"metric": False}, doc=doc)


@dataclass(frozen=True)
class DiagnosticMetrics:
    """What :func:`diagnose` gives for one predictor (the module docstring defines each value).

    The metric fields (:meth:`metrics`, keys :data:`KEYS`; the grid's diagnostic columns) are
    all lower-is-better; then the counts (:data:`COUNT_KEYS`). Each field declares its display
    info (:class:`capo.metrics.FieldInfo`: label, LaTeX, unit, decimals, direction; a ``%``
    rate is stored as a fraction and shown x 100). :meth:`as_dict` is the stored JSON form
    (the store's ``diagnostics``, NaN there as null), :meth:`from_dict` reads it back.
    """

    nll: float = _metric("NLL", "nats", 2, doc="mean -log q(y | x) per valid agent; NaN without a likelihood")
    ade: float = _metric("ADE", "m", 2, doc="mean displacement of one sample per agent")
    fde: float = _metric("FDE", "m", 2, doc="final displacement of one sample per agent")
    min_ade: float = _metric("minADE10", "m", 2, latex=r"minADE$_{10}$", doc="the best of 10 samples' ADE")
    phantom_brake_rate: float = _metric("Phantom brake", "%", 1,
                                        doc="share of frames whose plan from a sample brakes >= 1 m/s^2 harder "
                                            "than from the true futures")
    missed_brake_rate: float = _metric("Missed brake", "%", 1,
                                       doc="share of frames whose plan from the true futures brakes >= 1 m/s^2 "
                                           "harder than from a sample")
    weighted_nll: float = _metric("w-NLL", "nats", 2, latex=r"$w$-NLL",
                                  doc="NLL weighted by the oracle's counterfactual control weights")
    weighted_ade: float = _metric("w-ADE", "m", 2, latex=r"$w$-ADE",
                                  doc="ADE weighted by the oracle's counterfactual control weights")
    frames: int = _count("Frames", 0, "diagnostic frames scored")
    agents: int = _count("Agents", 0, "valid agents over the frames")
    zero_weight_frames: float = _count("Zero-weight frames", _NAN, "share of frames whose weights are all zero")
    plan_failures: int = _count("Plan failures", 0, "frames left out of the rates for a non-finite plan")
    prediction_fallbacks: int = _count("Prediction fallbacks", 0,
                                       "non-finite predicted agents replaced by standing still (per draw)")

    @classmethod
    def fields_info(cls) -> tuple[FieldInfo, ...]:
        """Display info of every field, metrics first, then the counts."""
        return record_fields(cls)

    @classmethod
    def metrics(cls) -> tuple[FieldInfo, ...]:
        """Display info of the metric fields (the grid's diagnostic columns), in order."""
        return tuple(f for f in cls.fields_info() if f.key in KEYS)

    def as_dict(self) -> dict[str, float | int]:
        """The stored JSON form: every field by name."""
        return {f.name: getattr(self, f.name) for f in fields(self)}

    @classmethod
    def from_dict(cls, row: Mapping[str, Any]) -> DiagnosticMetrics:
        """The record of a stored form (null -> NaN); an unknown key is a ``ValueError`` naming it."""
        known = [f.name for f in fields(cls)]
        unknown = sorted(set(row) - set(known))
        if unknown:
            raise ValueError(f"unknown diagnostic field {unknown[0]!r}; known: {', '.join(known)}")
        return cls(**{k: _NAN if v is None else v for k, v in row.items()})


# The metrics every diagnosis reports (grid columns), then its counts.
KEYS = tuple(f.name for f in fields(DiagnosticMetrics) if f.metadata["metric"])
COUNT_KEYS = tuple(f.name for f in fields(DiagnosticMetrics) if not f.metadata["metric"])


@dataclass(frozen=True)
class DiagnoseConfig:
    """How diagnostic frames are recorded."""

    oracle_k: int = 10  # [samples] oracle samples per agent kept with each frame (weights; the oracle's score)
    drive_k: int = 5  # [samples] the expert plans on this many oracle samples while driving (paper: 5)
    frame_stride: int = 10  # [steps] record every n-th step (1 s at 10 Hz: frames of one episode differ)
    batch_episodes: int = 16  # episodes run in lockstep at once
    max_episodes: int = 10_000  # give up (ValueError) when this many episodes did not give enough frames

    def __post_init__(self) -> None:
        for name in ("oracle_k", "drive_k", "frame_stride", "batch_episodes", "max_episodes"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")


@dataclass
class DiagnosticFrames:
    """``F`` held-out frames, the oracle's samples for them and the planner's counterfactual weights.

    ``weights`` are those of the planner the frames were recorded with (``meta["planner"]``,
    the cache key's spec; ``meta["planner_resolved"]``, that planner's own ``spec()``).
    """

    data: FrameDataset  # F frames with true futures
    oracle_samples: Tensor  # [F, N, K, T, 2] m, K = DiagnoseConfig.oracle_k
    weights: Tensor  # [F, N] m/s^2, w_n = max_k |pi(y) - pi(y, y_n := oracle sample k)|; 0 for masked agents
    episode: Tensor | None = None  # [F] int64 seed of each frame's episode (recorded frames)
    meta: dict[str, Any] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.data)

    def validate(self) -> None:
        """Raise ``ValueError`` naming the first field with a wrong shape."""
        f, n, t = self.data.agents_future.shape[:3]
        s = self.oracle_samples
        if s.dim() != 5 or s.shape[:2] != (f, n) or s.shape[3:] != (t, 2):
            raise ValueError(f"oracle_samples must be [F={f}, N={n}, K, T={t}, 2], got {tuple(s.shape)}")
        if tuple(self.weights.shape) != (f, n):
            raise ValueError(f"weights must be [F={f}, N={n}], got {tuple(self.weights.shape)}")

    def save(self, path: Path) -> None:
        """``path`` (the frames, a FrameDataset file) and ``<stem>.oracle.safetensors`` beside it.

        Written under per-process temporary names and renamed, the frames file last (its
        presence means the rest is there), so concurrent writers of one key are safe.
        """
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f"{path.stem}.partial-{os.getpid()}.safetensors")
        extras = {"oracle_samples": self.oracle_samples.contiguous(), "weights": self.weights.contiguous()}
        if self.episode is not None:
            extras["episode"] = self.episode.contiguous()
        save_file(extras, str(_extras_path(tmp)))
        self.data.save(tmp, {"diagnose_format": FORMAT_VERSION, **self.meta})
        _extras_path(tmp).replace(_extras_path(path))
        tmp.with_suffix(".json").replace(path.with_suffix(".json"))
        tmp.replace(path)

    @classmethod
    def load(cls, path: Path) -> DiagnosticFrames:
        path = Path(path)
        data = FrameDataset.load(path)
        meta = json.loads(path.with_suffix(".json").read_text())
        if meta.get("diagnose_format") != FORMAT_VERSION:
            raise ValueError(f"{path}: diagnostic format {meta.get('diagnose_format')} != {FORMAT_VERSION}")
        extras = load_file(str(_extras_path(path)))
        out = cls(data, extras["oracle_samples"], extras["weights"], extras.get("episode"), meta)
        out.validate()
        return out


def _extras_path(path: Path) -> Path:
    return path.with_name(path.stem + ".oracle.safetensors")


class _DiagnosticRecorder(FrameRecorder):
    """The expert recorder's frames (:class:`capo.data.FrameRecorder`) plus ``K`` oracle samples.

    The samples are drawn at recording time (the oracle needs ``batch.sim_state``) from an
    oracle with its own generator, so the expert's driving is not perturbed.
    """

    def __init__(self, cfg: ScenarioConfig, stride: int, seeds: list[int], oracle: OraclePredictor, k: int) -> None:
        super().__init__(cfg, stride, seeds)
        self.oracle, self.k = oracle, k

    def extras(self, batch: SceneBatch) -> dict[str, Tensor]:
        return {"oracle": self.oracle.sample(batch, self.k)}


AGENT_KEYS = (*AGENT_FIELDS, "oracle")  # frame arrays with an agent axis


def frames_key(cfg: ScenarioConfig, planner_spec: dict[str, Any], n_frames: int, seed: int,
               diag: DiagnoseConfig) -> str:
    """Content key of a set of diagnostic frames."""
    blob = json.dumps({"scenario": asdict(cfg), "planner": planner_spec, "frames": n_frames, "seed": seed,
                       "diagnose": asdict(diag), "format": FORMAT_VERSION}, sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def _planner_spec(planner: Any) -> dict[str, Any] | None:
    try:
        return as_planner(planner).spec()
    except NotImplementedError:
        return None


def record_frames(cfg: ScenarioConfig, planner: Planner, n_frames: int, seed: int = 0,
                  diag: DiagnoseConfig | None = None) -> DiagnosticFrames:
    """Record ``n_frames`` frames with at least one valid agent (no cache); see :func:`diagnostic_frames`.

    Episodes run ``batch_episodes`` at a time, seeds ``episode_list("diagnose", seed, ...)``,
    until enough frames are recorded; frames are then ordered by episode (and time
    within it) and the first ``n_frames`` kept, so a run with more frames extends one
    with fewer.
    """
    diag = diag or DiagnoseConfig()
    if n_frames < 1:
        raise ValueError(f"n_frames must be >= 1, got {n_frames}")
    planner = as_planner(planner)
    frames: list[dict[str, Tensor]] = []
    have, episodes, j = 0, 0, 0
    while have < n_frames:
        if episodes >= diag.max_episodes:
            raise ValueError(f"{episodes} diagnostic episodes gave {have} < {n_frames} frames")
        chunk = episode_list("diagnose", seed, episodes + diag.batch_episodes)[episodes:]
        drive = OraclePredictor(cfg, seed=2 * (seed * diag.max_episodes + j))
        watch = OraclePredictor(cfg, seed=2 * (seed * diag.max_episodes + j) + 1)
        rec = _DiagnosticRecorder(cfg, diag.frame_stride, chunk, watch, diag.oracle_k)
        run_episodes(cfg, planner, drive, chunk, diag.drive_k, recorder=rec)
        for f in rec.frames:
            has = f["mask"].any(dim=1)
            if has.any():
                frames.append({k: v[has] for k, v in f.items()})
                have += int(has.sum())
        episodes += len(chunk)
        j += 1
    arrays = pad_cat(frames, AGENT_KEYS)
    order = torch.sort(arrays["episode"], stable=True).indices[:n_frames]  # by episode, then time
    arrays = {k: v[order] for k, v in arrays.items()}
    data = FrameDataset(**{k: arrays[k] for k in FIELDS}, road=road_spec(cfg))
    weights = oracle_weights(planner, data, arrays["oracle"])
    resolved = _planner_spec(planner)  # what diagnose() compares its planner with
    meta = {"planner": resolved, "planner_resolved": json.loads(json.dumps(resolved, default=str)), "seed": seed,
            "frames": len(data), "episodes": episodes, "diagnose": asdict(diag)}
    return DiagnosticFrames(data, arrays["oracle"], weights, arrays["episode"], meta)


def oracle_weights(planner: Planner, data: FrameDataset, oracle_samples: Tensor, chunk: int = 256) -> Tensor:
    """Counterfactual weights ``[F, N]`` (m/s^2, ``reduce="max"``) of ``planner`` with the oracle's samples.

    Non-finite weights become 0.
    """
    out = []
    for start in range(0, len(data), chunk):
        sl = slice(start, start + chunk)
        w = counterfactual_weights(planner, data.batch(sl), oracle_samples[sl], reduce="max")
        out.append(torch.where(torch.isfinite(w), w, torch.zeros_like(w)).float())
    return torch.cat(out) if out else torch.zeros(0, data.mask.shape[1])


def diagnostic_frames(cfg: ScenarioConfig, planner: Planner, n_frames: int, seed: int = 0, root: Path | None = None,
                      planner_spec: dict[str, Any] | None = None,
                      diag: DiagnoseConfig | None = None) -> DiagnosticFrames:
    """Held-out frames of ``cfg`` (the test configuration) for :func:`diagnose`, cached under ``root``.

    The cache file is ``root/diagnose-<planner>-<key>.safetensors`` (plus its sidecar and
    ``.oracle.safetensors``), keyed by :func:`frames_key`; ``planner_spec`` defaults to
    ``planner.spec()`` and is required for caching a planner without one. ``root=None``
    records without caching.
    """
    diag = diag or DiagnoseConfig()
    if root is None:
        return record_frames(cfg, planner, n_frames, seed, diag)
    spec = planner_spec or _planner_spec(planner)
    if spec is None:
        raise ValueError("caching diagnostic frames needs a planner spec: "
                         "pass planner_spec={'name': ..., 'config': ...}")
    key = frames_key(cfg, spec, n_frames, seed, diag)
    path = Path(root) / f"diagnose-{spec.get('name', 'planner')}-{key}.safetensors"
    if path.exists() and path.with_suffix(".json").exists() and _extras_path(path).exists():
        try:
            return DiagnosticFrames.load(path)
        except (ValueError, KeyError):  # written by another format version: record again
            pass
    frames = record_frames(cfg, planner, n_frames, seed, diag)
    frames.meta = {**frames.meta, "planner": spec, "key": key}
    frames.save(path)
    return frames


def fitted_constant_velocity(scenario: str, planner: Planner, planner_spec: dict[str, Any],
                             collect: CollectConfig | None = None, root: Path | str = Path("capo-results") / "datasets",
                             window: int = 2) -> ConstantVelocityPredictor:
    """A constant-velocity predictor whose spread is fitted on the planner's *training*-configuration expert data.

    The data set is :func:`capo.data.load_or_collect` of ``scenario``'s train config with
    ``collect`` (default :class:`CollectConfig`) under ``root`` (the grid keeps its data
    sets in ``<out>/datasets``, so a grid's data set is reused, not collected again).
    """
    from capo.scenarios import scenario_config

    train_cfg = scenario_config(scenario, "train")
    data, _ = load_or_collect(train_cfg, as_planner(planner), planner_spec, collect or CollectConfig(), Path(root))
    return ConstantVelocityPredictor(train_cfg, window=window).fit_spread(data)


# --- the metrics ------------------------------------------------------------------------------


def _per_agent_errors(samples: Tensor, truth: Tensor) -> tuple[Tensor, Tensor]:
    """ADE [B, N, K] and FDE [B, N, K] (m) of samples [B, N, K, T, 2] against truth [B, N, T, 2]."""
    err = (samples - truth[:, :, None]).norm(dim=-1)
    return err.mean(dim=-1), err[..., -1]


def _draw(predictor: Predictor, batch: SceneBatch, k: int, stored: Tensor | None, counts: dict[str, int]) -> Tensor:
    """``K = k`` samples [B, N, K, T, 2]: the first ``k`` stored ones, else the predictor's, made finite."""
    if stored is not None:
        return stored[:, :, :k]
    out, bad = check_futures(predictor.sample(batch, k).detach().float(), batch)
    counts["fallbacks"] += int(bad.sum())
    return out


@torch.no_grad()
def diagnose(planner: Planner, predictor: Predictor, frames: DiagnosticFrames, k_min_ade: int = 10, seed: int = 0,
             k_plan: int = 1, brake_margin: float = 1.0, chunk: int = 256) -> DiagnosticMetrics:
    """Score ``predictor`` on ``frames``: its :class:`DiagnosticMetrics` (module docstring).

    ``planner`` plans the phantom / missed brake comparisons; the weighted metrics use
    ``frames.weights`` (the recording planner's, see :class:`DiagnosticFrames`). An
    :class:`~capo.predictors.oracle.OraclePredictor` is scored on the frames' stored
    oracle samples (it cannot sample without the simulator's state): its K = 1 sample is
    stored sample 0. Other predictors sample ``K = 1`` (ADE/FDE, the plan when
    ``k_plan == 1``), ``K = k_plan`` and ``K = k_min_ade`` under ``torch`` RNG seeded
    with ``seed`` (the caller's global RNG state is restored). Non-finite predictions
    become the agent standing still (``prediction_fallbacks`` counts such agents, once per
    draw). Frames recorded with another planner (``meta["planner_resolved"]``) raise ``ValueError``.
    """
    frames.validate()
    if k_min_ade < 1 or k_plan < 1:
        raise ValueError(f"k_min_ade and k_plan must be >= 1, got {k_min_ade}, {k_plan}")
    is_oracle = isinstance(predictor, OraclePredictor)
    stored_k = frames.oracle_samples.shape[2]
    if is_oracle and max(k_min_ade, k_plan) > stored_k:
        raise ValueError(f"the frames keep {stored_k} oracle samples; k_min_ade={k_min_ade}, k_plan={k_plan}")
    planner = as_planner(planner)
    recorded, given = frames.meta.get("planner_resolved"), _planner_spec(planner)
    if recorded is not None and given is not None and recorded != json.loads(json.dumps(given, default=str)):
        raise ValueError(f"these frames carry the weights of planner {recorded}, not of {given}: "
                         "record frames with the planner you score for")
    likelihood = bool(getattr(predictor, "has_likelihood", False))
    sums = {k: 0.0 for k in ("nll", "ade", "fde", "min_ade", "w_nll", "w_ade", "w")}
    counts = {k: 0 for k in ("agents", "rated", "phantom", "missed", "zero_weight", "plan_failures", "fallbacks")}
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        for start in range(0, len(frames), chunk):
            sl = slice(start, start + chunk)
            batch = frames.data.batch(sl)
            valid, truth, w = batch.mask, batch.agents_future, frames.weights[sl].double()

            stored = frames.oracle_samples[sl] if is_oracle else None
            one = _draw(predictor, batch, 1, stored, counts)
            ade1, fde1 = (x[..., 0].double() for x in _per_agent_errors(one, truth))
            many = _draw(predictor, batch, k_min_ade, stored, counts) if k_min_ade > 1 else one
            ade_k, _ = _per_agent_errors(many, truth)
            if likelihood:
                nll = -predictor.log_prob(batch).detach().double()
            else:
                nll = torch.full(valid.shape, float("nan"), dtype=torch.float64)
            sums["nll"] += float(nll[valid].sum())
            sums["ade"] += float(ade1[valid].sum())
            sums["fde"] += float(fde1[valid].sum())
            sums["min_ade"] += float(ade_k.min(dim=-1).values.double()[valid].sum())
            wv = torch.where(valid, w, torch.zeros_like(w))
            sums["w"] += float(wv.sum())
            if likelihood:
                sums["w_nll"] += float((wv * nll)[valid].sum())
            sums["w_ade"] += float((wv * ade1)[valid].sum())
            counts["agents"] += int(valid.sum())
            counts["zero_weight"] += int((wv.sum(dim=1) == 0).sum())
            # plans: predicted vs true futures
            plan_samples = one if k_plan == 1 else _draw(predictor, batch, k_plan, stored, counts)
            u_hat = planner.plan(batch.planner_input(plan_samples)).detach().double().reshape(-1)
            u_true = planner.plan(batch.true_planner_input()).detach().double().reshape(-1)
            ok = torch.isfinite(u_hat) & torch.isfinite(u_true) & valid.any(dim=1)
            counts["plan_failures"] += int((valid.any(dim=1) & ~ok).sum())
            counts["rated"] += int(ok.sum())
            counts["phantom"] += int((ok & (u_hat <= u_true - brake_margin)).sum())
            counts["missed"] += int((ok & (u_true <= u_hat - brake_margin)).sum())
    nan = float("nan")
    agents, rated = counts["agents"], counts["rated"]
    per_agent = lambda key: sums[key] / agents if agents else nan  # noqa: E731
    weighted = lambda key: sums[key] / sums["w"] if sums["w"] > 0 else nan  # noqa: E731
    return DiagnosticMetrics(
        nll=per_agent("nll") if likelihood else nan,
        ade=per_agent("ade"),
        fde=per_agent("fde"),
        min_ade=per_agent("min_ade"),
        phantom_brake_rate=counts["phantom"] / rated if rated else nan,
        missed_brake_rate=counts["missed"] / rated if rated else nan,
        weighted_nll=weighted("w_nll") if likelihood else nan,
        weighted_ade=weighted("w_ade"),
        frames=len(frames),
        agents=agents,
        zero_weight_frames=counts["zero_weight"] / len(frames) if len(frames) else nan,
        plan_failures=counts["plan_failures"],
        prediction_fallbacks=counts["fallbacks"],
    )


# --- the command ------------------------------------------------------------------------------


def diagnose_model(planner: Planner, planner_spec: dict[str, Any], model: Predictor, scenario: str = "jaywalk",
                   root: Path | str = "capo-results", n_frames: int = 200, seed: int = 0,
                   collect: CollectConfig | None = None, diag: DiagnoseConfig | None = None,
                   k_min_ade: int = 10) -> DiagnosticMetrics:
    """The diagnosis of one model for one planner (a grid cell's diagnostic columns).

    Frames: :func:`diagnostic_frames` of ``scenario``'s test config, cached in
    ``root/diagnose`` and shared by every model of the planner. An unfitted
    :class:`ConstantVelocityPredictor` is first fitted on the planner's training data
    (:func:`fitted_constant_velocity`, ``root/datasets``, ``collect``). Returns
    :func:`diagnose`'s record.
    """
    from capo.scenarios import scenario_config

    root = Path(root)
    test_cfg = scenario_config(scenario, "test")
    frames = diagnostic_frames(test_cfg, planner, n_frames, seed=seed, root=root / "diagnose",
                               planner_spec=planner_spec, diag=diag)
    if isinstance(model, ConstantVelocityPredictor) and not model.spread_fitted:
        model = fitted_constant_velocity(scenario, planner, planner_spec, collect, root / "datasets",
                                         window=model.window)
    return diagnose(planner, model, frames, k_min_ade=k_min_ade, seed=seed)


def run_diagnose(planner: str, predictor: str, frames: int = 200, seed: int = 0, scenario: str = "jaywalk",
                 root: Path | str = "capo-results", collect: CollectConfig | None = None,
                 k_min_ade: int = 10, diag: DiagnoseConfig | None = None) -> DiagnosticMetrics:
    """``capo diagnose``: score ``predictor`` (a registered name or a checkpoint) for ``planner`` (a registered name).

    :func:`diagnose_model` with the planner built by name: frames cached in
    ``root/diagnose``; ``constant_velocity`` by name gets its spread fitted on the
    planner's training data in ``root/datasets`` (collected with ``collect`` if absent).
    """
    from capo.predictors.build import build_predictor
    from capo.registry import make_planner
    from capo.scenarios import scenario_config

    plan = make_planner(planner)
    model = build_predictor(predictor, scenario_config(scenario, "test"), seed=seed)
    return diagnose_model(plan, plan.spec(), model, scenario, root, n_frames=frames, seed=seed, collect=collect,
                          diag=diag, k_min_ade=k_min_ade)


def diagnosis_json(result: DiagnosticMetrics) -> str:
    """``result`` as strict JSON (NaN -> null), for ``capo diagnose --json``."""
    clean = {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in result.as_dict().items()}
    return json.dumps(clean, indent=2)


def format_diagnosis(planner: str, predictor: str, result: DiagnosticMetrics) -> str:
    """One line per field after frames and agents (key, value, unit), for ``capo diagnose`` without ``--json``."""
    lines = [f"planner={planner} predictor={predictor} frames={result.frames} agents={result.agents}"]
    for info in result.fields_info():
        if info.key in ("frames", "agents"):
            continue
        value = getattr(result, info.key)
        text = "nan" if isinstance(value, float) and math.isnan(value) else f"{value:.4g}"
        lines.append(f"  {info.key:<22}{text:>10}  {info.unit}".rstrip())
    return "\n".join(lines)
