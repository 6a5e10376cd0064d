"""manipulation-{reach,pick,stack} on robosuite: contract, seeding, dynamics, rewards."""

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import envs
from envs import manipulation as M

TASKS = ("reach", "pick", "stack")
EEF, GRIPPER, CUBE, BLOCK, RANDOM, MARKERS = (slice(0, 3), slice(3, 5), slice(5, 8), slice(8, 11),
                                              slice(11, 14), slice(14, 23))


@pytest.fixture(scope="module")
def task_envs():
    """One env per task for the whole module (building a robosuite scene is the slow part)."""
    made = {task: envs.make(f"manipulation-{task}", seed=0) for task in TASKS}
    yield made
    for env in made.values():
        env.close()


def _toward(obs, target, gripper=-1.0):
    """Action that moves the end-effector straight at `target` (full speed) with a gripper command."""
    return np.append(np.clip((target - obs[EEF]) / M.ACTION_SCALE, -1, 1), gripper).astype(np.float32)


def _drive(env, obs, target, gripper, steps):
    for _ in range(steps):
        obs, reward, terminated, truncated, info = env.step(_toward(obs, target, gripper))
    return obs, reward, info


@pytest.mark.parametrize("task", TASKS)
def test_check_env_and_contract(task_envs, task):
    env = task_envs[task]
    check_env(env.unwrapped, skip_render_check=True)
    u = env.unwrapped
    assert [v["name"] for v in u.variables][:5] == ["eef_x", "eef_y", "eef_z", "gripper_q0", "gripper_q1"]
    assert len(u.variables) == 23 and all(v["kind"] == "continuous" and v["dim"] == 1 for v in u.variables)
    assert u.variables[14]["name"] == "marker0_x"
    assert u.action_variables == [envs.base.continuous("action", 4)]
    obs, info = env.reset(seed=1)
    assert obs.shape == (23,) and obs.dtype == np.float32
    assert set(info) >= {"success", "goal"} and info["goal"].shape == (3,)


def test_true_graph_structure(task_envs):
    g = task_envs["reach"].unwrapped.true_graph
    assert g.shape == (23, 24) and g.dtype == np.uint8
    assert np.all(np.diag(g[:, :23]) == 1)
    for static in (BLOCK, RANDOM, MARKERS):  # parents: only themselves, coordinate by coordinate
        rows = g[static]
        assert rows.sum() == rows.shape[0]
        assert np.array_equal(rows[:, static], np.eye(rows.shape[0], dtype=np.uint8))
    cube = g[CUBE]
    assert cube[:, EEF].all() and cube[:, GRIPPER].all() and cube[:, CUBE].all() and cube[:, BLOCK].all()
    assert not cube[:, RANDOM].any() and not cube[:, MARKERS].any()
    assert g[EEF, 23].all() and g[GRIPPER, 23].all() and g[CUBE, 23].all() and not g[8:, 23].any()
    # nothing but the random block / markers depends on the random block / markers
    assert np.array_equal(g[:, RANDOM][:11], np.zeros((11, 3), np.uint8))
    assert np.array_equal(g[:, MARKERS][:14], np.zeros((14, 9), np.uint8))


def test_same_seed_same_episode(task_envs):
    actions = np.random.default_rng(0).uniform(-1, 1, (25, 4)).astype(np.float32)

    def rollout(env, seed):
        obs, _ = env.reset(seed=seed)
        observations, rewards = [obs], []
        for a in actions:
            obs, r, *_ = env.step(a)
            observations.append(obs)
            rewards.append(r)
        return np.array(observations), np.array(rewards)

    fresh = envs.make("manipulation-pick", seed=0)
    first_obs, _ = fresh.reset()  # constructor seed drives the first reset
    shared = task_envs["pick"]
    shared.reset(seed=9)
    for _ in range(4):  # leave arm and gripper state behind: a reset must not carry it over
        shared.step(np.array([1, 0, 0, 1], np.float32))
    obs_a, rew_a = rollout(shared, 0)
    obs_b, rew_b = rollout(fresh, 0)
    fresh.close()
    assert np.array_equal(first_obs, obs_a[0])
    assert np.array_equal(obs_a, obs_b) and np.array_equal(rew_a, rew_b)
    obs_c, _ = rollout(task_envs["pick"], 1)
    assert not np.allclose(obs_a[0], obs_c[0])


@pytest.mark.parametrize("task", TASKS)
def test_reward_responds_to_the_arm(task_envs, task):
    env = task_envs[task]
    results = []
    for sign in (+1, -1):
        obs, info = env.reset(seed=3)
        target = info["goal"] if task == "reach" else obs[CUBE] + np.array([0, 0, 0.03])
        away = obs[EEF] - (target - obs[EEF])  # the point mirrored through the start
        _, reward, _ = _drive(env, obs, target if sign > 0 else away, -1.0, 6)
        results.append(reward)
    assert results[0] > results[1] + 0.01, results


