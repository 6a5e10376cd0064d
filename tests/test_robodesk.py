"""RoboDesk-style TV desk: contract, determinism, button -> TV hue -> reward, video, arm."""

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import envs
from envs.video import VideoSourceError

ENV_ID = "robodesk-tv_green_hue"


@pytest.fixture(scope="module")
def env():
    e = envs.make(ENV_ID, seed=0)
    yield e
    e.close()


def rollout(env, actions, seed):
    obs, info = env.reset(seed=seed)
    frames, rewards, factors = [obs], [], [info["factors"]]
    for a in actions:
        obs, reward, _, _, info = env.step(a)
        frames.append(obs)
        rewards.append(reward)
        factors.append(info["factors"])
    return np.stack(frames), np.array(rewards), factors


def press_button(env, steps=40):
    """Scripted policy: hover over the button cap, then push down; returns the last info."""
    u = env.unwrapped
    info = None
    for _ in range(steps):
        ee = u.end_effector()
        top = u.button_top
        above = np.linalg.norm((ee - top)[:2]) > 0.015
        goal = top + np.array([0.0, 0.0, 0.05]) if above else top - np.array([0.0, 0.0, 0.03])
        delta = np.clip((goal - ee) / 0.03, -1.0, 1.0)
        _, reward, _, _, info = env.step(np.array([*delta, 0.0, -1.0], np.float32))
    return reward, info


def screen_mask(env):
    """(S, S) bool: pixels where the TV screen geom is visible (segmentation render)."""
    u = env.unwrapped
    seg = u._renderer.render_segmentation(u.data, u._camera)
    screen = u.model.geom("tv_screen").id
    return (seg[..., 0] == screen) & (seg[..., 1] == 5)  # 5 = mjOBJ_GEOM


def test_check_env_and_spaces(env):
    check_env(env.unwrapped, skip_render_check=False)
    obs, info = env.reset(seed=1)
    assert obs.shape == (64, 64, 3) and obs.dtype == np.uint8
    assert env.action_space.shape == (5,)
    u = env.unwrapped
    assert set(info["factors"]) == set(u.factor_categories)
    assert u.factor_categories == {"arm_end_effector": "ar", "button": "ar", "tv_hue": "ar",
                                   "video_brightness": "nr", "light": "nn", "camera": "nn"}
    for value in info["factors"].values():
        assert value.dtype == np.float32 and value.ndim == 1
    assert np.array_equal(env.render(), obs)


def test_same_seed_same_episode_other_seed_differs(env):
    actions = np.random.default_rng(7).uniform(-1, 1, (25, 5)).astype(np.float32)
    other = envs.make(ENV_ID, seed=3)
    try:
        frames_a, rewards_a, factors_a = rollout(env, actions, seed=3)
        frames_b, rewards_b, factors_b = rollout(other, actions, seed=None)  # construction seed 3
    finally:
        other.close()
    assert np.array_equal(frames_a, frames_b)
    assert np.array_equal(rewards_a, rewards_b)
    for fa, fb in zip(factors_a, factors_b):
        for k in fa:
            assert np.array_equal(fa[k], fb[k]), k
    frames_c, rewards_c, _ = rollout(env, actions, seed=4)
    assert not np.array_equal(frames_a, frames_c)
    assert not np.array_equal(rewards_a, rewards_c)


def test_reward_in_unit_interval_and_truncation():
    e = envs.make(ENV_ID, seed=2, episode_length=9, action_repeat=2)
    try:
        e.reset()
        rng = np.random.default_rng(0)
        truncations = []
        for _ in range(5):
            _, reward, terminated, truncated, _ = e.step(rng.uniform(-1, 1, 5).astype(np.float32))
            assert 0.0 <= reward <= 2.0  # two env steps, each in [0, 1]
            assert not terminated
            truncations.append(truncated)
        assert truncations == [False, False, False, False, True]  # 2+2+2+2+1 = 9 env steps
    finally:
        e.close()
    e = envs.make(ENV_ID, seed=5)
    try:
        e.reset()
        rewards = [e.step(a)[1] for a in np.random.default_rng(1).uniform(-1, 1, (60, 5)).astype(np.float32)]
        assert all(0.0 <= r <= 1.0 for r in rewards)
    finally:
        e.close()


