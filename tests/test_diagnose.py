"""Control-aware evaluation (capo.diagnose): metrics on hand-built frames with known answers, then recording."""

from __future__ import annotations

import json
import math

import pytest
import torch

from capo.counterfactual import counterfactual_weights
from capo.data import FIELDS, FrameDataset
from capo.diagnose import (
    COUNT_KEYS,
    KEYS,
    DiagnoseConfig,
    DiagnosticFrames,
    DiagnosticMetrics,
    diagnose,
    diagnosis_json,
    diagnostic_frames,
    fitted_constant_velocity,
    format_diagnosis,
    oracle_weights,
    record_frames,
    run_diagnose,
)
from capo.evaluate import episode_seeds
from capo.predictors.base import Predictor
from capo.predictors.constant_velocity import ConstantVelocityPredictor
from capo.predictors.oracle import OraclePredictor
from capo.seeds import episode_list, space_of
from planners.base import Planner, PlannerInput, RoadSpec
from planners.idm import IDMPlanner
from scenarios.jaywalk import JaywalkConfig, jaywalk_config

P, T, DT = 10, 30, 0.1
LANE = 1.75  # [m] RoadSpec().lane_center
BRAKE = -4.0  # [m/s^2] BandBrake's answer to an agent in the lane
CFG = JaywalkConfig()


class BandBrake(Planner):
    """Brakes at ``BRAKE`` when any valid agent's any future point is within 1 m of the lane centre, else 0."""

    differentiable = False

    def compute_plan(self, inp: PlannerInput) -> torch.Tensor:
        near = ((inp.futures[..., 1] - inp.road.lane_center).abs() < 1.0).flatten(2).any(dim=-1) & inp.mask
        return torch.where(near.any(dim=1), BRAKE, 0.0).to(inp.futures.dtype)


class Shifted(Predictor):
    """Returns the true futures, with agent 0's y set to ``y0`` when given (never has a likelihood)."""

    name = "shifted"

    def __init__(self, y0: float | None = None, dx0: float = 0.0) -> None:
        super().__init__(horizon=T)
        self.y0, self.dx0 = y0, dx0

    def sample(self, batch, k):
        fut = batch.agents_future.clone()
        fut[:, 0, :, 0] += self.dx0
        if self.y0 is not None:
            fut[:, 0, :, 1] = self.y0
        return fut[:, :, None].expand(-1, -1, k, -1, -1)


def _dataset(past: torch.Tensor, future: torch.Tensor, mask: torch.Tensor) -> FrameDataset:
    f = past.shape[0]
    extra = {"episode": torch.arange(f, dtype=torch.int64)} if "episode" in FIELDS else {}
    return FrameDataset(ego=torch.tensor([[0.0, 10.0, 0.0]]).expand(f, 3).clone(), ego_past=torch.zeros(f, P, 2),
                        ego_future=torch.zeros(f, T, 2), agents_past=past, agents_future=future, mask=mask,
                        road=RoadSpec(dt=DT), **extra)


def toy_frames(crossing: list[bool], weights: torch.Tensor | None = None) -> DiagnosticFrames:
    """One frame per entry, two agents standing 30 m ahead: agent 0 in the lane where ``crossing``, else 8 m left.

    Agent 1 stands on the far sidewalk (y = 12 m). The oracle's 10 samples of every agent
    are its truth; ``weights`` default to ``oracle_weights`` of :class:`BandBrake`.
    """
    f = len(crossing)
    pos = torch.tensor([[30.0, 8.0], [30.0, 12.0]]).repeat(f, 1, 1)  # [F, 2, 2]
    pos[torch.tensor(crossing), 0, 1] = LANE
    past = pos[:, :, None].expand(f, 2, P, 2).clone()
    future = pos[:, :, None].expand(f, 2, T, 2).clone()
    data = _dataset(past, future, torch.ones(f, 2, dtype=torch.bool))
    oracle = future[:, :, None].expand(f, 2, 10, T, 2).clone()
    w = oracle_weights(BandBrake(), data, oracle) if weights is None else weights
    return DiagnosticFrames(data, oracle, w)


CROSSING = [True, False, False, True, False]  # 2 of 5 frames: the truth brakes


def test_true_futures_score_zero_phantom_and_missed_brakes():
    frames = toy_frames(CROSSING, weights=torch.ones(5, 2))
    out = diagnose(BandBrake(), Shifted(), frames)
    assert set(KEYS) <= set(out.as_dict())
    assert out.phantom_brake_rate == 0.0 and out.missed_brake_rate == 0.0
    assert out.ade == 0.0 and out.fde == 0.0 and out.min_ade == 0.0 and out.weighted_ade == 0.0
    assert math.isnan(out.nll) and math.isnan(out.weighted_nll)  # no likelihood
    assert out.frames == 5 and out.agents == 10


