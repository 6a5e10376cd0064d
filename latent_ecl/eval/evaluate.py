"""Evaluation of a run dir: the one `eval.json` builder of every agent.

    result = evaluate(run_dir, make_env, episodes=10, policy="mode", ident_episodes=8, heatmap=False,
                      out=None)  # None: RUN/eval.json

eval.json holds, for every agent: `env`, `agent`, `seed`, `env_steps`, `episodes`, `return_mean`,
`return_std`, `returns`, `eval_policy` (the policy's mode, or its samples under `policy="sample"`;
state agents plan greedily), `random_return_mean` / `random_return_std` (uniformly random actions
on the same episode seeds). Then the checks the agent's registry entry names:

    graph            state agents: `graph`, `graph_detectable`, `graph_collected`,
                     `prediction` {id, ood}                                           (state_checks.py)
    identifiability  pixel agents on envs with factors: `identifiability`             (pixel_checks.py)
    graph_blocks     ECL on latents: the block-level mask against the layout          (latent_checks.py)
"""

from __future__ import annotations

import functools
import json
import os
from pathlib import Path

import numpy as np
import torch

from latent_ecl.agents.registry import resolve
from latent_ecl.errors import CheckpointError, ConfigError
from latent_ecl.eval.progress import Progress
from latent_ecl.formatting import format_number
from latent_ecl.runtime.config import config_from_dict
from latent_ecl.runtime.device import resolve_device
from latent_ecl.runtime.lock import run_lock
from latent_ecl.runtime.loop import EVAL_SEED_OFFSET, UniformRandomPolicy, eval_envs, run_episodes
from latent_ecl.runtime.provenance import code_version
from latent_ecl.runtime.rundir import load_checkpoint_file, restore_agent, seed_everything
from latent_ecl.runtime.typed_config import read_yaml

POLICIES = ("mode", "sample")


def check_policy(spec, policy: str) -> None:
    """Refuse a policy the agent of registry entry `spec` has no use for: only pixel agents sample."""
    if policy not in POLICIES:
        raise ValueError(f"unknown policy {policy!r}; valid: {', '.join(POLICIES)}")
    if policy != "mode" and "identifiability" not in spec.checks:
        raise ConfigError("--policy applies to pixel agents; state agents act by CEM planning")


def load_run(run_dir: str | Path, make_env, device=None):
    """(config, registry spec, agent with the latest checkpoint's weights, the checkpoint's counters)."""
    run_dir = Path(run_dir)
    cfg_file = run_dir / "config.yaml"
    if not cfg_file.exists():
        raise ConfigError(f"{run_dir} is not a run dir (no config.yaml)")
    cfg = config_from_dict(read_yaml(cfg_file))
    spec = resolve(cfg.agent, cfg.family)
    if cfg.threads > 0:
        # as in training: on the shared 2-core machine torch's default 2 threads made CEM planning
        # ~11x slower per action (physical: 5.6 s vs 0.5 s)
        torch.set_num_threads(cfg.threads)
    device = resolve_device(cfg.device) if device is None else device
    ckpt = load_checkpoint_file(run_dir / "ckpt")  # to the CPU; `restore` copies it to the agent's device
    if ckpt is None:
        raise CheckpointError(f"{run_dir} has no checkpoint yet (ckpt/latest.pt); train it first")
    probe = make_env(seed=cfg.seed, **cfg.env)
    try:
        agent = spec.build(cfg, probe, device)
    finally:
        probe.close()
    restore_agent(agent, ckpt["agent"], run_dir / "ckpt")
    if isinstance(agent, torch.nn.Module):
        agent.eval()
    return cfg, spec, agent, ckpt["counters"]


def _one_evaluator(evaluate_fn):
    """Check the run dir and the episode count, then hold the run dir's lock (a training or another
    evaluation of the run refuses to start meanwhile) while `evaluate_fn` runs."""
    @functools.wraps(evaluate_fn)
    def wrapper(run_dir: str | Path, make_env, episodes: int = 10, *args, **kwargs):
        if not (Path(run_dir) / "config.yaml").exists():
            raise ConfigError(f"{run_dir} is not a run dir (no config.yaml)")
        if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 1:
            raise ConfigError(f"--episodes must be an integer >= 1; got {episodes!r}")
        with run_lock(run_dir, "evaluate"):
            return evaluate_fn(run_dir, make_env, episodes, *args, **kwargs)
    return wrapper


