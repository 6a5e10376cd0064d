"""Physical env: API, determinism, push rules, the one-step true graph checked by intervention, Push task."""

import itertools

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import envs
from envs.physical import PhysicalEnv


def _state(*cells):
    return np.array(cells, np.float32).ravel()


def _next(env, state, action):
    env.set_state(state)
    return env.step(action)[0]


def test_check_env_and_layout():
    env = envs.make("physical", seed=0)
    check_env(env)
    assert [v["name"] for v in env.variables[:3]] == ["obj0_x", "obj0_y", "obj1_x"]
    assert all(v["kind"] == "categorical" and v["classes"] == 5 for v in env.variables)
    assert env.action_space.n == 25 and env.action_variables[0]["classes"] == 25
    assert env.true_graph.shape == (10, 11) and env.true_graph.dtype == np.uint8
    assert list(env.weights) == [5, 4, 3, 2, 1]


def test_seed_determinism():
    def rollout(seed):
        env = envs.make("physical", seed=seed)
        obs, info = env.reset()
        out = [obs, info["goal"].ravel()]
        for a in np.random.default_rng(5).integers(0, 25, 120):
            obs, r, _, tr, _ = env.step(int(a))
            out += [obs, [r]]
            if tr:
                out.append(env.reset()[0])
        return np.concatenate(out)

    assert np.array_equal(rollout(3), rollout(3))
    assert not np.array_equal(rollout(3), rollout(4))


def test_push_rules():
    env = envs.make("physical", seed=0)
    env.reset()
    E, W, S, N = 3, 1, 4, 2  # move indices; action = object * 5 + move
    far = [(4, 4), (4, 3), (3, 4)]  # parking cells for the objects a case does not use
    # a move into a free cell; N = +y
    assert np.array_equal(_next(env, _state((2, 2), (0, 0), *far), 0 * 5 + N), _state((2, 3), (0, 0), *far))
    # the heavier obj0 pushes the lighter obj1 one cell
    assert np.array_equal(_next(env, _state((1, 2), (2, 2), *far), 0 * 5 + E), _state((2, 2), (3, 2), *far))
    # the lighter obj1 is blocked by the heavier obj0
    s = _state((2, 2), (1, 2), *far)
    assert np.array_equal(_next(env, s, 1 * 5 + E), s)
    # two objects in a row cannot be pushed (obj0 -> obj3 -> obj4)
    s = _state((0, 2), (4, 0), (3, 0), (1, 2), (2, 2))
    assert np.array_equal(_next(env, s, 0 * 5 + E), s)
    # walls: no move off the grid, no push into the wall
    s = _state((0, 0), (2, 2), *far)
    assert np.array_equal(_next(env, s, 0 * 5 + W), s) and np.array_equal(_next(env, s, 0 * 5 + S), s)
    s = _state((3, 2), (4, 2), (0, 0), (0, 1), (0, 2))
    assert np.array_equal(_next(env, s, 0 * 5 + E), s)
    # stay changes nothing
    s = _state((1, 2), (2, 2), *far)
    assert np.array_equal(_next(env, s, 0 * 5 + 0), s)


def _estimated_graph(env, states):
    """Intervention estimate of the (deterministic) one-step graph: edge j -> i iff changing state
    coordinate j to another valid value (or changing the action) changes s_{t+1}^i for some tested state."""
    d = 2 * env.num_objects
    sizes = np.tile([env.width, env.height], env.num_objects)
    actions = range(env.action_space.n)
    found = np.zeros((d, d + 1), bool)
    for state in states:
        base = np.stack([_next(env, state, a) for a in actions])  # (A, d)
        found[:, d] |= (base != base[0]).any(0)
        cells = {tuple(c) for c in state.reshape(-1, 2)}
        for j in range(d):
            for value in range(sizes[j]):
                pert = state.copy()
                pert[j] = value
                if value == state[j] or len({tuple(c) for c in pert.reshape(-1, 2)}) < len(cells):
                    continue  # unchanged, or two objects on one cell
                moved = np.stack([_next(env, pert, a) for a in actions])
                found[:, j] |= (moved != base).any(0)
    return found.astype(np.uint8)


