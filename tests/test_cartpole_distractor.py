"""cartpole-distractor: contract, determinism, and the causal structure of its factors."""

import mujoco  # conftest.py fixes MUJOCO_GL before this import
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import envs
from envs.cartpole_distractor import CartpoleDistractorEnv, light_std_under_random_actions

N_STEPS = 150  # agent steps = 300 env steps: enough for both carts to reach their slider limits


def _make(seed=0, **kw):
    return envs.make("cartpole-distractor", seed=seed, **kw)


def _rollout(env, actions, seed=None, before_step=None):
    """obs (T+1, S, S, 3), rewards (T,), factors {name: (T+1, d)} for a fixed action sequence."""
    obs, info = env.reset(seed=seed)
    frames, rewards, factors = [obs], [], {k: [v] for k, v in info["factors"].items()}
    for t, a in enumerate(actions):
        if before_step is not None:
            before_step(env, t)
        obs, r, terminated, truncated, info = env.step(a)
        assert not terminated
        frames.append(obs)
        rewards.append(r)
        for k, v in info["factors"].items():
            factors[k].append(v)
    return np.stack(frames), np.array(rewards), {k: np.stack(v) for k, v in factors.items()}


def _actions(kind, n=N_STEPS, seed=0):
    if kind == "random":
        return np.random.default_rng(seed).uniform(-1, 1, (n, 1)).astype(np.float32)
    if kind == "push":  # drives the agent's cart into its slider limit
        return np.ones((n, 1), np.float32)
    return np.zeros((n, 1), np.float32)


@pytest.fixture(scope="module")
def env():
    e = _make(seed=3)
    yield e
    e.close()


@pytest.mark.filterwarnings("ignore:.*alternative render modes")  # env built without gymnasium.make
def test_check_env_and_contract(env):
    check_env(env.unwrapped)
    obs, info = env.reset(seed=1)
    assert obs.shape == (64, 64, 3) and obs.dtype == np.uint8
    assert set(info["factors"]) == {"target_cartpole", "distractor_cartpole", "light"}
    assert env.unwrapped.factor_categories == {"target_cartpole": "ar", "light": "an",
                                               "distractor_cartpole": "nn"}
    for name, dim in (("target_cartpole", 5), ("distractor_cartpole", 5), ("light", 1)):
        assert info["factors"][name].dtype == np.float32 and info["factors"][name].shape == (dim,)
    cart, cos, sin = info["factors"]["target_cartpole"][:3]
    assert abs(cart) < 0.1 and cos < -0.99 and abs(cos**2 + sin**2 - 1) < 1e-5  # swing-up: pole down
    np.testing.assert_array_equal(env.render(), obs)


def test_same_seed_same_episode_different_seed_differs():
    acts = _actions("random")[:40]
    a, b, c = _make(seed=7), _make(seed=7), _make(seed=8)
    try:
        runs = [_rollout(e, acts) for e in (a, b, c)]
        second = [_rollout(e, acts) for e in (a, b)]  # the next episode, reset without a seed
    finally:
        for e in (a, b, c):
            e.close()
    np.testing.assert_array_equal(runs[0][0], runs[1][0])
    np.testing.assert_array_equal(runs[0][1], runs[1][1])
    np.testing.assert_array_equal(second[0][0], second[1][0])
    assert not np.array_equal(runs[0][0], second[0][0])  # episodes of one env differ
    assert not np.array_equal(runs[0][0], runs[2][0])
    assert not np.array_equal(runs[0][2]["distractor_cartpole"], runs[2][2]["distractor_cartpole"])


def test_agent_actions_never_change_distractor_but_change_target_and_light(env):
    results = {kind: _rollout(env, _actions(kind), seed=11) for kind in ("push", "random", "zero")}
    push, rand, zero = (results[k][2] for k in ("push", "random", "zero"))
    # Both carts hit their slider limits in these runs, so the limit constraints are active.
    assert np.abs(push["target_cartpole"][:, 0]).max() > 1.75
    assert np.abs(push["distractor_cartpole"][:, 0]).max() > 1.75
    for other in (rand, zero):
        np.testing.assert_array_equal(push["distractor_cartpole"], other["distractor_cartpole"])
        assert np.abs(push["target_cartpole"] - other["target_cartpole"]).max() > 0.5
        assert np.abs(push["light"] - other["light"]).max() > 0.5
    np.testing.assert_allclose(push["light"][-1], 1.0, atol=1e-6)  # b -> a under a constant action
    np.testing.assert_allclose(zero["light"], 0.0)
    # The light's pixels follow its state: bright when pushed, dimmer at rest.
    light_px = _light_pixels(env)
    assert results["push"][0][-1][light_px][:, 1].mean() > results["zero"][0][-1][light_px][:, 1].mean() + 40


