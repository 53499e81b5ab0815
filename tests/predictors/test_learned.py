"""Contract tests of the learned predictors (r2p2, attention) plus model-specific checks."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, replace

import pytest
import torch
from safetensors.torch import load_file, save_file
from torch.distributions import MultivariateNormal

from capo.batch import SceneBatch
from capo.predictors.attention import AttentionPredictor, MixtureDecoder
from capo.predictors.checkpoint import CheckpointError, load_predictor, save_predictor
from capo.predictors.r2p2 import N_ROAD_FEATURES, R2P2Predictor, expm2, road_features, step_features
from capo.registry import PREDICTORS, register_predictor
from planners.base import RoadSpec
from scenarios.base import RoadLayout
from scenarios.jaywalk import JaywalkConfig, RoadGeometry

for _name, _cls in (("r2p2", R2P2Predictor), ("attention", AttentionPredictor)):
    if _name not in PREDICTORS.names():
        register_predictor(_name, _cls)

LEARNED = ["r2p2", "attention"]
SMALL = {"r2p2": {"hidden": 16}, "attention": {"hidden": 16, "heads": 2, "modes": 3}}
B, N, P, T = 4, 5, 10, 30
DT = 0.1  # [s]


def make_batch(seed: int = 0) -> SceneBatch:
    """Walking pedestrians on the road/sidewalks; scene 1 and 2 partly masked, scene 3 fully masked."""
    g = torch.Generator().manual_seed(seed)
    start = torch.stack([torch.rand(B, N, generator=g) * 200.0, torch.rand(B, N, generator=g) * 15.0 - 4.0], -1)
    heading = torch.rand(B, N, generator=g) * 2 * math.pi
    speed = 0.5 + torch.rand(B, N, generator=g)  # [m/s]
    vel = speed[..., None] * torch.stack([heading.cos(), heading.sin()], -1)
    times = torch.arange(-(P - 1), T + 1, dtype=torch.float32) * DT  # [P + T] s
    wiggle = (0.01 * torch.randn(B, N, P + T, 2, generator=g)).cumsum(dim=2)
    traj = start[:, :, None] + vel[:, :, None] * times[:, None] + wiggle
    past, future = traj[:, :, :P].clone(), traj[:, :, P:].clone()
    mask = torch.ones(B, N, dtype=torch.bool)
    mask[1, 3:] = False
    mask[2, 0] = False
    mask[3] = False
    past[~mask] = 1.0e3 * torch.randn(int((~mask).sum()), P, 2, generator=g)  # arbitrary, finite
    future[~mask] = 1.0e3 * torch.randn(int((~mask).sum()), T, 2, generator=g)
    ego_x = torch.rand(B, generator=g) * 100.0
    ego_v = 15.0 + 5.0 * torch.rand(B, generator=g)
    ego_a = -2.0 * torch.rand(B, generator=g)
    tp = torch.arange(-(P - 1), 1, dtype=torch.float32) * DT
    tf = torch.arange(1, T + 1, dtype=torch.float32) * DT
    lane = torch.full((B, 1), 1.75)
    ego_past = torch.stack([ego_x[:, None] + ego_v[:, None] * tp, lane.expand(B, P)], -1)
    ego_future = torch.stack([ego_x[:, None] + ego_v[:, None] * tf + 0.5 * ego_a[:, None] * tf**2,
                              lane.expand(B, T)], -1)
    batch = SceneBatch(ego=torch.stack([ego_x, ego_v, ego_a], -1), ego_past=ego_past, agents_past=past, mask=mask,
                       road=RoadSpec(dt=DT), agents_future=future, ego_future=ego_future)
    batch.validate()
    return batch


@pytest.fixture(scope="module")
def batch() -> SceneBatch:
    return make_batch()


def build(name: str, seed: int = 0):
    return PREDICTORS.get(name)(scenario=JaywalkConfig(), seed=seed, **SMALL[name])


def total_log_prob(model, batch: SceneBatch) -> torch.Tensor:
    """Sum of the valid agents' log-likelihood (plus the ego's for attention)."""
    lp = model.log_prob(batch)[batch.mask].sum()
    if isinstance(model, AttentionPredictor):
        lp = lp + model.ego_log_prob(batch).sum()
    return lp


# --- contract, parametrised over the learned predictors ---------------------------------


@pytest.mark.parametrize("name", LEARNED)
def test_class_attributes_and_rebuild(name: str) -> None:
    model = build(name, seed=3)
    assert model.name == name and model.has_likelihood and model.trainable
    config = model.config_dict()
    json.dumps(config)  # JSON-able
    twin = type(model)(scenario=JaywalkConfig(), **config)
    for (k, v), (k2, v2) in zip(model.state_dict().items(), twin.state_dict().items()):
        assert k == k2 and torch.equal(v, v2)


@pytest.mark.parametrize("name", LEARNED)
def test_shapes_and_finite(name: str, batch: SceneBatch) -> None:
    model = build(name)
    samples = model.sample(batch, 3)
    assert samples.shape == (B, N, 3, T, 2)
    assert torch.isfinite(samples).all()
    lp = model.log_prob(batch)
    assert lp.shape == (B, N)
    assert torch.isfinite(lp).all()
    assert (lp[~batch.mask] == 0).all()
    if isinstance(model, AttentionPredictor):
        assert model.ego_log_prob(batch).shape == (B,)
        assert torch.isfinite(model.ego_log_prob(batch)).all()
        assert model.sample_ego(batch, 2).shape == (B, 2, T, 2)


@pytest.mark.parametrize("name", LEARNED)
def test_every_parameter_gets_a_gradient(name: str, batch: SceneBatch) -> None:
    model = build(name)
    total_log_prob(model, batch).backward()
    for pname, p in model.named_parameters():
        assert p.grad is not None, pname
        assert torch.isfinite(p.grad).all(), pname
        assert p.grad.abs().sum() > 0, pname


@pytest.mark.parametrize("name", LEARNED)
def test_samples_are_reparameterised(name: str, batch: SceneBatch) -> None:
    model = build(name)
    model.sample(batch, 2)[batch.mask].square().mean().backward()
    grads = [p.grad for p in model.parameters() if p.grad is not None]
    assert grads and any(g.abs().sum() > 0 for g in grads)


@pytest.mark.parametrize("name", LEARNED)
def test_checkpoint_round_trip(name: str, batch: SceneBatch, tmp_path) -> None:
    model = build(name, seed=1)
    with torch.no_grad():  # move away from the seed's init so loading matters
        for p in model.parameters():
            p.add_(0.01 * torch.randn_like(p))
    path = save_predictor(model, tmp_path / "model.safetensors")
    meta = json.loads(path.with_suffix(".json").read_text())
    assert meta["predictor"] == name and meta["format_version"] == 1
    assert meta["scenario"]["past_steps"] == P and meta["scenario"]["future_steps"] == T
    assert {k: meta["scenario"][k] for k in ("name", "version", "split")} == {"name": "jaywalk", "version": 1,
                                                                             "split": "train"}
    loaded = load_predictor(path)
    assert type(loaded) is type(model)
    assert torch.equal(model.log_prob(batch), loaded.log_prob(batch))
    torch.manual_seed(7)
    a = model.sample(batch, 4)
    torch.manual_seed(7)
    b = loaded.sample(batch, 4)
    assert torch.equal(a, b)


def test_checkpoint_errors(tmp_path) -> None:
    model = build("r2p2")
    path = save_predictor(model, tmp_path / "m.safetensors")
    state = load_file(str(path))
    dropped = sorted(state)[0]
    del state[dropped]
    save_file(state, str(path))
    with pytest.raises(CheckpointError, match="missing keys"):
        load_predictor(path)
    meta = json.loads(path.with_suffix(".json").read_text())
    save_predictor(model, path)
    meta["config"]["hidden"] = 8
    path.with_suffix(".json").write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match="shape mismatches"):
        load_predictor(path)
    path.with_suffix(".json").unlink()
    with pytest.raises(CheckpointError, match="sidecar not found"):
        load_predictor(path)
    with pytest.raises(CheckpointError, match="not found"):
        load_predictor(tmp_path / "absent.safetensors")
    with pytest.raises(CheckpointError, match=".safetensors"):
        save_predictor(model, tmp_path / "m.pt")


@pytest.mark.parametrize("name", LEARNED)
def test_masked_agents_do_not_affect_valid_ones(name: str, batch: SceneBatch) -> None:
    model = build(name)
    past, future = batch.agents_past.clone(), batch.agents_future.clone()
    past[~batch.mask] = past[~batch.mask] * -3.0 + 17.0
    future[~batch.mask] = 5.0e3
    other = replace(batch, agents_past=past, agents_future=future)
    m = batch.mask
    with torch.no_grad():
        assert torch.allclose(model.log_prob(batch)[m], model.log_prob(other)[m])
        torch.manual_seed(0)
        a = model.sample(batch, 2)
        torch.manual_seed(0)
        b = model.sample(other, 2)
        assert torch.allclose(a[m], b[m])
        if isinstance(model, AttentionPredictor):
            assert torch.allclose(model.ego_log_prob(batch), model.ego_log_prob(other))
            assert torch.allclose(model(batch).alpha, model(other).alpha)


@pytest.mark.parametrize("name", LEARNED)
def test_fully_masked_scene(name: str, batch: SceneBatch) -> None:
    model = build(name)
    scene = batch.index(slice(3, 4))
    assert not scene.mask.any()
    lp = model.log_prob(scene)
    assert torch.isfinite(lp).all() and (lp == 0).all()
    assert torch.isfinite(model.sample(scene, 2)).all()
    if isinstance(model, AttentionPredictor):
        out = model(scene)
        assert torch.isfinite(model.ego_log_prob(scene)).all()
        assert torch.allclose(out.alpha_ego, torch.ones(1))
        assert (out.alpha == 0).all()


def _padded(batch: SceneBatch, extra: int) -> SceneBatch:
    """The batch with ``extra`` more agent slots, all masked (arbitrary finite tracks)."""
    def pad(x: torch.Tensor, value: float) -> torch.Tensor:
        return torch.cat([x, torch.full((x.shape[0], extra, *x.shape[2:]), value, dtype=x.dtype)], dim=1)

    return replace(batch, agents_past=pad(batch.agents_past, 7.0), agents_future=pad(batch.agents_future, -3.0),
                   mask=pad(batch.mask, False))


@pytest.mark.parametrize("name", LEARNED)
def test_padding_slots_change_no_number(name: str, batch: SceneBatch) -> None:
    """Closed-loop batches are mostly padding; valid agents' numbers must be exactly those
    of the unpadded batch (the models compute valid rows only), keyed samples included."""
    model = build(name)
    keyed = replace(batch, noise_seed=torch.arange(B, dtype=torch.int64) + 11, noise_step=4)
    padded = _padded(keyed, 6)
    m = batch.mask
    with torch.no_grad():
        assert torch.equal(model.log_prob(keyed)[m], model.log_prob(padded)[:, :N][m])
        assert torch.equal(model.sample(keyed, 3)[m], model.sample(padded, 3)[:, :N][m])
        if isinstance(model, AttentionPredictor):
            a, b = model(keyed), model(padded)
            # The attention softmax reduces over the padded length: on some CPUs its vectorised sum
            # runs in another order there (ulp-level differences, ~3e-8 seen on AMD EPYC), so the
            # weights are compared to float32 round-off; the model's outputs above stay exact.
            torch.testing.assert_close(a.alpha, b.alpha[:, :N], rtol=0, atol=1e-6)
            torch.testing.assert_close(a.alpha_ego, b.alpha_ego, rtol=0, atol=1e-6)
            assert torch.equal(model.ego_log_prob(keyed), model.ego_log_prob(padded))


def test_attention_sample_is_forward_agent_dist(batch: SceneBatch) -> None:
    """``sample`` skips the ego branch; its draws are those of ``forward``'s agent distribution."""
    from capo.predictors.attention import rsample_mixture

    model = build("attention")
    keyed = replace(batch, noise_seed=torch.arange(B, dtype=torch.int64), noise_step=2)
    m = batch.mask
    with torch.no_grad():
        out = model(keyed)
        full = rsample_mixture(out.agent_dist, 5, keyed) + out.agent_origin[:, :, None, None]
        # equal up to float32 rounding: on one thread ``sample`` runs the compiled kernels
        # (capo.predictors.native), whose product chains match torch's one-thread sgemm on the CPUs
        # measured but not on every CPU (an AMD EPYC differs by an ulp); the draws are the same draws
        assert torch.allclose(model.sample(keyed, 5)[m], full[m], rtol=0.0, atol=1e-5)


