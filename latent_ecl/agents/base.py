"""What the run loop (`latent_ecl.runtime.loop`) and the evaluation need of an agent.

An agent owns its networks, optimisers and update credit, and decides per stage how it acts and
learns. Subclasses override what differs; the defaults describe a one-env agent with one replay.

    stages(cfg) -> StageSchedule              stage names by env step ("random" stages act randomly)
    replay_splits, replay_capacity/chunk      the replays the loop keeps, by name
    stage_in_replay                            each stored step also records its stage's index
    num_envs, eval_parallel, info_keys        envs stepped together; env info entries it reads
    initial_state(E)                           acting state of E envs (None for stateless agents)
    act(batch, state, stage, explore)          -> (actions (E, ...) numpy, next state)
    episode_split(stage, rng)                  the replay an episode starting now goes to
    learn(stage, env_steps, replays, rng)      -> one metrics dict per update run (0-d tensors on the
                                               device, or numbers: the loop reads them once per log)
    log_extras(), progress(row)                extra log values; the progress bar's postfix
    save_artifacts(run)                        files beside each checkpoint (e.g. causal_mask.npz)
    checkpoint(), restore(state)               everything a resume needs
"""

from __future__ import annotations

import numpy as np
import torch


class Agent:
    replay_splits: tuple[str, ...] = ("train",)
    replay_capacity: int = 1_000_000
    replay_chunk: int = 1024
    stage_in_replay: bool = False
    num_envs: int = 1
    eval_parallel: int = 1
    info_keys: tuple[str, ...] = ()
    device: torch.device = torch.device("cpu")

    def initial_state(self, envs: int = 1):
        return None

    def episode_split(self, stage: str, rng: np.random.Generator) -> str:
        return self.replay_splits[0]

    def log_extras(self) -> dict[str, float]:
        return {}

    def progress(self, row: dict) -> dict[str, str]:
        return {}

    def save_artifacts(self, run) -> None:
        pass
