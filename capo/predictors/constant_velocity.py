r"""Constant-velocity extrapolation, the naive baseline, with an optional Gaussian spread around it.

The mean path extrapolates each agent's mean velocity over the last ``window`` steps:

.. math::
    \mu_t = x_0 + t\,\Delta t\,\bar v, \qquad \bar v = (x_0 - x_{-w}) / (w\,\Delta t), \qquad t = 1..T.

Its likelihood is an isotropic Gaussian per future step, the steps independent:

.. math::
    q(y \mid x) = \prod_{t=1}^{T} \mathcal{N}(y_t;\, \mu_t,\, \sigma_t^2 I_2),

with a per-step spread :math:`\sigma \in \mathbb{R}^T` (metres) fitted by maximum likelihood
on expert frames (:meth:`ConstantVelocityPredictor.fit_spread`):
:math:`\hat\sigma_t^2 = \frac{1}{2M} \sum_{m} \lVert y_{mt} - \mu_{mt} \rVert^2` over the
``M`` valid agents of the data set. Only the marginals of the steps are modelled; a
sample is the mean path plus independent per-step noise.

**Unfitted default**: ``sigma = 0`` (a point mass on the mean path). An unfitted model
has no likelihood (``has_likelihood`` is false, ``log_prob`` raises) and every sample is
the mean path, which is the plain constant-velocity baseline that closed-loop
evaluation has always used. The spread is a buffer, so a fitted model keeps it through
:func:`capo.predictors.checkpoint.save_predictor` / ``load_predictor``.

Example:
    >>> cv = ConstantVelocityPredictor(scenario_config("jaywalk")).fit_spread(train_frames)
    >>> cv.sample(batch, 1)       # [B, N, 1, T, 2], the mean path
    >>> cv.sample(batch, 10)      # [B, N, 10, T, 2], Gaussian samples around it
    >>> nll = -cv.log_prob(batch)  # [B, N] nats; 0 for masked agents
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import torch
from torch import Tensor

from capo.batch import SceneBatch
from capo.predictors.base import Predictor, standard_normal
from capo.scenarios import default_config
from scenarios.base import ScenarioConfig

if TYPE_CHECKING:
    from capo.data import FrameDataset

LOG_2PI = math.log(2.0 * math.pi)
SIGMA_FLOOR = 1e-3  # [m] smallest fitted per-step std (a data set with exact CV futures stays finite)


class _HasLikelihood:
    """``has_likelihood``: false on the class (not every instance has one), ``spread_fitted`` on an instance."""

    def __get__(self, obj: ConstantVelocityPredictor | None, owner: type) -> bool:
        return False if obj is None else obj.spread_fitted


class ConstantVelocityPredictor(Predictor):
    """Constant-velocity mean path; a Gaussian of per-step std ``sigma`` [T] (m) around it once fitted.

    ``sample(batch, k)`` returns the mean path ``k`` times, except where it is stochastic:
    by default when the spread is fitted and ``k > 1``, or whenever ``stochastic=True``
    (which needs a fitted spread). The noise is :func:`capo.predictors.base.standard_normal`
    (common random numbers in closed loop, torch's global RNG otherwise). See the module
    docstring for the model and the unfitted default.
    """

    name = "constant_velocity"
    label = "Constant velocity"
    latex = r"\textit{Constant velocity}"
    order = 6
    has_likelihood = _HasLikelihood()  # type: ignore[assignment]

    def __init__(self, scenario: ScenarioConfig | None = None, seed: int = 0, window: int = 2) -> None:
        scenario = scenario if scenario is not None else default_config()
        super().__init__(horizon=scenario.future_steps)
        self.scenario = scenario
        if window < 1:
            raise ValueError(f"window must be >= 1 step, got {window}")
        self.window = window
        self.register_buffer("sigma", torch.zeros(self.horizon))  # [T] m; 0 = unfitted

    def config_dict(self) -> dict[str, Any]:
        return {"window": self.window}

    @property
    def spread_fitted(self) -> bool:
        """Whether ``sigma`` is set (every step positive): only then is there a likelihood."""
        return bool((self.sigma > 0).all())

    # --- the mean path ------------------------------------------------------------------------

    @torch.no_grad()
    def mean_path(self, batch: SceneBatch) -> Tensor:
        """-> [B, N, T, 2] constant-velocity extrapolation (m)."""
        past = batch.agents_past
        w = min(self.window, past.shape[2] - 1)
        vel = (past[:, :, -1] - past[:, :, -1 - w]) / (w * batch.road.dt) if w > 0 else torch.zeros_like(past[:, :, -1])
        steps = torch.arange(1, self.horizon + 1, dtype=past.dtype) * batch.road.dt  # [T]
        return past[:, :, -1, None, :] + vel[:, :, None, :] * steps[:, None]

    @torch.no_grad()
    def sample(self, batch: SceneBatch, k: int, stochastic: bool | None = None) -> Tensor:
        """-> [B, N, K, T, 2]. ``stochastic`` defaults to ``spread_fitted and k > 1``."""
        mean = self.mean_path(batch)[:, :, None]  # [B, N, 1, T, 2]
        if stochastic is None:
            stochastic = self.spread_fitted and k > 1
        if not stochastic:
            return mean.expand(-1, -1, k, -1, -1).contiguous()
        self._require_spread("sample stochastically")
        noise = standard_normal(batch, k, self.horizon, dtype=mean.dtype)  # [B, N, K, T, 2]
        return mean + noise * self.sigma.to(mean.dtype)[:, None]

    # --- the likelihood -----------------------------------------------------------------------

    def log_prob_futures(self, batch: SceneBatch, futures: Tensor) -> Tensor:
        """``log q(futures | x)`` [B, N, K] (nats) of futures [B, N, K, T, 2]; 0 for masked agents."""
        self._require_spread("compute a likelihood")
        mean = self.mean_path(batch)[:, :, None].to(futures.dtype)
        sigma = self.sigma.to(futures.dtype)[:, None]  # [T, 1]
        z = (futures - mean) / sigma
        per_step = -0.5 * z.square().sum(dim=-1) - 2.0 * sigma[:, 0].log() - LOG_2PI  # [B, N, K, T]
        logq = per_step.sum(dim=-1)
        return torch.where(batch.mask[:, :, None], logq, torch.zeros_like(logq))

    def log_prob(self, batch: SceneBatch) -> Tensor:
        """``log q(batch.agents_future | x)`` [B, N] (nats); 0 for masked agents."""
        if batch.agents_future is None:
            raise ValueError("log_prob needs batch.agents_future")
        return self.log_prob_futures(batch, batch.agents_future[:, :, None])[..., 0]

    # --- fitting ------------------------------------------------------------------------------

    @torch.no_grad()
    def fit_spread(self, dataset: FrameDataset, chunk: int = 4096) -> ConstantVelocityPredictor:
        """Maximum-likelihood ``sigma`` [T] from the valid agents of ``dataset``; returns ``self``.

        ``sigma_t^2`` is the mean squared residual per coordinate at step ``t`` over the
        valid agents whose pasts and futures are finite, floored at ``SIGMA_FLOOR``. Raises
        ``ValueError`` when the data set has no such agent or another horizon.
        """
        if dataset.agents_future.shape[2] != self.horizon:
            raise ValueError(f"dataset futures have {dataset.agents_future.shape[2]} steps, "
                             f"the predictor's horizon is {self.horizon}")
        sq = torch.zeros(self.horizon, dtype=torch.float64)
        count = 0
        for start in range(0, len(dataset), chunk):
            batch = dataset.batch(slice(start, start + chunk))
            resid = (batch.agents_future - self.mean_path(batch)).double()  # [B, N, T, 2]
            ok = batch.mask & torch.isfinite(resid).flatten(2).all(dim=-1)  # [B, N]
            sq += resid[ok].square().sum(dim=(0, 2))
            count += int(ok.sum())
        if count == 0:
            raise ValueError("fit_spread: the dataset has no valid agent with finite past and future")
        var = sq / (2 * count)
        self.set_spread(var.sqrt().clamp_min(SIGMA_FLOOR))
        return self

    @torch.no_grad()
    def set_spread(self, sigma: Tensor | Any) -> ConstantVelocityPredictor:
        """Set the per-step std ``sigma`` [T] (m, finite, > 0); returns ``self``."""
        sigma = torch.as_tensor(sigma, dtype=torch.float32).reshape(-1)
        if sigma.shape != (self.horizon,):
            raise ValueError(f"sigma must have shape [{self.horizon}], got {tuple(sigma.shape)}")
        if not bool((torch.isfinite(sigma) & (sigma > 0)).all()):
            raise ValueError("sigma must be finite and > 0 at every step")
        self.sigma.copy_(sigma.to(self.sigma.device))
        return self

    def _require_spread(self, what: str) -> None:
        if not self.spread_fitted:
            raise NotImplementedError(f"predictor {self.name!r} needs a spread to {what}: call fit_spread(dataset) "
                                      "or set_spread(sigma) first (the unfitted default sigma = 0 has no density)")
