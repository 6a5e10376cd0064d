"""The one run loop of every agent: collect with the stage's policy, learn at the agent's update
ratio, log, evaluate, checkpoint, resume.

    counters = train(spec, cfg, make_env, logdir, force=False, quiet=False)

Units: `env_steps` counts environment steps (an agent step is `action_repeat` env steps; E envs
stepped together take E agent steps at once), `agent_steps` counts the entries in the replays (one
per agent step, an episode's first frame included), `grad_steps` counts the updates the agent
reports.

Each iteration: the stage at the current env step picks the policy (`random` stages use
`UniformRandomPolicy`, every other stage the agent's `act`), the E envs step once, the agent
learns from the replays for the env steps just taken (`UpdateRatio` credits updates), and logs,
evaluations and checkpoints fall due by env step. Episode `n` of a run (counted over all envs)
starts from `reset(seed=episode_seed(seed, n))`, so a resumed run continues the episode sequence.

Agents with `stage_in_replay` get a `stage` entry in every stored step: the index, in
`agent.stages(cfg).names`, of the stage that took the step's action (of the stage at reset for an
episode's first frame), so the data can be split by the policy that collected it. A resumed run
whose replays predate the entry goes on without it.

Resume: the checkpoint (`ckpt/latest.pt`, the previous one kept) holds the agent (networks,
optimisers, its update credit), the counters, every RNG state and the number of steps each replay
held; the replays reload exactly that many steps. Episodes in progress at the checkpoint restart.

The agent interface (`agents/base.py`): stages(cfg) -> StageSchedule, replay_splits, info_keys,
initial_state(E), act(batch, state, stage, explore) -> (actions, state), episode_split(stage, rng),
learn(stage, env_steps, replays, rng) -> [metrics], log_extras(), progress(row), save_artifacts(run),
checkpoint() / restore(state).

Shape legend: E envs; a batch maps key -> (E, ...): obs, is_first and the env's info keys.
"""

from __future__ import annotations

import contextlib
import json
import signal
import sys
import threading
import time
import warnings
from collections import defaultdict
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from latent_ecl.errors import CheckpointError, ConfigError, Interrupted
from latent_ecl.runtime.config import Config
from latent_ecl.runtime.device import configure_device, host_means, resolve_device
from latent_ecl.runtime.lock import run_lock
from latent_ecl.runtime.replay import Replay
from latent_ecl.runtime.rundir import (
    MetricsLogger,
    RunDir,
    metrics_rows,
    pack_rng,
    restore_agent,
    rng_state,
    seed_everything,
    set_rng_state,
    unpack_rng,
)

EVAL_SEED_OFFSET = 1_000_000  # evaluation episodes use their own seeds, the same at every evaluation
CHECKPOINT_SCHEMA = 1


def episode_seed(seed: int, episode: int) -> int:
    return (seed * 100_003 + episode) % 2**31


class StageSchedule:
    """Consecutive stages by env step: [(name, end), ...]; the last one has end None (open)."""

    def __init__(self, stages: list[tuple[str, int | None]]):
        if not stages or stages[-1][1] is not None:
            raise ValueError("a stage schedule ends with an open stage (end None)")
        self.stages = [(name, end) for name, end in stages if end is None or end > 0]

    def at(self, env_steps: int) -> str:
        for name, end in self.stages:
            if end is None or env_steps < end:
                return name
        raise AssertionError("unreachable: the last stage is open")

    def start_of(self, name: str) -> int | None:
        """Env step where stage `name` begins (None if the schedule has no such stage)."""
        start = 0
        for stage, end in self.stages:
            if stage == name:
                return start
            start = end if end is not None else start
        return None

    @property
    def names(self) -> list[str]:
        return [name for name, _ in self.stages]


def mixed_source(rng: np.random.Generator, mix: bool, usual, other):
    """`usual`, or with `mix` `other` half the time: the data source of an update that mixes two
    replays. `rng` is drawn only when mixing, so a run that does not mix draws the same numbers."""
    return other if mix and rng.random() < 0.5 else usual