def _all_states(env):
    cells = list(itertools.product(range(env.width), range(env.height)))
    return [_state(*p) for p in itertools.permutations(cells, env.num_objects)]


@pytest.mark.parametrize("width,height,num_objects", [(3, 3, 1), (4, 3, 2)])
def test_true_graph_exhaustive_small_grids(width, height, num_objects):
    env = PhysicalEnv(width=width, height=height, num_objects=num_objects)
    env.reset(seed=0)
    assert np.array_equal(_estimated_graph(env, _all_states(env)), env.true_graph)


def test_true_graph_interventions_default():
    env = envs.make("physical", seed=0)
    env.reset()
    rng = np.random.default_rng(0)
    states = [_state(*[divmod(int(c), 5) for c in rng.choice(25, 5, replace=False)]) for _ in range(40)]
    assert np.array_equal(_estimated_graph(env, states), env.true_graph)


def test_push_reward_goal_and_episode_length():
    env = envs.make("physical", seed=2)
    obs, info = env.reset()
    goal = info["goal"]
    assert goal.shape == (5, 2) and not np.array_equal(goal.ravel(), obs)  # 30 moves changed it
    rng = np.random.default_rng(0)
    for t in range(1, 101):
        obs, r, term, trunc, info = env.step(int(rng.integers(25)))
        dist = np.abs(obs.reshape(5, 2) - goal).sum(1).mean()
        assert r == pytest.approx(8.0 - dist) and 0.0 <= r <= 8.0
        assert not term and trunc == (t == 100)  # all 100 steps are the agent's
    env.set_state(goal.ravel().astype(np.float32))
    _, r, _, _, info = env.step(0)  # obj0 stays
    assert r == 8.0 and info["success"]


def test_bad_arguments():
    with pytest.raises(ValueError, match="num_objects"):
        envs.make("physical", num_objects=24)
    with pytest.raises(ValueError, match="width must be an int >= 3"):
        envs.make("physical", width=2)  # the true graph argument needs 3 columns
    with pytest.raises(TypeError, match="height"):
        envs.make("physical", heigth=4)
    env = envs.make("physical", seed=0)
    env.reset()
    with pytest.raises(ValueError, match="stay, W, N, E, S"):
        env.step(-1)
    with pytest.raises(ValueError, match="distinct"):
        env.set_state(_state((0, 0), (0, 0), (1, 1), (2, 2), (3, 3)))
    with pytest.raises(ValueError, match="integers"):
        env.set_state(_state((0, 5), (0, 1), (1, 1), (2, 2), (3, 3)))


def test_edge_information_matches_the_closed_form_for_one_object():
    # one object, uniform random moves: x is uniform (the lazy walk with walls is doubly stochastic).
    # Interior x: x' = x under stay/N/S (3/5), x -/+ 1 (1/5 each); at a wall W (or E) is blocked.
    # I(a -> x) = E[-log p(x' | x, y)] = (3 (0.6 ln 5/3 + 0.4 ln 5) + 2 (0.8 ln 5/4 + 0.2 ln 5)) / 5
    interior = 0.6 * np.log(5 / 3) + 0.4 * np.log(5)
    wall = 0.8 * np.log(5 / 4) + 0.2 * np.log(5)
    expected = (3 * interior + 2 * wall) / 5
    env = envs.make("physical", seed=0, num_objects=1).unwrapped
    cmi = env.edge_information(samples=6000, seed=1)
    assert cmi.shape == (2, 3)
    assert cmi[0, 1] == 0 and cmi[1, 0] == 0  # x ignores y and y ignores x: no obstacles but walls
    assert abs(cmi[0, 2] - expected) < 0.04 and abs(cmi[1, 2] - expected) < 0.04, (cmi, expected)


def test_most_one_step_edges_carry_less_than_the_cmi_threshold():
    # why Physical's F1 against the all-ones true graph is bounded at the paper's 0.01-nat threshold:
    # another object matters only when it is next to the mover, so most edges carry a few millinats
    env = envs.make("physical", seed=0)
    obs, _ = env.reset(seed=3)
    cmi = env.unwrapped.edge_information(samples=2000, seed=0)
    np.testing.assert_array_equal(env.unwrapped._obs(), obs)  # the env's own episode is untouched
    d = 10
    off = ~np.eye(d, dtype=bool)
    state = cmi[:, :d][off]
    assert np.all(np.isfinite(cmi)) and np.all(cmi >= 0)
    assert np.all(state > 0)  # every edge of the all-ones graph is real ...
    assert np.mean(state >= 0.01) < 0.5 and np.median(state) < 0.01  # ... and most are faint
    assert np.all(cmi[:, d] > 0.1)  # the action moves one object in 4 of 5 moves: strong edges


