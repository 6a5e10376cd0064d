"""Chemical env: API, determinism, the one-step true graph checked by intervention, the Match task,
the "strong" and "cdl" mechanisms."""

import hashlib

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


# ----- mechanisms: "strong" (default, pinned) and "cdl" (CDL's sampler) -----

def _rollout_digest(graph_type, seed, **kwargs):
    """Colour trajectory hash, last positions, edge CMIs, weight norms and draw count of a rollout."""
    env = ChemicalEnv(seed=seed, graph_type=graph_type, **kwargs)
    obs, info = env.reset()
    out = [obs[0::3], info["goal"]]
    for a in np.random.default_rng(5).integers(0, env.action_space.n, 40):
        obs = env.step(int(a))[0]
        out.append(obs[0::3])
    colours = np.concatenate(out).astype(np.int8)
    return (hashlib.sha256(colours.tobytes()).hexdigest()[:16], obs[1:3], env.edge_cmi,
            np.abs(env.mechanisms.w1).sum(), np.abs(env.mechanisms.w2).sum(), env.mechanism_attempt)


# recorded with the code before the `mechanisms` option existed
STRONG_PINNED = [
    (("chain", 0, {}), ("15ec25309613b258", [0.05103, -1.15683], [0.90404, 0.9128, 0.9518, 1.17115],
                        361.9324, 1807.123, 0)),
    (("collider", 1, {"instantaneous": True}),
     ("c3a4ce4c9ae8a41b", [2.13097, 0.9129], [0.44701, 0.56667, 0.54889, 0.58246], 180.1244, 1807.123, 0)),
    (("full", 3, {}), ("b0c6a7d635d7cc0c", [-0.31082, 0.75261],
                       [0.90404, 0.63826, 0.63941, 0.50019, 0.5712, 0.51261, 0.44701, 0.56667, 0.54889,
                        0.58246], 555.2759, 1807.123, 0)),
    # needs 4 draws: pins the redraw sequence too
    (("random", 2, {"graph_seed": 7, "num_objects": 6, "num_colors": 3}),
     ("033d9e7ff487f3bf", [-0.50012, 0.47245], [0.63619, 0.25639, 0.63651, 0.43247, 0.37418],
      268.7804, 1384.9318, 3)),
]


@pytest.mark.parametrize("explicit", [False, True])
@pytest.mark.parametrize("args,expected", STRONG_PINNED)
def test_strong_mechanisms_unchanged(args, expected, explicit):
    graph_type, seed, kwargs = args
    if explicit:
        kwargs = {**kwargs, "mechanisms": "strong", "min_edge_cmi": MIN_EDGE_CMI}
    digest, pos, cmi, w1, w2, attempt = _rollout_digest(graph_type, seed, **kwargs)
    assert digest == expected[0] and attempt == expected[5]
    np.testing.assert_allclose(pos, expected[1], atol=1e-5)
    np.testing.assert_allclose(cmi, expected[2], atol=1e-5)
    assert w1 == pytest.approx(expected[3], abs=1e-3) and w2 == pytest.approx(expected[4], abs=1e-3)


@pytest.mark.parametrize("graph_type", ["collider", "full"])
def test_cdl_mechanisms_weaker_and_noisier_than_strong(graph_type):
    for graph_seed in (0, 1):
        strong = ChemicalEnv(graph_type=graph_type, graph_seed=graph_seed)
        cdl = ChemicalEnv(graph_type=graph_type, graph_seed=graph_seed, mechanisms="cdl")
        assert cdl.mechanism_kind == "cdl" and cdl.min_edge_cmi == 0.0 and cdl.mechanism_attempt == 0
        assert strong.mechanism_kind == "strong" and strong.min_edge_cmi == MIN_EDGE_CMI
        assert cdl.edge_cmi.max() < strong.edge_cmi.max()
        assert np.median(cdl.edge_cmi) < 0.5 * np.median(strong.edge_cmi)
        assert np.nanmin(cdl.output_entropy) > np.nanmax(strong.output_entropy)
        assert cdl.dag_edges.shape == (len(cdl.edge_cmi), 2)
        assert np.array_equal(cdl.dag_edges, np.argwhere(cdl.object_graph))
        # roots have no mechanism
        assert np.array_equal(np.isnan(cdl.output_entropy), cdl.roots)