# --- R2P2 ----------------------------------------------------------------------------


def test_road_features_curbs_and_doors() -> None:
    """Curb distances, curb proximity and the signed offset to the nearest shop door (jaywalk's landmarks)."""
    geo = RoadGeometry()
    layout = JaywalkConfig().road_layout()
    doors = geo.shop_doors()
    origin = torch.tensor([[float(doors[3]) + 2.0, -1.0], [float(doors[5]) - 7.0, geo.y_curb_left + 0.5]])
    rel = torch.zeros(2, 1, 2)
    kw = dict(dt=DT, layout=layout, position_scale=5.0, velocity_scale=2.0)
    f = road_features(rel, torch.zeros(2, 2), origin, **kw)
    assert f.shape == (2, 1, N_ROAD_FEATURES)
    assert torch.allclose(f[:, 0, 4], origin[:, 1] / 5.0)  # y - 0 (the right curb)
    assert torch.allclose(f[:, 0, 5], (origin[:, 1] - geo.y_curb_left) / 5.0)
    assert torch.allclose(f[:, 0, 6], torch.exp(-torch.tensor([1.0, 0.5]) / 0.5))  # nearest curb
    assert torch.allclose(f[:, 0, 7], torch.tanh(torch.tensor([-1.0, -0.5]) / 0.5))  # both on a sidewalk
    half = geo.shop_spacing / 2
    assert torch.allclose(f[:, 0, 8], torch.tensor([2.0, -7.0]) / half, atol=1e-5)
    assert torch.allclose(f[:, 0, 9], torch.exp(-torch.tensor([2.0, 7.0])), atol=1e-5)
    on_road = road_features(rel[:1], torch.zeros(1, 2), torch.tensor([[0.0, 2.0]]), **kw)
    assert on_road[0, 0, 7] > 0.99
    # translation along x by one door spacing changes nothing; relative inputs move with rel
    shifted = origin + torch.tensor([geo.shop_spacing, 0.0])
    assert torch.allclose(f, road_features(rel, torch.zeros(2, 2), shifted, **kw), atol=1e-4)


