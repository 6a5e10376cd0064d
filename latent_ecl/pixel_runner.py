"""Entry points of the pixel agents for scripts/train.py and scripts/evaluate.py.

    train(args, make_env)     args: env, agent, preset, steps, seed, logdir, quiet, force, overrides
    evaluate(args, make_env)  args: run, episodes, quiet[, policy] -> RUN/eval.json

eval.json (SPEC §7): `return_mean`, `return_std`, `returns` and `eval_policy` (the policy's mode,
or its samples under `--policy sample`), `random_return_mean`/`random_return_std` (uniformly
random actions on the same episode seeds), `env`, `agent`, `seed`, `env_steps`, and for envs
with ground-truth factors `identifiability` = {blocks, factors, r2 (blocks × factors),
r2_posterior_only, factor_cross_r2, targets, policy, episodes}. The identifiability data come from
`--ident-episodes` episodes with uniformly random actions (so controllable factors are not tied by one
policy); each step's block features are [h^k, posterior of z^k] after observing that frame.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch
import yaml
from tqdm import tqdm

from latent_ecl.config import ConfigError, from_dict
from latent_ecl.identifiability import check_targets, identifiability
from latent_ecl.pixel_agent import PixelAgent
from latent_ecl.pixel_config import PixelConfig, load_pixel_config
from latent_ecl.rundir import ConfigMismatchError, RunDir, resolve_device, seed_everything
from latent_ecl.trainer import EVAL_SEED_OFFSET, Trainer, UniformRandomPolicy, run_episode

ID_SEED_OFFSET = 2_000_000
IDENT_EPISODES = 8  # random-action episodes for identifiability: 6 to fit, 2 held out


def env_shapes(make_env, cfg: PixelConfig) -> tuple[int, int]:
    env = make_env(seed=cfg.seed, **cfg.env)
    try:
        shape, action_shape = env.observation_space.shape, env.action_space.shape
    finally:
        env.close()
    if len(shape) != 3 or shape[0] != shape[1] or shape[2] != 3:
        raise ValueError(f"pixel agents need square RGB frames (S, S, 3); the env gives {shape}")
    if action_shape is None or len(action_shape) != 1:
        raise ValueError("pixel agents need a 1-D continuous (Box) action space")
    return shape[0], action_shape[0]


def build_agent(cfg: PixelConfig, make_env, device=None) -> PixelAgent:
    image_size, action_dim = env_shapes(make_env, cfg)
    return PixelAgent(cfg, image_size, action_dim, resolve_device(cfg.device) if device is None else device)


def train(args, make_env) -> dict:
    try:
        cfg = load_pixel_config(make_env.env_id, args.agent, args.preset, args.overrides, args.seed,
                                args.steps)
        run = RunDir(args.logdir, cfg, force=args.force)
    except (ConfigError, ConfigMismatchError) as e:
        raise SystemExit(f"error: {e}") from None
    seed_everything(cfg.seed)
    if cfg.train.threads > 0:
        torch.set_num_threads(cfg.train.threads)
    agent = build_agent(cfg, make_env)
    trainer = Trainer(cfg, agent, make_env, run, quiet=args.quiet)
    counts = trainer.train()
    if not args.quiet:
        print(f"[train] {cfg.agent} on {cfg.env_id}: {counts['env_steps']} env steps, "
              f"{counts['grad_steps']} gradient steps, {counts['episodes']} episodes -> {run.path}")
    return counts


def load_run(run_dir: str | Path, make_env=None, device=None) -> tuple[PixelConfig, PixelAgent, dict]:
    """Config, agent with the latest checkpoint's weights, and the checkpoint's counters."""
    run_dir = Path(run_dir)
    cfg = from_dict(PixelConfig, yaml.safe_load((run_dir / "config.yaml").read_text()))
    ckpt_path = run_dir / "ckpt" / "latest.pt"
    if not ckpt_path.exists():
        raise SystemExit(f"error: {run_dir} has no checkpoint yet ({ckpt_path})")
    if make_env is None:
        raise ValueError("load_run needs the env factory to know the frame and action shapes")
    device = resolve_device(cfg.device) if device is None else device
    agent = build_agent(cfg, make_env, device)
    ckpt = torch.load(ckpt_path, map_location=device, weights_only=True)
    agent.load_state_dict(ckpt["agent"])
    agent.eval()
    return cfg, agent, ckpt["counters"]


def collect_factors(agent: PixelAgent, env, episodes: int, seed: int, max_steps: int | None = None) -> dict:
    """Random-action episodes: per-step block features, true factors and episode ids."""
    rng = np.random.default_rng(seed)
    feats, factors, groups = {}, {}, []

    def add(state, info, episode):
        for k, v in agent.block_features(state).items():
            feats.setdefault(k, []).append(v)
        for k, v in info["factors"].items():
            factors.setdefault(k, []).append(np.asarray(v, np.float32).reshape(-1))
        groups.append(episode)

    for ep in range(episodes):
        obs, info = env.reset(seed=seed + ep)
        state = agent.observe_step(obs, agent.initial_state())
        add(state, info, ep)
        done, steps = False, 0
        while not done and (max_steps is None or steps < max_steps):
            action = rng.uniform(env.action_space.low, env.action_space.high).astype(np.float32)
            obs, _, terminated, truncated, info = env.step(action)
            state["action"] = torch.as_tensor(action, device=agent.device)[None]
            state = agent.observe_step(obs, state)
            add(state, info, ep)
            done, steps = terminated or truncated, steps + 1
    return {"features": {k: np.stack(v) for k, v in feats.items()},
            "factors": {k: np.stack(v) for k, v in factors.items()}, "groups": np.asarray(groups)}


def evaluate(args, make_env) -> dict:
    cfg, agent, counters = load_run(args.run, make_env)
    env = make_env(seed=cfg.seed + EVAL_SEED_OFFSET, **cfg.env)
    quiet = getattr(args, "quiet", False)
    eval_policy = getattr(args, "policy", "mode")
    if eval_policy not in ("mode", "sample"):
        raise ValueError(f"unknown policy {eval_policy!r}; valid: mode, sample")
    sample = eval_policy == "sample"
    n_ident = getattr(args, "ident_episodes", None)
    n_ident = IDENT_EPISODES if n_ident is None else int(n_ident)
    if n_ident < 2:
        raise ValueError(f"ident_episodes must be >= 2 (train and held-out episodes); got {n_ident}")
    seed_everything(cfg.seed + EVAL_SEED_OFFSET)  # posterior and action samples: a rerun reproduces
    returns = []
    for i in tqdm(range(args.episodes), desc="eval episodes", disable=quiet):
        returns.append(run_episode(env, agent, EVAL_SEED_OFFSET + i, explore=sample)["return"])
    random_returns = [run_episode(env, UniformRandomPolicy(env.action_space, cfg.seed + i),
                                  EVAL_SEED_OFFSET + i)["return"] for i in range(args.episodes)]
    result = {"env": cfg.env_id, "agent": cfg.agent, "seed": cfg.seed,
              "env_steps": int(counters["env_steps"]),
              "return_mean": float(np.mean(returns)), "return_std": float(np.std(returns)),
              "returns": [float(r) for r in returns], "eval_policy": eval_policy,
              "random_return_mean": float(np.mean(random_returns)),
              "random_return_std": float(np.std(random_returns))}
    obs, info = env.reset(seed=ID_SEED_OFFSET)
    categories = getattr(env.unwrapped, "factor_categories", None)
    if "factors" in info:
        data = collect_factors(agent, env, n_ident, ID_SEED_OFFSET)
        ident = identifiability(data["features"], data["factors"], data["groups"], seed=cfg.seed)
        ident["policy"], ident["episodes"] = "random", n_ident
        # The same regression from the posterior of z^k alone (no GRU memory h^k): shows whether a
        # factor sits in the block's stochastic state or only in what its recurrence remembers.
        ident["r2_posterior_only"] = identifiability(agent.posterior_features(data["features"]),
                                                     data["factors"], data["groups"], seed=cfg.seed)["r2"]
        if categories:
            ident["categories"] = dict(categories)
            ident["targets"] = check_targets(ident, categories)
        result["identifiability"] = ident
    env.close()
    out = Path(args.run) / "eval.json"
    out.write_text(json.dumps(result, indent=2))
    if not quiet:
        print(f"[eval] return {result['return_mean']:.1f} ± {result['return_std']:.1f} over "
              f"{len(returns)} episodes (random actions: {result['random_return_mean']:.1f}) -> {out}")
        if "identifiability" in result:
            ident = result["identifiability"]
            print("[eval] identifiability R² (rows: blocks; cols: " + ", ".join(ident["factors"]) + ")")
            for b, row in zip(ident["blocks"], ident["r2"]):
                print(f"  {b:>4}: " + "  ".join(f"{v:.2f}" for v in row))
    return result
