"""The ego-attention predictor of the attention CAPO (paper Section IV-B, Fig. 3-4)."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import torch
from torch import Tensor, nn
from torch.distributions import Categorical, Independent, MixtureSameFamily, Normal

from capo.batch import SceneBatch
from capo.predictors import native
from capo.predictors.base import Predictor, sample_uniform, standard_normal
from capo.predictors.r2p2 import N_ROAD_FEATURES, agent_frames, road_features, road_layout
from capo.scenarios import default_config
from scenarios.base import ScenarioConfig


@dataclass(frozen=True)
class AttentionConfig:
    """Options of :class:`AttentionPredictor`."""

    hidden: int = 64  # [-] width of every encoder, decoder and attention embedding
    heads: int = 4  # [-] attention heads (must divide hidden)
    modes: int = 3  # [-] mixture components per trajectory
    position_scale: float = 5.0  # [m] divides agent-centred positions in the inputs
    velocity_scale: float = 2.0  # [m/s] divides agent velocities in the inputs
    ego_position_scale: float = 20.0  # [m] divides ego-centred positions in the inputs
    ego_velocity_scale: float = 20.0  # [m/s] divides ego velocities in the inputs
    accel_scale: float = 5.0  # [m/s^2] divides the ego's last acceleration
    agent_step_scale: float = 0.005  # [m] unit of the agent decoder's per-step acceleration residual
    # (a second difference, like R2P2's; walking pedestrians: median ~0.001 m, 90 % under 0.011 m)
    ego_step_scale: float = 0.05  # [m] unit of the ego decoder's (0.05 m per step^2 = 5 m/s^2)
    min_std: float = 0.002  # [m] floor of every per-step standard deviation
    log_scale_gain: float = 5.0  # [-] noise = step_scale * exp(gain * output): Adam moves its log by
    # ~gain * lr per step, so a few hundred steps span the data's range of scales

    def __post_init__(self) -> None:
        if self.hidden < 1 or self.heads < 1 or self.hidden % self.heads:
            raise ValueError(f"hidden ({self.hidden}) must be a positive multiple of heads ({self.heads})")
        if self.modes < 1:
            raise ValueError(f"modes must be >= 1, got {self.modes}")
        for name in ("min_std", "agent_step_scale", "ego_step_scale", "log_scale_gain", "position_scale",
                     "velocity_scale", "ego_position_scale", "ego_velocity_scale", "accel_scale"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")


@dataclass(frozen=True)
class AttentionOutput:
    """One forward pass. Distributions are over positions relative to the origins.

    ``agent_dist``: batch [B, N], event [T, 2]; ``ego_dist``: batch [B], event [T, 2];
    both ``MixtureSameFamily`` of ``Independent(Normal)`` (one Gaussian per step and mode,
    one mixture weight per trajectory). Absolute position = sample + origin.
    """

    agent_dist: MixtureSameFamily
    ego_dist: MixtureSameFamily
    alpha: Tensor  # [B, N] head-averaged attention of the ego query on each agent (0 where masked)
    alpha_ego: Tensor  # [B] the ego's attention on itself; alpha_ego + alpha.sum(-1) = 1
    agent_origin: Tensor  # [B, N, 2] agents' current positions (m)
    ego_origin: Tensor  # [B, 2] ego's current front-bumper position (m)


class MixtureDecoder(nn.Module):
    r"""GRU decoder: context [..., C] -> Gaussian mixture over a [T, 2] trajectory.

    Per mode :math:`j`, a random walk in velocity around the prior (the second-difference
    structure of R2P2): :math:`\mu_{j,t} = \text{prior}_t + \Delta \sum_{\tau \le t} (t - \tau + 1) d_{j,\tau}`,
    :math:`\sigma_{j,t} = \sigma_{min} + \Delta \sqrt{\sum_{\tau \le t} (t - \tau + 1)^2 e^{2 g r_{j,\tau}}}`
    (uncertainty grows along the horizon as a sum of per-step acceleration noises), with
    :math:`\Delta` the step scale (m per step^2) and :math:`g` the log-scale gain. Zero network
    outputs give the constant-velocity prior with per-step acceleration std :math:`\Delta`.
    """

    def __init__(self, context: int, hidden: int, modes: int, horizon: int, step_scale: float,
                 min_std: float, log_scale_gain: float = 1.0) -> None:
        super().__init__()
        self.modes, self.horizon, self.step_scale, self.min_std = modes, horizon, step_scale, min_std
        self.log_scale_gain = log_scale_gain
        lag = torch.arange(horizon)[:, None] - torch.arange(horizon)[None, :] + 1.0  # t - tau + 1
        lag = torch.where(lag > 0, lag, torch.zeros_like(lag))
        self.register_buffer("_lag", lag, persistent=False)  # [T, T], lower-triangular
        self.init = nn.Linear(context, hidden)
        self.gru = nn.GRU(context + 1, hidden, batch_first=True)
        self.out = nn.Linear(hidden, modes * 4)
        self.logits = nn.Linear(context, modes)

    def forward(self, context: Tensor, prior: Tensor, valid: Tensor | None = None,
                native_gru: bool = False) -> MixtureSameFamily:
        """context [..., C], prior [..., T, 2] (m) -> mixture with batch [...], event [T, 2].

        ``valid`` [...] (bool, optional): only these rows are decoded; the others get the
        prior as mean, unit scale and uniform mode weights (placeholders for masked agents).
        Each row is computed on its own, so the valid rows come out as without the mask.
        ``native_gru``: the GRU through :func:`capo.predictors.native.gru_sequence` (autograd off;
        the same numbers).
        """
        lead = context.shape[:-1]
        ctx = context.reshape(-1, context.shape[-1])  # [M', C]
        prior = prior.reshape(-1, self.horizon, 2)
        index = None if valid is None else valid.reshape(-1).nonzero().squeeze(1)
        if index is not None:
            ctx, prior_rows = ctx[index], prior[index]
        else:
            prior_rows = prior
        tau = torch.linspace(0.0, 1.0, self.horizon, dtype=ctx.dtype)
        h0 = torch.tanh(self.init(ctx))
        if native_gru:  # inputs [ctx, tau_t]: the context's share of the input projection once per row
            g, rows = self.gru, ctx.shape[0]
            out = native.gru_context_sequence(ctx, tau[:, None], g.weight_ih_l0, g.weight_hh_l0, g.bias_ih_l0,
                                              g.bias_hh_l0, h0=h0)  # [M', T, H]
            raw = torch.mm(out.flatten(0, 1), self.out.weight.t()).add_(self.out.bias)  # self.out's numbers
            raw = raw.view(rows, self.horizon, self.out.out_features)
        else:
            inputs = torch.cat([ctx[:, None].expand(-1, self.horizon, -1),
                                tau[None, :, None].expand(ctx.shape[0], -1, 1)], dim=-1)  # [M', T, C + 1]
            out, _ = self.gru(inputs, h0[None])  # [M', T, H]
            raw = self.out(out)
        raw = raw.unflatten(-1, (self.modes, 4)).transpose(1, 2)  # [M', modes, T, 4]
        lag = self._lag.to(raw.dtype)
        product = native.weighted_sums if native_gru else torch.matmul  # the same sums, the zeros skipped
        loc = prior_rows[:, None] + self.step_scale * product(lag, raw[..., :2])
        var = product(lag.square(), torch.exp(2.0 * self.log_scale_gain * raw[..., 2:]))
        scale = self.min_std + self.step_scale * var.sqrt()
        logits = self.logits(ctx)
        if index is not None:  # scatter the valid rows into placeholders
            loc = prior[:, None].expand(-1, self.modes, -1, -1).index_copy(0, index, loc)
            scale = torch.ones_like(loc).index_copy(0, index, scale)
            logits = logits.new_zeros(prior.shape[0], self.modes).index_copy(0, index, logits)
        comp = Independent(Normal(loc.unflatten(0, lead), scale.unflatten(0, lead)), 2)
        return MixtureSameFamily(Categorical(logits=logits.unflatten(0, lead)), comp)


def rsample_mixture(dist: MixtureSameFamily, k: int, batch: SceneBatch | None = None, fast: bool = False) -> Tensor:
    """K samples, reparameterised within the drawn component: batch [...] -> [..., K, T, 2].

    With a closed-loop ``batch`` (``noise_seed`` set) and an agent distribution of batch
    shape [B, N], the component (inverse CDF of a uniform) and the Gaussian noise are common
    random numbers keyed by (episode, step, agent slot); otherwise torch's RNG. ``fast``: their
    hash compiled (:func:`capo.predictors.base.standard_normal`; the same numbers).
    """
    keyed = batch is not None and batch.noise_seed is not None and dist.batch_shape == batch.mask.shape
    if keyed:
        cdf = dist.mixture_distribution.probs.cumsum(-1)  # [B, N, M]
        u = sample_uniform(batch, k, fast=fast).to(cdf.dtype)  # [B, N, K]
        idx = (u[..., None] > cdf[..., None, :]).sum(-1).clamp(max=cdf.shape[-1] - 1)
    else:
        idx = dist.mixture_distribution.sample((k,)).movedim(0, -1)  # [..., K]
    normal = dist.component_distribution.base_dist
    gather = idx[..., None, None].expand(*idx.shape, *normal.loc.shape[-2:])
    loc = normal.loc.gather(-3, gather)
    scale = normal.scale.gather(-3, gather)
    if keyed:
        return loc + scale * standard_normal(batch, k, loc.shape[-2], loc.dtype, fast=fast)
    return loc + scale * torch.randn_like(loc)


class AttentionPredictor(Predictor):
    r"""Ego-attention encoder/decoder with Gaussian-mixture outputs (Leurent & Mercat 2019; Mercat 2020).

    A GRU encodes the ego past (with its speed and last acceleration); a shared GRU
    encodes every agent's past (agent-centred, with the road features of the scenario's
    :class:`~scenarios.base.RoadLayout`: distances to both curbs, the nearest landmark). The ego
    encoding is the query of a multi-head attention whose keys and values are the tokens
    ``[ego; agents]``, an agent's token adding an embedding of its position and velocity
    relative to the ego to its encoding. Masked agents are excluded by
    ``key_padding_mask``; the ego token is always valid. The ego decoder reads the
    attention output; the agent decoder (shared) reads each agent's own encoding only, so
    agents attend to nobody. Attention weights (eq. 4) averaged over heads (eq. 5) give
    ``alpha`` [B, N] and ``alpha_ego`` [B].

    Example:
        >>> model = AttentionPredictor(scenario_config("jaywalk"), hidden=32)
        >>> out = model(batch)  # AttentionOutput
        >>> loss = -(out.alpha.detach() * model.log_prob(batch)).sum() - model.ego_log_prob(batch).sum()
    """

    name = "attention"
    has_likelihood = True
    trainable = True
    # Without autograd, sample's GRUs run through capo.predictors.native where it can be built (the same
    # numbers, bit for bit, with far fewer torch calls); False: torch's GRU modules (the reference).
    fast_sampling = True

    def __init__(self, scenario: ScenarioConfig | None = None, seed: int = 0, **options: Any) -> None:
        scenario = scenario if scenario is not None else default_config()
        super().__init__(horizon=scenario.future_steps)
        self.scenario = scenario
        self.config = c = AttentionConfig(**options)
        self.seed = seed
        self.dt = scenario.dt  # [s]
        self.layout = road_layout(scenario)
        h = c.hidden
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            self.ego_encoder = nn.GRU(N_ROAD_FEATURES + 2, h, batch_first=True)
            self.agent_encoder = nn.GRU(N_ROAD_FEATURES, h, batch_first=True)
            self.relative = nn.Linear(4, h)  # agent position / velocity relative to the ego
            self.attention = nn.MultiheadAttention(h, c.heads, batch_first=True)
            self.ego_decoder = MixtureDecoder(h, h, c.modes, self.horizon, c.ego_step_scale, c.min_std,
                                              c.log_scale_gain)
            self.agent_decoder = MixtureDecoder(h, h, c.modes, self.horizon, c.agent_step_scale, c.min_std,
                                                c.log_scale_gain)
            for decoder in (self.ego_decoder, self.agent_decoder):  # start at the prior, unit noise
                with torch.no_grad():
                    decoder.out.weight.mul_(0.1)
                    decoder.out.bias.zero_()

    def config_dict(self) -> dict[str, Any]:
        return {"seed": self.seed, **asdict(self.config)}

    def _agents(self, batch: SceneBatch, valid_only: bool) -> tuple[Tensor, Tensor, Tensor]:
        """Agent encodings -> (h_agent [B, N, H], velocity [B, N, 2] m/s, origin [B, N, 2] m).

        ``valid_only`` encodes the valid agents only (zeros for masked ones, which never reach
        an output): the sampling path, where padding is two thirds of the slots. Training
        (``forward``) encodes every slot: the same values for valid agents, but the summed
        weight gradients would differ by float rounding, and Adam turns rounding noise in the
        attention's key bias (whose gradient is zero in exact arithmetic) into real steps.
        """
        c, dtype = self.config, self.relative.weight.dtype
        b, n = batch.mask.shape
        past_rel, origin = agent_frames(batch)
        past_rel, origin = past_rel.to(dtype), origin.to(dtype)
        rows, row_origin = past_rel.flatten(0, 1), origin.flatten(0, 1)  # [B*N, P, 2], [B*N, 2]
        index = batch.mask.flatten().nonzero().squeeze(1) if valid_only else None
        if index is not None:
            rows, row_origin = rows[index], row_origin[index]
        feats = road_features(rows, rows[:, 0], row_origin, dt=self.dt, layout=self.layout,
                              position_scale=c.position_scale, velocity_scale=c.velocity_scale)
        if valid_only and self._fast():
            g = self.agent_encoder
            h = native.gru_sequence(feats, g.weight_ih_l0, g.weight_hh_l0, g.bias_ih_l0, g.bias_hh_l0,
                                    outputs=False)[None]
        else:
            _, h = self.agent_encoder(feats)
        h = h[0] if index is None else h.new_zeros(b * n, h.shape[-1]).index_copy(0, index, h[0])
        vel = (past_rel[..., -1, :] - past_rel[..., -2, :]) / self.dt if past_rel.shape[2] > 1 else past_rel[..., -1, :]
        return h.unflatten(0, (b, n)), vel, origin

    def _agent_dist(self, h_agent: Tensor, vel: Tensor, valid: Tensor | None) -> MixtureSameFamily:
        """The agent decoder (it reads each agent's own encoding only), on ``valid`` rows if given."""
        steps = torch.arange(1, self.horizon + 1, dtype=vel.dtype) * self.dt  # [T] s
        return self.agent_decoder(h_agent, vel[..., None, :] * steps[:, None], valid=valid,
                                  native_gru=valid is not None and self._fast())

    def _fast(self) -> bool:
        """Whether the GRUs of the sampling path run through the compiled kernels: ``fast_sampling``,
        autograd off, float32 weights, one torch thread (a grid worker's; the kernels equal torch's
        there) and a C compiler."""
        return (self.fast_sampling and not torch.is_grad_enabled() and self.relative.weight.dtype == torch.float32
                and torch.get_num_threads() == 1 and native.available())

    def forward(self, batch: SceneBatch) -> AttentionOutput:
        c, dtype = self.config, self.relative.weight.dtype
        valid = batch.mask
        h_agent, vel, origin = self._agents(batch, valid_only=False)
        # Ego: ego-centred past plus speed and acceleration.
        ego_past = batch.ego_past.to(dtype)
        ego_now = ego_past[:, -1]  # [B, 2]
        ego_rel = ego_past - ego_now[:, None]
        ego_feats = road_features(ego_rel, ego_rel[:, 0], ego_now, dt=self.dt, layout=self.layout,
                                  position_scale=c.ego_position_scale, velocity_scale=c.ego_velocity_scale)
        ego_state = batch.ego[:, 1:].to(dtype) / torch.tensor([c.ego_velocity_scale, c.accel_scale], dtype=dtype)
        ego_feats = torch.cat([ego_feats, ego_state[:, None].expand(-1, ego_feats.shape[1], -1)], dim=-1)
        _, h_ego = self.ego_encoder(ego_feats)
        h_ego = h_ego[0]  # [B, H]
        # Ego attention over [ego; agents].
        ego_vel = torch.stack([batch.ego[:, 1].to(dtype), torch.zeros_like(ego_now[:, 1])], dim=-1)
        rel = torch.cat([(origin - ego_now[:, None]) / c.ego_position_scale,
                         (vel - ego_vel[:, None]) / c.ego_velocity_scale], dim=-1)  # [B, N, 4]
        rel = torch.where(valid[..., None], rel, torch.zeros_like(rel))
        tokens = torch.cat([h_ego[:, None], h_agent + self.relative(rel)], dim=1)  # [B, 1+N, H]
        padding = torch.cat([torch.zeros_like(valid[:, :1]), ~valid], dim=1)
        attended, weights = self.attention(h_ego[:, None], tokens, tokens, key_padding_mask=padding,
                                           need_weights=True, average_attn_weights=False)
        weights = weights[:, :, 0].mean(dim=1)  # [B, 1+N]
        # Decoders; priors are constant-velocity extrapolations.
        steps = torch.arange(1, self.horizon + 1, dtype=dtype) * self.dt  # [T] s
        agent_dist = self._agent_dist(h_agent, vel, valid=None)
        ego_dist = self.ego_decoder(attended[:, 0], ego_vel[:, None] * steps[:, None])
        return AttentionOutput(agent_dist=agent_dist, ego_dist=ego_dist, alpha=weights[:, 1:],
                               alpha_ego=weights[:, 0], agent_origin=origin, ego_origin=ego_now)

    def log_prob(self, batch: SceneBatch, output: AttentionOutput | None = None) -> Tensor:
        """log q(agents_future) -> [B, N] nats; 0 for masked agents."""
        if batch.agents_future is None:
            raise ValueError("log_prob needs batch.agents_future")
        out = self(batch) if output is None else output
        rel = batch.agents_future.to(out.agent_origin.dtype) - out.agent_origin[:, :, None]
        valid = batch.mask
        rel = torch.where(valid[..., None, None], rel, torch.zeros_like(rel))
        lp = out.agent_dist.log_prob(rel)
        return torch.where(valid, lp, torch.zeros_like(lp))

    def ego_log_prob(self, batch: SceneBatch, output: AttentionOutput | None = None) -> Tensor:
        """log q(ego_future) -> [B] nats, the ego future taken relative to its current position."""
        if batch.ego_future is None:
            raise ValueError("ego_log_prob needs batch.ego_future")
        out = self(batch) if output is None else output
        return out.ego_dist.log_prob(batch.ego_future.to(out.ego_origin.dtype) - out.ego_origin[:, None])

    def sample(self, batch: SceneBatch, k: int) -> Tensor:
        """-> [B, N, K, T, 2] absolute futures; reparameterised within the drawn mode.

        Agents attend to nobody, so this runs the agent encoder and decoder only (no ego
        encoder, attention or ego decoder): the same numbers as ``forward``'s ``agent_dist``.
        Masked agents' samples are placeholders (unit-scale noise around 0); nothing reads them.
        """
        h_agent, vel, origin = self._agents(batch, valid_only=True)
        dist = self._agent_dist(h_agent, vel, batch.mask)
        return rsample_mixture(dist, k, batch, fast=self._fast()) + origin[:, :, None, None]

    def sample_ego(self, batch: SceneBatch, k: int) -> Tensor:
        """-> [B, K, T, 2] absolute ego futures."""
        out = self(batch)
        return rsample_mixture(out.ego_dist, k) + out.ego_origin[:, None, None]