def test_jaywalk_road_layout_is_its_geometry() -> None:
    g, layout = RoadGeometry(), JaywalkConfig().road_layout()
    assert (layout.y_curb_right, layout.y_curb_left) == (0.0, g.road_width)
    assert (layout.landmark_spacing, layout.landmark_x) == (g.shop_spacing, float(g.shop_doors()[0]))


def test_road_features_follow_the_layout_not_y_zero() -> None:
    """A road whose right curb is not at y = 0 gives the features of the same scene on jaywalk's road,
    shifted with it; a road without landmarks gives zero landmark features at every x."""
    g = torch.Generator().manual_seed(5)
    rel, prev = torch.randn(64, 6, 2, generator=g), torch.randn(64, 2, generator=g)
    origin = torch.stack([torch.rand(64, generator=g) * 200.0, torch.rand(64, generator=g) * 12.0 - 3.0], 1)
    kw = dict(dt=DT, position_scale=5.0, velocity_scale=2.0)
    base = RoadLayout(y_curb_right=0.0, y_curb_left=7.0, landmark_spacing=15.0, landmark_x=-25.0)
    moved = RoadLayout(y_curb_right=-3.25, y_curb_left=3.75, landmark_spacing=15.0, landmark_x=-12.0)
    f = road_features(rel, prev, origin, layout=base, **kw)
    h = road_features(rel, prev, origin + torch.tensor([13.0, -3.25]), layout=moved, **kw)
    assert torch.allclose(f, h, atol=1e-5)
    bare = road_features(rel, prev, origin, layout=RoadLayout(y_curb_right=0.0, y_curb_left=7.0), **kw)
    assert torch.equal(bare[..., :8], f[..., :8]) and (bare[..., 8:] == 0).all()
    with pytest.raises(ValueError, match="y_curb_left"):
        RoadLayout(y_curb_right=1.0, y_curb_left=1.0)
    with pytest.raises(ValueError, match="landmark_spacing"):
        RoadLayout(y_curb_right=0.0, y_curb_left=3.0, landmark_spacing=0.0)


