"""What a run's collected data can reveal: stage codes in the replay, the scripted collector, and
evaluation's `graph_collected` (contact rate, detectable graph, ceiling, overall and per stage)."""

import copy

import numpy as np
import pytest
import torch

import envs
from envs.physical import PhysicalEnv
from latent_ecl import api
from latent_ecl.agents.state import build
from latent_ecl.errors import ConfigError
from latent_ecl.eval.state_checks import collected_data_scores, collected_transitions, state_checks
from latent_ecl.runtime.loop import Collector
from latent_ecl.runtime.replay import Replay

make_physical = envs.factory("physical")


def _agent(overrides=()):
    cfg = api.config(make_physical, "ecl", "tiny", seed=0, overrides=list(overrides))
    env = make_physical(seed=0, **cfg.env)
    try:
        return cfg, build(cfg, env, "cpu")
    finally:
        env.close()


def _cells(*cells):
    return np.array(cells, np.float32).ravel()


def _step(obs, action, first, stage):
    return {"obs": obs, "action": np.int64(action), "reward": np.float32(0.0), "is_first": np.bool_(first),
            "is_terminal": np.bool_(False), "stage": np.int8(stage)}


def test_collected_transitions_and_scores_on_a_hand_built_replay(tmp_path):
    # one episode: obj0 walks east into obj1 and pushes it to the wall (free, push, push, blocked)
    # in stage 0, then obj0 moves south twice in stage 1 (free, free)
    far = [(4, 4), (4, 3), (3, 4)]
    E, S = 3, 4
    states = [_cells((0, 2), (2, 2), *far), _cells((1, 2), (2, 2), *far), _cells((2, 2), (3, 2), *far),
              _cells((3, 2), (4, 2), *far), _cells((3, 2), (4, 2), *far), _cells((3, 1), (4, 2), *far),
              _cells((3, 0), (4, 2), *far)]
    actions = [E, E, E, E, S, S]
    stages = [0, 0, 0, 0, 1, 1]
    env = make_physical(seed=0)
    env.reset()
    for t, a in enumerate(actions):  # the sequence follows the env's rule
        env.unwrapped.set_state(states[t])
        assert np.array_equal(env.step(a)[0], states[t + 1]), t
    replay = Replay(1024, tmp_path / "replay" / "train")
    replay.add(_step(states[0], 0, True, 0))
    for t, (a, s) in enumerate(zip(actions, stages)):
        replay.add(_step(states[t + 1], a, False, s))
    replay.save()
    cfg, agent = _agent()
    got = collected_transitions(tmp_path, agent)
    assert np.array_equal(got["states"], np.stack(states[:-1])) and got["actions"].tolist() == actions
    assert np.array_equal(got["next_states"], np.stack(states[1:]))
    assert got["stages"].tolist() == stages
    out = collected_data_scores(agent, env, got, ["random", "step1", "step2"], threshold=0.01, seed=0)
    assert out["overall"]["transitions"] == 6 and out["overall"]["contact_rate"] == pytest.approx(3 / 6)
    assert set(out["per_stage"]) == {"random", "step1"}  # no step2 data
    assert out["per_stage"]["random"]["contact_rate"] == pytest.approx(3 / 4)
    assert out["per_stage"]["step1"]["contact_rate"] == 0.0
    entry = out["overall"]
    assert np.asarray(entry["edge_cmi"]).shape == (10, 11)
    assert set(entry["ceiling_vs_true_graph"]) == {"f1", "precision", "recall"}
    assert 0 <= entry["mask_vs_detectable"]["f1"] <= 1
    # the model's next state per move outcome: free, push, push, blocked, free, free
    by_outcome = entry["prediction_by_outcome"]
    assert {k: v["share"] for k, v in by_outcome.items()} == pytest.approx(
        {"free": 3 / 6, "push": 2 / 6, "blocked": 1 / 6})
    keys = ("next_state_right", "next_state_right_full")
    assert all(0 <= v[k] <= 1 for v in by_outcome.values() for k in keys)
    # a model that predicts no change gets exactly the blocked move right; an oracle gets all
    # (the oracle looks the true next state up by the encoded (state, action): each pair occurs once)
    def key(x, a):
        return x.numpy().tobytes() + a.numpy().tobytes()

    truth = {key(agent.encode(got["states"][i:i + 1]), agent.encode_action(got["actions"][i:i + 1])):
             agent.encode(got["next_states"][i:i + 1]) for i in range(6)}

    def oracle(x, a):
        return torch.cat([truth[key(x[j:j + 1], a[j:j + 1])] for j in range(len(x))])

    # the causal mode predicts no change, the full one is the oracle (and the reverse)
    still = {"free": 0.0, "push": 0.0, "blocked": 1.0}
    every = {"free": 1.0, "push": 1.0, "blocked": 1.0}
    for full_is_oracle in (True, False):
        agent.predict_next = lambda x, a, full=False, o=full_is_oracle: oracle(x, a) if full == o else x
        scored = collected_data_scores(agent, env, got, ["random", "step1", "step2"], threshold=0.01, seed=0)
        by_outcome = scored["overall"]["prediction_by_outcome"]
        planning = {k: v["next_state_right"] for k, v in by_outcome.items()}
        dense = {k: v["next_state_right_full"] for k, v in by_outcome.items()}
        assert (planning, dense) == ((still, every) if full_is_oracle else (every, still))
    # a replay from before stages were stored: overall only
    del got["stages"]
    assert collected_data_scores(agent, env, got, ["random"], 0.01, 0)["per_stage"] is None


