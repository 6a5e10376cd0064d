"""The synthetic block world: its ground truth is what the env says it is.

The action moves ar and an and never nr or nn; the reward reads ar and nr only; a change of one
block reaches, one step later, exactly the blocks `true_block_graph` names; the mixing is
injective; keywords are checked."""

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import envs
from envs.blocks_synthetic import BLOCKS


def _run(actions, seed=3, change=None, **kw):
    """Factors (T+1 dicts) and rewards (T) of one episode under `actions`, optionally with
    change = (block, step): that block intervened on after `step` steps."""
    env = envs.make("blocks-synthetic", seed=seed, **kw).unwrapped
    _, info = env.reset(seed=seed)
    factors, rewards = [info["factors"]], []
    for t, a in enumerate(actions):
        if change is not None and t == change[1]:
            env.intervene(change[0], np.random.default_rng(0))
            factors[-1] = env.factors()
        _, r, _, _, info = env.step(a)
        factors.append(info["factors"])
        rewards.append(r)
    return factors, np.array(rewards)


def _actions(seed, n=30, dim=2):
    return np.random.default_rng(seed).uniform(-1, 1, (n, dim)).astype(np.float32)


def test_gymnasium_checker_passes_and_spaces_are_vectors():
    env = envs.make("blocks-synthetic", seed=0)
    check_env(env.unwrapped, skip_render_check=True)
    obs, info = env.reset(seed=0)
    assert obs.shape == (16,) and obs.dtype == np.float32
    assert set(info["factors"]) == set(BLOCKS) and all(v.shape == (2,) for v in info["factors"].values())
    assert env.unwrapped.factor_categories == {b: b for b in BLOCKS}
    assert envs.spec("blocks-synthetic").kind == "vector"


def test_the_action_moves_ar_and_an_and_never_nr_or_nn():
    first, _ = _run(_actions(0))
    second, _ = _run(_actions(1))
    for block in BLOCKS:
        diff = max(np.abs(a[block] - b[block]).max() for a, b in zip(first, second))
        if block in ("ar", "an"):
            assert diff > 0.1, block
        else:
            assert diff == 0.0, block


def test_the_reward_reads_ar_and_nr_only():
    actions = _actions(0)
    base, r = _run(actions)
    for block in BLOCKS:
        changed, r_changed = _run(actions, change=(block, 10))
        moved = np.abs(r_changed - r).max()
        if block in ("an", "nn"):  # their change reaches neither ar nor nr, nor the reward
            assert moved == 0.0, block
        else:
            assert moved > 1e-3, block


def test_a_change_reaches_exactly_the_blocks_of_the_true_graph_one_step_later():
    env = envs.make("blocks-synthetic", seed=0).unwrapped
    graph = env.true_block_graph
    assert graph.shape == (4, 5)
    expected = {"ar": ("ar",), "an": ("an", "ar"), "nr": ("nr",), "nn": ("nn", "nr")}
    for i, b in enumerate(BLOCKS):
        assert {BLOCKS[j] for j in np.flatnonzero(graph[i, :4])} == set(expected[b])
        assert graph[i, 4] == int(b in ("ar", "an"))
    actions = _actions(0)
    base, _ = _run(actions)
    for j, parent in enumerate(BLOCKS):
        changed, _ = _run(actions, change=(parent, 10))
        for i, child in enumerate(BLOCKS):
            step_after = np.abs(changed[11][child] - base[11][child]).max()
            # the intervened block itself changed at step 10; a child moves at 11, a non-child not
            if graph[i, j] and child != parent:
                assert step_after > 1e-3, (parent, child)
            elif child != parent:
                assert step_after == 0.0, (parent, child)