def test_learned_predictors_need_a_road_layout() -> None:
    @dataclass(frozen=True)
    class NoLayout:  # a configuration written before the protocol asked for road_layout()
        future_steps: int = 30
        dt: float = 0.1

    for name in LEARNED:
        with pytest.raises(ValueError, match="road_layout"):
            PREDICTORS.get(name)(scenario=NoLayout(), **SMALL[name])


def test_expm2_matches_matrix_exp() -> None:
    g = torch.Generator().manual_seed(0)
    s = 1.5 * torch.randn(500, 2, 2, generator=g, dtype=torch.float64)
    s[:50] *= 1e-3  # near-zero discriminant: the series branch
    s[50:60] = torch.diag_embed(torch.randn(10, 2, generator=g, dtype=torch.float64))  # diagonal
    s.requires_grad_(True)
    a, b = expm2(s), torch.linalg.matrix_exp(s)
    assert torch.allclose(a, b, atol=1e-9)
    ga, = torch.autograd.grad(a.sum(), s)
    gb, = torch.autograd.grad(b.sum(), s)
    assert torch.isfinite(ga).all() and torch.allclose(ga, gb, atol=1e-8)


def test_r2p2_initial_scale() -> None:
    """Untrained: s_t close to log(init_scale) I and m_t small, so samples are a narrow random walk."""
    batch = make_batch()
    model = R2P2Predictor(JaywalkConfig(), seed=0, hidden=16, init_scale=0.004)
    with torch.no_grad():
        m, s = model.flow_params(batch, batch.agents_future[:, :, None])
    valid = batch.mask
    eye = torch.eye(2)
    assert (s[valid] - math.log(0.004) * eye).abs().max() < 1.0
    assert m[valid].abs().max() < 0.01  # [m] per step^2
    assert (m[~valid] == 0).all() and (s[~valid] == 0).all()




