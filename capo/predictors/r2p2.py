"""R2P2: an autoregressive affine normalising flow over each agent's future (PRECOG form)."""

from __future__ import annotations

import functools
import math
from dataclasses import asdict, dataclass
from typing import Any, Callable, List, Optional, Tuple

import torch
from torch import Tensor, nn

from capo.batch import SceneBatch
from capo.predictors import native
from capo.predictors.base import Predictor, standard_normal, standard_normal_rows
from capo.scenarios import default_config
from scenarios.base import RoadLayout, ScenarioConfig

LOG_2PI = math.log(2.0 * math.pi)
N_ROAD_FEATURES = 10
CURB_SCALE = 0.5  # [m] length scale of the curb-proximity feature
DOOR_SCALE = 1.0  # [m] length scale of the landmark-proximity feature


def road_features(rel: Tensor, prev: Tensor, origin: Tensor, *, dt: float, layout: RoadLayout,
                  position_scale: float, velocity_scale: float) -> Tensor:
    """Normalised per-step features of a trajectory in an agent-centred frame.

    Arguments:
        rel: [..., L, 2] positions relative to the agent's current position (m).
        prev: [..., 2] the relative position one step before ``rel[..., 0, :]`` (m).
        origin: [..., 2] the agent's current absolute position in the road frame (m).
        layout: the scenario's road (``ScenarioConfig.road_layout()``): curbs and landmarks.

    Returns:
        [..., L, N_ROAD_FEATURES]: relative position and velocity (finite differences),
        each divided by its scale; the signed distances to the right curb (y - y_right) and
        to the left curb (y - y_left) divided by ``position_scale``; the proximity to the
        nearest curb, ``exp(-d / CURB_SCALE)`` (jaywalk's crossing hazard rises as
        ``exp(-d / 0.5 m)``); the on-road indicator ``tanh(depth / CURB_SCALE)``, with depth the
        distance into the road from the nearer curb (negative off the road), which separates
        crossers from walkers; the signed x offset to the nearest landmark (jaywalk: a shop
        door) divided by half the landmark spacing, in [-1, 1); and the landmark proximity
        ``exp(-|dx| / DOOR_SCALE)`` (jaywalk's pedestrians pause within 1 m of a door). Both
        landmark features are 0 on a road without landmarks.
    """
    return path_features(rel, prev, origin, dt, layout.y_curb_right, layout.width, layout.landmark_x,
                         layout.landmark_spacing, position_scale, velocity_scale)


def step_features(rel: Tensor, prev: Tensor, origin: Tensor, *, dt: float, layout: RoadLayout,
                  position_scale: float, velocity_scale: float) -> Tensor:
    """:func:`road_features` of one step: rel, prev, origin [..., 2] -> [..., N_ROAD_FEATURES].

    Equal, bit for bit, to ``road_features(rel[..., None, :], prev, origin)[..., 0, :]`` (the same
    floating-point operations on the same values) without the length-1 axis, the concatenation
    and the difference along it: the sampling loop calls it once per step.
    """
    return one_step_features(rel, prev, origin, dt, layout.y_curb_right, layout.width, layout.landmark_x,
                             layout.landmark_spacing, position_scale, velocity_scale)


# The functions below take the layout as numbers (not a RoadLayout) so that TorchScript compiles
# them as they are: the closed-loop sampler runs a scripted copy of decode_steps, the same code.

def path_features(rel: Tensor, prev: Tensor, origin: Tensor, dt: float, y_curb_right: float, width: float,
                  landmark_x: float, landmark_spacing: Optional[float], position_scale: float,
                  velocity_scale: float) -> Tensor:
    """:func:`road_features` with the layout as numbers: ``width`` [m] curb to curb, the others as in RoadLayout."""
    full = torch.cat([prev[..., None, :], rel], dim=-2)
    vel = full.diff(dim=-2) / dt  # [..., L, 2] m/s
    return _features(rel, vel, rel[..., 0] + origin[..., None, 0], rel[..., 1] + (origin[..., None, 1] - y_curb_right),
                     width, landmark_x, landmark_spacing, position_scale, velocity_scale)


