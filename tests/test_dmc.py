"""dm_control with video backgrounds (envs/dmc.py)."""

import cv2
import imageio.v3 as iio
import numpy as np
import pytest
from dm_control import suite
from gymnasium.utils.env_checker import check_env

import envs
from envs.dmc import NOISY_SENSOR_REWARDS
from envs.registry import DMC_TASKS, DMC_VARIANTS
from envs.video import VideoSourceError

DMC_IDS = [f"dmc-{t}-{v}" for t in DMC_TASKS for v in DMC_VARIANTS]


@pytest.fixture
def make():
    """envs.make that closes every env it built (frees GL contexts before interpreter exit)."""
    built = []

    def _make(env_id, **kw):
        env = envs.make(env_id, **kw)
        built.append(env)
        return env

    yield _make
    for env in built:
        env.close()


def _actions(env, n, seed=0):
    return np.random.default_rng(seed).uniform(-1, 1, (n,) + env.action_space.shape).astype(np.float32)


def test_ids_registered():
    assert set(DMC_IDS) <= set(envs.list_envs("pixels"))


@pytest.mark.parametrize("variant", DMC_VARIANTS)
def test_check_env_reacher(make, variant):
    env = make(f"dmc-reacher_easy-{variant}", seed=0)
    check_env(env.unwrapped)
    assert env.render().shape == (64, 64, 3)


@pytest.mark.parametrize("env_id", [i for i in DMC_IDS if "reacher" not in i])
def test_reset_step_contract(make, env_id):
    env = make(env_id, seed=1)
    obs, info = env.reset()
    assert obs.shape == (64, 64, 3) and obs.dtype == np.uint8 and env.observation_space.contains(obs)
    assert env.action_space.shape == (6,) and env.action_space.dtype == np.float32
    for action in _actions(env, 3):
        obs, reward, terminated, truncated, info = env.step(action)
        assert isinstance(reward, float) and not terminated and not truncated
    factors = info["factors"]
    assert set(factors) == set(env.unwrapped.factor_categories)
    assert all(v.dtype == np.float32 and v.ndim == 1 for v in factors.values())
    assert set(env.unwrapped.factor_categories.values()) <= {"ar", "an", "nr", "nn"}
    video_category = env.unwrapped.factor_categories.get("background_brightness")
    assert video_category == {"noiseless": None, "video_noisy_sensor": "nr"}.get(env_id.split("-")[2], "nn")


def test_seeded_determinism(make):
    a, b = (make("dmc-walker_walk-video_camera_jitter", seed=7) for _ in range(2))
    obs = [e.reset()[0] for e in (a, b)]
    assert np.array_equal(obs[0], obs[1])
    assert not np.array_equal(b.reset(seed=8)[0], obs[0])
    b.reset(seed=7)
    for action in _actions(a, 10):
        (oa, ra, *_), (ob, rb, *_) = a.step(action), b.step(action)
        assert np.array_equal(oa, ob) and ra == rb
    # reset(seed=...) restarts every random source the same way
    first = a.reset(seed=3)[0]
    a.step(_actions(a, 1)[0])
    assert np.array_equal(a.reset(seed=3)[0], first)


@pytest.mark.parametrize("task", DMC_TASKS)
def test_video_replaces_background_only(make, task):
    plain, video = make(f"dmc-{task}-noiseless", seed=2), make(f"dmc-{task}-video", seed=2)
    plain.reset(), video.reset()
    previous = None
    for action in _actions(plain, 8):
        po, pr, *_ = plain.step(action)
        vo, vr, *_, info = video.step(action)
        assert pr == vr  # same physics: same reward
        mask = video.unwrapped.background_mask()
        assert 0.3 < mask.mean() < 0.995, mask.mean()  # there is background and there is a body
        assert np.array_equal(vo[~mask], po[~mask])  # body (and kept floor) pixels untouched
        gray = vo[mask]
        assert np.array_equal(gray[:, 0], gray[:, 1]) and np.array_equal(gray[:, 0], gray[:, 2])
        assert not np.array_equal(vo[mask], po[mask])
        if previous is not None:  # the video moves: background pixels change between steps
            both = mask & previous[1]
            assert np.abs(vo[both].astype(int) - previous[0][both]).mean() > 0.2
        previous = (vo, mask)
        assert np.isclose(info["factors"]["background_brightness"][0],
                          video.unwrapped._video[video.unwrapped._video_index].mean() / 255, atol=1e-5)