class UpdateRatio:
    """Gradient updates per env step as credit: `add(env_steps)` returns how many updates are due."""

    def __init__(self, per_env_step: float):
        self.ratio, self.credit = float(per_env_step), 0.0

    def add(self, env_steps: int) -> int:
        self.credit += self.ratio * env_steps
        due = 0
        while self.credit >= 1.0:  # exact for credits < 2**52
            self.credit -= 1.0
            due += 1
        return due

    def state_dict(self) -> dict:
        return {"credit": self.credit}

    def load_state_dict(self, state: dict) -> None:
        self.credit = float(state["credit"])


class UniformRandomPolicy:
    """Uniformly random actions behind the agents' acting interface, so the loop's random stages,
    Step 1 random collection and the evaluation's random baseline are one policy."""

    def __init__(self, action_space, rng: np.random.Generator | int):
        self.space = action_space
        self.rng = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)

    def initial_state(self, envs: int = 1) -> None:
        return None

    def act(self, batch: dict[str, np.ndarray], state=None, stage: str = "random", explore: bool = True):
        E = len(batch["obs"])
        if hasattr(self.space, "n"):
            return self.rng.integers(0, self.space.n, size=E), None
        low, high = self.space.low, self.space.high
        return self.rng.uniform(low, high, size=(E, *self.space.shape)).astype(np.float32), None


def _zero_action(space) -> np.ndarray:
    if hasattr(space, "n"):
        return np.int64(0)
    return np.zeros(space.shape, np.float32)


def _env_action(action: np.ndarray):
    return action.item() if np.ndim(action) == 0 else action


class Collector:
    """E envs stepped together. Env k is built with seed `seed + 1000 k`; a finished env resets on
    the next `batch()`, with the next episode seed. Steps go to the replay named by `split(rng)`
    (drawn when an episode starts): straight through with one env, as whole episodes (buffered per
    env) with several, so the replay holds each episode's steps one after another. With
    `record_stage`, each step also stores the stage code passed to `batch` / `step`."""

    def __init__(self, make_env: Callable, env_kwargs: dict, num_envs: int, seed: int, episodes_started: int,
                 replays: dict[str, Replay] | None = None, split: Callable | None = None,
                 info_keys: tuple[str, ...] = (), record_stage: bool = False):
        self.envs = [make_env(seed=seed + 1000 * k, **env_kwargs) for k in range(num_envs)]
        self.seed, self.started = seed, int(episodes_started)
        self.replays, self.split, self.info_keys = replays or {}, split, tuple(info_keys)
        self.record_stage = bool(record_stage)
        space = self.envs[0].observation_space
        self.obs_dtype = space.dtype if space.dtype == np.uint8 else np.float32
        self.zero_action = _zero_action(self.envs[0].action_space)
        E = len(self.envs)
        self.obs: list[Any] = [None] * E
        self.info: list[dict] = [{}] * E
        self.first = np.zeros(E, bool)
        self.returns, self.lengths = np.zeros(E), np.zeros(E, np.int64)
        self.dest: list[str | None] = [None] * E
        self.pending: list[list[dict]] = [[] for _ in range(E)]

    @property
    def write_through(self) -> bool:
        return len(self.envs) == 1

    def _step_dict(self, k: int, action, reward: float, first: bool, terminal: bool, stage: int) -> dict:
        step = {"obs": np.asarray(self.obs[k], self.obs_dtype),
                "action": np.asarray(action, getattr(self.zero_action, "dtype", np.float32)),
                "reward": np.float32(reward), "is_first": np.bool_(first), "is_terminal": np.bool_(terminal)}
        for key in self.info_keys:
            step[key] = np.asarray(self.info[k][key], np.float32).reshape(-1)
        if self.record_stage:
            step["stage"] = np.int8(stage)
        return step

    def _record(self, k: int, step: dict) -> None:
        if self.dest[k] is None:
            return
        if self.write_through:
            self.replays[self.dest[k]].add(step)
        else:
            self.pending[k].append(step)

    def _end_episode(self, k: int) -> None:
        if self.dest[k] is not None and not self.write_through:
            for step in self.pending[k]:
                self.replays[self.dest[k]].add(step)
        self.pending[k] = []
        self.obs[k] = None

    def batch(self, rng: np.random.Generator | None = None, stage: int = -1) -> dict[str, np.ndarray]:
        """Reset the envs whose episode ended; the acting batch (E, ...)."""
        for k, env in enumerate(self.envs):
            if self.obs[k] is None:
                self.obs[k], self.info[k] = env.reset(seed=episode_seed(self.seed, self.started))
                self.started += 1
                self.first[k] = True
                self.returns[k], self.lengths[k] = 0.0, 0
                self.dest[k] = self.split(rng) if self.split is not None else None
                self._record(k, self._step_dict(k, self.zero_action, 0.0, True, False, stage))
        out = {"obs": np.stack([np.asarray(o, self.obs_dtype) for o in self.obs]),
               "is_first": self.first.copy()}
        for key in self.info_keys:
            out[key] = np.stack([np.asarray(i[key], np.float32).reshape(-1) for i in self.info])
        return out

    def step(self, actions: np.ndarray, stage: int = -1) -> list[tuple[float, int]]:
        """Step every env once (the actions of stage code `stage`); (return, length) of the episodes
        that ended."""
        finished = []
        for k, env in enumerate(self.envs):
            a = actions[k]
            obs, reward, terminated, truncated, info = env.step(_env_action(a))
            self.obs[k], self.info[k] = obs, info
            self.first[k] = False
            self.returns[k] += float(reward)
            self.lengths[k] += 1
            self._record(k, self._step_dict(k, a, reward, False, bool(terminated), stage))
            if terminated or truncated:
                finished.append((float(self.returns[k]), int(self.lengths[k])))
                self._end_episode(k)
        return finished

    def close(self) -> None:
        for env in self.envs:
            env.close()


