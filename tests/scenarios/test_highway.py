"""highway-env road network, off-screen renderer, GIFs and the gymnasium environment."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch
from PIL import Image

from scenarios.base import save_gif
from scenarios.jaywalk import JaywalkSim, RoadGeometry, jaywalk_config
from scenarios.jaywalk.gym_env import ENV_ID, JaywalkEnv, register_envs
from scenarios.jaywalk.highway import (
    EGO_COLOR,
    EGO_LANE_INDEX,
    ONCOMING_LANE_INDEX,
    SIDEWALK_LEFT,
    SIDEWALK_RIGHT,
    JaywalkRenderer,
    build_road_network,
    ego_center,
    from_highway,
    to_highway,
)

GEO = RoadGeometry()


def _lane_span(lane) -> tuple[float, float, float]:
    """(y of the lane's two edges in our frame, sorted) and its centre y."""
    edges = sorted(float(from_highway(lane.position(0.0, s * 0.5 * lane.width))[1]) for s in (-1, 1))
    return edges[0], edges[1], float(from_highway(lane.position(0.0, 0.0))[1])


def test_frame_mapping_roundtrip() -> None:
    xy = np.array([[12.0, 1.75], [-3.0, -2.0]])
    assert np.allclose(from_highway(to_highway(xy)), xy)
    assert np.allclose(to_highway(xy)[:, 1], -xy[:, 1])  # y left of travel -> y down the screen


def test_road_network_matches_geometry() -> None:
    net = build_road_network(GEO)
    lanes = {idx: net.get_lane(idx) for idx in
             (ONCOMING_LANE_INDEX, EGO_LANE_INDEX, (*SIDEWALK_LEFT, 0), (*SIDEWALK_RIGHT, 0))}
    assert len(net.lanes_list()) == 4
    for lane in lanes.values():
        assert lane.length == pytest.approx(GEO.x_max - GEO.x_min)
        assert from_highway(lane.start)[0] == pytest.approx(GEO.x_min)
        assert from_highway(lane.end)[0] == pytest.approx(GEO.x_max)
        assert lane.heading == pytest.approx(0.0)
    expected = {
        EGO_LANE_INDEX: (GEO.y_curb_right, GEO.lane_width, GEO.ego_lane_center),
        ONCOMING_LANE_INDEX: (GEO.lane_width, GEO.y_curb_left, 1.5 * GEO.lane_width),
        (*SIDEWALK_LEFT, 0): (GEO.y_curb_left, GEO.y_building_left, GEO.y_curb_left + 0.5 * GEO.sidewalk_width),
        (*SIDEWALK_RIGHT, 0): (GEO.y_building_right, GEO.y_curb_right, -0.5 * GEO.sidewalk_width),
    }
    for idx, (lo, hi, center) in expected.items():
        assert np.allclose(_lane_span(lanes[idx]), (lo, hi, center)), idx
    assert lanes[EGO_LANE_INDEX].width == GEO.lane_width
    assert lanes[(*SIDEWALK_LEFT, 0)].width == GEO.sidewalk_width
    # The ego's centre in highway-env coordinates lies on the ego lane.
    assert net.get_closest_lane_index(to_highway(ego_center(GEO, 20.0)), 0.0) == EGO_LANE_INDEX


@pytest.fixture(scope="module")
def scene() -> dict:
    cfg = jaywalk_config("test")
    sim = JaywalkSim(cfg, [3])
    for _ in range(5):
        sim.step(torch.tensor([0.0]))
    obs = sim.observe()
    peds = obs.agents_past[0, :, -1].numpy()
    preds = peds[:, None, None, :] + np.linspace(0.2, 3.0, 30)[None, None, :, None] * np.array([0.5, 1.0])
    preds = np.repeat(preds, 2, axis=1)  # [M, K=2, T, 2]
    return {"x": float(obs.ego[0, 0]), "v": float(obs.ego[0, 1]), "peds": peds, "preds": preds,
            "mask": obs.mask[0].numpy()}


def test_renderer_frame_not_black_and_shows_ego(scene: dict) -> None:
    r = JaywalkRenderer(GEO, width=640, height=200, scaling=7.0)
    f = r.frame(scene["x"], scene["v"], scene["peds"], None, scene["mask"], text="hello")
    assert f.shape == (200, 640, 3) and f.dtype == np.uint8
    assert f.std() > 20.0 and f.mean() > 30.0
    col, row = r.pixel(ego_center(GEO, scene["x"]))
    assert 0 <= col < 640 and abs(row - 100) < 40  # road centred vertically
    window = f[row - 3:row + 4, col - 3:col + 4].reshape(-1, 3)
    assert (window == np.array(EGO_COLOR)).all(axis=-1).any()


def test_predictions_change_the_frame(scene: dict) -> None:
    r = JaywalkRenderer(GEO)
    plain = r.frame(scene["x"], scene["v"], scene["peds"], None, scene["mask"])
    with_preds = r.frame(scene["x"], scene["v"], scene["peds"], scene["preds"], scene["mask"])
    assert (plain != with_preds).any(axis=-1).sum() > 100
    again = r.frame(scene["x"], scene["v"], scene["peds"], None, scene["mask"])
    assert np.array_equal(plain, again)  # nothing leaks between frames


def test_save_gif(tmp_path, scene: dict) -> None:
    r = JaywalkRenderer(GEO, width=320, height=120, scaling=5.0)
    frames = [r.frame(scene["x"] + 2.0 * i, scene["v"], scene["peds"]) for i in range(3)]
    path = save_gif(frames, tmp_path / "clip.gif", fps=10)
    with Image.open(path) as im:
        assert im.n_frames == 3
        assert im.size == (320, 120)


def test_register_is_idempotent_and_make_works() -> None:
    register_envs()
    register_envs()
    assert ENV_ID in gym.registry
    env = gym.make(ENV_ID, split="train")
    assert isinstance(env.unwrapped, JaywalkEnv) and env.unwrapped.cfg.split == "train"
    env.close()


def test_reset_is_deterministic() -> None:
    env = gym.make(ENV_ID)
    a, _ = env.reset(seed=3)
    b, _ = env.reset(seed=3)
    c, _ = env.reset(seed=4)
    for k in a:
        assert np.array_equal(a[k], b[k]), k
    assert not np.array_equal(a["agents_past"], c["agents_past"])


def test_env_matches_sim() -> None:
    cfg = jaywalk_config("test")
    env = JaywalkEnv(config=cfg)
    obs, _ = env.reset(seed=11)
    sim = JaywalkSim(cfg, [11])
    actions = [0.0, -2.0, 1.5, -9.0, 4.0, 0.5]
    for i in range(len(actions) + 1):
        ref = sim.observe()
        assert np.array_equal(obs["ego"], ref.ego[0].numpy())
        assert np.array_equal(obs["agents_past"], ref.agents_past[0].numpy())
        assert np.array_equal(obs["mask"].astype(bool), ref.mask[0].numpy())
        if i < len(actions):
            x0 = float(sim.x[0])
            obs, reward, *_ = env.step(np.array([actions[i]], dtype=np.float32))
            sim.step(torch.tensor([actions[i]]))
            assert reward == pytest.approx(float(sim.x[0]) - x0)


def test_max_braking_stops_and_times_out() -> None:
    cfg = jaywalk_config("test", max_time=8.0)  # short timeout keeps the test fast
    env = JaywalkEnv(config=cfg)
    obs, info = env.reset(seed=5)
    brake = np.array([cfg.accel_min], dtype=np.float32)
    xs, terminated, truncated, steps = [], False, False, 0
    while not (terminated or truncated):
        obs, reward, terminated, truncated, info = env.step(brake)
        xs.append(float(obs["ego"][0]))
        steps += 1
        assert steps <= cfg.max_steps
    assert info["outcome"] in ("timeout", "collision")
    if info["outcome"] == "timeout":
        assert truncated and not terminated and steps == cfg.max_steps
        assert obs["ego"][1] == 0.0
        assert xs[-1] == xs[-10]  # stopped for good
    else:
        assert terminated and reward < -50.0


def test_render_rgb_array() -> None:
    env = gym.make(ENV_ID, render_mode="rgb_array")
    env.reset(seed=2)
    f = env.render()
    assert f.shape[2] == 3 and f.dtype == np.uint8 and f.std() > 20.0


def test_check_env_passes() -> None:
    from gymnasium.utils.env_checker import check_env

    env = gym.make(ENV_ID, render_mode="rgb_array", config=jaywalk_config("test"))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)
    # The one accepted warning: the action is a physical acceleration in [accel_min, accel_max]
    # (m/s^2), deliberately not normalised to [-1, 1].
    unexpected = [str(w.message) for w in caught if "normalized space" not in str(w.message)]
    assert not unexpected, unexpected