def _light_pixels(env):
    """Boolean (S, S) mask of the light geom in the fixed camera view."""
    seg = env.unwrapped._renderer.render_segmentation(env.unwrapped.data, "fixed")
    light_id = mujoco.mj_name2id(env.unwrapped.model, mujoco.mjtObj.mjOBJ_GEOM, "light")
    mask = (seg[..., 0] == light_id) & (seg[..., 1] == mujoco.mjtObj.mjOBJ_GEOM)
    assert mask.sum() >= 6, "the light must be visible"
    return mask


def test_light_never_changes_reward(env):
    """Same seed and actions; one run has its light state overwritten mid-episode. Everything but the
    light (its factor and pixels) must stay identical, rewards bit for bit."""
    acts = _actions("random", seed=1)
    overwrite = np.random.default_rng(5).uniform(-1, 1, N_STEPS)

    def jam_light(e, t):
        if t % 7 == 3:
            e.unwrapped.set_light(overwrite[t])

    frames_a, rewards_a, fac_a = _rollout(env, acts, seed=12)
    frames_b, rewards_b, fac_b = _rollout(env, acts, seed=12, before_step=jam_light)
    np.testing.assert_array_equal(rewards_a, rewards_b)
    np.testing.assert_array_equal(fac_a["target_cartpole"], fac_b["target_cartpole"])
    np.testing.assert_array_equal(fac_a["distractor_cartpole"], fac_b["distractor_cartpole"])
    assert np.abs(fac_a["light"] - fac_b["light"]).max() > 0.3
    light_px = _light_pixels(env)
    assert not np.array_equal(frames_a[:, light_px], frames_b[:, light_px])
    np.testing.assert_array_equal(frames_a[:, ~light_px], frames_b[:, ~light_px])  # only the light moved
    assert 0.0 <= rewards_a.min() and rewards_a.max() <= 2.0  # two env steps of a [0, 1] reward


def test_distractor_setter_moves_only_the_distractor(env):
    """Same seed and actions; one run has the distractor's state overwritten at one step. The
    distractor's factor and pixels change from there on; the agent's cart-pole and the rewards stay
    identical bit for bit."""
    acts = _actions("random", n=40, seed=2)

    def move_distractor(e, t):
        if t == 10:
            e.unwrapped.set_distractor_state([0.8, 0.0], [0.0, 0.0])  # cart right, pole up
            assert e.unwrapped.factors()["distractor_cartpole"][:2] == pytest.approx([0.8, 1.0], abs=1e-6)

    frames_a, rewards_a, fac_a = _rollout(env, acts, seed=13)
    frames_b, rewards_b, fac_b = _rollout(env, acts, seed=13, before_step=move_distractor)
    np.testing.assert_array_equal(rewards_a, rewards_b)
    np.testing.assert_array_equal(fac_a["target_cartpole"], fac_b["target_cartpole"])
    np.testing.assert_array_equal(fac_a["light"], fac_b["light"])
    np.testing.assert_array_equal(fac_a["distractor_cartpole"][:11], fac_b["distractor_cartpole"][:11])
    assert np.abs(fac_a["distractor_cartpole"][11:, :3] - fac_b["distractor_cartpole"][11:, :3]).max() > 0.3
    np.testing.assert_array_equal(frames_a[:11], frames_b[:11])
    top = np.abs(frames_a[11:, :24].astype(np.int16) - frames_b[11:, :24])  # the distractor's rows
    assert top.max() > 30


def test_intervene_changes_the_factor_and_the_frame_it_returns(env):
    u = env.unwrapped
    env.reset(seed=14)
    for _ in range(5):
        env.step(np.full(1, 0.9, np.float32))
    before_frame, before = env.render(), u.factors()
    rng = np.random.default_rng(0)
    frame = u.intervene("light", rng)
    # to the other side of 0, two random-action stds out (not to the range's end, which that data lacks)
    assert before["light"][0] > 0.3
    np.testing.assert_allclose(u.factors()["light"][0], -2.0 * light_std_under_random_actions(2), rtol=1e-6)
    light_px = _light_pixels(env)
    assert frame[light_px][:, 1].mean() < before_frame[light_px][:, 1].mean() - 40
    np.testing.assert_array_equal(frame[~light_px], before_frame[~light_px])
    np.testing.assert_array_equal(frame, env.render())
    frame = u.intervene("distractor_cartpole", rng)
    assert np.abs(u.factors()["distractor_cartpole"][:3] - before["distractor_cartpole"][:3]).max() > 0.1
    assert not np.array_equal(frame[:24], before_frame[:24])
    np.testing.assert_array_equal(u.factors()["target_cartpole"], before["target_cartpole"])
    assert set(u.intervenable_factors) == {"light", "distractor_cartpole"}
    with pytest.raises(ValueError, match="valid: light, distractor_cartpole"):
        u.intervene("target_cartpole", rng)