def test_r2p2_first_step_moments(batch: SceneBatch) -> None:
    """S_1 ~ N(2 S_0 - S_-1 + m_1, expm(s_1) expm(s_1)^T)."""
    model = build("r2p2")
    scene = batch.index(slice(0, 1))
    k = 4000
    with torch.no_grad():
        torch.manual_seed(0)
        s1 = model.sample(scene, k)[:, :, :, 0]  # [1, N, K, 2]
        m, s = model.flow_params(scene, scene.agents_future[:, :, None])
    now, prev = scene.agents_past[:, :, -1], scene.agents_past[:, :, -2]
    mean = 2 * now - prev + m[:, :, 0, 0]  # [1, N, 2]
    scale = torch.linalg.matrix_exp(s[:, :, 0, 0])  # [1, N, 2, 2]
    white = torch.linalg.solve(scale[:, :, None], (s1 - mean[:, :, None])[..., None])[..., 0]  # [1, N, K, 2]
    assert white.mean(dim=2).abs().max() < 0.1
    cov = torch.einsum("bnki,bnkj->bnij", white, white) / k
    assert torch.allclose(cov, torch.eye(2).expand_as(cov), atol=0.12)


def test_r2p2_sample_log_prob_matches_log_prob(batch: SceneBatch) -> None:
    """The path log q of samples equals the teacher-forced inverse's log q."""
    model = build("r2p2")
    with torch.no_grad():
        torch.manual_seed(1)
        samples, logq = model.sample_with_log_prob(batch, 3)
        again = model.log_prob_futures(batch, samples)
    assert samples.shape == (B, N, 3, T, 2) and logq.shape == (B, N, 3)
    assert torch.allclose(logq, again, rtol=1e-4, atol=1e-2)