def test_pressing_button_turns_tv_green_and_raises_reward(env):
    obs_before, info_before = env.reset(seed=11)
    _, reward_before, _, _, info_before = env.step(np.zeros(5, np.float32))
    mask = screen_mask(env)
    assert mask.sum() > 40  # the screen is a large visible patch
    green_before = obs_before[mask].astype(float)

    reward_pressed, info = press_button(env)
    u = env.unwrapped
    assert info["pressed"] and info["factors"]["button"][0] > 0.9
    assert info["button_reading"] > info_before["button_reading"] + 0.7
    assert info["factors"]["tv_hue"][0] > 0.6 > info_before["factors"]["tv_hue"][0] + 0.5
    # green <- green (1 - w) + 255 w with w > 0.6: most of the way to full green, whatever the video.
    assert info["tv_green"] - info_before["tv_green"] > 0.5 * (255 - info_before["tv_green"]) > 0
    assert reward_pressed > reward_before + 0.4 and reward_pressed > 0.8
    # The picture on screen is green-dominated now: the texture reached the rendered pixels.
    obs = u.render()
    mask = screen_mask(env)
    green_after = obs[mask].astype(float)
    dominance = lambda px: (px[:, 1] - 0.5 * (px[:, 0] + px[:, 2])).mean()  # noqa: E731
    headroom = 255 - green_before[:, 1].mean()  # the blend moves green by w (255 - green), w > 0.6
    assert dominance(green_after) - dominance(green_before) > max(20.0, 0.45 * headroom)


def test_video_plays_on_the_tv(env):
    env.reset(seed=12)
    mask = screen_mask(env)
    pictures, frames = [], []
    for _ in range(6):
        obs, *_ = env.step(np.zeros(5, np.float32))
        pictures.append(env.unwrapped.tv_picture())
        frames.append(obs)
    changes = [np.abs(a.astype(int) - b.astype(int)).mean() for a, b in zip(pictures, pictures[1:])]
    assert min(changes) > 0.2  # a new frame every env step
    screen_change = np.abs(frames[-1].astype(int) - frames[0].astype(int))[mask].mean()
    assert screen_change > 2.0
    brightness = [env.step(np.zeros(5, np.float32))[4]["factors"]["video_brightness"][0] for _ in range(40)]
    assert np.ptp(brightness) > 0.005


def test_arm_follows_actions_and_distractors_ignore_them(env):
    env.reset(seed=13)
    start = env.unwrapped.end_effector()
    for _ in range(8):
        _, _, _, _, info = env.step(np.array([1, 0, 0, 0, 0], np.float32))
    moved_x = info["factors"]["arm_end_effector"] - start
    assert moved_x[0] > 0.15 and abs(moved_x[1]) < 0.05 and abs(moved_x[2]) < 0.05
    for _ in range(8):
        _, _, _, _, info = env.step(np.array([0, 0, -1, 0, 0], np.float32))
    assert info["factors"]["arm_end_effector"][2] < start[2] + moved_x[2] - 0.1

    # Same seed, other actions: lamps, camera and video follow the seed alone.
    _, _, still = rollout(env, np.zeros((10, 5), np.float32), seed=13)
    _, _, moving = rollout(env, np.tile(np.array([[0, 1, 1, 1, 1]], np.float32), (10, 1)), seed=13)
    for a, b in zip(still, moving):
        for k in ("light", "camera", "video_brightness"):
            assert np.array_equal(a[k], b[k]), k
    assert not np.allclose(still[-1]["arm_end_effector"], moving[-1]["arm_end_effector"])
    assert not np.array_equal(still[1]["light"], still[-1]["light"])  # the lamps do flicker


def test_image_size_96_and_bad_kwargs():
    e = envs.make(ENV_ID, seed=0, image_size=96)
    try:
        obs, _ = e.reset()
        assert obs.shape == (96, 96, 3)
        assert e.step(np.zeros(5, np.float32))[0].shape == (96, 96, 3)
        with pytest.raises(ValueError, match="shape"):
            e.step(np.zeros(3, np.float32))
        with pytest.raises(ValueError, match="finite"):
            e.step(np.full(5, np.nan, np.float32))
    finally:
        e.close()
    with pytest.raises(ValueError, match="image_size"):
        envs.make(ENV_ID, image_size=0)
    with pytest.raises(ValueError, match="fast"):
        envs.make(ENV_ID, render_profile="pretty")
    with pytest.raises(ValueError, match="action_repeat"):
        envs.make(ENV_ID, action_repeat=0)
    with pytest.raises(VideoSourceError, match="no_such_video.mp4"):
        envs.make(ENV_ID, video_source="/nonexistent/no_such_video.mp4")
    with pytest.raises(TypeError, match="image_size"):
        envs.make(ENV_ID, image_sise=64)