def _reference_edge_information(env, states, actions):
    """The CMI definition sample by sample with the scalar move rule (slow, obviously right): for
    each (s, a) and input j, the share of s_j's valid values (every action, for the action input)
    under which s_i(t+1) comes out as it did."""
    n, d = env.num_objects, 2 * env.num_objects
    sizes = np.tile([env.width, env.height], n)
    cmi = np.zeros((d, d + 1))

    def nxt(flat, a):
        pos = flat.reshape(n, 2).astype(int).tolist()
        env._move(pos, env._occupancy(pos), *divmod(int(a), 5))
        return np.array(pos).ravel()

    for s, a in zip(states, actions):
        truth = nxt(s, a)
        for j in range(d + 1):
            if j < d:
                alts = []
                for v in range(sizes[j]):
                    alt = s.copy()
                    alt[j] = v
                    if len({tuple(c) for c in alt.reshape(n, 2).tolist()}) == n:
                        alts.append(nxt(alt, a))
            else:
                alts = [nxt(s, b) for b in range(env.action_space.n)]
            cmi[:, j] -= np.log((np.stack(alts) == truth).mean(0))
    return cmi / len(states)


def _rollout(env, steps, seed, choose):
    """(states, actions, contact flags) of `steps` actions `choose(obs, first)` stepped through the env."""
    obs, _ = env.reset(seed=seed)
    first, states, actions, contact = True, [], [], []
    for _ in range(steps):
        a = choose(obs, first)
        first = False
        states.append(obs)
        actions.append(a)
        obs, _, _, truncated, info = env.step(a)
        contact.append(info["contact"])
        if truncated:
            obs, _ = env.reset()
            first = True
    return np.array(states), np.array(actions), np.array(contact)


def _random_action_data(env, steps, seed):
    """The rollout of uniformly random actions."""
    rng = np.random.default_rng(seed)
    return _rollout(env, steps, seed, lambda obs, first: int(rng.integers(env.action_space.n)))


def test_batched_move_rule_agrees_with_the_scalar_one():
    env = envs.make("physical", seed=0).unwrapped
    rng = np.random.default_rng(0)
    states = np.stack([_state(*[divmod(int(c), 5) for c in rng.choice(25, 5, replace=False)])
                       for _ in range(200)])
    states = np.repeat(states, 25, axis=0)  # every action from every state
    actions = np.tile(np.arange(25), 200)
    nxt, outcome = env._step_batch(env._positions(states), actions)
    for s, a, expected, code in zip(states, actions, nxt, outcome):
        pos = s.reshape(5, 2).astype(int).tolist()
        assert env._move(pos, env._occupancy(pos), *divmod(int(a), 5)) == code
        assert np.array_equal(np.array(pos), expected)


def test_empirical_edge_information_is_the_per_sample_definition():
    env = envs.make("physical", seed=0, width=4, height=3, num_objects=3).unwrapped
    states, actions = env.random_transitions(150, seed=4)
    np.testing.assert_allclose(env.empirical_edge_information(states, actions, chunk=64),
                               _reference_edge_information(env, states, actions), rtol=0, atol=1e-12)


def test_empirical_edge_information_on_random_action_data_equals_the_uniform_version():
    # the same quantity from two independent samples: data stepped through the env with uniform
    # random actions (3000 transitions) against edge_information's own walk (6000). The tolerances
    # are ~2x the largest differences measured over 4 seeds (state edges 0.014, self/action 0.038;
    # mean over state edges 0.002)
    env = envs.make("physical", seed=0)
    u = env.unwrapped
    states, actions, _ = _random_action_data(env, 3000, seed=1)
    empirical = u.empirical_edge_information(states, actions)
    uniform = u.edge_information(samples=6000, seed=2)
    d = 10
    state_edges = ~np.eye(d, d + 1, dtype=bool)
    state_edges[:, d] = False
    diff = np.abs(empirical - uniform)
    assert diff[state_edges].max() < 0.03 and diff[state_edges].mean() < 0.004, diff
    assert np.diag(diff).max() < 0.08 and diff[:, d].max() < 0.08, diff
    # and edge_information is the empirical version on its own random walk, exactly
    np.testing.assert_array_equal(u.edge_information(500, 3),
                                  u.empirical_edge_information(*u.random_transitions(500, 3)))


