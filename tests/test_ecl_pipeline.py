"""The state pipeline end to end on a tiny synthetic env (seconds), and the Chemical learning test."""

import json
from argparse import Namespace

import gymnasium as gym
import numpy as np
import pytest
import torch

import envs
from latent_ecl import api
from latent_ecl.errors import ConfigError, ConfigMismatchError
from latent_ecl.eval.evaluate import load_run
from latent_ecl.eval.graph_metrics import score_graph
from latent_ecl.runtime.replay import Replay
from latent_ecl.runtime.rundir import read_metrics


class TinyChainEnv(gym.Env):
    """3 categorical variables (3 classes) in a lagged chain c0 -> c1 -> c2 plus a noise variable.
    Action k * 3 + v sets c_k to v. c0 keeps its colour; c1, c2 copy a permutation of their parent."""

    def __init__(self, seed=None, ood_scale: float = 1.0, episode_length: int = 20):
        self.rng = np.random.default_rng(seed)
        self.ood_scale, self.episode_length = ood_scale, episode_length
        self.variables = [{"name": f"c{i}", "kind": "categorical", "classes": 3, "dim": 1} for i in range(3)]
        self.variables.append({"name": "noise", "kind": "continuous", "classes": 0, "dim": 1})
        self.action_variables = [{"name": "action", "kind": "categorical", "classes": 9, "dim": 1}]
        g = np.zeros((4, 5), np.uint8)
        g[0, 0] = g[1, 0] = g[2, 1] = 1
        g[:3, 4] = 1
        self.true_graph = g
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (4,), np.float32)
        self.action_space = gym.spaces.Discrete(9)

    def _obs(self):
        return np.array([*self.c, self.rng.standard_normal() * self.ood_scale], np.float32)

    def reset(self, seed=None, options=None):
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        self.c = self.rng.integers(0, 3, 3)
        self.goal = self.rng.integers(0, 3, 3)
        self.t = 0
        return self._obs(), {"goal": self.goal.copy()}

    def step(self, action):
        k, v = divmod(int(action), 3)
        new = np.array([self.c[0], (self.c[0] + 1) % 3, (2 - self.c[1]) % 3])
        new[k] = v
        self.c, self.t = new, self.t + 1
        reward = float((self.c == self.goal).mean())
        return self._obs(), reward, False, self.t >= self.episode_length, {"goal": self.goal.copy()}


def factory(cls):
    """make_env of a test env class, with the attributes a factory carries."""
    def make_env(seed=None, **kwargs):
        return cls(seed=seed, **kwargs)
    make_env.env_id, make_env.kind = "tiny-chain", "state"
    return make_env


make_tiny = factory(TinyChainEnv)


def train(args, make_env):
    return api.train(make_env, args.agent, args.logdir, args.preset, args.seed, args.steps, args.overrides,
                     force=args.force, quiet=True)


def evaluate(args, make_env):
    return api.evaluate(args.run, make_env, args.episodes, heatmap=args.heatmap, quiet=True)


TINY = ["pipeline.num_envs=4", "pipeline.init_random_steps=200", "pipeline.step1_steps=1200",
        "pipeline.step2_steps=200", "dynamics.feature_dims=[16]", "dynamics.head_dims=[16]",
        "dynamics.batch_size=32",
        "dynamics.updates_per_step=0.5", "mask.every=5", "mask.batch=64", "mask.ema=0.9", "log_every=200",
        "ckpt_every=800", "planner.candidates=16", "planner.iterations=2", "planner.top=4",
        "planner.horizon=2",
        "mask.cit_every=400", "mask.cit_samples=1000", "mask.sco_warmup=200", "threads=1",
        "dynamics.mlp_dims=[32]", "dynamics.gnn_dim=16", "dynamics.gnn_layers=1", "reward.hidden=[32]"]


def _args(logdir, agent="ecl", steps=1600, overrides=(), force=False):
    return Namespace(env="tiny-chain", agent=agent, preset="cpu", steps=steps, seed=0, logdir=str(logdir),
                     quiet=True, force=force, overrides=list(TINY) + list(overrides))


def test_train_writes_the_run_dir_and_resumes(tmp_path):
    run = tmp_path / "run"
    train(_args(run, steps=1000), make_tiny)
    for name in ("config.yaml", "metrics.jsonl", "ckpt/latest.pt", "causal_mask.npz"):
        assert (run / name).exists(), name
    assert list(run.glob("events.out.tfevents.*"))
    rows = read_metrics(run)
    assert rows and all("step" in r and "wall_s" in r for r in rows)
    assert {"graph_f1", "nll_full", "reward_loss"} <= set(rows[-1])
    z = np.load(run / "causal_mask.npz")
    assert z["mask"].shape == (4, 5) and z["scores"].shape == (4, 5)
    assert list(z["variables"]) == ["c0", "c1", "c2", "noise"]
    stored = len(Replay(10**6, run / "replay" / "train"))
    assert stored > 500
    ckpt = torch.load(run / "ckpt" / "latest.pt", weights_only=True)
    updates = ckpt["agent"]["model_updates"]
    # the same command with more steps resumes: counters, replay and wall clock continue
    train(_args(run, steps=1600), make_tiny)
    ckpt = torch.load(run / "ckpt" / "latest.pt", weights_only=True)
    assert ckpt["counters"]["env_steps"] >= 1600 and ckpt["counters"]["resumes"] == 1
    assert ckpt["agent"]["model_updates"] > updates
    assert len(Replay(10**6, run / "replay" / "train")) > stored
    rows = read_metrics(run)
    steps = [r["step"] for r in rows]
    assert steps == sorted(steps) and rows[-1]["wall_s"] >= rows[0]["wall_s"]
    with pytest.raises(ConfigMismatchError):
        train(_args(run, steps=1600, overrides=["dynamics.lr=0.5"]), make_tiny)