def one_step_features(rel: Tensor, prev: Tensor, origin: Tensor, dt: float, y_curb_right: float, width: float,
                      landmark_x: float, landmark_spacing: Optional[float], position_scale: float,
                      velocity_scale: float) -> Tensor:
    """:func:`step_features` with the layout as numbers (see :func:`path_features`)."""
    x, y = rel[..., 0] + origin[..., 0], rel[..., 1] + (origin[..., 1] - y_curb_right)
    return _features(rel, (rel - prev) / dt, x, y, width, landmark_x, landmark_spacing, position_scale, velocity_scale)


def _features(rel: Tensor, vel: Tensor, x: Tensor, y: Tensor, width: float, landmark_x: float,
              landmark_spacing: Optional[float], position_scale: float, velocity_scale: float,
              curb_scale: float = CURB_SCALE, door_scale: float = DOOR_SCALE) -> Tensor:
    """rel, vel [..., 2] (m, m/s), absolute x [...] and y above the right curb [...] (m) -> [..., N_ROAD_FEATURES].

    ``y`` is measured from the right curb (the shift applies to the agent's origin, which carries
    no gradient, so the graph through ``rel`` is the same for every layout); ``width`` [m] is the
    left curb's height above the right one.
    """
    curb = torch.minimum(y.abs(), (y - width).abs())  # [m] to the nearest curb
    depth = torch.minimum(y, width - y)  # [m] into the road (negative off it)
    if landmark_spacing is None:
        offset = torch.zeros_like(x)
        proximity = offset
    else:
        half = 0.5 * landmark_spacing
        landmark = torch.remainder(x - landmark_x + half, landmark_spacing) - half
        offset, proximity = landmark / half, torch.exp(-landmark.abs() / door_scale)
    return torch.cat([rel / position_scale, vel / velocity_scale, (y / position_scale)[..., None],
                      ((y - width) / position_scale)[..., None], torch.exp(-curb / curb_scale)[..., None],
                      torch.tanh(depth / curb_scale)[..., None], offset[..., None], proximity[..., None]], dim=-1)


def road_layout(scenario: ScenarioConfig) -> RoadLayout:
    """``scenario.road_layout()``, or a ``ValueError`` saying what a learned predictor needs of the scenario."""
    method = getattr(scenario, "road_layout", None)
    layout = method() if callable(method) else None
    if not isinstance(layout, RoadLayout):
        got = "has no road_layout()" if not callable(method) else f"returned {type(layout).__name__} from road_layout()"
        raise ValueError(f"scenario config {type(scenario).__name__} {got}: the learned predictors need a "
                         "scenarios.base.RoadLayout (curbs and landmarks; see docs/scenarios.md)")
    return layout




def expm2(s: Tensor) -> Tensor:
    r"""Matrix exponential of [..., 2, 2] matrices in closed form (cheaper than ``matrix_exp``).

    With :math:`\mu = \operatorname{tr}(s)/2`, :math:`N = s - \mu I` and :math:`x = -\det N`
    (so :math:`N^2 = x I`): :math:`e^s = e^\mu (C(x) I + S(x) N)` with
    :math:`C(x) = \cosh\sqrt{x}`, :math:`S(x) = \sinh\sqrt{x} / \sqrt{x}` (their analytic
    continuations ``cos`` / ``sin`` for x < 0, and Taylor series near 0, so gradients stay finite).
    """
    a, b, c, d = s[..., 0, 0], s[..., 0, 1], s[..., 1, 0], s[..., 1, 1]
    mu, half = 0.5 * (a + d), 0.5 * (a - d)
    x = half * half + b * c
    small = x.abs() < 1e-4
    r = torch.where(small, torch.ones_like(x), x.abs()).sqrt()
    pos = x > 0
    cosine = torch.where(pos, torch.cosh(r), torch.cos(r))
    sine = torch.where(pos, torch.sinh(r), torch.sin(r)) / r
    cosine = torch.where(small, 1.0 + x / 2.0 + x * x / 24.0, cosine)
    sine = torch.where(small, 1.0 + x / 6.0 + x * x / 120.0, sine)
    e = torch.exp(mu)
    ec, es = e * cosine, e * sine
    return torch.stack([torch.stack([ec + es * half, es * b], dim=-1),
                        torch.stack([es * c, ec - es * half], dim=-1)], dim=-2)