def run_episodes(policy, envs: list, seeds: list[int], explore: bool = False, stage: str = "eval",
                 info_keys: tuple[str, ...] = (), record: Callable | None = None,
                 on_step: Callable[[int], None] | None = None) -> list[dict[str, Any]]:
    """Episodes with `policy` (an agent or UniformRandomPolicy) on the given envs, len(envs) at a
    time; episode i starts from reset(seed=seeds[i]). `record(k, obs, action, reward, info)` sees
    every step of env k; `on_step(n)` is told each time the n envs still running have stepped (a
    progress bar). -> [{"return", "length"}] in the order of `seeds`."""
    out: list[dict[str, Any]] = []
    for start in range(0, len(seeds), len(envs)):
        chunk = seeds[start:start + len(envs)]
        n = len(chunk)
        obs, infos = zip(*[envs[k].reset(seed=s) for k, s in enumerate(chunk)])
        obs, infos = list(obs), list(infos)
        if record:
            for k in range(n):
                record(k, obs[k], None, 0.0, infos[k])
        alive, total, length = np.ones(n, bool), np.zeros(n), np.zeros(n, np.int64)
        first = np.ones(n, bool)
        state = policy.initial_state(n)
        while alive.any():
            batch = {"obs": np.stack(obs), "is_first": first.copy()}
            for key in info_keys:
                batch[key] = np.stack([np.asarray(i[key], np.float32).reshape(-1) for i in infos])
            actions, state = policy.act(batch, state, stage=stage, explore=explore)
            first[:] = False
            n_stepped = alive.sum()
            for k in range(n):
                if not alive[k]:
                    continue
                obs[k], reward, terminated, truncated, infos[k] = envs[k].step(_env_action(actions[k]))
                total[k] += float(reward)
                length[k] += 1
                if record:
                    record(k, obs[k], actions[k], float(reward), infos[k])
                if terminated or truncated:
                    alive[k] = False
            if on_step:
                on_step(int(n_stepped))
        out += [{"return": float(total[k]), "length": int(length[k])} for k in range(n)]
    return out