@_one_evaluator
def evaluate(run_dir: str | Path, make_env, episodes: int = 10, policy: str = "mode",
             ident_episodes: int | None = None, heatmap: bool = False, quiet: bool = False,
             out: str | Path | None = None) -> dict:
    """Evaluate the run's latest checkpoint; writes the result to `out` (default RUN/eval.json, the file
    the comparison report reads; another path keeps a second evaluation, e.g. the other policy, beside it).
    Unless `quiet`, a bar shows each stage and each stage's lines of `summary` print as it finishes."""
    from latent_ecl.eval.pixel_checks import IDENT_EPISODES
    ident_episodes = IDENT_EPISODES if ident_episodes is None else int(ident_episodes)
    if ident_episodes < 2:
        raise ConfigError(f"--ident-episodes must be >= 2 (train and held-out episodes); "
                          f"got {ident_episodes}")
    progress = Progress(quiet)
    with progress.stage("loading the checkpoint"):
        cfg, spec, agent, counters = load_run(run_dir, make_env)
    check_policy(spec, policy)
    progress.table(f"[eval] {cfg.agent} on {cfg.env_id}, seed {cfg.seed}, at {counters['env_steps']:,} "
                   f"env steps ({Path(run_dir)})")
    seed_everything(cfg.seed + EVAL_SEED_OFFSET)  # posterior and action samples: a rerun reproduces
    envs = eval_envs(make_env, cfg, agent.eval_parallel)
    try:
        seeds = [EVAL_SEED_OFFSET + i for i in range(episodes)]
        length = getattr(envs[0].unwrapped, "episode_length", None)
        with progress.stage("episodes", 2 * episodes * length if length else None) as bar:
            bar.set_postfix_str("the agent's policy")
            returns = [e["return"] for e in run_episodes(agent, envs, seeds, explore=policy == "sample",
                                                         info_keys=agent.info_keys, on_step=bar.update)]
            bar.set_postfix_str("random actions")
            random_policy = UniformRandomPolicy(envs[0].action_space, cfg.seed)
            random_returns = [e["return"] for e in run_episodes(random_policy, envs, seeds,
                                                                on_step=bar.update)]
        # the evaluating code's commit: a later re-evaluation of a checkpoint is told from the training run
        result = {"env": cfg.env_id, "agent": cfg.agent, "seed": cfg.seed, "commit": code_version(),
                  "env_steps": int(counters["env_steps"]), "episodes": episodes,
                  "return_mean": float(np.mean(returns)), "return_std": float(np.std(returns)),
                  "returns": [float(r) for r in returns],
                  "eval_policy": policy if "identifiability" in spec.checks else "plan",
                  "random_return_mean": float(np.mean(random_returns)),
                  "random_return_std": float(np.std(random_returns))}
        progress.table(returns_text(result))
        if "graph" in spec.checks:
            from latent_ecl.eval.state_checks import state_checks
            with progress.stage("graph and prediction checks"):
                result.update(state_checks(agent, make_env, cfg, 10_000 + 100 * cfg.seed, Path(run_dir),
                                           heatmap))
            progress.table(graph_text(result))
        if "graph_blocks" in spec.checks:
            from latent_ecl.eval.latent_checks import graph_blocks_check
            result["graph_blocks"] = graph_blocks_check(agent, envs[0])
            progress.table(blocks_text(result))
        if "identifiability" in spec.checks:
            from latent_ecl.eval.pixel_checks import identifiability_check
            ident = identifiability_check(
                agent, envs[0], ident_episodes, cfg.seed, progress,
                on_fitted=lambda fitted: progress.table(identifiability_text(fitted)))
            if ident is not None:
                result["identifiability"] = ident
                progress.table(intervention_text(ident))
    finally:
        for env in envs:
            env.close()
    if counters.get("replay_restarts"):  # a new agent took over the replay at these env steps
        result["replay_restarts"] = [int(step) for step in counters["replay_restarts"]]
    out = Path(run_dir) / "eval.json" if out is None else Path(out)
    write_record(out, result)
    progress.table(f"[eval] wrote {out}")
    return result


def write_record(path: Path, result: dict) -> None:
    """Write an evaluation record atomically, after checking it is whole: a record with no episode
    or a non-finite return never replaces the file (the previous one stays)."""
    n = result.get("episodes")
    returns = result.get("returns", [])
    if not (isinstance(n, int) and n >= 1 and len(returns) == n and np.isfinite(returns).all()
            and np.isfinite([result["return_mean"], result["return_std"]]).all()):
        raise RuntimeError(f"an evaluation record with episodes={n!r} and returns {returns[:3]!r}... is not "
                           f"whole; {path} is left as it was")
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(result, indent=2))
    os.replace(tmp, path)


def summary(result: dict, path: Path) -> str:
    """The lines an evaluation prints, stage by stage, as one text."""
    ident = result.get("identifiability") or {}
    parts = [returns_text(result), graph_text(result), blocks_text(result), identifiability_text(ident),
             intervention_text(ident), f"[eval] wrote {path}"]
    return "\n".join(p for p in parts if p)