def test_phantom_and_missed_brakes_on_a_known_case():
    frames = toy_frames(CROSSING)
    # agent 0 predicted in the lane everywhere: the 3 frames whose truth is clear are phantom brakes
    phantom = diagnose(BandBrake(), Shifted(y0=LANE), frames)
    assert phantom.phantom_brake_rate == pytest.approx(3 / 5) and phantom.missed_brake_rate == 0.0
    # agent 0 predicted far away everywhere: the 2 crossing frames are missed brakes
    missed = diagnose(BandBrake(), Shifted(y0=20.0), frames)
    assert missed.missed_brake_rate == pytest.approx(2 / 5) and missed.phantom_brake_rate == 0.0
    # the brake difference (4 m/s^2) is below a 5 m/s^2 margin: nothing counts
    assert diagnose(BandBrake(), Shifted(y0=LANE), frames, brake_margin=5.0).phantom_brake_rate == 0.0


def test_oracle_weights_known_values_and_equal_the_engine():
    frames = toy_frames(CROSSING)
    # replacing a crossing agent 0 by itself changes nothing; oracle samples equal the truth -> all zero
    assert torch.equal(frames.weights, torch.zeros(5, 2))
    # an oracle that sometimes puts agent 0 in the lane: w_0 = |0 - BRAKE| in the clear frames
    oracle = frames.oracle_samples.clone()
    oracle[:, 0, 3, :, 1] = LANE
    w = oracle_weights(BandBrake(), frames.data, oracle, chunk=2)
    expected = torch.tensor([[0.0 if c else -BRAKE, 0.0] for c in CROSSING])
    assert torch.equal(w, expected)
    assert torch.equal(w, counterfactual_weights(BandBrake(), frames.data.batch(slice(None)), oracle, reduce="max"))


def test_weights_belong_to_the_scene_not_the_scored_model():
    crossing = [False, False, False, True]
    base = toy_frames(crossing)
    oracle = base.oracle_samples.clone()
    oracle[:2, 0, 0, :, 1] = LANE  # frames 0, 1: agent 0 could cross -> weight 4; frames 2, 3: weight 0
    w = oracle_weights(BandBrake(), base.data, oracle)
    frames = DiagnosticFrames(base.data, oracle, w)
    before = frames.weights.clone()
    results = [diagnose(BandBrake(), model, frames) for model in (Shifted(), Shifted(dx0=2.0), Shifted(y0=20.0))]
    assert torch.equal(frames.weights, before)  # scoring never touches the weights
    assert [r.zero_weight_frames for r in results] == [0.5] * 3
    # weighted_ade = sum w ade / sum w: only agent 0 of frames 0 and 1 carries weight
    assert results[0].weighted_ade == 0.0
    assert results[1].weighted_ade == pytest.approx(2.0)  # agent 0 off by 2 m at every step
    assert results[1].ade == pytest.approx(2.0 * 4 / 8)  # unweighted: 4 of 8 agents off by 2 m
    y_err = (20.0 - 8.0)  # frames 0, 1: agent 0 truly at y = 8, predicted at 20
    assert results[2].weighted_ade == pytest.approx(y_err)


def test_weighted_nll_normalisation_and_all_zero_weights():
    g = torch.Generator().manual_seed(0)
    f, n = 4, 3
    start = torch.rand(f, n, 2, generator=g) * 10
    vel = torch.randn(f, n, 2, generator=g)
    times = torch.arange(-(P - 1), T + 1, dtype=torch.float32) * DT
    traj = start[:, :, None] + vel[:, :, None] * times[:, None]
    future = traj[:, :, P:] + 0.3 * torch.randn(f, n, T, 2, generator=g)
    mask = torch.ones(f, n, dtype=torch.bool)
    mask[2, 2] = False
    data = _dataset(traj[:, :, :P].clone(), future, mask)
    oracle = future[:, :, None].expand(f, n, 10, T, 2).clone()
    w = torch.tensor([[1.0, 0.0, 2.0], [0.0, 0.0, 0.0], [0.5, 0.0, 9.0], [0.0, 3.0, 0.0]])  # [2, 2] masked
    cv = ConstantVelocityPredictor(CFG).set_spread(torch.full((T,), 0.3))
    out = diagnose(BandBrake(), cv, DiagnosticFrames(data, oracle, w))
    nll = -cv.log_prob(data.batch(slice(None))).double()
    wv = torch.where(mask, w.double(), 0.0)
    assert out.weighted_nll == pytest.approx(float((wv * nll).sum() / wv.sum()), rel=1e-6)
    assert out.nll == pytest.approx(float(nll[mask].mean()), rel=1e-6)
    assert out.zero_weight_frames == pytest.approx(1 / 4)
    none = diagnose(BandBrake(), cv, DiagnosticFrames(data, oracle, torch.zeros(f, n)))
    assert math.isnan(none.weighted_nll) and math.isnan(none.weighted_ade) and math.isfinite(none.nll)
    assert none.zero_weight_frames == 1.0