def test_r2p2_analytic_random_walk(batch: SceneBatch) -> None:
    """m_t = 0, s_t = log(sigma) I: S_t - 2 S_{t-1} + S_{t-2} ~ N(0, sigma^2 I)."""
    sigma = 0.05  # [m]
    model = build("r2p2")
    model.set_constant_output(m=torch.zeros(2), s=math.log(sigma) * torch.eye(2))
    with torch.no_grad():
        lp = model.log_prob(batch).double()
    valid = batch.mask
    past, fut = batch.agents_past.double(), batch.agents_future.double()
    seq = torch.cat([past[:, :, -2:], fut], dim=2)  # S_-1 .. S_T
    accel = seq[:, :, 2:] - 2 * seq[:, :, 1:-1] + seq[:, :, :-2]  # [B, N, T, 2]
    analytic = (-0.5 * accel.square().sum(-1) / sigma**2 - math.log(2 * math.pi * sigma**2)).sum(-1)
    assert torch.allclose(lp[valid], analytic[valid], rtol=1e-4, atol=1e-2)

    # Second, independent check: the whole trajectory is Gaussian, D S = c + sigma z per coordinate.
    eye = torch.eye(T, dtype=torch.float64)
    d = eye - 2 * eye.roll(1, dims=0).tril(-1) + eye.roll(2, dims=0).tril(-2)  # second-difference operator
    precision = torch.block_diag(d.T @ d, d.T @ d) / sigma**2  # [2T, 2T], order (x_1..x_T, y_1..y_T)
    for bi, ni in valid.nonzero().tolist():
        c = torch.zeros(T, 2, dtype=torch.float64)
        c[0] = 2 * past[bi, ni, -1] - past[bi, ni, -2]
        c[1] = -past[bi, ni, -1]
        loc = torch.linalg.solve_triangular(d, c, upper=False)  # [T, 2]
        mvn = MultivariateNormal(loc.T.reshape(-1), precision_matrix=precision)
        ref = mvn.log_prob(fut[bi, ni].T.reshape(-1))
        assert torch.allclose(lp[bi, ni], ref, rtol=1e-4, atol=1e-2), (bi, ni)

    # The samples follow the same law: whitened second differences are standard normal.
    with torch.no_grad():
        torch.manual_seed(2)
        samples = model.sample(batch.index(slice(0, 1)), 200).double()  # [1, N, K, T, 2]
    now = batch.agents_past[:1, :, None, -2:].double().expand(-1, -1, 200, -1, -1)
    seq = torch.cat([now, samples], dim=3)
    z = (seq[..., 2:, :] - 2 * seq[..., 1:-1, :] + seq[..., :-2, :]) / sigma
    assert z.mean().abs() < 0.05 and abs(z.std().item() - 1.0) < 0.05


# --- attention ----------------------------------------------------------------------