def test_evaluate_writes_a_consistent_eval_json_and_heatmap(tmp_path):
    run = tmp_path / "run"
    train(_args(run), make_tiny)
    out = evaluate(Namespace(run=str(run), episodes=4, heatmap=True, quiet=True), make_tiny)
    saved = json.loads((run / "eval.json").read_text())
    for key in ("return_mean", "return_std", "returns", "graph", "prediction", "env", "agent", "seed",
                "env_steps", "random_return_mean"):
        assert key in saved, key
    assert saved["return_mean"] == pytest.approx(np.mean(saved["returns"]))
    assert saved["return_std"] == pytest.approx(np.std(saved["returns"]))
    assert len(saved["returns"]) == 4 and saved["returns"] == out["returns"]
    ckpt = torch.load(run / "ckpt" / "latest.pt", weights_only=True)
    assert saved["env_steps"] == ckpt["counters"]["env_steps"]
    # the graph eval.json reports is the saved mask scored against the env's true graph
    z = np.load(run / "causal_mask.npz")
    recomputed = score_graph(z["mask"], TinyChainEnv().true_graph, z["scores"])
    assert saved["graph"] == json.loads(json.dumps(recomputed))
    # at this budget (1600 env steps) ECL recovers the tiny chain, predicts it, and plans on it
    assert saved["graph"]["f1"] >= 0.9 and saved["graph"]["roc_auc"] >= 0.9, saved["graph"]
    assert saved["prediction"]["id"] >= 0.95 and saved["prediction"]["ood"] >= 0.9
    assert saved["return_mean"] > saved["random_return_mean"] + 3  # measured: 15.3 against 6.5
    assert (run / "causal_mask.png").stat().st_size > 1000


SMOKE = ["pipeline.init_random_steps=100", "pipeline.step1_steps=500", "pipeline.step2_steps=100",
         "log_every=50"]
ALL_STAGES = {"random", "step1", "step2", "step3"}
ECL_OBJECTIVES = {"pred": "pred", "explore": "gap", "bonus": "cur"}


@pytest.mark.parametrize("agent,extra,stages,objectives", [
    ("ecl-sco", [], ALL_STAGES, ECL_OBJECTIVES),
    ("ecl-cit", [], ALL_STAGES, ECL_OBJECTIVES),
    ("cdl", [], {"random", "step1", "step3"}, {"pred": "pred", "explore": "gap"}),
    ("reg", [], {"random", "step1", "step3"}, {"pred": "pred", "explore": "gap"}),
    ("mlp", [], {"random", "step1", "step3"}, {}),
    ("gnn", [], {"random", "step1", "step3"}, {}),
    ("ecl", ["pipeline.empowerment=emp"], ALL_STAGES, {**ECL_OBJECTIVES, "explore": "emp"}),
    ("ecl", ["pipeline.simultaneous=true"], {"random", "sim"}, ECL_OBJECTIVES),
    ("ecl", ["pipeline.shaping=cau"], ALL_STAGES, {**ECL_OBJECTIVES, "bonus": "cau"}),
])
def test_every_agent_and_ablation_is_wired_as_configured(tmp_path, agent, extra, stages, objectives):
    """A smoke test of every agent and ablation (700 env steps: too few for their returns to differ),
    checking the wiring each one is defined by: its stages, its objectives, its mask."""
    run = tmp_path / "run"
    make = factory(TinyChainEnv)
    train(_args(run, agent=agent, steps=700, overrides=SMOKE + extra), make)
    assert {r["stage"] for r in read_metrics(run) if "stage" in r} == stages
    cfg, _, built, _ = load_run(run, make)
    assert {k: o.name for k, o in built.objectives.items()} == objectives
    assert (built.masks is None) == (agent in ("mlp", "gnn"))
    assert (run / "causal_mask.npz").exists() == (agent not in ("mlp", "gnn"))
    out = evaluate(Namespace(run=str(run), episodes=2, heatmap=False, quiet=True), make)
    assert np.isfinite(out["return_mean"])
    assert (out["graph"] is None) == (agent in ("mlp", "gnn"))


def test_bad_override_suggests_the_key(tmp_path):
    with pytest.raises(ConfigError, match="batch_size"):
        train(_args(tmp_path / "r", overrides=["dynamics.batch_sise=3"]), make_tiny)