def test_oracle_is_scored_on_its_stored_samples():
    frames = toy_frames(CROSSING)
    frames.oracle_samples[:, :, 1:, :, 0] += 1.0  # samples 1.. are 1 m off, sample 0 is the truth
    out = diagnose(BandBrake(), OraclePredictor(CFG), frames)
    assert out.ade == 0.0 and out.min_ade == 0.0 and math.isnan(out.nll)
    with pytest.raises(ValueError, match="oracle samples"):
        diagnose(BandBrake(), OraclePredictor(CFG), frames, k_min_ade=11)


def test_format_diagnosis_names_every_key():
    text = format_diagnosis("band", "shifted", diagnose(BandBrake(), Shifted(), toy_frames(CROSSING)))
    for key in KEYS:
        assert key in text


def _nan_as_none(d: dict) -> dict:
    return {k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in d.items()}


def test_diagnostic_metrics_declare_their_display_info_and_read_back():
    metrics = DiagnosticMetrics.metrics()
    assert tuple(f.key for f in metrics) == KEYS and all(f.higher_is_better is False for f in metrics)
    info = {f.key: f for f in DiagnosticMetrics.fields_info()}
    assert tuple(info) == KEYS + COUNT_KEYS and all(f.label for f in info.values())
    assert info["phantom_brake_rate"].format(0.6) == "60.0%" and info["ade"].format(1.234) == "1.23"
    assert info["nll"].unit == "nats" and info["ade"].unit == "m" and info["frames"].higher_is_better is None
    out = diagnose(BandBrake(), Shifted(y0=LANE), toy_frames(CROSSING))
    stored = json.loads(diagnosis_json(out))  # NaN -> null, as the store keeps it
    back = DiagnosticMetrics.from_dict(stored)
    assert math.isnan(back.nll) and back.phantom_brake_rate == out.phantom_brake_rate == pytest.approx(3 / 5)
    assert _nan_as_none(back.as_dict()) == _nan_as_none(out.as_dict()) == stored
    with pytest.raises(ValueError, match="unknown diagnostic field 'nope'.*known: nll"):
        DiagnosticMetrics.from_dict({"nope": 1.0})


def test_committed_store_diagnoses_read_as_records():
    import sqlite3
    from pathlib import Path

    store = Path(__file__).parent.parent / "results" / "paper" / "results.sqlite"
    conn = sqlite3.connect(f"file:{store}?mode=ro", uri=True)
    rows = [json.loads(r[0]) for r in conn.execute("SELECT metrics_json FROM diagnostics WHERE status = 'done'")]
    conn.close()
    assert rows
    for row in rows:
        record = DiagnosticMetrics.from_dict(row)
        assert _nan_as_none(record.as_dict()) == row


# --- recording on the simulator (tiny) -----------------------------------------------------------

SIM_CFG = jaywalk_config("test", max_time=5.0)
TINY = DiagnoseConfig(batch_episodes=2, frame_stride=10, drive_k=1)  # quick: the expert on 1 sample