def test_blocks_barely_predict_each_other():
    """An even cross-block input: a child carries its parent's magnitude, not its value."""
    from latent_ecl.eval.identifiability import identifiability
    env = envs.make("blocks-synthetic", seed=0)
    rng = np.random.default_rng(0)
    factors, groups = {b: [] for b in BLOCKS}, []
    for ep in range(6):
        _, info = env.reset(seed=ep)
        for _ in range(100):
            _, _, _, _, info = env.step(rng.uniform(-1, 1, 2))
            for b in BLOCKS:
                factors[b].append(info["factors"][b])
            groups.append(ep)
    factors = {b: np.stack(v) for b, v in factors.items()}
    r2 = np.asarray(identifiability(factors, factors, np.array(groups))["r2"])
    assert np.diag(r2).min() > 0.95
    for i, parent in enumerate(BLOCKS):
        for j, child in enumerate(BLOCKS):
            # ar and an share the action as a cause; the evaluation's gain discounts that
            limit = 0.6 if {parent, child} == {"ar", "an"} else 0.05
            if i != j:
                assert r2[i, j] < limit, (parent, child, r2[i, j])


def test_the_mixing_is_injective_and_depends_on_every_block():
    env = envs.make("blocks-synthetic", seed=0, obs_dim=12, mixing_layers=3).unwrapped
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    for _ in range(5):
        z = rng.standard_normal(8)
        eps = 1e-5
        jac = np.stack([(env._mix_raw((z + eps * e)[None]) - env._mix_raw((z - eps * e)[None]))[0] / (2 * eps)
                        for e in np.eye(8)], 1)  # (obs, latent)
        s = np.linalg.svd(jac, compute_uv=False)
        # full column rank: orthogonal layers and leaky-ReLU slopes in [0.2, 1] bound the condition
        # number by 5 per layer
        assert s.min() >= 0.2 ** 3 * s.max() * 0.999 and s.min() > 1e-3
        assert (np.abs(jac).sum(1) > 0).all()


def test_seeds_reproduce_and_the_world_seed_draws_another_world():
    a = envs.make("blocks-synthetic", seed=5)
    b = envs.make("blocks-synthetic", seed=5)
    c = envs.make("blocks-synthetic", seed=5, world_seed=1)
    oa, ob, oc = a.reset()[0], b.reset()[0], c.reset()[0]
    assert np.array_equal(oa, ob) and not np.allclose(oa, oc)
    for act in _actions(0, 5):
        assert np.array_equal(a.step(act)[0], b.step(act)[0])


def test_keywords_are_checked_and_name_the_valid_ones():
    env = envs.make("blocks-synthetic", seed=0, block_dims={"ar": 3}, obs_dim=20, action_dim=1,
                    episode_length=7, noise_scale=0.1)
    obs, info = env.reset()
    assert obs.shape == (20,) and info["factors"]["ar"].shape == (3,) and info["factors"]["nn"].shape == (2,)
    steps = 0
    while not env.step(np.zeros(1, np.float32))[3]:
        steps += 1
    assert steps == 6
    with pytest.raises(envs.EnvArgumentError, match="Valid: action_dim, block_dims, episode_length"):
        envs.make("blocks-synthetic", image_size=32)
    for kw, msg in (({"obs_dim": 4}, "obs_dim must be an integer >= 8"),
                    ({"noise_scale": 0}, "noise_scale must be a number > 0"),
                    ({"reward_scale": -1.0}, "reward_scale must be a number > 0"),
                    ({"block_dims": {"xx": 1}}, "unknown block"),
                    ({"mixing_layers": 0}, "mixing_layers must be an integer >= 1")):
        with pytest.raises(envs.EnvArgumentError, match=msg):
            envs.make("blocks-synthetic", **kw)


def test_intervene_moves_one_block_to_the_other_side_and_names_the_valid_blocks():
    env = envs.make("blocks-synthetic", seed=0).unwrapped
    env.reset(seed=0)
    before = env.factors()
    obs = env.intervene("nn", np.random.default_rng(0))
    after = env.factors()
    assert not np.allclose(before["nn"], after["nn"])
    assert all(np.array_equal(before[b], after[b]) for b in ("ar", "an", "nr"))
    assert np.allclose(obs, env._observe())
    with pytest.raises(ValueError, match="valid: ar, an, nr, nn"):
        env.intervene("light", np.random.default_rng(0))


def test_reward_scale_multiplies_the_reward():
    rewards = []
    for scale in (1.0, 10.0):
        env = envs.make("blocks-synthetic", seed=3, reward_scale=scale)
        env.reset(seed=3)
        rewards.append(env.step(np.full(2, 0.5, np.float32))[1])
    assert rewards[1] == pytest.approx(10 * rewards[0]) and 0 < rewards[0] <= 1