@pytest.mark.parametrize("task", DMC_TASKS)
def test_rewards_equal_plain_dm_control_and_noisy_sensor_differs(make, task):
    domain, name = task.split("_", 1)
    video, noisy = make(f"dmc-{task}-video", seed=4), make(f"dmc-{task}-video_noisy_sensor", seed=4)
    video.reset(), noisy.reset()
    reference = suite.load(domain, name, task_kwargs={"random": 0})
    reference.reset()
    with reference.physics.reset_context():  # same start state as our env (incl. reacher's target)
        reference.physics.set_state(video.unwrapped.physics.get_state())
        reference.physics.model.geom_pos[:] = video.unwrapped.physics.model.geom_pos
    ours, ref, perturbed = [], [], []
    for action in _actions(video, 25):
        ours.append(video.step(action)[1])
        perturbed.append(noisy.step(action)[1])
        ref.append(sum(reference.step(action).reward for _ in range(2)))  # action repeat 2
    assert np.allclose(ours, ref, rtol=0, atol=1e-12)
    if domain == "reacher":  # its reward is 0 until the finger reaches the target: test the sensor directly
        env = noisy.unwrapped
        assert env.sensor_noise() != 0.0
    else:
        assert not np.allclose(ours, perturbed)


def test_noisy_sensor_rewards_reduce_to_dm_control_at_zero_noise():
    rng = np.random.default_rng(0)
    for (domain, name), reward_fn in NOISY_SENSOR_REWARDS.items():
        env = suite.load(domain, name, task_kwargs={"random": 1})
        env.reset()
        for _ in range(5):
            for _ in range(10):
                env.step(rng.uniform(-1, 1, env.action_spec().shape))
            assert reward_fn(env.physics, 0.0) == pytest.approx(env.task.get_reward(env.physics), abs=1e-12)
        if (domain, name) == ("cheetah", "run"):  # +noise reads as faster: more reward below run speed
            assert reward_fn(env.physics, 0.3) > reward_fn(env.physics, -0.3)
        if domain == "reacher":  # target just within reach: a positive distance perturbation loses it
            physics = env.physics
            radii = physics.named.model.geom_size[["target", "finger"], 0].sum()
            physics.named.model.geom_pos["target", :2] = physics.named.data.geom_xpos["finger", :2] + [
                0.75 * radii, 0]
            physics.forward()
            assert reward_fn(physics, 0.0) == 1.0 and reward_fn(physics, 0.5) < 1.0


def test_video_file_drives_background(make, tmp_path):
    levels = np.arange(10) * 25 + 5  # 10 frames of uniform brightness 5, 30, ..., 230
    path = tmp_path / "clip.gif"
    iio.imwrite(path, np.stack([np.full((40, 40, 3), v, np.uint8) for v in levels]), duration=40, loop=0)
    env = make("dmc-walker_walk-video", seed=0, video_source=str(path), n_video_frames=10)
    obs, _ = env.reset()
    seen = []
    for action in _actions(env, 6):
        obs, *_ = env.step(action)
        values = np.unique(obs[env.unwrapped.background_mask()])
        assert len(values) == 1  # the background is exactly the file's current frame
        seen.append(int(np.argmin(np.abs(levels - values[0]))))
        assert abs(levels[seen[-1]] - values[0]) <= 1
    assert all((b - a) % 10 == 2 for a, b in zip(seen, seen[1:]))  # one frame per env step, repeat 2


def test_bad_video_path_names_the_path():
    with pytest.raises(VideoSourceError, match="no_such_video.mp4"):
        envs.make("dmc-cheetah_run-video", seed=0, video_source="/tmp/definitely/no_such_video.mp4")


def test_camera_jitter_is_a_shift_of_the_video_frame(make):
    video, jitter = make("dmc-cheetah_run-video", seed=5), make("dmc-cheetah_run-video_camera_jitter", seed=5)
    video.reset(), jitter.reset()
    shifts = []
    for action in _actions(video, 30):
        vo, *_ = video.step(action)
        jo, *_, info = jitter.step(action)
        dx, dy = info["factors"]["camera_shift"]
        shifts.append((dx, dy))
        expected = cv2.warpAffine(vo, np.array([[1, 0, dx], [0, 1, dy]], np.float32), (64, 64),
                                  flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        assert np.array_equal(jo, expected)
    shifts = np.array(shifts)
    assert np.abs(shifts).max() <= 9.0 + 1e-4
    assert np.abs(np.diff(shifts, axis=0)).max() < 1.5  # smooth: sub-pixel-ish steps
    assert np.ptp(shifts, axis=0).max() > 0.5  # and it does move


def test_episode_length_counts_env_steps(make):
    env = make("dmc-reacher_easy-noiseless", seed=0, episode_length=9, action_repeat=2)
    env.reset()
    flags = [env.step(a)[3] for a in _actions(env, 5)]
    assert flags == [False, False, False, False, True]


def test_bad_arguments_name_valid_choices():
    from envs.dmc import DMCVideoEnv
    with pytest.raises(ValueError, match="video_camera_jitter"):
        DMCVideoEnv(seed=0, domain="cheetah", task="run", variant="videos")
    with pytest.raises(ValueError, match="walk"):
        DMCVideoEnv(seed=0, domain="walker", task="sprint", variant="video")
    with pytest.raises(ValueError, match="faithful"):
        DMCVideoEnv(seed=0, domain="cheetah", task="run", variant="video", render_profile="pretty")
