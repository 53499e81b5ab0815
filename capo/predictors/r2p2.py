"""R2P2: an autoregressive affine normalising flow over each agent's future (PRECOG form)."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import torch
from torch import Tensor, nn

from capo.batch import SceneBatch
from capo.predictors.base import Predictor
from scenarios.jaywalk import JaywalkConfig

LOG_2PI = math.log(2.0 * math.pi)


def road_features(rel: Tensor, prev: Tensor, origin_y: Tensor, *, dt: float, y_left: float,
                  position_scale: float, velocity_scale: float) -> Tensor:
    """Normalised per-step features of a trajectory in an agent-centred frame.

    Arguments:
        rel: [..., L, 2] positions relative to the agent's current position (m).
        prev: [..., 2] the relative position one step before ``rel[..., 0, :]`` (m).
        origin_y: [...] the agent's current absolute y (m); the right curb is y = 0.

    Returns:
        [..., L, 6]: relative position, velocity (finite differences), distance to the
        right curb (y - 0) and to the left curb (y - y_left), each divided by its scale.
    """
    full = torch.cat([prev[..., None, :], rel], dim=-2)
    vel = full.diff(dim=-2) / dt  # [..., L, 2] m/s
    y = rel[..., 1] + origin_y[..., None]
    return torch.cat([rel / position_scale, vel / velocity_scale, (y / position_scale)[..., None],
                      ((y - y_left) / position_scale)[..., None]], dim=-1)


N_ROAD_FEATURES = 6


def agent_frames(batch: SceneBatch) -> tuple[Tensor, Tensor, Tensor]:
    """Agent-centred pasts with masked agents neutralised.

    Returns (past_rel [B, N, P, 2], origin_y [B, N], origin [B, N, 2]): pasts relative to the
    current position, zero for masked agents (their values may be arbitrary); the current
    y used in features (0 for masked agents); and the absolute origin to which outputs are
    added (the current position, non-finite values replaced by 0).
    """
    past = batch.agents_past
    now = past[:, :, -1]
    valid = batch.mask
    past_rel = torch.where(valid[:, :, None, None], past - now[:, :, None], torch.zeros_like(past))
    origin_y = torch.where(valid, now[..., 1], torch.zeros_like(now[..., 1]))
    origin = now.nan_to_num(nan=0.0, posinf=0.0, neginf=0.0)
    return past_rel, origin_y, origin


@dataclass(frozen=True)
class R2P2Config:
    """Options of :class:`R2P2Predictor`."""

    hidden: int = 64  # [-] width of the past encoder and the step decoder GRUs
    init_scale: float = 0.03  # [m] initial per-step std of the second-difference noise
    # (0.03 m at 10 Hz is ~3 m/s^2 of acceleration noise, ~2.8 m position std at 3 s)
    position_scale: float = 5.0  # [m] divides positions in the network inputs
    velocity_scale: float = 2.0  # [m/s] divides velocities in the network inputs

    def __post_init__(self) -> None:
        if self.hidden < 1:
            raise ValueError(f"hidden must be >= 1, got {self.hidden}")
        if not self.init_scale > 0:
            raise ValueError(f"init_scale must be > 0 m, got {self.init_scale}")


class R2P2Predictor(Predictor):
    r"""Reparameterised pushforward policy (R2P2), per-agent, in the PRECOG form.

    .. math::
        S_t = 2 S_{t-1} - S_{t-2} + m_t + e^{s_t} z_t, \quad z_t \sim \mathcal{N}(0, I_2), \quad t = 1..T

    with :math:`S_0` the current position and :math:`S_{-1}` the previous one. The mean
    :math:`m_t \in \mathbb{R}^2` and the unconstrained :math:`s_t \in \mathbb{R}^{2 \times 2}`
    come from a GRU decoder whose state starts from a GRU encoding of the agent's past
    and is fed the generated prefix :math:`S_{<t}` (road-frame features, including the
    distances to both curbs). The log-density is

    .. math::
        \log q(S) = \sum_t \log \mathcal{N}(z_t; 0, I) - \operatorname{tr} s_t,

    since :math:`\log |\det e^{s}| = \operatorname{tr} s`. Agents are independent. The
    model works in each agent's frame (origin at its current position), so absolute
    x (up to hundreds of metres) never enters the networks.

    References:
        Rhinehart et al., "R2P2: A ReparameteRized Pushforward Policy for Diverse,
        Precise Generative Path Forecasting", ECCV 2018; Rhinehart et al., "PRECOG", ICCV 2019.

    Example:
        >>> model = R2P2Predictor(JaywalkConfig(), seed=0, hidden=32)
        >>> futures = model.sample(batch, k=4)  # [B, N, 4, T, 2], reparameterised
        >>> nll = -model.log_prob(batch)  # [B, N]; 0 for masked agents
    """

    name = "r2p2"
    has_likelihood = True
    trainable = True

    def __init__(self, scenario: JaywalkConfig | None = None, seed: int = 0, **options: Any) -> None:
        scenario = scenario or JaywalkConfig()
        super().__init__(horizon=scenario.future_steps)
        self.scenario = scenario
        self.config = R2P2Config(**options)
        self.seed = seed
        self.dt = scenario.geometry.dt  # [s]
        self.y_left = scenario.geometry.y_curb_left  # [m]
        h = self.config.hidden
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            self.encoder = nn.GRU(N_ROAD_FEATURES, h, batch_first=True)
            self.init = nn.Linear(h, h)
            self.decoder = nn.GRU(N_ROAD_FEATURES, h, batch_first=True)
            self.head = nn.Linear(h, 6)  # [m (2), s (2x2, row-major)]
            with torch.no_grad():
                self.head.weight.mul_(0.1)
                self.head.bias.zero_()
                self.head.bias[[2, 5]] = math.log(self.config.init_scale)

    def config_dict(self) -> dict[str, Any]:
        return {"seed": self.seed, **asdict(self.config)}

    @torch.no_grad()
    def set_constant_output(self, m: Tensor | None = None, s: Tensor | None = None) -> None:
        """Test hook: make ``m_t = m`` [2] and ``s_t = s`` [2, 2] for every step and input.

        Zeroes the output layer's weights and writes the biases; default m = 0, s = 0.
        """
        m = torch.zeros(2) if m is None else torch.as_tensor(m, dtype=torch.float32)
        s = torch.zeros(2, 2) if s is None else torch.as_tensor(s, dtype=torch.float32)
        self.head.weight.zero_()
        self.head.bias.copy_(torch.cat([m.reshape(2), s.reshape(4)]))

    # --- internals -------------------------------------------------------------------

    def _features(self, rel: Tensor, prev: Tensor, origin_y: Tensor) -> Tensor:
        c = self.config
        return road_features(rel, prev, origin_y, dt=self.dt, y_left=self.y_left,
                             position_scale=c.position_scale, velocity_scale=c.velocity_scale)

    def _encode(self, batch: SceneBatch) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """-> (h0 [1, B*N, H], S_-1 relative [B*N, 2], origin_y [B*N], origin [B, N, 2])."""
        dtype = self.head.weight.dtype
        past_rel, origin_y, origin = agent_frames(batch)
        past_rel, origin_y = past_rel.to(dtype).flatten(0, 1), origin_y.to(dtype).flatten()
        feats = self._features(past_rel, past_rel[:, 0], origin_y)  # [BN, P, 6]
        _, h = self.encoder(feats)
        h0 = torch.tanh(self.init(h))  # [1, BN, H]
        prev = past_rel[:, -2] if past_rel.shape[1] > 1 else past_rel[:, -1]
        return h0, prev, origin_y, origin

    def _head(self, out: Tensor) -> tuple[Tensor, Tensor]:
        """[..., H] -> (m [..., 2], s [..., 2, 2])."""
        raw = self.head(out)
        return raw[..., :2], raw[..., 2:].unflatten(-1, (2, 2))

    # --- public API ------------------------------------------------------------------

    def _teacher_forced(self, batch: SceneBatch, futures: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """futures [B, N, K, T, 2] -> (m, second differences S_t - 2S_{t-1} + S_{t-2}, s)."""
        b, n, k, t = futures.shape[:4]
        h0, prev, origin_y, origin = self._encode(batch)
        rel = futures.to(h0.dtype) - origin[:, :, None, None].to(h0.dtype)
        rel = torch.where(batch.mask[:, :, None, None, None], rel, torch.zeros_like(rel)).flatten(0, 2)  # [BNK,T,2]
        prev = prev.repeat_interleave(k, 0)  # S_-1
        inputs = torch.cat([torch.zeros_like(rel[:, :1]), rel[:, :-1]], dim=1)  # S_0 .. S_{T-1}
        feats = self._features(inputs, prev, origin_y.repeat_interleave(k, 0))
        out, _ = self.decoder(feats, h0.repeat_interleave(k, 1))
        m, s = self._head(out)
        seq = torch.cat([prev[:, None], inputs[:, :1], rel], dim=1)  # S_-1 .. S_T
        accel = seq[:, 2:] - 2 * seq[:, 1:-1] + seq[:, :-2]
        return tuple(x.unflatten(0, (b, n, k)) for x in (m, accel, s))  # type: ignore[return-value]

    def flow_params(self, batch: SceneBatch, futures: Tensor) -> tuple[Tensor, Tensor]:
        """Teacher-forced ``(m [B, N, K, T, 2], s [B, N, K, T, 2, 2])`` given futures [B, N, K, T, 2].

        ``m[..., 0, :]`` and ``s[..., 0, :, :]`` depend on the past only.
        """
        m, _, s = self._teacher_forced(batch, futures)
        return m, s

    def log_prob_futures(self, batch: SceneBatch, futures: Tensor) -> Tensor:
        """log q of futures [B, N, K, T, 2] (absolute, m) -> [B, N, K] nats; 0 for masked agents.

        Inverts the recursion under teacher forcing: z_t = expm(-s_t)(S_t - 2S_{t-1} + S_{t-2} - m_t).
        For score-function gradients pass detached samples.
        """
        m, accel, s = self._teacher_forced(batch, futures)
        z = (torch.linalg.matrix_exp(-s) @ (accel - m)[..., None])[..., 0]
        trace = s.diagonal(dim1=-2, dim2=-1).sum(-1)  # [B, N, K, T]
        logq = (-0.5 * z.square().sum(-1) - LOG_2PI - trace).sum(-1)
        return torch.where(batch.mask[:, :, None], logq, torch.zeros_like(logq))

    def log_prob(self, batch: SceneBatch) -> Tensor:
        """log q(agents_future) -> [B, N] nats; 0 for masked agents."""
        if batch.agents_future is None:
            raise ValueError("log_prob needs batch.agents_future")
        return self.log_prob_futures(batch, batch.agents_future[:, :, None])[:, :, 0]

    def sample_with_log_prob(self, batch: SceneBatch, k: int) -> tuple[Tensor, Tensor]:
        """Reparameterised samples [B, N, K, T, 2] (absolute, m) and their log q [B, N, K].

        ``logq`` is evaluated along the sampling path, so it carries pathwise gradients
        through the samples as well; it is 0 for masked agents. Uses the global RNG.
        """
        b, n = batch.mask.shape
        h0, prev, origin_y, origin = self._encode(batch)
        h = h0.repeat_interleave(k, 1)
        prev2 = prev.repeat_interleave(k, 0)  # S_{t-2}, relative
        prev1 = torch.zeros_like(prev2)  # S_{t-1}
        origin_y = origin_y.repeat_interleave(k, 0)
        z = torch.randn(b * n * k, self.horizon, 2, dtype=h0.dtype)
        steps, logq = [], torch.zeros(b * n * k, dtype=h0.dtype)
        for t in range(self.horizon):
            out, h = self.decoder(self._features(prev1[:, None], prev2, origin_y), h)
            m, s = self._head(out[:, 0])
            nxt = 2 * prev1 - prev2 + m + (torch.linalg.matrix_exp(s) @ z[:, t, :, None])[..., 0]
            logq = logq - 0.5 * z[:, t].square().sum(-1) - LOG_2PI - s.diagonal(dim1=-2, dim2=-1).sum(-1)
            steps.append(nxt)
            prev2, prev1 = prev1, nxt
        rel = torch.stack(steps, dim=1).unflatten(0, (b, n, k))  # [B, N, K, T, 2]
        samples = rel + origin[:, :, None, None].to(rel.dtype)
        logq = logq.unflatten(0, (b, n, k))
        return samples, torch.where(batch.mask[:, :, None], logq, torch.zeros_like(logq))

    def sample(self, batch: SceneBatch, k: int) -> Tensor:
        """-> [B, N, K, T, 2] reparameterised futures (absolute, m)."""
        return self.sample_with_log_prob(batch, k)[0]
