"""Chemical env: API, determinism, the one-step true graph checked by intervention, the Match task."""

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import envs
from envs.chemical import MIN_EDGE_CMI, ChemicalEnv

CHEMICAL_IDS = [f"chemical-{g}" for g in ("chain", "collider", "full", "random")]


@pytest.mark.parametrize("env_id", CHEMICAL_IDS)
def test_check_env_and_layout(env_id):
    env = envs.make(env_id, seed=0)
    check_env(env)
    n, c = env.num_objects, env.num_colors
    assert [v["name"] for v in env.variables[:3]] == ["obj0_colour", "obj0_x", "obj0_y"]
    assert len(env.variables) == 3 * n and env.action_space.n == n * c
    assert env.action_variables == [{"name": "action", "kind": "categorical", "classes": n * c, "dim": 1,
                                     "group": "action"}]
    assert env.true_graph.shape == (3 * n, 3 * n + 1) and env.true_graph.dtype == np.uint8
    # positions: no parents, never parents; every colour depends on the action
    pos = np.r_[1:3 * n:3, 2:3 * n:3]
    assert env.true_graph[pos].sum() == 0 and env.true_graph[:, pos].sum() == 0
    assert np.all(env.true_graph[0::3, -1] == 1)


def test_seed_determinism():
    def rollout(seed):
        env = envs.make("chemical-full", seed=seed)
        obs, info = env.reset()
        out = [obs, info["goal"]]
        for a in np.random.default_rng(5).integers(0, 25, 60):
            obs, r, _, tr, _ = env.step(int(a))
            out += [obs, [r]]
            if tr:
                out.append(env.reset()[0])
        return np.concatenate([np.ravel(x) for x in out])

    assert np.array_equal(rollout(3), rollout(3))
    assert not np.array_equal(rollout(3), rollout(4))


def test_lagged_graph_is_the_dag():
    env = envs.make("chemical-chain", seed=0)
    col = env.true_graph[0::3][:, np.r_[0:15:3]]  # colour -> colour block
    expected = np.eye(5, k=-1, dtype=np.uint8)
    expected[0, 0] = 1  # the root keeps its colour unless intervened
    assert np.array_equal(col, expected)


def test_instantaneous_graph_closed_form():
    n = 5
    block = {}
    for g in ("chain", "collider", "full"):
        env = envs.make(f"chemical-{g}", seed=0, instantaneous=True)
        block[g] = env.true_graph[0::3][:, np.r_[0:3 * n:3]]
    assert np.array_equal(block["chain"], np.diag([1, 1, 1, 1, 0]))  # sink: action only
    collider = np.diag([1, 1, 1, 1, 0])
    collider[4, :4] = 1
    assert np.array_equal(block["collider"], collider)
    full = np.diag([1, 1, 1, 1, 0]) + np.tril(np.ones((n, n), int), k=-2)  # u -> v iff u <= v - 2
    assert np.array_equal(block["full"], full)


def _next_samples(env, state, action, m, crn_seed=1234):
    """(m, d) samples of s_{t+1} from state `state` and `action`, with common random numbers: sample k
    of every condition uses the same random stream, so an input the dynamics ignore gives identical
    samples (and a changed distribution shows with little sampling noise)."""
    out = np.empty((m, len(state)), np.float32)
    for k in range(m):
        env.np_random = np.random.default_rng([crn_seed, k])
        env.set_state(state)
        out[k] = env.step(action)[0]
    return out


def _distance(a, b, categorical, classes):
    """TV distance between empirical categorical samples, or 1-Wasserstein for continuous ones."""
    if categorical:
        pa = np.bincount(a.astype(int), minlength=classes) / len(a)
        pb = np.bincount(b.astype(int), minlength=classes) / len(b)
        return 0.5 * np.abs(pa - pb).sum()
    return np.abs(np.sort(a) - np.sort(b)).mean()


def _estimated_graph(env, n_states=4, m=32, seed=0, tau=0.1):
    """Intervention estimate of the one-step graph: edge j -> i iff changing input j (state variable j,
    or the action) changes the distribution of s_{t+1}^i by more than tau in some tested condition."""
    rng = np.random.default_rng(seed)
    n, c = env.num_objects, env.num_colors
    d = 3 * n
    cat = np.array([v["kind"] == "categorical" for v in env.variables])
    score = np.zeros((d, d + 1))
    for _ in range(n_states):
        state = np.zeros(d, np.float32)
        state[0::3] = rng.integers(0, c, n)
        state[1::3], state[2::3] = rng.standard_normal(n), rng.standard_normal(n)
        # one action per object k (random colour) plus a second colour for the action comparisons
        colours = np.stack([rng.choice(c, 2, replace=False) for _ in range(n)])
        actions = [k * c + colours[k, 0] for k in range(n)] + [k * c + colours[k, 1] for k in range(n)]
        base = {a: _next_samples(env, state, a, m) for a in actions}
        for a in actions[:n]:
            for j in range(d):
                pert = state.copy()
                pert[j] = (pert[j] + rng.integers(1, c)) % c if cat[j] else pert[j] + 3.0
                other = _next_samples(env, pert, a, m)
                for i in range(d):
                    score[i, j] = max(score[i, j], _distance(base[a][:, i], other[:, i], cat[i], c))
        for x in range(len(actions)):
            for y in range(x + 1, len(actions)):
                for i in range(d):
                    dist = _distance(base[actions[x]][:, i], base[actions[y]][:, i], cat[i], c)
                    score[i, d] = max(score[i, d], dist)
    return (score > tau).astype(np.uint8), score


