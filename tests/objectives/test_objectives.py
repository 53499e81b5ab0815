"""Objectives: contract over every registered objective x built-in planner, estimators, bad inputs, training."""

from __future__ import annotations

import logging
import math
import warnings
from dataclasses import replace

import pytest
import torch
from scenes import PLANNER_NAMES, SCENARIO, P, T, approaching_batch, make_batch, tiny_dataset
from torch import nn

from capo.batch import SceneBatch
from capo.objectives import PlannerWeightedObjective, build_objective
from capo.objectives.gradient import control_gradient
from capo.predictors.r2p2 import R2P2Predictor
from capo.registry import OBJECTIVES, UnknownNameError, make_planner
from capo.train import TrainConfig, train
from planners.base import PlannerInput

SMALL = {"control_error": {"k": 3}, "grad_pred": {"k": 2}, "cf_mean": {"k": 3}, "cf_max": {"k": 3}}
WEIGHTED = ("grad_pred", "grad_true", "cf_mean", "cf_max", "attention_weight")
WEIGHT_TERMS = {"w_mean", "w_max", "w_zero_frac", "w_all_zero", "w_ess", "w_max_over_mean", "event_lift",
                "w_event_sum", "w_event_n", "w_other_sum", "w_other_n"}
MAY_BE_NAN = {"w_max_over_mean", "event_lift"}  # undefined for all-zero weights / an empty group
ESTIMATORS = {"nll": {"likelihood"}, "control_error": {"autograd", "score_function"},
              "grad_pred": {"autograd", "sensitivity", "smoothed"},
              "grad_true": {"autograd", "sensitivity", "smoothed"}, "cf_mean": {"counterfactual"},
              "cf_max": {"counterfactual"}, "attention": {"likelihood"}, "attention_weight": {"attention"}}


def tiny_model(kind: str) -> nn.Module:
    if kind == "attention":
        from capo.predictors.attention import AttentionPredictor

        return AttentionPredictor(SCENARIO, seed=0, hidden=8, heads=2, modes=2)
    return R2P2Predictor(SCENARIO, seed=0, hidden=8)


def quiet_objective(name: str, planner, **options) -> object:
    return build_objective(name, planner, **{**SMALL.get(name, {}), **options})


def far_batch() -> SceneBatch:
    """Every agent far from the ego lane: no planner reacts to any of them."""
    b = make_batch(b=3, n=3, t=T, p=P)
    shift = torch.tensor([0.0, 1.0]) * torch.where(b.agents_past[..., :1, 1:] > 1.75, 12.0, -9.0)
    return replace(b, agents_past=b.agents_past + shift, agents_future=b.agents_future + shift)


class GaussianPredictor(nn.Module):
    """Constant velocity + a learnable offset, independent Gaussian steps of learnable std (reparameterised)."""

    has_likelihood = True
    name = "gaussian"

    def __init__(self, horizon: int, offset: tuple[float, float] = (0.0, 0.0), std: float = 0.5) -> None:
        super().__init__()
        self.horizon = horizon
        self.offset = nn.Parameter(torch.tensor(offset))
        self.log_std = nn.Parameter(torch.full((2,), math.log(std)))

    def mean(self, batch: SceneBatch) -> torch.Tensor:
        past = batch.agents_past
        vel = (past[:, :, -1] - past[:, :, -2]) / batch.road.dt
        steps = torch.arange(1, self.horizon + 1, dtype=past.dtype) * batch.road.dt
        return past[:, :, -1, None] + vel[:, :, None] * steps[:, None] + self.offset  # [B, N, T, 2]

    def sample(self, batch: SceneBatch, k: int) -> torch.Tensor:
        mu = self.mean(batch)[:, :, None]
        return mu + self.log_std.exp() * torch.randn(*mu.shape[:2], k, *mu.shape[3:])

    def log_prob_futures(self, batch: SceneBatch, futures: torch.Tensor) -> torch.Tensor:
        dist = torch.distributions.Normal(self.mean(batch)[:, :, None], self.log_std.exp())
        lp = dist.log_prob(futures).sum(dim=(-2, -1))
        return torch.where(batch.mask[:, :, None], lp, torch.zeros_like(lp))

    def log_prob(self, batch: SceneBatch) -> torch.Tensor:
        return self.log_prob_futures(batch, batch.agents_future[:, :, None])[:, :, 0]