def test_contact_flags_on_a_hand_built_push_sequence():
    from envs.physical import BLOCKED, FREE, OUTCOMES, PUSH, STAY, WALL
    env = envs.make("physical", seed=0)
    env.reset()
    u = env.unwrapped
    E, W, N = 3, 1, 2
    far = [(4, 4), (4, 3), (3, 4)]
    cases = [  # (state, action, outcome)
        (_state((1, 2), (2, 2), *far), 0 * 5 + E, PUSH),  # obj0 pushes the lighter obj1
        (_state((2, 2), (3, 2), *far), 0 * 5 + E, PUSH),  # ... and again
        (_state((3, 2), (4, 2), (0, 0), (0, 1), (0, 2)), 0 * 5 + E, BLOCKED),  # obj1 against the wall
        (_state((2, 2), (1, 2), *far), 1 * 5 + E, BLOCKED),  # obj1 blocked by the heavier obj0
        (_state((0, 2), (4, 0), (3, 0), (1, 2), (2, 2)), 0 * 5 + E, BLOCKED),  # two in a row
        (_state((2, 2), (0, 0), *far), 0 * 5 + N, FREE),  # a free cell
        (_state((2, 2), (2, 1), *far), 0 * 5 + W, FREE),  # obj1 beside the move: no contact
        (_state((0, 0), (2, 2), *far), 0 * 5 + W, WALL),  # the wall alone is no contact
        (_state((1, 2), (2, 2), *far), 0 * 5 + 0, STAY),  # stay next to obj1
    ]
    states = np.stack([c[0] for c in cases])
    actions = np.array([c[1] for c in cases])
    expected = [c[2] for c in cases]
    assert [OUTCOMES[o] for o in u.move_outcomes(states, actions)] == [OUTCOMES[o] for o in expected]
    flags = [True, True, True, True, True, False, False, False, False]
    assert u.contacts(states, actions).tolist() == flags
    for (state, action, _), flag in zip(cases, flags):  # the env's own step says the same
        env.set_state(state)
        assert env.step(action)[4]["contact"] is flag
    # a sequence: obj0 walks into obj1 and pushes it along the row to the wall
    env.set_state(_state((0, 2), (2, 2), *far))
    got = [env.step(0 * 5 + E)[4]["contact"] for _ in range(4)]
    assert got == [False, True, True, True]  # free, push, push, blocked (obj1 at the wall)
    with pytest.raises(ValueError, match="shape"):
        u.contacts(states[:, :4], actions)
    with pytest.raises(ValueError, match="actions"):
        u.contacts(states, actions + 25)


def test_scripted_policy_seeks_contacts():
    # a few hundred steps: random actions touch another object in ~10% of the moves, the scripted
    # pusher in ~half of them; and the contacts reveal edges random actions leave faint
    env = envs.make("physical", seed=0)
    u = env.unwrapped
    _, _, random_contacts = _random_action_data(env, 400, seed=0)
    policy = u.scripted_policy(seed=0)
    states, actions, contacts = _rollout(env, 400, 0,
                                         lambda obs, first: int(policy.act(obs[None], np.array([first]))[0]))
    scripted_rate, random_rate = np.mean(contacts), np.mean(random_contacts)
    assert scripted_rate > 0.3 and scripted_rate > 3 * random_rate, (scripted_rate, random_rate)
    assert np.array_equal(u.contacts(np.array(states), np.array(actions)), np.array(contacts))
    off = ~np.eye(10, 11, dtype=bool)
    scripted_cmi = u.empirical_edge_information(np.array(states), np.array(actions))
    random_cmi = u.edge_information(samples=2000, seed=0)
    assert np.median(scripted_cmi[off]) > 1.5 * np.median(random_cmi[off])