def test_recorded_frames_from_the_test_configuration(tmp_path):
    planner = IDMPlanner()
    frames = diagnostic_frames(SIM_CFG, planner, 4, seed=0, root=tmp_path, diag=TINY)
    frames.validate()
    assert len(frames) == 4 and frames.data.mask.any(dim=1).all()
    f, n = frames.data.mask.shape
    assert frames.oracle_samples.shape == (f, n, 10, T, 2) and frames.weights.shape == (f, n)
    assert torch.all(frames.weights[~frames.data.mask] == 0)
    # the oracle samples start where the agents are now (aligned with the recorded agents)
    valid = frames.data.mask
    first = frames.oracle_samples[:, :, :, 0][valid]  # [V, K, 2]
    now = frames.data.agents_past[:, :, -1][valid]
    assert float((first - now[:, None]).norm(dim=-1).max()) < 0.5
    # disjoint seeds: every frame comes from the "diagnose" space, none from tests or collection
    seeds = set(frames.episode.tolist())
    assert {space_of(s) for s in seeds} == {"diagnose"}
    assert not seeds & set(episode_seeds(0, 1000)) and not seeds & set(episode_list("collect", 0, 1000))
    # cached: the second call loads the same arrays
    again = diagnostic_frames(SIM_CFG, planner, 4, seed=0, root=tmp_path, diag=TINY)
    assert torch.equal(again.oracle_samples, frames.oracle_samples) and torch.equal(again.weights, frames.weights)
    assert torch.equal(again.data.agents_future, frames.data.agents_future)
    truth = diagnose(planner, Shifted(), again)
    assert truth.phantom_brake_rate == 0.0 and truth.missed_brake_rate == 0.0 and truth.ade == 0.0
    cv = diagnose(planner, ConstantVelocityPredictor(SIM_CFG), again)
    assert cv.ade > 0 and cv.min_ade == pytest.approx(cv.ade)  # unfitted CV: deterministic
    with pytest.raises(ValueError, match="weights of planner"):
        diagnose(IDMPlanner(time_headway=2.0), Shifted(), again)  # another planner's weights


def test_recording_is_deterministic_and_extends():
    one = DiagnoseConfig(batch_episodes=1, frame_stride=10, drive_k=1)
    few = record_frames(SIM_CFG, IDMPlanner(), 1, seed=1, diag=one)
    more = record_frames(SIM_CFG, IDMPlanner(), 2, seed=1, diag=one)
    n = few.data.mask.shape[1]
    assert torch.equal(few.data.agents_future, more.data.agents_future[:1, :n])
    assert torch.equal(few.oracle_samples, more.oracle_samples[:1, :n])


def test_run_diagnose_reports_every_key_as_json(tmp_path):
    out = run_diagnose("idm", "oracle", frames=2, root=tmp_path, diag=DiagnoseConfig(batch_episodes=1, drive_k=1))
    parsed = json.loads(diagnosis_json(out))
    assert set(KEYS) | set(COUNT_KEYS) == set(parsed)
    assert parsed["nll"] is None and parsed["weighted_nll"] is None  # the oracle has no likelihood
    assert parsed["frames"] == 2 and parsed["min_ade"] <= parsed["ade"] + 1e-9
    assert list((tmp_path / "diagnose").glob("diagnose-idm-*.safetensors"))


def test_fitted_constant_velocity_uses_the_training_data_set(tmp_path):
    from capo.data import CollectConfig, dataset_key
    from capo.scenarios import scenario_config

    planner = IDMPlanner()
    spec = {"name": "idm", "config": {}}
    collect = CollectConfig(episodes=1)
    # a stand-in for the planner's training data set, where load_or_collect looks for it
    g = torch.Generator().manual_seed(1)
    f, n, sigma = 400, 2, 0.2  # [m]
    times = torch.arange(-(P - 1), T + 1, dtype=torch.float32) * DT
    traj = torch.rand(f, n, 1, 2, generator=g) * 10 + torch.randn(f, n, 1, 2, generator=g) * times[:, None]
    future = traj[:, :, P:] + sigma * torch.randn(f, n, T, 2, generator=g)
    data = _dataset(traj[:, :, :P].clone(), future, torch.ones(f, n, dtype=torch.bool))
    key = dataset_key(scenario_config("jaywalk", "train"), spec, collect)
    data.save(tmp_path / f"idm-{key}.safetensors", {"key": key})
    cv = fitted_constant_velocity("jaywalk", planner, spec, collect, tmp_path, window=3)
    assert cv.has_likelihood and cv.window == 3
    assert torch.allclose(cv.sigma, torch.full((T,), sigma), rtol=0.08)


def test_a_likelihood_model_gets_an_nll():
    from capo.predictors.r2p2 import R2P2Predictor

    frames = toy_frames(CROSSING, weights=torch.ones(5, 2))
    model = R2P2Predictor(CFG, seed=0, hidden=8)
    out = diagnose(BandBrake(), model, frames)
    with torch.no_grad():
        nll = -model.log_prob(frames.data.batch(slice(None))).double()
    assert out.nll == pytest.approx(float(nll.mean()), rel=1e-5)
    assert out.weighted_nll == pytest.approx(out.nll, rel=1e-5)  # uniform weights
    assert math.isfinite(out.min_ade) and math.isfinite(out.ade)
