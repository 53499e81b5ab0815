"""Constant-velocity predictor: mean path, fitted Gaussian spread, likelihood, sampling, checkpoints."""

from __future__ import annotations

import math

import pytest
import torch
from torch.distributions import Normal

from capo.data import FrameDataset
from capo.objectives.base import require_likelihood
from capo.predictors.checkpoint import load_predictor, save_predictor
from capo.predictors.constant_velocity import ConstantVelocityPredictor
from planners.base import RoadSpec
from scenarios.jaywalk import JaywalkConfig

P, T, DT = 10, 30, 0.1
CFG = JaywalkConfig()
SIGMA = 0.05 + 0.04 * torch.arange(1, T + 1, dtype=torch.float64)  # [m] known per-step std, 0.09 .. 1.25


def cv_frames(f: int, n: int, sigma: torch.Tensor | None = SIGMA, seed: int = 0) -> FrameDataset:
    """``f`` frames of ``n`` walking agents whose futures are the CV path plus N(0, sigma_t^2) per coordinate.

    The last agent slot of every other frame is masked and filled with garbage.
    """
    g = torch.Generator().manual_seed(seed)
    start = torch.stack([torch.rand(f, n, generator=g) * 100.0, torch.rand(f, n, generator=g) * 10.0 - 2.0], -1)
    vel = 1.5 * torch.randn(f, n, 2, generator=g)  # [m/s]
    times = torch.arange(-(P - 1), T + 1, dtype=torch.float64) * DT
    traj = start[:, :, None].double() + vel[:, :, None].double() * times[:, None]
    past, future = traj[:, :, :P], traj[:, :, P:].clone()
    if sigma is not None:
        future += torch.randn(f, n, T, 2, generator=g, dtype=torch.float64) * sigma[:, None]
    mask = torch.ones(f, n, dtype=torch.bool)
    mask[::2, -1] = False
    past, future = past.float(), future.float()
    past[~mask] = 1e3
    future[~mask] = -1e3
    return FrameDataset(ego=torch.zeros(f, 3), ego_past=torch.zeros(f, P, 2), ego_future=torch.zeros(f, T, 2),
                        agents_past=past, agents_future=future, mask=mask, road=RoadSpec(dt=DT))


def test_mean_path_is_the_constant_velocity_extrapolation():
    data = cv_frames(3, 2, sigma=None)
    cv = ConstantVelocityPredictor(CFG)
    out = cv.sample(data.batch(slice(None)), 4)
    assert out.shape == (3, 2, 4, T, 2)
    m = data.mask
    assert torch.allclose(out[m], data.agents_future[m][:, None].expand(-1, 4, -1, -1), atol=1e-4)


def test_unfitted_default_has_no_likelihood_and_samples_the_mean_path():
    cv = ConstantVelocityPredictor(CFG)
    assert not cv.spread_fitted and not cv.has_likelihood and not ConstantVelocityPredictor.has_likelihood
    assert torch.equal(cv.sigma, torch.zeros(T))
    batch = cv_frames(2, 3).batch(slice(None))
    out = cv.sample(batch, 5)
    assert torch.equal(out, out[:, :, :1].expand_as(out))  # deterministic, as closed-loop eval expects
    with pytest.raises(NotImplementedError, match="fit_spread"):
        cv.log_prob(batch)
    with pytest.raises(NotImplementedError):
        cv.sample(batch, 2, stochastic=True)
    with pytest.raises(TypeError):
        require_likelihood("nll", cv)


def test_fitted_sigma_recovers_the_known_per_step_std():
    data = cv_frames(1500, 3)  # 3750 valid agents: ~1.2% standard error on each sigma_t
    cv = ConstantVelocityPredictor(CFG).fit_spread(data, chunk=700)  # several chunks
    assert cv.has_likelihood and cv.spread_fitted
    require_likelihood("nll", cv)
    rel = (cv.sigma.double() / SIGMA - 1).abs()
    assert float(rel.max()) < 0.05, rel