# --- contract ----------------------------------------------------------------------------------


@pytest.mark.parametrize("planner_name", PLANNER_NAMES)
@pytest.mark.parametrize("name", OBJECTIVES.names())
def test_contract(name: str, planner_name: str) -> None:
    torch.manual_seed(0)
    planner = make_planner(planner_name)
    objective = quiet_objective(name, planner)
    model = tiny_model(objective.predictor)
    batch = make_batch(b=4, n=3, t=T, p=P)
    result = objective.loss(model, batch)
    loss, terms = result.loss, result.terms
    assert loss.dim() == 0 and torch.isfinite(loss)
    assert (result.weights is not None) == isinstance(objective, PlannerWeightedObjective)
    assert {"loss", "nll", "planner_calls"} <= set(terms) and all(isinstance(v, float) for v in terms.values())
    assert all(math.isfinite(v) for k, v in terms.items() if k not in MAY_BE_NAN)
    if name in WEIGHTED:
        assert WEIGHT_TERMS <= set(terms)
    if name in ESTIMATORS:
        assert objective.estimator in ESTIMATORS[name]
    assert objective.stats["batches"] == 1 and objective.stats["planner_calls"] == terms["planner_calls"]
    loss.backward()
    grads = [p.grad for p in model.parameters()]
    assert all(g is not None and torch.isfinite(g).all() for g in grads)
    moved = sum(float(g.abs().sum()) for g in grads)
    if name in WEIGHTED and planner_name != "stopper":  # the stopper's weights may all be zero on 4 scenes
        assert terms["w_max"] > 0, "the crossing agent should get a weight"
    # no signal when every weight is zero or every sample gets the true control (the stopper, often)
    silent = (name in WEIGHTED and terms["w_max"] == 0) or (name == "control_error" and terms["control_error"] == 0)
    if not silent:
        assert moved > 0, "no gradient reached the model"


def test_estimators_and_notes(caplog: pytest.LogCaptureFixture) -> None:
    """The estimator follows the planner's declared capabilities; a fallback is a note (logged once), no warning."""
    idm, stopper, mpc = make_planner("idm"), make_planner("stopper"), make_planner("mpc")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert build_objective("control_error", idm).estimator == "autograd"
        grad = build_objective("grad_true", idm)
        assert grad.estimator == "autograd" and grad.notes == [] and grad.name == "grad_true"
        with caplog.at_level(logging.INFO, logger="capo"):
            ce = build_objective("control_error", stopper)
            fd = build_objective("grad_pred", stopper)
            sens = build_objective("grad_pred", mpc)
    assert ce.estimator == "score_function" and "score-function" in ce.notes[0]
    assert fd.estimator == "smoothed" and len(fd.notes) == 1 and "smoothed" in fd.notes[0]
    assert sens.estimator == "sensitivity" and "sensitivity" in sens.notes[0]
    assert build_objective("control_error", mpc).estimator == "score_function"  # its choices: autograd, score
    logged = [r.getMessage() for r in caplog.records if r.name == "capo"]
    assert logged == ce.notes + fd.notes + sens.notes
    fd.note("planner StopperPlanner is not differentiable; using the smoothed estimator")
    assert len(fd.notes) == 1  # each note once
    with pytest.raises(ValueError, match="not differentiable"):
        build_objective("grad_true", stopper, method="autograd")
    with pytest.raises(ValueError, match="control_gradient"):
        build_objective("grad_true", stopper, method="sensitivity")


def test_estimator_choice_in_one_place() -> None:
    from capo.objectives.estimators import choose_estimator, supported_estimators

    assert supported_estimators(make_planner("idm"))[0] == "autograd"
    assert supported_estimators(make_planner("mpc"))[0] == "sensitivity"
    assert supported_estimators(make_planner("stopper")) == ("smoothed", "finite_difference", "score_function")
    assert choose_estimator(make_planner("stopper"), "auto", ("autograd", "score_function")) == "score_function"
    with pytest.raises(ValueError, match="unknown estimator"):
        choose_estimator(make_planner("idm"), "magic", ("autograd",))


