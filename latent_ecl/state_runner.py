"""Training and evaluation of the state agents on state envs (SPEC §6–7).

`train(args, make_env)` and `evaluate(args, make_env)` are what scripts/train.py and
scripts/evaluate.py call. The env comes only through `make_env(seed=None, **env_kwargs)` and the
generic attributes of a state env (`variables`, `action_variables`, `true_graph`), so this module
never imports `envs`.

Pipeline, in env steps (SPEC §6.3):
  Step 1  [0, step1_steps): random actions for `init_random_steps`, then the collection policy;
          the dynamics model, the mask and the reward model learn.
  Step 2  [step1, step1 + step2_steps) if enabled: pi_e (empowerment gap) collects; the dynamics
          network is frozen; the mask (CMI on pi_e's data / sco logits) and reward model learn.
  Step 3  afterwards: CEM on the causal and reward models with the curiosity-shaped reward; the
          reward model keeps learning. Baselines without Step 2 spend its budget in Step 1.
  w/ Sim  after the random steps, the Step-3 policy acts while everything learns at once.
Run dir: config.yaml, metrics.jsonl, TensorBoard, ckpt/latest.pt, replay/{train,heldout,step2}/,
causal_mask.npz. Rerunning resumes (model, optimisers, mask, replay, counters, RNG); episodes in
progress at the checkpoint are restarted.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import torch

from encoders.variables import Variable, Variables
from latent_ecl.config import from_dict
from latent_ecl.graph_metrics import offdiagonal, score_graph
from latent_ecl.replay import Replay
from latent_ecl.rundir import (
    MetricsLogger,
    RunDir,
    pack_rng,
    rng_state,
    seed_everything,
    set_rng_state,
    unpack_rng,
)
from latent_ecl.state_agent import GoalSpec, StateAgent, goal_spec_from
from latent_ecl.state_config import StateConfig, build_config

REPLAY_CAPACITY = 1_000_000


# -- env description ---------------------------------------------------------------------------------
class EnvInfo:
    """What the agent needs to know of a state env, read from one instance."""

    def __init__(self, env):
        u = env.unwrapped
        for attr in ("variables", "action_variables"):
            if not hasattr(u, attr):
                raise TypeError(f"{type(u).__name__} is not a state env: it has no `{attr}`")
        self.variables = Variables.from_dicts(u.variables)
        if len(u.action_variables) != 1:
            raise ValueError("state envs describe their action as ONE action variable")
        self.action = Variable.from_dict(u.action_variables[0])
        self.true_graph = np.asarray(u.true_graph) if getattr(u, "true_graph", None) is not None else None
        space = env.action_space
        self.low = np.asarray(getattr(space, "low", -1.0), np.float32)
        self.high = np.asarray(getattr(space, "high", 1.0), np.float32)
        _, info = env.reset()
        self.goal = goal_spec_from(info.get("goal"), self.variables)


def goal_of(info: dict, spec: GoalSpec) -> np.ndarray | None:
    if spec.mode == "none":
        return None
    return np.asarray(info["goal"], np.float32).reshape(-1)


def make_agent(cfg: StateConfig, info: EnvInfo, device) -> StateAgent:
    return StateAgent(cfg, info.variables, info.action, info.goal, info.low, info.high, device)


# -- collection --------------------------------------------------------------------------------------
class Collector:
    """E envs stepped together. Each env's episode is kept apart and written to the train,
    held-out or Step-2 replay when it ends, so the replay holds whole episodes one after another
    (the replay is one stream; interleaving envs would splice their steps together)."""

    def __init__(self, make_env, cfg: StateConfig, goal: GoalSpec, replays: dict[str, Replay],
                 seed: int, rng: np.random.Generator, zero_action):
        self.envs = [make_env(seed=seed + k, **cfg.env) for k in range(cfg.pipeline.num_envs)]
        self.goal, self.replays, self.rng = goal, replays, rng
        self.heldout_fraction = cfg.model.heldout_fraction
        self.zero_action = zero_action
        self.stage2 = False
        self.returns = np.zeros(len(self.envs))
        self.finished: list[float] = []
        self.obs, self.goals, self.pending = [], [], []
        for env in self.envs:
            obs, info = env.reset()
            self._begin(obs, info)

    def _step_dict(self, k: int, obs, action, reward: float, first: bool, terminal: bool) -> dict:
        step = {"obs": np.asarray(obs, np.float32), "action": action, "reward": np.float32(reward),
                "is_first": np.bool_(first), "is_terminal": np.bool_(terminal)}
        if self.goal.mode != "none":
            step["goal"] = self.goals[k]
        return step

    def _begin(self, obs, info, k: int | None = None) -> None:
        if k is None:
            self.obs.append(obs)
            self.goals.append(goal_of(info, self.goal))
            self.pending.append([])
            k = len(self.obs) - 1
        else:
            self.obs[k], self.goals[k], self.pending[k] = obs, goal_of(info, self.goal), []
        self.pending[k].append(self._step_dict(k, obs, self.zero_action, 0.0, True, False))

    def _flush(self, k: int) -> None:
        if self.stage2:
            split = "step2"
        else:
            split = "heldout" if self.rng.random() < self.heldout_fraction else "train"
        for step in self.pending[k]:
            self.replays[split].add(step)
        self.pending[k] = []

    def step(self, actions: np.ndarray) -> None:
        for k, env in enumerate(self.envs):
            a = actions[k]
            obs, reward, terminated, truncated, info = env.step(a.item() if a.ndim == 0 else a)
            self.returns[k] += reward
            if self.goal.mode != "none":
                self.goals[k] = goal_of(info, self.goal)
            self.pending[k].append(self._step_dict(k, obs, a, reward, False, terminated))
            self.obs[k] = obs
            if terminated or truncated:
                self.finished.append(float(self.returns[k]))
                self.returns[k] = 0.0
                self._flush(k)
                obs, info = env.reset()
                self._begin(obs, info, k)

    def goal_batch(self):
        return None if self.goal.mode == "none" else np.stack(self.goals)

    def close(self) -> None:
        for env in self.envs:
            env.close()


# -- batches -----------------------------------------------------------------------------------------
def sample_window(agent: StateAgent, replay: Replay, batch: int, length: int, rng: np.random.Generator,
                  replace: bool = True):
    """(B, T+1, d, P) encodings, (B, T, A) actions, (B, T) rewards, goals of the transitions.
    replace=False: distinct windows, B capped at the number the replay holds."""
    b = replay.sample(batch, length, rng, within_episode=True, replace=replace)
    xs = agent.encode(b["obs"])
    actions = agent.encode_action(b["action"][:, 1:])
    rewards = torch.as_tensor(b["reward"][:, 1:], device=agent.device)
    goals = agent.encode_goal(b["goal"][:, 1:]) if "goal" in b else None
    return xs, actions, rewards, goals


def _has_window(replay: Replay, length: int) -> bool:
    if len(replay) < length * 4:
        return False
    try:
        replay.sample(1, length, np.random.default_rng(0), within_episode=True)
        return True
    except ValueError:
        return False


def _stage(cfg: StateConfig, env_steps: int) -> str:
    p = cfg.pipeline
    if env_steps < p.init_random_steps:
        return "random"
    if p.simultaneous:
        return "sim"
    if env_steps < p.step1_steps:
        return "step1"
    if p.step2 and env_steps < p.step1_steps + p.step2_steps:
        return "step2"
    if not p.step2 and env_steps < p.step1_steps + p.step2_steps:
        return "step1"  # baselines spend Step 2's budget on model learning
    return "step3"


def _policy(cfg: StateConfig, stage: str) -> str:
    if stage == "random":
        return "random"
    if stage == "step1":
        return "gap" if cfg.pipeline.collection == "gap" else "random"
    if stage == "step2":
        return "emp"
    return "task"


def detectable_graph_scores(agent: StateAgent, env, threshold: float, seed: int,
                            samples: int = 5000) -> dict | None:
    """For envs that can compute each edge's population CMI (`edge_information`, e.g. Physical):
    the learned mask scored against the edges whose CMI under random-action collection reaches the
    CMI threshold, i.e. the part of `true_graph` a perfect CMI learner at this threshold can find,
    plus the F1 such a learner would get against `true_graph` (its ceiling)."""
    u = env.unwrapped
    if agent.masks is None or not hasattr(u, "edge_information"):
        return None
    cmi = np.asarray(u.edge_information(samples, seed))
    detectable = (cmi >= threshold).astype(np.uint8)
    np.fill_diagonal(detectable, 1)
    true = np.asarray(u.true_graph)
    ceiling = score_graph(detectable, true)
    out = score_graph(agent.mask().cpu().numpy(), detectable, agent.masks.scores().cpu().numpy())
    out.update(threshold=float(threshold), samples=int(samples), edge_cmi=cmi.round(5).tolist(),
               detectable_edges=int(detectable[offdiagonal(len(cmi))].sum()),
               ceiling_vs_true_graph={k: ceiling[k] for k in ("f1", "precision", "recall")})
    return out


def graph_scores(agent: StateAgent, true_graph: np.ndarray | None) -> dict | None:
    if agent.masks is None or true_graph is None:
        return None
    return score_graph(agent.mask().cpu().numpy(), true_graph, agent.masks.scores().cpu().numpy())


# -- training ----------------------------------------------------------------------------------------
def train(args, make_env) -> Path:
    cfg = build_config(args.env, args.agent, args.preset, args.seed, args.steps, list(args.overrides))
    run = RunDir(args.logdir, cfg, force=args.force)
    if cfg.torch_threads > 0:
        torch.set_num_threads(cfg.torch_threads)
    from latent_ecl.rundir import resolve_device
    device = resolve_device(cfg.device)
    seed_everything(cfg.seed)
    probe = make_env(seed=cfg.seed, **cfg.env)
    info = EnvInfo(probe)
    probe.close()
    agent = make_agent(cfg, info, device)
    replays = {name: Replay(REPLAY_CAPACITY, run.path / "replay" / name)
               for name in ("train", "heldout", "step2")}
    rng = np.random.default_rng(cfg.seed)
    counters = {"env_steps": 0, "episodes": 0, "wall_s": 0.0, "resumes": 0}
    ckpt = run.load_checkpoint(device)
    if ckpt is not None:
        agent.load_state_dict(ckpt["agent"])
        counters = dict(ckpt["counters"])
        counters["resumes"] += 1
        set_rng_state(unpack_rng(ckpt["rng"]))
        rng.bit_generator.state = json.loads(ckpt["np_generator"])
    logger = MetricsLogger(run.path, wall_offset=counters["wall_s"])
    # each (re)start gets fresh env seeds, so a resumed run does not replay its first episodes
    zero_action = np.int64(0) if info.action.categorical else np.zeros(info.action.dim, np.float32)
    collector = Collector(make_env, cfg, info.goal, replays, cfg.seed * 1000 + counters["resumes"] * 100, rng,
                          zero_action)
    T = cfg.model.pred_steps + 1
    E = len(collector.envs)
    debt: dict = {}
    logs: dict[str, float] = {}
    next_log = (counters["env_steps"] // cfg.log_every + 1) * cfg.log_every
    next_ckpt = (counters["env_steps"] // cfg.ckpt_every + 1) * cfg.ckpt_every
    t_start = time.time()
    steps_at_start = counters["env_steps"]
    bar = None
    if not args.quiet:
        from tqdm import tqdm
        bar = tqdm(total=cfg.steps, initial=counters["env_steps"], unit="step", dynamic_ncols=True)

    def checkpoint() -> None:
        counters["wall_s"] = logger.wall_s
        for r in replays.values():
            r.save()
        run.save_checkpoint({"agent": agent.state_dict(), "counters": counters, "rng": pack_rng(rng_state()),
                             "np_generator": json.dumps(rng.bit_generator.state)})
        if agent.masks is not None:
            run.save_causal_mask(agent.mask().cpu().numpy(), agent.masks.scores().cpu().numpy(),
                                 info.variables.names)

    try:
        while counters["env_steps"] < cfg.steps:
            stage = _stage(cfg, counters["env_steps"])
            collector.stage2 = stage == "step2"
            policy = _policy(cfg, stage)
            explore_lambda = 0.0 if cfg.pipeline.shaping == "none" else None
            actions = agent.act(np.stack(collector.obs), collector.goal_batch(), policy,
                                bonus_lambda=explore_lambda)
            collector.step(actions.cpu().numpy())
            counters["env_steps"] += E
            if bar is not None:
                bar.update(E)
            logs.update(_learn(agent, cfg, stage, replays, rng, T, E, debt))
            if collector.finished:
                counters["episodes"] += len(collector.finished)
                logs["episode_return"] = float(np.mean(collector.finished))
                collector.finished.clear()
            if counters["env_steps"] >= next_log:
                next_log += cfg.log_every
                row = {"stage": stage, "model_updates": agent.model_updates,
                       "env_steps_per_s": (counters["env_steps"] - steps_at_start) / (time.time() - t_start)}
                g = graph_scores(agent, info.true_graph)
                if g is not None:
                    row.update({f"graph_{k}": g[k] for k in ("f1", "precision", "recall", "roc_auc")
                                if g[k] is not None})
                row.update(logs)
                logger.log(counters["env_steps"], **row)
                if bar is not None and g is not None:
                    bar.set_postfix(stage=stage, f1=f"{g['f1']:.3f}")
                logs = {}
            if counters["env_steps"] >= next_ckpt:
                next_ckpt += cfg.ckpt_every
                checkpoint()
        checkpoint()
    finally:
        if bar is not None:
            bar.close()
        collector.close()
        logger.close()
    return run.path


def _learn(agent: StateAgent, cfg: StateConfig, stage: str, replays, rng, T: int, E: int, debt) -> dict:
    """The learning that follows E env steps in `stage`. `debt` carries fractional update counts
    and the clock of mask updates between calls."""
    logs: dict[str, float] = {}
    train, heldout, step2 = replays["train"], replays["heldout"], replays["step2"]
    if stage == "random" or not _has_window(train, T):
        return logs
    train_model = stage in ("step1", "sim") or (stage == "step3" and cfg.pipeline.step3_train_model)
    in_step2 = stage == "step2" and _has_window(step2, T)
    masks = agent.masks
    if masks is not None and masks.distinct_samples:
        # model-free tests (cit): every transition the replay holds counts, each one once -- a
        # p-value on resampled duplicates is overconfident (every edge looked significant)
        mask_source = step2 if in_step2 else train
    else:
        mask_source = step2 if in_step2 else (heldout if _has_window(heldout, 2) else train)
    mask_learns = masks is not None and stage in ("step1", "step2", "sim")
    debt["model"] = debt.get("model", 0.0) + cfg.model.updates_per_step * E
    while debt["model"] >= 1:
        debt["model"] -= 1
        if train_model or (stage == "step2" and agent.mask_opt is not None):
            # Step 2 with sco: only the mask logits learn, on pi_e's data (dense network frozen)
            xs, acts, _, _ = sample_window(agent, step2 if in_step2 else train, cfg.model.batch_size, T, rng)
            logs.update(agent.update_model(xs, acts, train_model=train_model))
        debt["mask_clock"] = debt.get("mask_clock", 0) + 1
        if mask_learns and masks.update_every and debt["mask_clock"] % masks.update_every == 0:
            xs, acts, _, _ = sample_window(agent, mask_source, masks.update_batch, 2, rng,
                                           replace=not masks.distinct_samples)
            logs.update(agent.update_mask(xs[:, 0], acts[:, 0], xs[:, 1]))
    debt["reward"] = debt.get("reward", 0.0) + cfg.reward.updates_per_step * E
    while debt["reward"] >= 1:
        debt["reward"] -= 1
        source = step2 if in_step2 and rng.random() < 0.5 else train
        xs, acts, rewards, goals = sample_window(agent, source, cfg.reward.batch_size, 2, rng)
        logs.update(agent.update_reward(xs[:, 1], acts[:, 0], rewards[:, 0],
                                        None if goals is None else goals[:, 0]))
    return logs


# -- evaluation --------------------------------------------------------------------------------------
def load_run(run_path: str | Path, device=None):
    from latent_ecl.config import read_yaml
    from latent_ecl.rundir import resolve_device
    run_path = Path(run_path)
    cfg = from_dict(StateConfig, read_yaml(run_path / "config.yaml"))
    device = resolve_device(cfg.device) if device is None else device
    ckpt_file = run_path / "ckpt" / "latest.pt"
    if not ckpt_file.exists():
        raise FileNotFoundError(f"{run_path} has no checkpoint (ckpt/latest.pt); train it first")
    ckpt = torch.load(ckpt_file, map_location=device, weights_only=True)
    return cfg, ckpt, device


@torch.no_grad()
def episode_returns(agent: StateAgent | None, make_env, cfg: StateConfig, episodes: int, seed: int,
                    info: EnvInfo) -> list[float]:
    """Returns of `episodes` episodes, planned greedily (no exploration, no curiosity) or random
    when agent is None; envs run in parallel batches."""
    E = max(1, min(cfg.pipeline.num_envs, episodes))
    returns: list[float] = []
    done_eps = 0
    rng = torch.Generator().manual_seed(seed)
    while done_eps < episodes:
        n = min(E, episodes - done_eps)
        envs = [make_env(seed=seed + done_eps + k, **cfg.env) for k in range(n)]
        obs, goals, alive, total = [], [], np.ones(n, bool), np.zeros(n)
        for env in envs:
            o, i = env.reset()
            obs.append(o)
            goals.append(goal_of(i, info.goal))
        while alive.any():
            if agent is None:
                if info.action.categorical:
                    acts = torch.randint(0, info.action.classes, (n,), generator=rng).numpy()
                else:
                    u = torch.rand(n, info.action.dim, generator=rng).numpy()
                    acts = info.low + u * (info.high - info.low)
            else:
                g = None if info.goal.mode == "none" else np.stack(goals)
                acts = agent.act(np.stack(obs), g, "task", explore=False, bonus_lambda=0.0).cpu().numpy()
            for k, env in enumerate(envs):
                if not alive[k]:
                    continue
                a = acts[k]
                o, r, term, trunc, i = env.step(a.item() if np.ndim(a) == 0 else a)
                total[k] += r
                obs[k], goals[k] = o, goal_of(i, info.goal)
                if term or trunc:
                    alive[k] = False
        for env in envs:
            env.close()
        returns += total.tolist()
        done_eps += n
    return returns


@torch.no_grad()
def prediction_accuracy(agent: StateAgent, env, n: int, tolerance: float, seed: int) -> float:
    """One-step prediction accuracy on `n` random-policy transitions of `env`: argmax accuracy over
    categorical variables (CDL's Chemical metric); for envs without categorical variables, the share
    of continuous predictions within `tolerance`."""
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    xs, acts, nxt = [], [], []
    for _ in range(n):
        space = env.action_space
        if hasattr(space, "n"):
            a = int(rng.integers(space.n))
        else:
            a = rng.uniform(space.low, space.high).astype(np.float32)
        o2, _, term, trunc, _ = env.step(a)
        xs.append(obs)
        acts.append(a)
        nxt.append(o2)
        obs = o2
        if term or trunc:
            obs, _ = env.reset()
    x = agent.encode(np.stack(xs))
    a = agent.encode_action(np.asarray(acts))
    target = agent.encode(np.stack(nxt))
    pred = agent.predict_next(x, a)
    layout = agent.model.layout
    cat = layout.is_cat
    if bool(cat.any()):
        hit = (pred[:, cat].argmax(-1) == target[:, cat].argmax(-1)).float()
        return float(hit.mean())
    err = (pred - target).abs()
    valid = layout.cont_valid
    return float(((err <= tolerance) & valid).sum() / (valid.sum() * len(pred)))


def _make_ood_env(make_env, cfg: StateConfig, seed: int):
    kwargs = dict(cfg.env)
    kwargs["ood_scale"] = cfg.eval.ood_scale
    try:
        return make_env(seed=seed, **kwargs)
    except TypeError:
        return None  # the env has no spurious variables to scale


def evaluate(args, make_env) -> dict:
    cfg, ckpt, device = load_run(args.run)
    if cfg.torch_threads > 0:
        # as in training: on the shared 2-core machine torch's default 2 threads made CEM planning
        # ~11x slower per action (physical: 5.6 s vs 0.5 s), so evaluation took minutes
        torch.set_num_threads(cfg.torch_threads)
    seed_everything(cfg.seed + 12345)
    probe = make_env(seed=cfg.seed, **cfg.env)
    info = EnvInfo(probe)
    agent = make_agent(cfg, info, device)
    agent.load_state_dict(ckpt["agent"])
    episodes = int(getattr(args, "episodes", 10))
    eval_seed = 10_000 + 100 * cfg.seed
    returns = episode_returns(agent, make_env, cfg, episodes, eval_seed, info)
    random_returns = episode_returns(None, make_env, cfg, episodes, eval_seed, info)
    out = {"env": cfg.env_id, "agent": cfg.agent, "seed": cfg.seed,
           "env_steps": int(ckpt["counters"]["env_steps"]),
           "episodes": episodes, "return_mean": float(np.mean(returns)), "return_std": float(np.std(returns)),
           "returns": returns, "random_return_mean": float(np.mean(random_returns)),
           "random_return_std": float(np.std(random_returns))}
    g = graph_scores(agent, info.true_graph)
    out["graph"] = g
    detectable = detectable_graph_scores(agent, probe, cfg.mask.threshold, cfg.seed)
    if detectable is not None:
        out["graph_detectable"] = detectable
    n = cfg.eval.prediction_transitions
    pred = {"id": prediction_accuracy(agent, probe, n, cfg.eval.tolerance, eval_seed + 1)}
    ood_env = _make_ood_env(make_env, cfg, cfg.seed)
    pred["ood"] = None if ood_env is None else prediction_accuracy(agent, ood_env, n, cfg.eval.tolerance,
                                                                     eval_seed + 2)
    out["prediction"] = pred
    probe.close()
    if ood_env is not None:
        ood_env.close()
    if getattr(args, "heatmap", False) and agent.masks is not None:
        from latent_ecl.mask_heatmap import write_mask_heatmap
        path = Path(args.run) / "causal_mask.png"
        write_mask_heatmap(path, agent.mask().cpu().numpy(), agent.masks.scores().cpu().numpy(),
                           info.true_graph, info.variables.names, title=f"{cfg.env_id} {cfg.agent}")
        out["heatmap"] = str(path)
    (Path(args.run) / "eval.json").write_text(json.dumps(out, indent=2))
    if not getattr(args, "quiet", False):
        brief = {k: out[k] for k in ("return_mean", "return_std", "random_return_mean")}
        if g is not None:
            brief.update(f1=g["f1"], roc_auc=g["roc_auc"])
        brief.update(prediction=pred)
        print(json.dumps(brief))
    return out