def test_fit_ignores_masked_agents_and_floors_exact_data():
    cv = ConstantVelocityPredictor(CFG).fit_spread(cv_frames(8, 3, sigma=None))
    assert torch.allclose(cv.sigma, torch.full((T,), 1e-3), atol=2e-4)  # masked garbage would be huge
    empty = cv_frames(2, 1)
    empty.mask[:] = False
    with pytest.raises(ValueError, match="no valid agent"):
        ConstantVelocityPredictor(CFG).fit_spread(empty)


def test_log_prob_is_the_analytic_gaussian_density():
    data = cv_frames(5, 3)
    batch = data.batch(slice(None))
    cv = ConstantVelocityPredictor(CFG).set_spread(SIGMA)
    logq = cv.log_prob(batch)
    assert logq.shape == (5, 3)
    mean = cv.sample(batch, 1)[:, :, 0].double()  # k = 1: the mean path even when fitted
    sigma = SIGMA.float().double()[:, None]
    expected = Normal(mean, sigma).log_prob(batch.agents_future.double()).sum(dim=(-1, -2))
    m = batch.mask
    assert torch.allclose(logq[m].double(), expected[m], rtol=1e-5, atol=1e-3)
    assert torch.all(logq[~m] == 0)
    # one hand-computed value: residual r over 2T coordinates
    r = (batch.agents_future[0, 0].double() - mean[0, 0]) / sigma
    by_hand = float(-0.5 * r.square().sum() - 2 * sigma.log().sum() - T * math.log(2 * math.pi))
    assert float(logq[0, 0]) == pytest.approx(by_hand, rel=1e-5)
    # log_prob_futures agrees per sample
    futs = torch.stack([batch.agents_future, batch.agents_future + 0.1], dim=2)
    both = cv.log_prob_futures(batch, futs)
    assert both.shape == (5, 3, 2) and torch.allclose(both[..., 0], logq)


def test_fitted_samples_are_gaussian_around_the_mean_path():
    batch = cv_frames(4, 2).batch(slice(None))
    cv = ConstantVelocityPredictor(CFG).set_spread(SIGMA)
    mean = cv.sample(batch, 1)
    assert torch.equal(cv.sample(batch, 1), mean)
    s = cv.sample(batch, 2000)
    assert s.shape == (4, 2, 2000, T, 2)
    std = (s - mean).std(dim=2).mean(dim=(0, 1, 3))  # [T]
    assert torch.allclose(std.double(), SIGMA, rtol=0.06)
    one = cv.sample(batch, 1, stochastic=True)
    assert one.shape == mean.shape and not torch.equal(one, mean)
    torch.manual_seed(3)
    again = cv.sample(batch, 5)
    torch.manual_seed(3)
    assert torch.equal(again, cv.sample(batch, 5))  # torch's global RNG outside closed loop


def test_closed_loop_noise_is_common_across_calls():
    from dataclasses import replace

    batch = cv_frames(3, 2).batch(slice(None))
    keyed = replace(batch, noise_seed=torch.tensor([11, 12, 13]), noise_step=4)
    cv = ConstantVelocityPredictor(CFG).set_spread(SIGMA)
    torch.manual_seed(0)
    a = cv.sample(keyed, 3)
    torch.manual_seed(1)
    assert torch.equal(a, cv.sample(keyed, 3))  # keyed by (episode, step), not by torch's RNG


def test_set_spread_validates():
    cv = ConstantVelocityPredictor(CFG)
    with pytest.raises(ValueError, match="shape"):
        cv.set_spread(torch.ones(T - 1))
    with pytest.raises(ValueError, match="> 0"):
        cv.set_spread(torch.zeros(T))


def test_fitted_spread_survives_the_checkpoint(tmp_path):
    cv = ConstantVelocityPredictor(CFG, window=3).set_spread(SIGMA)
    path = save_predictor(cv, tmp_path / "cv.safetensors")
    back = load_predictor(path)
    assert isinstance(back, ConstantVelocityPredictor) and back.window == 3
    assert back.has_likelihood and torch.equal(back.sigma, cv.sigma)
    batch = cv_frames(2, 2).batch(slice(None))
    assert torch.equal(back.log_prob(batch), cv.log_prob(batch))
    unfitted = load_predictor(save_predictor(ConstantVelocityPredictor(CFG), tmp_path / "u.safetensors"))
    assert not unfitted.has_likelihood