class _SensitivityIDM:
    """A plain plugin: a non-differentiable view of IDM offering ``control_gradient`` (as a solver's sensitivity)."""

    differentiable = False

    def __init__(self) -> None:
        self.inner = make_planner("idm")

    def plan(self, inp: PlannerInput) -> torch.Tensor:
        with torch.no_grad():
            return self.inner.plan(inp)

    def control_gradient(self, inp: PlannerInput) -> torch.Tensor:
        fut = inp.futures.detach().clone().requires_grad_(True)
        with torch.enable_grad():
            (g,) = torch.autograd.grad(self.inner.plan(replace(inp, futures=fut)).sum(), fut)
        return g


def test_sensitivity_path_is_used_and_matches_autograd() -> None:
    batch = make_batch(b=4, n=3, t=T, p=P)
    adjoint = build_objective("grad_true", _SensitivityIDM())
    assert adjoint.estimator == "sensitivity" and "sensitivity" in adjoint.notes[0]
    model = tiny_model("r2p2")
    a = adjoint.loss(model, batch).terms
    b = build_objective("grad_true", make_planner("idm")).loss(model, batch).terms
    assert a["w_mean"] == pytest.approx(b["w_mean"]) and a["loss"] == pytest.approx(b["loss"])


# --- gradient weights: finite differences against autograd --------------------------------------


@pytest.mark.parametrize(("planner_name", "method", "gaps"), [("idm", "autograd", (25.0, 30.0, 40.0)),
                                                               ("mpc", "sensitivity", (12.0, 16.0, 20.0))])
def test_finite_differences_match_exact_gradients(planner_name: str, method: str, gaps: tuple) -> None:
    batch = approaching_batch(gaps)
    inp = batch.true_planner_input()
    planner = make_planner(planner_name)
    exact, _, _ = control_gradient(planner, inp, method)
    fd, calls, rows = control_gradient(planner, inp, "finite_difference", fd_step=0.01)
    assert (exact[:, 0].abs().sum(dim=(-2, -1)) > 0).all()
    torch.testing.assert_close(fd, exact, atol=1e-4, rtol=1e-3)
    assert rows <= 3 + 4 * T * int(batch.mask.sum()) and calls >= 1
    # the objective's default step (5 cm) agrees too
    model = tiny_model("r2p2")
    w_exact = quiet_objective("grad_true", planner).loss(model, batch).terms["w_mean"]
    w_fd = quiet_objective("grad_true", planner, method="finite_difference").loss(model, batch).terms["w_mean"]
    assert w_exact > 0 and w_fd == pytest.approx(w_exact, rel=1e-3)


@pytest.mark.parametrize(("planner_name", "method", "gaps"), [("idm", "autograd", (25.0, 30.0, 40.0)),
                                                               ("mpc", "sensitivity", (12.0, 16.0, 20.0))])
def test_smoothed_estimator_approaches_exact_gradients(planner_name: str, method: str, gaps: tuple) -> None:
    """On a smooth case the smoothed estimate tends to the exact gradient as sigma -> 0 (d orthogonal pairs)."""
    inp = approaching_batch(gaps).true_planner_input()
    planner = make_planner(planner_name)
    exact, _, _ = control_gradient(planner, inp, method)
    errors = []
    for sigma in (0.3, 0.03, 1e-3):
        smooth, calls, rows = control_gradient(planner, inp, "smoothed", smooth_sigma=sigma, smooth_seed=5)
        assert rows <= 3 + 4 * T * int(inp.mask.sum()) and calls >= 1  # the cost of central differences
        errors.append(float((smooth - exact).abs().max()))
    assert errors[-1] < 1e-3 * float(exact.abs().max()) + 1e-6
    assert errors[-1] <= errors[0]


