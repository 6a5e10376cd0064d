"""Online training loop for pixel agents: prefill, collect, train at a ratio, evaluate, log, resume.

Units: `env_steps` counts environment steps (an agent step is `action_repeat` env steps),
`agent_steps` counts policy decisions (= replay entries), `grad_steps` counts updates.
`train_ratio` is gradient steps per env step: after the prefill, each agent step earns
`train_ratio · action_repeat` updates of credit and every whole unit of credit runs an update.

Resume (SPEC §7): the checkpoint (`ckpt/latest.pt`, atomic) holds the agent, its optimisers, the
counters, the update credit and every RNG state; the replay reloads from `replay/` exactly as it
was saved with that checkpoint. A resumed run starts a fresh episode (the interrupted one stays in
the replay, cut short) and continues the step counters, metrics.jsonl and wall clock.

The agent needs: update(batch) -> metrics, act(obs, state, explore) -> (action, state),
initial_state(), state_dict()/load_state_dict(), optim_state_dict()/load_optim_state_dict().
"""

from __future__ import annotations

import json
import time
from collections import defaultdict
from collections.abc import Callable
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from latent_ecl.pixel_agent import batch_to_torch
from latent_ecl.pixel_config import PixelConfig
from latent_ecl.replay import Replay
from latent_ecl.rundir import MetricsLogger, RunDir, pack_rng, rng_state, set_rng_state, unpack_rng

EVAL_SEED_OFFSET = 1_000_000  # eval episodes use their own seeds, the same at every evaluation


def episode_seed(seed: int, episode: int) -> int:
    return (seed * 100_003 + episode) % 2**31


class UniformRandomPolicy:
    """Uniformly random actions behind the agents' acting interface (`initial_state`, `act`), so
    `run_episode` also gives the random baseline."""

    def __init__(self, action_space, seed: int):
        self.low, self.high = action_space.low, action_space.high
        self.rng = np.random.default_rng(seed)

    def initial_state(self) -> None:
        return None

    def act(self, obs, state, explore: bool = True) -> tuple[np.ndarray, None]:
        return self.rng.uniform(self.low, self.high).astype(np.float32), None


def run_episode(env, agent, seed: int, explore: bool = False,
                record: Callable | None = None) -> dict[str, Any]:
    """One episode with the agent's policy; `record(obs, action, reward, info)` sees every step."""
    obs, info = env.reset(seed=seed)
    state = agent.initial_state()
    total, length, done = 0.0, 0, False
    if record:
        record(obs, None, 0.0, info)
    while not done:
        action, state = agent.act(obs, state, explore=explore)
        obs, reward, terminated, truncated, info = env.step(action)
        total += float(reward)
        length += 1
        done = terminated or truncated
        if record:
            record(obs, action, float(reward), info)
    return {"return": total, "length": length}