def eval_envs(make_env: Callable, cfg: Config, parallel: int) -> list:
    return [make_env(seed=cfg.seed + EVAL_SEED_OFFSET + 1000 * k, **cfg.env) for k in range(parallel)]


class Loop:
    """One run: built on a new run dir, or on one to resume (the replays and metrics checked: what
    cannot be read is warned about, named with the steps it loses). `restart_from_replay`: when no
    checkpoint can be read, a new agent takes over the replay at the step of the last checkpoint
    record (`ckpt/latest.json`) and first makes the updates the lost agent had made."""

    def __init__(self, spec, cfg: Config, agent, make_env: Callable, run: RunDir, quiet: bool = False,
                 restart_from_replay: bool = False):
        self.spec, self.cfg, self.agent, self.make_env = spec, cfg, agent, make_env
        self.run, self.quiet = run, quiet
        self.rng = np.random.default_rng(cfg.seed)
        self.counters = {"env_steps": 0, "agent_steps": 0, "grad_steps": 0, "episodes": 0,
                         "episodes_started": 0, "resumes": 0, "wall_s": 0.0}
        record = None  # the checkpoint record a restart from the replay starts at
        try:
            ckpt = run.load_checkpoint()  # to the CPU: `restore` copies to the agent's device, the RNGs stay
        except CheckpointError:
            if not restart_from_replay:
                raise
            ckpt, record = None, self._restart_record()
        if ckpt is None and record is None:
            for split in agent.replay_splits:
                if any((run.path / "replay" / split).glob("*.npz")):
                    fix = ("rerun with --restart-from-replay to train a new agent from it, or "
                           if run.checkpoint_record() is not None else "")
                    raise CheckpointError(f"{run.path / 'replay' / split} holds replay data but the run has "
                                          f"no checkpoint; {fix}use --force to start over")
        self.resumed, self.restarted = ckpt is not None, record is not None
        upto = (ckpt if ckpt is not None else record or {}).get("replay_steps", {})
        capacity, chunk = agent.replay_capacity, agent.replay_chunk
        self.replays = {split: Replay(capacity, run.path / "replay" / split, chunk, upto=upto.get(split, 0))
                        for split in agent.replay_splits}
        self.replay_losses = [loss for r in self.replays.values() for loss in r.losses]
        if ckpt is not None:
            restore_agent(agent, ckpt["agent"], run.path / "ckpt")
            self.counters.update(ckpt["counters"])
            set_rng_state(unpack_rng(ckpt["rng"]), agent.device)
            self.rng.bit_generator.state = json.loads(ckpt["loop_rng"])
        if record is not None:
            self.counters.update(record["counters"])
            self.counters["grad_steps"] = 0  # the new agent's, counted by its catch-up
            self.counters["replay_restarts"] = [*self.counters.get("replay_restarts", []),
                                                int(self.counters["env_steps"])]
        if self.resumed or self.restarted:
            self.counters["resumes"] += 1
            self.counters["agent_steps"] = sum(r.total_steps for r in self.replays.values())
            self._check_metrics()
        self.stages = agent.stages(cfg)
        self.logger = MetricsLogger(run.path, wall_offset=self.counters["wall_s"],
                                    resume_step=self.counters["env_steps"] if self.resumed or self.restarted
                                    else None)
        self._eval_envs: list | None = None

    def _restart_record(self) -> dict:
        """The checkpoint record to restart from; the unreadable checkpoints are renamed `*.damaged`."""
        found = self.run.checkpoint_record()
        if found is None:
            raise CheckpointError(f"no readable checkpoint in {self.run.path / 'ckpt'} and no checkpoint "
                                  "record (ckpt/latest.json) to restart from; use --force to start over")
        path, record = found
        moved = self.run.set_aside_checkpoints()
        step = record["counters"]["env_steps"]
        warnings.warn(f"restarting {self.run.path} from its replay at env step {step} ({path.name}); the "
                      f"unreadable checkpoints are kept as {', '.join(p.name for p in moved) or 'nothing'}",
                      stacklevel=3)
        return record

    def _check_metrics(self) -> None:
        """Warn about a resumed run's metrics.jsonl when it is missing or holds lines that are not rows."""
        path, step = self.run.path / "metrics.jsonl", int(self.counters["env_steps"])
        if not path.exists():
            warnings.warn(f"{path} is missing: the learning curve up to env step {step} is lost; the run "
                          f"goes on and logs from env step {step}", stacklevel=3)
            return
        _, bad = metrics_rows(path)
        if bad:
            warnings.warn(f"{path}: line{'s' * (len(bad) > 1)} {', '.join(map(str, bad[:5]))}"
                          f"{' ...' if len(bad) > 5 else ''} not a JSON row (a write cut short?); those rows "
                          "are lost, the others are kept", stacklevel=3)

    def _catch_up(self, per_step: int) -> int:
        """A restarted agent's learning up to the restart step, on the stored data: `learn` called as
        the loop calls it (every `per_step` env steps, in the stage of each), so each stage gets as
        many updates as its ratio gives; the number of updates."""
        reached, done, updates = int(self.counters["env_steps"]), 0, 0
        while done < reached:
            n = min(per_step, reached - done)
            done += n
            updates += len(self.agent.learn(self.stages.at(done), n, self.replays, self.rng))
        return updates

    def save(self) -> None:
        for replay in self.replays.values():
            replay.save()
        self.counters["wall_s"] = self.logger.wall_s
        self.run.save_checkpoint({
            "schema": CHECKPOINT_SCHEMA, "agent": self.agent.checkpoint(), "counters": dict(self.counters),
            "rng": pack_rng(rng_state(self.agent.device)),
            "loop_rng": json.dumps(self.rng.bit_generator.state),
            "replay_steps": {name: r.total_steps for name, r in self.replays.items()}})
        self.agent.save_artifacts(self.run)

    def evaluate(self, episodes: int) -> dict[str, float]:
        if self._eval_envs is None:
            self._eval_envs = eval_envs(self.make_env, self.cfg, self.agent.eval_parallel)
        seeds = [EVAL_SEED_OFFSET + i for i in range(episodes)]
        returns = [e["return"] for e in run_episodes(self.agent, self._eval_envs, seeds,
                                                     info_keys=self.agent.info_keys)]
        return {"eval/return_mean": float(np.mean(returns)), "eval/return_std": float(np.std(returns))}

    def train(self) -> dict[str, int]:
        cfg, c, agent = self.cfg, self.counters, self.agent
        # an older run's replays have no stage entry: keep their step layout
        record_stage = agent.stage_in_replay and all(not r.keys() or "stage" in r.keys()
                                                     for r in self.replays.values())
        stage_codes = {name: code for code, name in enumerate(self.stages.names)}
        collector = Collector(self.make_env, cfg.env, agent.num_envs, cfg.seed, c["episodes_started"],
                              self.replays,
                              lambda rng: agent.episode_split(self.stages.at(c["env_steps"]), rng),
                              agent.info_keys, record_stage)
        repeat = int(getattr(collector.envs[0].unwrapped, "action_repeat", 1))
        E = len(collector.envs)
        random_policy = UniformRandomPolicy(collector.envs[0].action_space, self.rng)
        held = sum(len(r) for r in self.replays.values())
        lost = f", {len(self.replay_losses)} replay file{'s' * (len(self.replay_losses) > 1)} lost" \
            if self.replay_losses else ""
        if self.restarted:
            print(f"[train] restarting {self.run.path} from its replay at env step {c['env_steps']}: a new "
                  f"agent learns from the {held} stored steps (as many updates as the run had made), "
                  f"then training goes on{lost}", file=sys.stderr, flush=True)
            c["grad_steps"] = self._catch_up(E * repeat)
            print(f"[train] caught up: {c['grad_steps']} gradient steps", file=sys.stderr, flush=True)
        elif self.resumed and not self.quiet:
            tqdm.write(f"[train] resuming {self.run.path} at env step {c['env_steps']} "
                       f"({c['grad_steps']} gradient steps, replay {held} steps loaded{lost})")
        periods = {"log": cfg.log_every, "eval": cfg.eval.every, "ckpt": cfg.ckpt_every}
        marks = {name: c["env_steps"] // every if every > 0 else 0 for name, every in periods.items()}
        sums: dict[str, list] = defaultdict(list)
        bar = tqdm(total=cfg.steps, initial=min(c["env_steps"], cfg.steps), unit="env step",
                   disable=self.quiet, dynamic_ncols=True, smoothing=0.05)
        state = agent.initial_state(E)
        last_log, saved_at = (time.time(), c["env_steps"]), None
        # the bar's fields: the last episode's return, the stage (where the agent has stages of its
        # own, beyond random actions and one learning stage) and what the agent reports
        postfix: dict[str, str] = {}
        show_stage = len(self.stages.names) > 2
        stop = StopOnSignal().install()
        try:
            while c["env_steps"] < cfg.steps and stop.signum is None:
                stage = self.stages.at(c["env_steps"])
                batch = collector.batch(self.rng, stage_codes[stage])
                c["episodes_started"] = collector.started  # a resume continues the episode seeds
                if stage == "random":
                    actions, _ = random_policy.act(batch)
                else:
                    actions, state = agent.act(batch, state, stage=stage, explore=True)
                finished = collector.step(actions, stage_codes[stage])
                c["agent_steps"] = sum(r.total_steps for r in self.replays.values())
                c["env_steps"] += E * repeat
                bar.update(E * repeat)
                for ret, length in finished:
                    c["episodes"] += 1
                    self.logger.log(c["env_steps"], **{"train/return": ret, "train/length": length,
                                                       "train/episodes": c["episodes"]})
                    postfix["ret"] = f"{ret:.1f}"
                    bar.set_postfix(postfix, refresh=False)
                updates = agent.learn(self.stages.at(c["env_steps"]), E * repeat, self.replays, self.rng)
                c["grad_steps"] += len(updates)
                for metrics in updates:
                    for k, v in metrics.items():
                        sums[k].append(v)
                if cfg.log_every > 0 and c["env_steps"] // cfg.log_every > marks["log"]:
                    marks["log"] = c["env_steps"] // cfg.log_every
                    now = time.time()
                    rate = (c["env_steps"] - last_log[1]) / max(now - last_log[0], 1e-9)
                    last_log = (now, c["env_steps"])
                    row = host_means(sums)  # the updates' metrics stay on the device until here
                    sums.clear()
                    row.update(agent.log_extras())
                    self.logger.log(c["env_steps"], stage=self.stages.at(c["env_steps"]),
                                    env_steps_per_s=rate, agent_steps=c["agent_steps"],
                                    grad_steps=c["grad_steps"], **row)
                    fields = agent.progress(row)
                    if show_stage:
                        fields = {**fields, "stage": self.stages.at(c["env_steps"])}
                    postfix.update({k: v for k, v in fields.items() if v != ""})
                    if postfix:
                        bar.set_postfix(postfix, refresh=False)
                if cfg.eval.every > 0 and c["env_steps"] // cfg.eval.every > marks["eval"]:
                    marks["eval"] = c["env_steps"] // cfg.eval.every
                    self.logger.log(c["env_steps"], **self.evaluate(cfg.eval.episodes))
                if cfg.ckpt_every > 0 and c["env_steps"] // cfg.ckpt_every > marks["ckpt"]:
                    marks["ckpt"] = c["env_steps"] // cfg.ckpt_every
                    self.save()
                    saved_at = c["env_steps"]
            if saved_at != c["env_steps"]:  # keep previous.pt one checkpoint behind
                self.save()
            if stop.signum is not None:
                raise Interrupted(f"{signal.Signals(stop.signum).name} at env step {c['env_steps']}: "
                                  f"checkpoint saved to {self.run.ckpt_path}; rerun the same command to "
                                  "resume", stop.signum)
        finally:
            stop.restore()
            bar.close()
            collector.close()
            self.logger.close()
            for env in self._eval_envs or []:
                env.close()
        # wall_s: the training clock over every resume, as of the last checkpoint (taken at the end)
        return {k: c[k] for k in ("env_steps", "agent_steps", "grad_steps", "episodes", "wall_s")}


def train(spec, cfg: Config, make_env: Callable, logdir: str | Path, force: bool = False,
          quiet: bool = False, restart_from_replay: bool = False) -> dict[str, int]:
    """Train `spec`'s agent with `cfg` into `logdir` (a new run, or a resume of the same config).
    The env and the agent are built before the run dir is touched: a start that fails on a bad
    env keyword, video file or config writes nothing. The run holds the run dir's lock
    (`runtime/lock.py`) from before it reads the dir to the end. `force` starts over: the old
    contents move aside (printed), and the new config is written once the run has started.
    `restart_from_replay`: see `Loop`."""
    if force and restart_from_replay:
        raise ConfigError("--force starts over and --restart-from-replay keeps the replay: give one of them")
    run = RunDir(logdir)
    run.check_path()
    stored = spec.config_dict(cfg)
    with contextlib.ExitStack() as held:
        if run.path.is_dir():  # refuse at once when another process holds the run dir
            held.enter_context(run_lock(run.path, "train"))
        if not force:
            run.check_config(stored)
        if cfg.threads > 0:
            torch.set_num_threads(cfg.threads)
        seed_everything(cfg.seed)
        device = resolve_device(cfg.device)
        # TF32 for the world models only: ECL's edges are NLL differences of ~0.02 nats, and the state
        # agents' small networks are bound by kernel launches, not by the products TF32 speeds up
        configure_device(device, cfg.deterministic, tf32=spec.family == "pixels")
        probe = make_env(seed=cfg.seed, **cfg.env)  # bad env keywords / video files fail here
        try:
            agent = spec.build(cfg, probe, device)
        finally:
            probe.close()
        run.path.mkdir(parents=True, exist_ok=True)
        held.enter_context(run_lock(run.path, "train"))
        moved = run.prepare(stored, force)
        if moved is not None:
            print(f"[train] --force: moved the old contents of {run.path} to {moved}; the run starts over",
                  file=sys.stderr, flush=True)
        loop = Loop(spec, cfg, agent, make_env, run, quiet, restart_from_replay)
        run.write_config(stored)  # the run has started: its dir now holds this config
        counts = loop.train()
    if not quiet:
        print(f"[train] {cfg.agent} on {cfg.env_id}: {counts['env_steps']} env steps, {counts['grad_steps']} "
              f"gradient steps, {counts['episodes']} episodes -> {run.path}")
    return counts


class StopOnSignal:
    """SIGINT / SIGTERM during training: the first one asks the loop to stop after the current step
    (it then saves a checkpoint and raises `Interrupted`); a second one stops at once
    (KeyboardInterrupt), without saving. Only the main thread can take signals; elsewhere it does nothing."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self):
        self.signum: int | None = None
        self._previous: dict[int, Any] = {}

    def install(self) -> StopOnSignal:
        if threading.current_thread() is threading.main_thread():
            for sig in self.SIGNALS:
                self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def _handle(self, signum, frame) -> None:
        if self.signum is not None:
            raise KeyboardInterrupt
        self.signum = signum
        print(f"\n[train] {signal.Signals(signum).name}: saving a checkpoint after this step "
              "(send it again to stop at once, without saving)", file=sys.stderr, flush=True)

    def restore(self) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        self._previous.clear()