# --- bad inputs ----------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["cf_max", "cf_mean", "grad_true", "grad_pred"])
def test_all_zero_weights(name: str) -> None:
    objective = quiet_objective(name, make_planner("idm"))
    model = tiny_model("r2p2")
    result = objective.loss(model, far_batch())
    loss, terms = result.loss, result.terms
    assert float(loss.detach()) == 0.0 and terms["w_max"] == 0.0 and terms["w_zero_frac"] == 1.0
    assert objective.stats["zero_weight_batches"] == 1 and objective.stats["nan_batches"] == 0
    loss.backward()
    assert all(p.grad is not None and (p.grad == 0).all() for p in model.parameters())


class _NaNAgent(GaussianPredictor):
    """Samples of agent 0 in scene 0 are NaN."""

    def sample(self, batch: SceneBatch, k: int) -> torch.Tensor:
        s = super().sample(batch, k).clone()
        s[0, 0] = float("nan")
        return s


@pytest.mark.parametrize("name", ["cf_max", "grad_pred", "control_error"])
def test_nan_samples_are_zero_weight_and_counted(name: str) -> None:
    objective = quiet_objective(name, make_planner("idm"))
    loss = objective.loss(_NaNAgent(T), make_batch(b=4, n=3, t=T, p=P)).loss
    assert torch.isfinite(loss) and objective.stats["nan_batches"] == 1
    loss.backward()


@pytest.mark.parametrize("name", OBJECTIVES.names())
def test_empty_batch(name: str) -> None:
    objective = quiet_objective(name, make_planner("idm"))
    model = tiny_model(objective.predictor)
    batch = make_batch(b=2, n=3, t=T, p=P)
    result = objective.loss(model, replace(batch, mask=torch.zeros_like(batch.mask)))
    loss, terms = result.loss, result.terms
    assert torch.isfinite(loss) and objective.stats["empty_batches"] == 1 and terms["planner_calls"] == 0
    loss.backward()


def test_wrong_predictor_names_and_options() -> None:
    idm = make_planner("idm")
    with pytest.raises(TypeError, match="attention predictor"):
        build_objective("attention_weight", idm).loss(tiny_model("r2p2"), make_batch(b=2, n=2, t=T, p=P))
    from capo.predictors.constant_velocity import ConstantVelocityPredictor

    with pytest.raises(TypeError, match="likelihood"):
        build_objective("cf_max", idm).loss(ConstantVelocityPredictor(SCENARIO), make_batch(b=2, n=2, t=T, p=P))
    with pytest.raises(UnknownNameError, match="cf_max"):
        build_objective("cf_maximum", idm)
    with pytest.raises(TypeError, match="its options: .*normalize"):
        build_objective("cf_max", idm, K=10)


def test_name_comes_from_the_registry_and_bases_are_shared() -> None:
    from capo.objectives import CFMaxObjective, CFMeanObjective, CounterfactualObjective, Objective
    from capo.registry import register_objective

    register_objective("cf_max_copy", CFMaxObjective)
    try:
        obj = build_objective("cf_max_copy", make_planner("idm"))
        assert obj.name == "cf_max_copy" and isinstance(obj, CounterfactualObjective)
        with pytest.raises(TypeError, match="objective 'cf_max_copy' has no option"):
            build_objective("cf_max_copy", make_planner("idm"), K=1)
    finally:
        OBJECTIVES.unregister("cf_max_copy")
    assert issubclass(CFMeanObjective, CounterfactualObjective) and not issubclass(CFMeanObjective, CFMaxObjective)
    assert not hasattr(CFMaxObjective, "name")  # the registry name is the only one
    with pytest.raises(TypeError, match="abstract"):
        Objective(make_planner("idm"))


@pytest.mark.parametrize("normalize", ["none", "batch_mean", "sum_to_count"])
def test_weight_normalisation(normalize: str) -> None:
    batch = make_batch(b=4, n=3, t=T, p=P)
    model = tiny_model("r2p2")
    torch.manual_seed(0)
    result = quiet_objective("cf_max", make_planner("idm"), normalize=normalize, floor=0.01).loss(model, batch)
    loss, terms = result.loss, result.terms
    assert torch.isfinite(loss) and float(loss.detach()) != 0.0
    if normalize == "batch_mean":  # the mean weight is 1: with equal NLLs it would be the NLL
        assert 0.0 < abs(float(loss.detach())) < 50 * abs(terms["nll"])