@pytest.mark.learning
def test_chemical_chain_graph_is_recovered(tmp_path):
    run = tmp_path / "chain"
    make_env = envs.factory("chemical-chain")
    api.train(make_env, "ecl-con", run, "cpu", steps=5000, quiet=True,
              overrides=["pipeline.step1_steps=4000", "pipeline.step2_steps=1000"])
    api.evaluate(run, make_env, episodes=2, quiet=True)
    graph = json.loads((run / "eval.json").read_text())["graph"]
    assert graph["f1"] >= 0.95, graph  # its time: scripts/bench.py and the README


def test_cit_tests_distinct_transitions_and_recovers_the_tiny_graph(tmp_path):
    # the held-out split holds ~10% of the data; resampling it up to cit_samples duplicated every
    # transition several times, which made every CI test significant (mask all ones, AUC 0.5)
    run = tmp_path / "run"
    train(_args(run, agent="ecl-cit", steps=1600, overrides=["mask.cit_samples=5000"]), make_tiny)
    out = evaluate(Namespace(run=str(run), episodes=1, heatmap=False, quiet=True), make_tiny)
    assert out["graph"]["f1"] >= 0.9 and out["graph"]["roc_auc"] >= 0.9, out["graph"]


class TinyChainWithEdgeInformation(TinyChainEnv):
    """The tiny env plus a known per-edge CMI: c0 -> c1 is made too faint for the threshold."""

    def edge_information(self, samples, seed):
        cmi = self.true_graph * 0.5
        cmi[1, 0] = 0.001
        return cmi


def test_evaluate_scores_the_detectable_graph_where_the_env_knows_edge_information(tmp_path):
    run = tmp_path / "run"
    make = factory(TinyChainWithEdgeInformation)
    train(_args(run), make)
    out = evaluate(Namespace(run=str(run), episodes=1, heatmap=False, quiet=True), make)
    det = out["graph_detectable"]
    true_off = int(TinyChainEnv().true_graph[~np.eye(4, 5, dtype=bool)].sum())
    assert det["detectable_edges"] == true_off - 1  # all true edges but the faint one
    # a perfect learner at this threshold misses exactly that edge of the true graph
    assert det["ceiling_vs_true_graph"]["precision"] == 1.0
    assert det["ceiling_vs_true_graph"]["recall"] == pytest.approx((true_off - 1) / true_off)
    assert np.asarray(det["edge_cmi"]).shape == (4, 5) and 0 <= det["f1"] <= 1
    assert "graph_detectable" not in evaluate(Namespace(run=str(run), episodes=1, heatmap=False, quiet=True),
                                              make_tiny)


def test_trains_model_names_the_stages_where_the_network_learns():
    from latent_ecl.ecl.config import PipelineConfig
    stages = ("random", "step1", "step2", "step3", "sim")
    assert [s for s in stages if PipelineConfig().trains_model(s)] == ["step1", "sim"]
    both = PipelineConfig(step2_train_model=True, step3_train_model=True)
    assert [s for s in stages if both.trains_model(s)] == ["step1", "step2", "step3", "sim"]


@pytest.mark.parametrize("switched", [False, True])
def test_step2_keeps_the_network_and_estimates_on_pi_e_data_unless_switched(tmp_path, monkeypatch, switched):
    """Step 2 (1200-1400 env steps here), as the paper: the dynamics network stays fixed and the CMI
    estimates use pi_e's data. `pipeline.step2_train_model` gives the network Step 1's update rate
    there (0.5 an env step: ~100 updates); `pipeline.step2_mask_data=all` estimates on pi_e's and
    Step 1's held-out data half and half."""
    from latent_ecl.agents.state import StateAgent

    seen, stage = [], {"now": None}
    original_sample, original_learn = StateAgent.sample_window, StateAgent.learn

    def learn(self, stage_name, *args, **kwargs):
        stage["now"] = stage_name
        return original_learn(self, stage_name, *args, **kwargs)

    def sample_window(self, replay, batch, length, rng, replace=True):
        # the mask's batch (mask.batch=64) differs from the model's (32) and the reward model's (128)
        if stage["now"] == "step2" and batch == self.core.masks.update_batch and length == 2:
            seen.append(replay.directory.name)
        return original_sample(self, replay, batch, length, rng, replace)

    monkeypatch.setattr(StateAgent, "learn", learn)
    monkeypatch.setattr(StateAgent, "sample_window", sample_window)
    flags = [f"pipeline.step2_train_model={str(switched).lower()}",
             f"pipeline.step2_mask_data={'all' if switched else 'pi_e'}"]
    run = tmp_path / "run"
    train(_args(run, steps=1400, overrides=flags), make_tiny)
    updates = {r["step"]: r["model_updates"] for r in read_metrics(run) if "model_updates" in r}
    grew = updates[1400] - updates[1200]
    assert updates[1200] > 0
    # the stage is read once per learn call of 4 env steps (2 updates), so the boundary may shift by one call
    assert 96 <= grew <= 100 if switched else grew == 0
    # until pi_e's first episodes are stored whole, Step 2 estimates on Step 1's held-out data
    after = seen[seen.index("step2"):]
    assert len(seen) >= 15 and set(after) == ({"step2", "heldout"} if switched else {"step2"})