def _collect(tmp_path, agent, steps_per_stage):
    """The loop's collection with stage codes: `steps_per_stage` steps random (code 0), then as many
    with the agent's step1 policy (code 1), two envs of 25-step episodes, into replay/train."""
    replays = {"train": Replay(100_000, tmp_path / "replay" / "train")}
    collector = Collector(make_physical, {"episode_length": 25}, 2, 0, 0, replays, lambda rng: "train",
                          record_stage=True)
    rng = np.random.default_rng(0)
    for code in (0, 1):
        for _ in range(steps_per_stage // 2):
            batch = collector.batch(rng, code)
            if code == 0:
                actions = rng.integers(0, 25, 2)
            else:
                actions, _ = agent.act(batch, None, stage="step1")
            collector.step(actions, code)
    collector.close()
    replays["train"].save()
    return replays["train"]


def test_scripted_collection_raises_the_contact_rate_and_the_ceiling(tmp_path):
    cfg, agent = _agent(["pipeline.collection=scripted"])
    replay = _collect(tmp_path, agent, 800)
    held = replay.held()
    assert held["stage"].dtype == np.int8 and set(held["stage"].tolist()) == {0, 1}
    out = state_checks(agent, make_physical, cfg, 1, tmp_path)
    collected = out["graph_collected"]
    random, scripted = collected["per_stage"]["random"], collected["per_stage"]["step1"]
    assert random["transitions"] + scripted["transitions"] == collected["overall"]["transitions"]
    assert scripted["contact_rate"] > 3 * random["contact_rate"], (scripted, random)
    assert scripted["ceiling_vs_true_graph"]["f1"] > random["ceiling_vs_true_graph"]["f1"] + 0.1
    assert "graph_detectable" in out  # the random-collection version stays


def test_scripted_collection_needs_an_env_that_has_one():
    class NoScript(PhysicalEnv):
        scripted_policy = None

    cfg = api.config(make_physical, "ecl", "tiny", seed=0, overrides=["pipeline.collection=scripted"])
    with pytest.raises(ConfigError, match="envs with one: physical"):
        build(cfg, NoScript(seed=0), "cpu")
    # an out-of-range share is refused when the config is assembled (the range checks), before a build
    with pytest.raises(ConfigError, match=r"pipeline.scripted_prob must be in \[0, 1\]"):
        api.config(make_physical, "ecl", "tiny", seed=0,
                   overrides=["pipeline.collection=scripted", "pipeline.scripted_prob=1.5"])


def test_scripted_prob_mixes_in_random_actions():
    _, never = _agent(["pipeline.collection=scripted", "pipeline.scripted_prob=0.0"])
    _, always = _agent(["pipeline.collection=scripted"])
    batch = {"obs": np.stack([make_physical(seed=k).reset()[0] for k in range(4)]),
             "is_first": np.ones(4, bool)}
    # prob 0: exactly the agent's uniform random policy; prob 1 (the default): the env's scripted one
    expected_random = copy.deepcopy(never.random).act(batch)[0]
    expected_scripted = copy.deepcopy(always.scripted).act(batch["obs"], batch["is_first"])
    assert np.array_equal(never.act(batch, None, stage="step1")[0], expected_random)
    assert np.array_equal(always.act(batch, None, stage="step1")[0], expected_scripted)