def test_attention_sample_moments(batch: SceneBatch) -> None:
    model = build("attention")
    k = 4000
    with torch.no_grad():
        out = model(batch)
        torch.manual_seed(0)
        samples = model.sample(batch, k)  # [B, N, K, T, 2]
        torch.manual_seed(1)
        ego = model.sample_ego(batch, k)  # [B, K, T, 2]
    m = batch.mask  # masked agents' samples are placeholders (sample skips them)
    for draws, dist, origin, keep in ((samples, out.agent_dist, out.agent_origin[:, :, None], m),
                                      (ego, out.ego_dist, out.ego_origin[:, None], torch.ones(B, dtype=torch.bool))):
        mean, var = (dist.mean + origin)[keep], dist.variance[keep]
        emp_mean, emp_var = draws.mean(dim=-3)[keep], draws.var(dim=-3)[keep]
        assert ((emp_mean - mean).abs() < 5 * (var / k).sqrt() + 1e-3).all()
        assert ((emp_var - var).abs() < 0.2 * var).all()


def test_attention_decoder_zero_output_is_cv_random_walk() -> None:
    """Zero network outputs: the mean is the prior, sigma_t = min_std + step * sqrt(sum_tau (t - tau + 1)^2)."""
    horizon, step, floor = 6, 0.01, 0.002
    dec = MixtureDecoder(4, 8, 2, horizon, step, floor, log_scale_gain=3.0)
    with torch.no_grad():
        dec.out.weight.zero_()
        dec.out.bias.zero_()
    prior = torch.randn(3, horizon, 2)
    dist = dec(torch.randn(3, 4), prior)
    normal = dist.component_distribution.base_dist
    assert torch.allclose(normal.loc, prior[:, None].expand(-1, 2, -1, -1))
    t = torch.arange(1, horizon + 1, dtype=torch.float32)
    expected = floor + step * (t * (t + 1) * (2 * t + 1) / 6).sqrt()  # sum of squares 1..t
    assert torch.allclose(normal.scale[0, 0, :, 0], expected)


def test_attention_weights(batch: SceneBatch) -> None:
    model = build("attention")
    with torch.no_grad():
        out = model(batch)
    assert out.alpha.shape == (B, N) and out.alpha_ego.shape == (B,)
    assert (out.alpha >= 0).all() and (out.alpha_ego > 0).all()
    assert (out.alpha[~batch.mask] == 0).all()
    assert torch.allclose(out.alpha.sum(-1) + out.alpha_ego, torch.ones(B))
    assert torch.allclose(out.alpha_ego[3], torch.tensor(1.0))
    assert tuple(out.agent_dist.batch_shape) == (B, N) and tuple(out.agent_dist.event_shape) == (T, 2)
    assert tuple(out.ego_dist.batch_shape) == (B,) and tuple(out.ego_dist.event_shape) == (T, 2)


def test_step_features_equal_road_features_bitwise() -> None:
    """The sampling loop's one-step features are road_features' of a length-1 path, bit for bit."""
    g = torch.Generator().manual_seed(3)
    rel, prev = torch.randn(257, 2, generator=g), torch.randn(257, 2, generator=g)
    origin = torch.stack([torch.rand(257, generator=g) * 200.0 - 30.0, torch.rand(257, generator=g) * 12.0 - 3.0], 1)
    kw = dict(dt=DT, layout=JaywalkConfig().road_layout(), position_scale=5.0, velocity_scale=2.0)
    assert torch.equal(step_features(rel, prev, origin, **kw), road_features(rel[:, None], prev, origin, **kw)[:, 0])


def test_r2p2_sample_is_sample_with_log_prob_bitwise(batch: SceneBatch) -> None:
    """``sample`` skips the log q but draws the very same futures (closed-loop keyed noise)."""
    model = build("r2p2")
    keyed = replace(batch, noise_seed=torch.arange(B, dtype=torch.int64), noise_step=3)
    with torch.no_grad():
        assert torch.equal(model.sample(keyed, 3), model.sample_with_log_prob(keyed, 3)[0])