def test_the_light_intervention_lands_inside_the_random_action_distribution(env):
    """The light's random-action std follows its formula, and `intervene` puts it 2 stds out on the
    other side of 0: a value random-action data holds in a few percent of its steps."""
    u = env.unwrapped
    lights = []
    for episode in range(6):  # 500 agent steps each, 50 of them skipped while b leaves its start at 0
        _, _, factors = _rollout(env, _actions("random", n=500, seed=4 + episode), seed=15 + episode)
        lights.append(factors["light"][51:, 0])
    lights = np.concatenate(lights)
    std = light_std_under_random_actions(u.action_repeat)
    assert 0.17 < std < 0.21 and abs(lights.std() - std) < 0.15 * std
    rng = np.random.default_rng(1)
    for start in (0.25, -0.1):
        u.set_light(start)
        u.intervene("light", rng)
        b = u.factors()["light"][0]
        assert np.sign(b) == -np.sign(start) and abs(abs(b) - 2 * std) < 1e-6
        assert 0.01 < np.mean(np.abs(lights) >= abs(b)) < 0.1  # inside the data, in its tails


def test_distractor_motion_changes_pixels(env):
    frames, _, fac = _rollout(env, _actions("zero")[:30])
    assert np.abs(np.diff(fac["distractor_cartpole"][:, :3], axis=0)).max() > 1e-3
    # Rows above the agent's highest reach (pole up: z = 2) show only the distractor.
    top = frames[:, :24].astype(np.int16)
    assert np.abs(top[1:] - top[:-1]).max() > 30


def test_matches_dm_control_cartpole_swingup():
    """The agent's cart-pole follows dm_control's cartpole-swingup physics and reward exactly."""
    from dm_control import suite

    ours = _make(seed=2, action_repeat=1)
    dmc = suite.load("cartpole", "swingup", task_kwargs={"random": 0})
    try:
        _, info = ours.reset()
        dmc.reset()
        u = ours.unwrapped
        with dmc.physics.reset_context():
            dmc.physics.data.qpos[:] = u.data.qpos[[u._slider, u._hinge]]
            dmc.physics.data.qvel[:] = u.data.qvel[[u._slider, u._hinge]]
        for a in _actions("random", n=200, seed=4):
            _, r, _, _, info = ours.step(a)
            ts = dmc.step(a)
            target = info["factors"]["target_cartpole"]
            expect = np.concatenate([ts.observation["position"], ts.observation["velocity"]])
            np.testing.assert_allclose(target, expect, rtol=1e-5, atol=1e-5)
            assert abs(r - ts.reward) < 1e-9
    finally:
        ours.close()
        dmc.close()


def test_episode_length_and_action_repeat():
    e = _make(seed=0, episode_length=9, action_repeat=2, image_size=32)
    try:
        obs, _ = e.reset()
        assert obs.shape == (32, 32, 3)
        truncs = [e.step(np.zeros(1, np.float32))[3] for _ in range(5)]
        assert truncs == [False] * 4 + [True]  # 2+2+2+2+1 env steps
        with pytest.raises(RuntimeError, match="reset"):
            e.step(np.zeros(1, np.float32))
        with pytest.raises(ValueError, match="shape"):
            e.reset()
            e.step(np.zeros(2, np.float32))
    finally:
        e.close()


def test_bad_kwargs_raise_clear_errors():
    with pytest.raises(TypeError, match="image_size"):
        envs.make("cartpole-distractor", seed=0, imagesize=64)
    with pytest.raises(ValueError, match="fast, faithful"):
        envs.make("cartpole-distractor", seed=0, render_profile="pretty")
    with pytest.raises(ValueError, match="image_size"):
        CartpoleDistractorEnv(seed=0, image_size=0)
    with pytest.raises(ValueError, match="action_repeat"):
        envs.make("cartpole-distractor", seed=0, action_repeat=1.5)