def returns_text(result: dict) -> str:
    return (f"[eval] return {format_number(result['return_mean'])} ± {format_number(result['return_std'])} "
            f"over {len(result['returns'])} episode{'s' if len(result['returns']) != 1 else ''} "
            f"(random actions: {format_number(result['random_return_mean'])})")


def graph_text(result: dict) -> str:
    """State agents: the learned graph's scores, one-step prediction, the collected data's checks."""
    g = result.get("graph")
    if not g:
        return ""
    auc = "n/a" if g["roc_auc"] is None else f"{g['roc_auc']:.3f}"
    lines = [f"[eval] graph F1 {g['f1']:.3f}, ROC AUC {auc}"]
    detectable = result.get("graph_detectable")
    if detectable:
        lines[0] += f"; against the detectable edges F1 {detectable['f1']:.3f}"
    pred = result.get("prediction")
    if pred:
        lines.append("[eval] one-step prediction accuracy: " + ", ".join(
            f"{name} {'n/a' if v is None else f'{v:.3f}'}"
            for name, v in (("in distribution", pred.get("id")), ("out of distribution", pred.get("ood")))))
    collected = result.get("graph_collected")
    if collected:
        groups = {"overall": collected["overall"], **(collected["per_stage"] or {})}
        lines.append("[eval] collected data (contact rate, ceiling F1): " + ", ".join(
            f"{name} {e['contact_rate']:.3f} {e['ceiling_vs_true_graph']['f1']:.3f}"
            for name, e in groups.items()))
        by_outcome = collected["overall"].get("prediction_by_outcome")
        if by_outcome:
            lines.append("[eval] next state right per move outcome, planning model / all inputs (share): "
                         + ", ".join(f"{name} {v['next_state_right']:.2f} / {v['next_state_right_full']:.2f} "
                                     f"({v['share']:.2f})" for name, v in by_outcome.items()))
    if result.get("heatmap"):
        lines.append(f"[eval] heatmap {result['heatmap']}")
    return "\n".join(lines)


def blocks_text(result: dict) -> str:
    """ECL on latents: the learned mask grouped to blocks, beside the layout's."""
    gb = result.get("graph_blocks")
    if not gb:
        return ""
    lines = ["[eval] block graph (learned | layout), columns " + ", ".join(gb["blocks"]) + ", action"]
    lines += [f"  {b:>4}: {' '.join(map(str, row))} | {' '.join(map(str, lay))}"
              for b, row, lay in zip(gb["blocks"], gb["mask"], gb["layout"])]
    return "\n".join(lines)


def identifiability_text(ident: dict) -> str:
    """Pixel agents: R² per block and factor, every block joined, the gain over the actions."""
    if not ident or "r2" not in ident:
        return ""
    lines = ["[eval] identifiability R² (rows: blocks; cols: " + ", ".join(ident["factors"]) + ")"]
    lines += [f"  {b:>4}: " + "  ".join(f"{v:.2f}" for v in row)
              for b, row in zip(ident["blocks"], ident["r2"])]
    if "r2_joined" in ident and len(ident["blocks"]) > 1:
        lines.append("[eval] every block joined: "
                     + "  ".join(f"{v:.2f}" for v in ident["r2_joined"].values()))
    if "gain" in ident:
        lines.append(f"[eval] gain over the last {ident['action_history']} actions (same rows and cols)")
        lines += [f"  {b:>4}: " + "  ".join(f"{ident['gain'][b][f]:.2f}" for f in ident["factors"])
                  for b in ident["blocks"]]
    return "\n".join(lines)


def intervention_text(ident: dict) -> str:
    """Pixel agents: the intervention test's shares, then the separation criterion per factor."""
    def block_shares(shares: dict) -> str:
        return ", ".join(f"{b} {share:.2f}" for b, share in shares.items())

    lines = []
    for factor, shares in (ident.get("intervention") or {}).items():
        onset = (ident.get("intervention_onset") or {}).get(factor)
        lines.append(f"[eval] intervention on {factor}, shares of the posterior's response: "
                     + block_shares(shares)
                     + ("" if onset is None else f"; at the change's step: {block_shares(onset)}"))
    if ident.get("targets"):
        lines.append("[eval] separation (own-block R² / limit, largest off-block gain, response share): "
                     + "; ".join(_separation_text(name, t) for name, t in ident["targets"].items()))
    return "\n".join(lines)


def _separation_text(factor: str, target: dict) -> str:
    share = "—" if target["response_share"] is None else f"{target['response_share']:.2f}"
    return (f"{factor} in {target['block']} {'pass' if target['pass'] else 'fail'} "
            f"({target['own_r2']:.2f} / {target['own_r2_limit']:.2f}, "
            f"{target['max_off_block_gain']:.2f} in {target['off_block'] or '—'}, {share})")