@pytest.mark.parametrize("instantaneous", [False, True])
@pytest.mark.parametrize("graph_type", ["chain", "collider", "full"])
def test_true_graph_matches_interventions(graph_type, instantaneous):
    env = envs.make(f"chemical-{graph_type}", seed=0, instantaneous=instantaneous)
    env.reset()
    estimated, score = _estimated_graph(env)
    wrong = np.argwhere(estimated != env.true_graph)
    assert len(wrong) == 0, f"mismatch at (output, input) {wrong.tolist()}; scores {score[tuple(wrong.T)]}"
    # present edges change the distribution by a clear margin, absent ones not at all (CRN)
    assert score[env.true_graph == 1].min() > 0.2
    assert score[env.true_graph == 0].max() == 0.0


def test_mechanisms_are_strong_and_seeded():
    for g in ("chain", "collider", "full", "random"):
        for n in (5, 10):
            env = ChemicalEnv(graph_type=g, num_objects=n, graph_seed=1, edge_prob=0.5)
            assert np.all(env.edge_cmi >= MIN_EDGE_CMI), (g, n, env.edge_cmi.min())
    a, b = ChemicalEnv(graph_type="full", graph_seed=2), ChemicalEnv(graph_type="full", graph_seed=2)
    assert np.array_equal(a.mechanisms.w1, b.mechanisms.w1)
    assert not np.array_equal(a.mechanisms.w1, ChemicalEnv(graph_type="full", graph_seed=3).mechanisms.w1)


def test_random_and_user_graphs():
    r1 = envs.make("chemical-random", seed=0, graph_seed=7)
    r2 = envs.make("chemical-random", seed=0, graph_seed=7)
    assert np.array_equal(r1.object_graph, r2.object_graph)
    assert np.all(np.triu(r1.object_graph) == 0)
    dense = envs.make("chemical-random", seed=0, graph_seed=7, edge_prob=1.0)
    assert np.array_equal(dense.object_graph, np.tril(np.ones((5, 5)), k=-1))
    user = np.zeros((5, 5), int)
    user[3, 1] = user[4, 0] = 1
    env = envs.make("chemical-chain", seed=0, graph=user)
    assert np.array_equal(env.object_graph, user)
    assert env.true_graph[9, 3] == 1 and env.true_graph[12, 0] == 1 and env.true_graph[9, 0] == 0


def test_match_reward_and_episode_length():
    env = envs.make("chemical-collider", seed=1, instantaneous=True)
    obs, info = env.reset()
    goal = info["goal"]
    assert goal.shape == (5,) and not np.array_equal(goal, obs[0::3])  # 10 interventions moved it
    rng = np.random.default_rng(0)
    for t in range(1, 51):
        obs, r, term, trunc, info = env.step(int(rng.integers(25)))
        assert r == pytest.approx(np.mean(obs[0::3] == goal)) and info["matched"] == round(5 * r)
        assert not term and trunc == (t == 50)  # goal generation used none of the 50 steps
    # from the goal colouring, re-setting the sink (no descendants) to its goal colour keeps all matched
    state = obs.copy()
    state[0::3] = goal
    env.set_state(state)
    _, r, _, _, info = env.step(4 * 5 + int(goal[4]))
    assert r == 1.0 and info["success"]


def test_ood_scale_scales_positions():
    pos = {}
    for scale in (1.0, 5.0):
        env = envs.make("chemical-chain", seed=0, ood_scale=scale)
        env.reset()
        pos[scale] = np.stack([env.step(0)[0].reshape(5, 3)[:, 1:] for _ in range(400)])
    assert np.std(pos[1.0]) == pytest.approx(1.0, abs=0.1)
    assert np.std(pos[5.0]) == pytest.approx(5.0, abs=0.5)


def test_bad_arguments():
    with pytest.raises(ValueError, match="chain, collider, full, random"):
        ChemicalEnv(graph_type="tree")
    with pytest.raises(ValueError, match="lower-triangular"):
        envs.make("chemical-chain", graph=np.triu(np.ones((5, 5)), 1))
    with pytest.raises(ValueError, match="shape"):
        envs.make("chemical-chain", graph=np.zeros((4, 4)))
    with pytest.raises(ValueError, match="0 or 1"):
        envs.make("chemical-chain", graph=2 * np.eye(5, k=-1))
    with pytest.raises(ValueError, match="edge_prob"):
        envs.make("chemical-random", edge_prob=1.5)
    with pytest.raises(ValueError, match="ood_scale"):
        envs.make("chemical-chain", ood_scale=0.0)
    with pytest.raises(TypeError, match="graph_seed"):
        envs.make("chemical-chain", graph_sed=1)
    env = envs.make("chemical-chain", seed=0)
    env.reset()
    with pytest.raises(ValueError, match=r"\[0, 25\)"):
        env.step(25)
    with pytest.raises(ValueError, match="colours"):
        env.set_state(np.full(15, 7.0, np.float32))