# --- the score-function estimator ---------------------------------------------------------------


class _FinalX:
    """u = the final x of agent 0's (only) future: E|u - uhat| has a closed-form gradient."""

    def __init__(self, differentiable: bool) -> None:
        self.differentiable = differentiable

    def plan(self, inp: PlannerInput) -> torch.Tensor:
        return inp.futures[:, 0, 0, -1, 0]


@pytest.mark.parametrize("differentiable", [False, True])
def test_control_error_gradient_is_unbiased(differentiable: bool) -> None:
    """E|m + s Z| with m = 0.3 m, s = 0.5 m: d/dm = 2 Phi(m/s) - 1, d/dlog s = s sqrt(2/pi) exp(-m^2/2s^2)."""
    t, m, s = 4, 0.3, 0.5
    batch = make_batch(b=1, n=1, t=t, p=P)
    model = GaussianPredictor(t, offset=(m, 0.0), std=s)
    batch = replace(batch, agents_future=(model.mean(batch) - model.offset).detach())  # truth = CV extrapolation
    torch.manual_seed(0)
    objective = quiet_objective("control_error", _FinalX(differentiable), k=20000)
    result = objective.loss(model, batch)
    loss, terms = result.loss, result.terms
    loss.backward()
    normal = torch.distributions.Normal(0.0, 1.0)
    d_m = 2 * float(normal.cdf(torch.tensor(m / s))) - 1
    d_log_s = s * math.sqrt(2 / math.pi) * math.exp(-(m**2) / (2 * s**2))
    assert terms["control_error"] == pytest.approx(d_log_s + m * d_m, abs=0.02)  # E|m + sZ| itself
    assert float(model.offset.grad[0]) == pytest.approx(d_m, abs=0.05)
    assert float(model.log_std.grad[0]) == pytest.approx(d_log_s, abs=0.05)
    assert objective.estimator == ("autograd" if differentiable else "score_function")


# --- training ------------------------------------------------------------------------------------


def test_train_runs_logs_and_is_deterministic() -> None:
    data = tiny_dataset()
    cfg = TrainConfig(epochs=2, batch_size=4, holdout=0.25, k=3, seed=5)
    runs = []
    for _ in range(2):
        objective = build_objective("cf_max", make_planner("idm"))
        result = train(objective, R2P2Predictor(SCENARIO, seed=1, hidden=8), data, cfg)
        runs.append(result)
        assert objective.options.k == 3  # TrainConfig.k sets the counterfactual sample count
    log = runs[0].log
    assert len(log) == 2 and 0 <= runs[0].best_epoch <= 2
    row = log[0]
    assert {"loss", "heldout_loss", "heldout_nll", "w_mean", "planner_calls", "estimator", "wall_time"} <= set(
        row.as_dict())
    assert row.estimator == "counterfactual" and row.planner_calls > 0 and row.steps == 3
    for a, b in zip(runs[0].model.state_dict().values(), runs[1].model.state_dict().values()):
        assert torch.equal(a, b)
    assert [r.loss for r in runs[0].log] == [r.loss for r in runs[1].log]


def test_train_selects_control_error_and_skips_nonfinite_steps() -> None:
    class _Exploding(GaussianPredictor):
        def log_prob(self, batch: SceneBatch) -> torch.Tensor:
            return super().log_prob(batch) * float("nan")

    data = tiny_dataset(8)
    result = train(build_objective("nll", make_planner("idm")), _Exploding(T), data,
                   TrainConfig(epochs=1, batch_size=4, holdout=0.25))
    assert result.log[0].skipped_steps > 0 and result.log[0].steps == 0
    objective = build_objective("control_error", make_planner("idm"), k=2)
    result = train(objective, R2P2Predictor(SCENARIO, seed=0, hidden=8), data,
                   TrainConfig(epochs=1, batch_size=4, holdout=0.25))
    assert math.isfinite(result.log[0].heldout_loss) and result.log[0].control_error is not None