def flow_head(raw: Tensor, s0: Tensor, mean_scale: float, log_scale_gain: float) -> Tuple[Tensor, Tensor]:
    """Head output [..., 6] -> (m [..., 2] m, s [..., 2, 2]) in the units of :class:`R2P2Config`."""
    return mean_scale * raw[..., :2], s0 + log_scale_gain * raw[..., 2:].unflatten(-1, (2, 2))


def decode_steps(h: Tensor, prev2: Tensor, prev1: Tensor, origin: Tensor, z: Tensor, w_ih: Tensor, w_hh: Tensor,
                 b_ih: Tensor, b_hh: Tensor, head_w: Tensor, head_b: Tensor, s0: Tensor, dt: float,
                 y_curb_right: float, width: float, landmark_x: float, landmark_spacing: Optional[float],
                 position_scale: float, velocity_scale: float, mean_scale: float, log_scale_gain: float,
                 step_wise: bool, with_trace: bool) -> Tuple[Tensor, Tensor]:
    """R2P2's autoregressive decoder over ``T = z.shape[1]`` steps, for R rows (agents x samples).

    Arguments: ``h`` [R, H] the decoder's initial state; ``prev2``, ``prev1`` [R, 2] S_{-1}, S_0
    relative to ``origin`` [R, 2] (m); ``z`` [R, T, 2] base noise; the decoder GRU's and the head's
    weights; ``s0`` [2, 2] the log-scale offset; the road layout as numbers (:func:`path_features`);
    ``step_wise``: :func:`one_step_features` (else :func:`path_features` of a length-1 path, same values).

    Returns (rel [R, T, 2] S_1..S_T relative to ``origin``, trace [R] sum over steps of tr s_t, zeros
    unless ``with_trace``).
    """
    steps: List[Tensor] = []
    trace = torch.zeros(h.shape[0], dtype=h.dtype)
    for t in range(z.shape[1]):
        if step_wise:
            feats = one_step_features(prev1, prev2, origin, dt, y_curb_right, width, landmark_x, landmark_spacing,
                                      position_scale, velocity_scale)
        else:
            feats = path_features(prev1[:, None], prev2, origin, dt, y_curb_right, width, landmark_x,
                                  landmark_spacing, position_scale, velocity_scale)[:, 0]
        h = torch.gru_cell(feats, h, w_ih, w_hh, b_ih, b_hh)
        raw = torch.nn.functional.linear(h, head_w, head_b)
        m, s = flow_head(raw, s0, mean_scale, log_scale_gain)
        nxt = 2 * prev1 - prev2 + m + (expm2(s) @ z[:, t, :, None])[..., 0]
        if with_trace:
            trace = trace + s.diagonal(dim1=-2, dim2=-1).sum(-1)
        steps.append(nxt)
        prev2, prev1 = prev1, nxt
    return torch.stack(steps, dim=1), trace


@functools.cache
def _scripted_decode_steps() -> Callable[..., Tuple[Tensor, Tensor]]:
    """TorchScript copy of :func:`decode_steps`, compiled once per process."""
    return torch.jit.script(decode_steps)


def agent_frames(batch: SceneBatch) -> tuple[Tensor, Tensor]:
    """Agent-centred pasts with masked agents neutralised.

    Returns (past_rel [B, N, P, 2], origin [B, N, 2]): pasts relative to the current
    position, and the current (absolute) position to which outputs are added; both zero
    for masked agents, whose values may be arbitrary.
    """
    past = batch.agents_past
    now = past[:, :, -1]
    valid = batch.mask
    past_rel = torch.where(valid[:, :, None, None], past - now[:, :, None], torch.zeros_like(past))
    origin = torch.where(valid[..., None], now, torch.zeros_like(now))
    return past_rel, origin