def test_pick_scripted_grasp_succeeds(task_envs):
    env = task_envs["pick"]
    obs, info = env.reset(seed=2)
    cube = obs[CUBE].copy()
    obs, r_above, _ = _drive(env, obs, cube + [0, 0, 0.08], -1.0, 12)
    obs, _, _ = _drive(env, obs, cube, -1.0, 8)
    obs, r_grasp, info = _drive(env, obs, cube, 1.0, 6)
    assert info["grasped"] and r_grasp > r_above + 0.3
    obs, r_goal, info = _drive(env, obs, info["goal"], 1.0, 25)
    assert info["success"] and info["grasped"] and r_goal > 0.9
    assert np.linalg.norm(obs[CUBE] - info["goal"]) < M.SUCCESS_DIST


def test_stack_scripted_succeeds(task_envs):
    env = task_envs["stack"]
    obs, info = env.reset(seed=1)
    cube, block = obs[CUBE].copy(), obs[BLOCK].copy()
    np.testing.assert_allclose(info["goal"], block + [0, 0, 2 * M.CUBE_HALF], atol=1e-6)
    obs, _, _ = _drive(env, obs, cube + [0, 0, 0.08], -1.0, 12)
    obs, _, _ = _drive(env, obs, cube, -1.0, 8)
    obs, _, info = _drive(env, obs, cube, 1.0, 6)
    obs, r_lift, info = _drive(env, obs, np.append(block[:2], M.STACK_LIFT_Z), 1.0, 20)
    assert info["grasped"] and r_lift > 1.0
    obs, _, _ = _drive(env, obs, block + [0, 0, 0.045], 1.0, 12)
    obs, r_stacked, info = _drive(env, obs, block + [0, 0, 0.045], -1.0, 12)
    assert info["success"] and not info["grasped"] and r_stacked > 2.0
    assert M.STACK_DZ[0] < obs[CUBE][2] - obs[BLOCK][2] < M.STACK_DZ[1]


def test_static_bodies_stay_and_random_block_walks(task_envs):
    env = task_envs["reach"]
    obs0, _ = env.reset(seed=4)
    # push the arm hard at the unmovable block, then flail
    obs, _, _ = _drive(env, obs0, obs0[BLOCK] + [0, 0, 0.005], 1.0, 15)
    rng = np.random.default_rng(1)
    random_xy = [obs[RANDOM][:2]]
    for _ in range(10):
        obs, *_ = env.step(rng.uniform(-1, 1, 4).astype(np.float32))
        random_xy.append(obs[RANDOM][:2])
    assert np.array_equal(obs[BLOCK], obs0[BLOCK]) and np.array_equal(obs[MARKERS], obs0[MARKERS])
    assert obs[RANDOM][2] == obs0[RANDOM][2]
    steps = np.abs(np.diff(random_xy, axis=0))
    assert (steps > 0).mean() > 0.5 and steps.max() < 5 * M.RANDOM_POS_STD  # small noise each step
    assert np.all(obs[EEF] <= M.WORKSPACE_HIGH + 0.02) and np.all(obs[EEF] >= M.WORKSPACE_LOW - 0.02)


def test_truncates_at_episode_length():
    env = envs.make("manipulation-reach", seed=0, episode_length=3)
    env.reset()
    flags = [env.step(np.zeros(4, np.float32))[3] for _ in range(3)]
    env.close()
    assert flags == [False, False, True]


def test_ood_scale_multiplies_markers_and_goal_in_obs(task_envs):
    base, _ = task_envs["reach"].reset(seed=7)
    env = envs.make("manipulation-reach", seed=7, ood_scale=5.0, goal_in_obs=True)
    obs, info = env.reset()
    env.close()
    np.testing.assert_allclose(obs[MARKERS], 5.0 * base[MARKERS], rtol=1e-6)
    np.testing.assert_array_equal(obs[:14], base[:14])
    assert obs.shape == (26,) and np.array_equal(obs[23:], info["goal"])
    assert env.unwrapped.true_graph.shape == (26, 27)


@pytest.mark.parametrize("kwargs, match", [
    ({"task": "push"}, "reach, pick, stack"),
    ({"robot": "Sawyer"}, "Panda"),
    ({"ood_scale": 0.0}, "ood_scale"),
    ({"episode_length": 0}, "episode_length"),
    ({"controller_period": 0}, "controller_period"),
])
def test_bad_kwargs_error(kwargs, match):
    with pytest.raises(ValueError, match=match):
        M.ManipulationEnv(seed=0, **kwargs)


def test_unknown_kwarg_names_valid_ones():
    with pytest.raises(TypeError, match="ood_scale"):
        envs.make("manipulation-reach", ood_scal=2.0)