class Trainer:
    def __init__(self, cfg: PixelConfig, agent, make_env: Callable, run: RunDir, quiet: bool = False):
        self.cfg, self.agent, self.make_env, self.run, self.quiet = cfg, agent, make_env, run, quiet
        t = cfg.train
        self.replay = Replay(t.replay_capacity, run.path / "replay", t.replay_chunk)
        self.rng = np.random.default_rng(cfg.seed)
        self.counters = {"env_steps": 0, "agent_steps": 0, "grad_steps": 0, "episodes": 0,
                         "credit": 0.0, "wall_s": 0.0, "pretrained": False}
        self.resumed = self._restore()
        self.logger = MetricsLogger(run.path, wall_offset=self.counters["wall_s"])
        self._eval_env = None

    # -- persistence ----------------------------------------------------------------------------
    def _restore(self) -> bool:
        ckpt = self.run.load_checkpoint(map_location=self.agent.device)
        if ckpt is None:
            if self.replay.total_steps:
                raise RuntimeError(f"{self.run.path / 'replay'} holds {self.replay.total_steps} steps but "
                                   "there is no checkpoint; use a fresh --logdir")
            return False
        self.agent.load_state_dict(ckpt["agent"])
        self.agent.load_optim_state_dict(ckpt["optim"])
        self.counters.update(ckpt["counters"])
        set_rng_state(unpack_rng(ckpt["rng"]))
        self.rng.bit_generator.state = json.loads(ckpt["trainer_rng"])
        if self.replay.total_steps != self.counters["agent_steps"]:
            raise RuntimeError(f"replay holds {self.replay.total_steps} steps, the checkpoint expects "
                               f"{self.counters['agent_steps']}: the run dir is inconsistent")
        return True

    def save(self) -> None:
        self.replay.save()
        self.counters["wall_s"] = self.logger.wall_s
        self.run.save_checkpoint({
            "agent": self.agent.state_dict(), "optim": self.agent.optim_state_dict(),
            "counters": dict(self.counters), "rng": pack_rng(rng_state()),
            "trainer_rng": json.dumps(self.rng.bit_generator.state)})

    # -- pieces ---------------------------------------------------------------------------------
    def _add(self, obs, action, reward, first, terminal) -> None:
        self.replay.add({"obs": np.asarray(obs, np.uint8), "action": np.asarray(action, np.float32),
                         "reward": np.float32(reward), "is_first": np.bool_(first),
                         "is_terminal": np.bool_(terminal)})

    def _update(self, sums: dict[str, list]) -> None:
        t = self.cfg.train
        batch = batch_to_torch(self.replay.sample(t.batch_size, t.batch_length, self.rng), self.agent.device)
        for k, v in self.agent.update(batch).items():
            sums[k].append(v)
        self.counters["grad_steps"] += 1

    def evaluate(self, episodes: int) -> dict[str, float]:
        if self._eval_env is None:
            self._eval_env = self.make_env(seed=self.cfg.seed + EVAL_SEED_OFFSET, **self.cfg.env)
        returns = [run_episode(self._eval_env, self.agent, EVAL_SEED_OFFSET + i)["return"]
                   for i in range(episodes)]
        return {"eval/return_mean": float(np.mean(returns)), "eval/return_std": float(np.std(returns))}

    # -- the loop -------------------------------------------------------------------------------
    def train(self) -> dict[str, int]:
        cfg, t, c = self.cfg, self.cfg.train, self.counters
        if t.threads > 0:
            torch.set_num_threads(t.threads)
        env = self.make_env(seed=cfg.seed, **cfg.env)
        repeat = int(getattr(env.unwrapped, "action_repeat", 1))
        action_space = env.action_space
        if self.resumed and not self.quiet:
            tqdm.write(f"[train] resuming {self.run.path} at env step {c['env_steps']} "
                       f"({c['grad_steps']} gradient steps, replay {len(self.replay)} steps)")
        periods = {"log": t.log_every, "eval": t.eval_every, "ckpt": t.ckpt_every}
        marks = {name: c["env_steps"] // every if every > 0 else 0 for name, every in periods.items()}
        sums: dict[str, list] = defaultdict(list)
        bar = tqdm(total=cfg.steps, initial=min(c["env_steps"], cfg.steps), unit="env step",
                   disable=self.quiet, dynamic_ncols=True, smoothing=0.05)
        obs, last_log = None, (time.time(), c["env_steps"])
        ep_return = ep_length = 0
        while c["env_steps"] < cfg.steps:
            if obs is None:
                obs, _ = env.reset(seed=episode_seed(cfg.seed, c["episodes"]))
                self._add(obs, np.zeros(action_space.shape, np.float32), 0.0, True, False)
                c["agent_steps"] += 1
                state, ep_return, ep_length = self.agent.initial_state(), 0.0, 0
            if c["env_steps"] < t.prefill:
                action = self.rng.uniform(action_space.low, action_space.high).astype(np.float32)
            else:
                action, state = self.agent.act(obs, state, explore=True)
            obs, reward, terminated, truncated, _ = env.step(action)
            self._add(obs, action, reward, False, terminated)
            c["agent_steps"] += 1
            c["env_steps"] += repeat
            ep_return += float(reward)
            ep_length += 1
            bar.update(repeat)
            if terminated or truncated:
                c["episodes"] += 1
                self.logger.log(c["env_steps"], **{"train/return": ep_return, "train/length": ep_length,
                                                  "train/episodes": c["episodes"]})
                bar.set_postfix(ret=f"{ep_return:.1f}", refresh=False)
                obs = None
            if c["env_steps"] >= t.prefill:
                if not c["pretrained"]:
                    for _ in range(t.pretrain):
                        self._update(sums)
                    c["pretrained"] = True
                c["credit"] += t.train_ratio * repeat
                while c["credit"] >= 1.0:
                    self._update(sums)
                    c["credit"] -= 1.0
            if t.log_every > 0 and c["env_steps"] // t.log_every > marks["log"]:
                marks["log"] = c["env_steps"] // t.log_every
                now = time.time()
                fps = (c["env_steps"] - last_log[1]) / max(now - last_log[0], 1e-9)
                last_log = (now, c["env_steps"])
                row = {k: float(np.mean(v)) for k, v in sums.items()}
                sums.clear()
                self.logger.log(c["env_steps"], fps=fps, agent_steps=c["agent_steps"],
                                grad_steps=c["grad_steps"], **row)
                if "wm/image_loss" in row:
                    bar.set_postfix(img=f"{row['wm/image_loss']:.1f}", rew=f"{row['wm/reward_loss']:.2f}",
                                    refresh=False)
            if t.eval_every > 0 and c["env_steps"] // t.eval_every > marks["eval"]:
                marks["eval"] = c["env_steps"] // t.eval_every
                self.logger.log(c["env_steps"], **self.evaluate(t.eval_episodes))
            if t.ckpt_every > 0 and c["env_steps"] // t.ckpt_every > marks["ckpt"]:
                marks["ckpt"] = c["env_steps"] // t.ckpt_every
                self.save()
        bar.close()
        self.save()
        self.logger.close()
        env.close()
        if self._eval_env is not None:
            self._eval_env.close()
        return {k: c[k] for k in ("env_steps", "agent_steps", "grad_steps", "episodes")}