@pytest.mark.parametrize("graph_type", ["collider", "full"])
def test_cdl_mechanisms_in_cdl_ranges(graph_type):
    """CDL's env, 5 objects: one-step CMI of true edges 0.055-0.15 (collider) / 0.031-0.15 (full) nats,
    output entropy 0.69-1.16 nats; allow seed-to-seed spread around those."""
    for graph_seed in (0, 1):
        env = envs.make(f"chemical-{graph_type}", seed=0, graph_seed=graph_seed, mechanisms="cdl",
                        instantaneous=True)
        ent = env.output_entropy[~env.roots]
        assert np.all((ent > 0.6) & (ent < 1.45)) and np.all(ent < np.log(5)), ent
        assert np.all((env.edge_cmi > 0.05) & (env.edge_cmi < 0.45)), env.edge_cmi
        truth = env.true_graph[0::3][:, 0:15:3].astype(bool) & ~np.eye(5, dtype=bool)
        one_step = env.one_step_cmi(n_states=32)[truth]
        assert np.all((one_step > 0.02) & (one_step < 0.2)), one_step


def test_instantaneous_one_step_truth():
    n = 5
    colour, pos = np.r_[0:3 * n:3], np.r_[1:3 * n:3, 2:3 * n:3]
    for mechanisms in ("strong", "cdl"):
        chain = envs.make("chemical-chain", seed=0, instantaneous=True, mechanisms=mechanisms).true_graph
        assert chain.shape == (3 * n, 3 * n + 1)
        state = chain[:, :-1]
        assert np.array_equal(state[np.ix_(colour, colour)], np.diag([1, 1, 1, 1, 0]))  # self only
        assert state.sum() == n - 1 and np.all(state == np.diag(np.diag(state)))  # no off-diagonal edge
        assert np.array_equal(chain[:, -1], np.isin(np.arange(3 * n), colour).astype(np.uint8))
        assert chain[pos].sum() == 0
        # collider: the same one-step truth for both dynamics, the lagged one being the DAG
        inst = envs.make("chemical-collider", seed=0, instantaneous=True, mechanisms=mechanisms)
        lagged = envs.make("chemical-collider", seed=0, mechanisms=mechanisms)
        assert np.array_equal(inst.true_graph, lagged.true_graph)
        dag = lagged.object_graph | np.diag(lagged.roots).astype(np.uint8)
        assert np.array_equal(inst.true_graph[np.ix_(colour, colour)], dag)


@pytest.mark.parametrize("instantaneous", [False, True])
def test_one_step_cmi_support_is_the_true_graph(instantaneous):
    for graph_type in ("chain", "collider", "full"):
        env = ChemicalEnv(graph_type=graph_type, mechanisms="cdl", instantaneous=instantaneous)
        cmi = env.one_step_cmi(n_states=8, n_paths=4)
        truth = env.true_graph[0::3][:, 0:15:3]
        assert np.array_equal(cmi > 0, truth == 1), (graph_type, cmi.round(4))


@pytest.mark.parametrize("instantaneous", [False, True])
def test_cdl_sampling_matches_mechanism(instantaneous):
    """The step paths (lagged batch, instantaneous one-by-one) sample the sink from its mechanism."""
    env = ChemicalEnv(seed=0, graph_type="collider", mechanisms="cdl", instantaneous=instantaneous)
    env.reset()
    state = np.zeros(15, np.float32)
    state[0::3] = [1, 3, 0, 2, 4]
    draws = []
    for _ in range(3000):
        env.set_state(state)
        draws.append(int(env.step(0 * 5 + 2)[0][12]))  # object 0 -> colour 2
    parents = state[0::3].astype(int)
    if instantaneous:  # resampled from the new colour of object 0
        parents[0] = 2
    p = env.mechanisms.probs(parents[None], np.array([4]))[0, 0]
    freq = np.bincount(draws, minlength=5) / len(draws)
    assert 0.5 * np.abs(freq - p).sum() < 0.04, (freq, p)


@pytest.mark.parametrize("env_id", CHEMICAL_IDS)
def test_published_setting_passes_check_env(env_id):
    env = envs.make(env_id, seed=0, mechanisms="cdl", instantaneous=True)
    check_env(env)
    assert env.unwrapped.mechanism_kind == "cdl" and env.unwrapped.instantaneous


def test_bad_mechanisms_and_min_edge_cmi():
    with pytest.raises(envs.EnvError, match="mechanisms 'weak'; valid: strong, cdl"):
        envs.make("chemical-collider", mechanisms="weak")
    for bad in (-0.1, float("nan"), "0.1", True):
        with pytest.raises(envs.EnvError, match="min_edge_cmi"):
            envs.make("chemical-full", mechanisms="cdl", min_edge_cmi=bad)
    with pytest.raises(envs.EnvError, match="lower min_edge_cmi"):  # no draw reaches it
        envs.make("chemical-full", mechanisms="cdl", min_edge_cmi=5.0)
    # an explicit floor on "cdl" redraws like "strong" does
    first = ChemicalEnv(graph_type="full", graph_seed=1, mechanisms="cdl")
    assert first.edge_cmi.min() < 0.13
    floored = ChemicalEnv(graph_type="full", graph_seed=1, mechanisms="cdl", min_edge_cmi=0.13)
    assert floored.mechanism_attempt > 0 and floored.edge_cmi.min() >= 0.13