@dataclass(frozen=True)
class R2P2Config:
    """Options of :class:`R2P2Predictor`."""

    hidden: int = 64  # [-] width of the past encoder and the step decoder GRUs
    init_scale: float = 0.005  # [m] initial per-step std of the second-difference noise
    # (walking pedestrians: median |second difference| ~0.001 m, 90 % under 0.011 m at 10 Hz;
    # 0.005 m is ~0.5 m/s^2 of acceleration noise, ~0.5 m position std at 3 s)
    mean_scale: float = 0.01  # [m] unit of the network's mean second difference m_t
    log_scale_gain: float = 5.0  # [-] s_t = log(init_scale) I + gain * (network output): lets Adam move
    # the log-scale by ~gain * lr per step, so a few hundred steps can cover the data's range of scales
    position_scale: float = 5.0  # [m] divides positions in the network inputs
    velocity_scale: float = 2.0  # [m/s] divides velocities in the network inputs

    def __post_init__(self) -> None:
        if self.hidden < 1:
            raise ValueError(f"hidden must be >= 1, got {self.hidden}")
        for name in ("init_scale", "mean_scale", "log_scale_gain", "position_scale", "velocity_scale"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")


class R2P2Predictor(Predictor):
    r"""Reparameterised pushforward policy (R2P2), per-agent, in the PRECOG form.

    .. math::
        S_t = 2 S_{t-1} - S_{t-2} + m_t + e^{s_t} z_t, \quad z_t \sim \mathcal{N}(0, I_2), \quad t = 1..T

    with :math:`S_0` the current position and :math:`S_{-1}` the previous one. The mean
    :math:`m_t \in \mathbb{R}^2` and the unconstrained :math:`s_t \in \mathbb{R}^{2 \times 2}`
    come from a GRU decoder whose state starts from a GRU encoding of the agent's past
    and is fed the generated prefix :math:`S_{<t}` (road-frame features: position and
    velocity, distances to both curbs, curb proximity, offset to and proximity of the
    nearest landmark of the scenario's :class:`~scenarios.base.RoadLayout`; see
    :func:`road_features`). The log-density is

    .. math::
        \log q(S) = \sum_t \log \mathcal{N}(z_t; 0, I) - \operatorname{tr} s_t,

    since :math:`\log |\det e^{s}| = \operatorname{tr} s`. Agents are independent. The
    model works in each agent's frame (origin at its current position), so absolute
    x (up to hundreds of metres) never enters the networks (only its offset to the
    nearest landmark). Output units: :math:`m_t` = ``mean_scale`` x (head output),
    :math:`s_t` = log(``init_scale``) I + ``log_scale_gain`` x (head output), the head
    starting near zero, so an untrained model is close to a random walk in acceleration
    with per-step std ``init_scale``. Only valid agents are computed.

    References:
        Rhinehart et al., "R2P2: A ReparameteRized Pushforward Policy for Diverse,
        Precise Generative Path Forecasting", ECCV 2018; Rhinehart et al., "PRECOG", ICCV 2019.

    Example:
        >>> model = R2P2Predictor(scenario_config("jaywalk"), seed=0, hidden=32)
        >>> futures = model.sample(batch, k=4)  # [B, N, 4, T, 2], reparameterised
        >>> nll = -model.log_prob(batch)  # [B, N]; 0 for masked agents
    """

    name = "r2p2"
    has_likelihood = True
    trainable = True
    scripted = True  # without autograd, sample through the TorchScript decoder (same numbers, less overhead)
    # Without autograd, draw the closed-loop noise for the valid agents only and decode through the compiled
    # decoder (capo.predictors.native) where it can be built: the same numbers, bit for bit, at a fraction
    # of the cost. False: the path of the reference (the whole noise array, the decoder above).
    fast_sampling = True

    def __init__(self, scenario: ScenarioConfig | None = None, seed: int = 0, **options: Any) -> None:
        scenario = scenario if scenario is not None else default_config()
        super().__init__(horizon=scenario.future_steps)
        self.scenario = scenario
        self.config = R2P2Config(**options)
        self.seed = seed
        self.layout = road_layout(scenario)
        self.dt = scenario.dt  # [s]
        h = self.config.hidden
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            self.encoder = nn.GRU(N_ROAD_FEATURES, h, batch_first=True)
            self.init = nn.Linear(h, h)
            self.decoder = nn.GRU(N_ROAD_FEATURES, h, batch_first=True)
            self.head = nn.Linear(h, 6)  # [m (2), s (2x2, row-major)], in the units above
            with torch.no_grad():
                self.head.weight.mul_(0.1)
                self.head.bias.zero_()
        self.register_buffer("_s0", math.log(self.config.init_scale) * torch.eye(2), persistent=False)

    def config_dict(self) -> dict[str, Any]:
        return {"seed": self.seed, **asdict(self.config)}

    @torch.no_grad()
    def set_constant_output(self, m: Tensor | None = None, s: Tensor | None = None) -> None:
        """Test hook: make ``m_t = m`` [2] and ``s_t = s`` [2, 2] for every step and input.

        Zeroes the output layer's weights and writes the biases; default m = 0, s = 0.
        """
        c = self.config
        m = torch.zeros(2) if m is None else torch.as_tensor(m, dtype=torch.float32)
        s = torch.zeros(2, 2) if s is None else torch.as_tensor(s, dtype=torch.float32)
        self.head.weight.zero_()
        self.head.bias.copy_(torch.cat([m.reshape(2) / c.mean_scale, ((s - self._s0) / c.log_scale_gain).reshape(4)]))

    # --- internals -------------------------------------------------------------------

    def _features(self, rel: Tensor, prev: Tensor, origin: Tensor) -> Tensor:
        c = self.config
        return road_features(rel, prev, origin, dt=self.dt, layout=self.layout,
                             position_scale=c.position_scale, velocity_scale=c.velocity_scale)

    def _fast(self) -> bool:
        """Whether the compiled kernels run: ``fast_sampling``, autograd off, float32 weights, one torch
        thread (a grid worker's; the kernels equal torch's there) and a C compiler."""
        return (self.fast_sampling and not torch.is_grad_enabled() and self.head.weight.dtype == torch.float32
                and torch.get_num_threads() == 1 and native.available())

    def _encode(self, batch: SceneBatch) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """Valid agents only: -> (index [V] into the flattened B*N, h0 [1, V, H], S_-1 relative [V, 2],
        origin [V, 2])."""
        dtype = self.head.weight.dtype
        past_rel, origin = agent_frames(batch)
        index = batch.mask.flatten().nonzero().squeeze(1)
        past_rel = past_rel.to(dtype).flatten(0, 1)[index]  # [V, P, 2]
        origin = origin.to(dtype).flatten(0, 1)[index]  # [V, 2]
        feats = self._features(past_rel, past_rel[:, 0], origin)  # [V, P, F]
        if self._fast():
            gru = self.encoder
            h = native.gru_sequence(feats, gru.weight_ih_l0, gru.weight_hh_l0, gru.bias_ih_l0, gru.bias_hh_l0,
                                    outputs=False)[None]
        else:
            _, h = self.encoder(feats)
        h0 = torch.tanh(self.init(h))  # [1, V, H]
        prev = past_rel[:, -2] if past_rel.shape[1] > 1 else past_rel[:, -1]
        return index, h0, prev, origin

    def _head(self, out: Tensor) -> tuple[Tensor, Tensor]:
        """[..., H] -> (m [..., 2] m, s [..., 2, 2])."""
        c = self.config
        return flow_head(self.head(out), self._s0, c.mean_scale, c.log_scale_gain)

    @staticmethod
    def _scatter(values: Tensor, index: Tensor, b: int, n: int, fill: Tensor | None = None) -> Tensor:
        """[V, ...] valid-agent values -> [B, N, ...], ``fill`` [B, N, ...] (default 0) for masked agents."""
        out = torch.zeros(b * n, *values.shape[1:], dtype=values.dtype) if fill is None else fill.flatten(0, 1)
        return out.index_copy(0, index, values).unflatten(0, (b, n))

    def _teacher_forced(self, batch: SceneBatch, futures: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """futures [B, N, K, T, 2] -> valid agents' (index [V], m, second differences
        S_t - 2S_{t-1} + S_{t-2}, s), each [V, K, T, ...]."""
        k = futures.shape[2]
        index, h0, prev, origin = self._encode(batch)
        rel = futures.to(h0.dtype).flatten(0, 1)[index] - origin[:, None, None]  # [V, K, T, 2]
        rel = rel.flatten(0, 1)  # [VK, T, 2]
        prev = prev.repeat_interleave(k, 0)  # S_-1
        inputs = torch.cat([torch.zeros_like(rel[:, :1]), rel[:, :-1]], dim=1)  # S_0 .. S_{T-1}
        feats = self._features(inputs, prev, origin.repeat_interleave(k, 0))
        out, _ = self.decoder(feats, h0.repeat_interleave(k, 1))
        m, s = self._head(out)
        seq = torch.cat([prev[:, None], inputs[:, :1], rel], dim=1)  # S_-1 .. S_T
        accel = seq[:, 2:] - 2 * seq[:, 1:-1] + seq[:, :-2]
        v = index.shape[0]
        return (index, *(x.unflatten(0, (v, k)) for x in (m, accel, s)))  # type: ignore[return-value]

    # --- public API ------------------------------------------------------------------

    def flow_params(self, batch: SceneBatch, futures: Tensor) -> tuple[Tensor, Tensor]:
        """Teacher-forced ``(m [B, N, K, T, 2], s [B, N, K, T, 2, 2])`` given futures [B, N, K, T, 2].

        ``m[..., 0, :]`` and ``s[..., 0, :, :]`` depend on the past only; zero for masked agents.
        """
        b, n = batch.mask.shape
        index, m, _, s = self._teacher_forced(batch, futures)
        return self._scatter(m, index, b, n), self._scatter(s, index, b, n)

    def log_prob_futures(self, batch: SceneBatch, futures: Tensor) -> Tensor:
        """log q of futures [B, N, K, T, 2] (absolute, m) -> [B, N, K] nats; 0 for masked agents.

        Inverts the recursion under teacher forcing: z_t = expm(-s_t)(S_t - 2S_{t-1} + S_{t-2} - m_t).
        For score-function gradients pass detached samples.
        """
        b, n = batch.mask.shape
        index, m, accel, s = self._teacher_forced(batch, futures)
        z = (expm2(-s) @ (accel - m)[..., None])[..., 0]
        trace = s.diagonal(dim1=-2, dim2=-1).sum(-1)  # [V, K, T]
        logq = (-0.5 * z.square().sum(-1) - LOG_2PI - trace).sum(-1)
        return self._scatter(logq, index, b, n)

    def log_prob(self, batch: SceneBatch) -> Tensor:
        """log q(agents_future) -> [B, N] nats; 0 for masked agents."""
        if batch.agents_future is None:
            raise ValueError("log_prob needs batch.agents_future")
        return self.log_prob_futures(batch, batch.agents_future[:, :, None])[:, :, 0]

    def sample_with_log_prob(self, batch: SceneBatch, k: int) -> tuple[Tensor, Tensor]:
        """Reparameterised samples [B, N, K, T, 2] (absolute, m) and their log q [B, N, K].

        ``logq`` is evaluated along the sampling path, so it carries pathwise gradients
        through the samples as well; it is 0 for masked agents, whose samples stay at
        their (arbitrary) current position. Noise: torch's RNG (one standard-normal
        [V * K, T, 2] draw for the V valid agents), or in closed loop (``batch.noise_seed``)
        :func:`~capo.predictors.base.standard_normal`, so cells share it episode by episode.
        """
        samples, logq = self._rollout(batch, k, with_log_prob=True)
        assert logq is not None
        return samples, logq

    def _rollout(self, batch: SceneBatch, k: int, with_log_prob: bool,
                 step_wise: bool | None = None) -> tuple[Tensor, Tensor | None]:
        """The autoregressive sampler: samples [B, N, K, T, 2] and, if asked, their log q [B, N, K].

        ``step_wise``: the per-step features from :func:`step_features` (default: when autograd
        is off) or from :func:`road_features` of a length-1 path (same values, bit for bit).
        """
        b, n = batch.mask.shape
        index, h0, prev, origin = self._encode(batch)
        dtype = h0.dtype
        h = h0[0].repeat_interleave(k, 0)  # [VK, H]
        prev2 = prev.repeat_interleave(k, 0)  # S_{t-2}, relative
        prev1 = torch.zeros_like(prev2)  # S_{t-1}
        origin_k = origin.repeat_interleave(k, 0)
        fast = self.fast_sampling and not torch.is_grad_enabled()
        if batch.noise_seed is None:  # training: torch's RNG, valid agents only
            z = torch.randn(h.shape[0], self.horizon, 2, dtype=dtype)
        elif fast:  # closed loop: common random numbers keyed by (episode, step, agent slot), drawn for V only
            z = standard_normal_rows(batch, index, k, self.horizon, dtype).flatten(0, 1)
        else:
            z = standard_normal(batch, k, self.horizon, dtype).flatten(0, 1)[index].flatten(0, 1)
        gru, c, layout = self.decoder, self.config, self.layout  # the decoder GRU stepped with its own weights
        # Without autograd the one-step features skip road_features' concatenation and difference
        # (same values, bit for bit). Under autograd the graph of road_features is kept: the other
        # graph sums the gradient into S_{t-2} in another order, which changes training by rounding.
        if step_wise is None:
            step_wise = not torch.is_grad_enabled()
        args = (h, prev2, prev1, origin_k, z, gru.weight_ih_l0, gru.weight_hh_l0, gru.bias_ih_l0, gru.bias_hh_l0,
                self.head.weight, self.head.bias, self._s0, self.dt, layout.y_curb_right, layout.width,
                layout.landmark_x, layout.landmark_spacing, c.position_scale, c.velocity_scale, c.mean_scale,
                c.log_scale_gain)
        if step_wise and not with_log_prob and self._fast():
            rel, trace = native.decode_steps_native(*args, CURB_SCALE, DOOR_SCALE), None
        else:
            # The scripted copy runs the same aten kernels on the same tensors (no fusion), at a fraction
            # of the interpreter's per-op cost; autograd keeps the eager function.
            decode = _scripted_decode_steps() if self.scripted and not torch.is_grad_enabled() else decode_steps
            rel, trace = decode(*args, step_wise, with_log_prob)
        v = index.shape[0]
        rel = rel.unflatten(0, (v, k))  # [V, K, T, 2]
        now = batch.agents_past[:, :, -1].to(dtype).nan_to_num(nan=0.0, posinf=0.0, neginf=0.0)
        fill = now[:, :, None, None].expand(b, n, k, self.horizon, 2).contiguous()
        samples = self._scatter(rel + origin[:, None, None], index, b, n, fill=fill)
        if not with_log_prob:
            return samples, None
        logq = (-0.5 * z.square().sum((-2, -1)) - self.horizon * LOG_2PI - trace).unflatten(0, (v, k))
        return samples, self._scatter(logq, index, b, n)

    def sample(self, batch: SceneBatch, k: int) -> Tensor:
        """-> [B, N, K, T, 2] reparameterised futures (absolute, m); the log q is not formed."""
        return self._rollout(batch, k, with_log_prob=False)[0]
