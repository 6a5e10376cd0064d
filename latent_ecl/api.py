"""The library's entry points (what `scripts/` calls): train, evaluate, export.

    import envs
    from latent_ecl import api
    make_env = envs.factory("cartpole-distractor")
    api.train(make_env, "ifactor", "runs/cp", preset="tiny", seed=0)
    api.evaluate("runs/cp", make_env, episodes=5)
    api.export_trajectories("runs/cp", make_env, episodes=1)

`make_env(seed=None, **env_kwargs)` builds the env; it carries `env_id` and `kind` ("pixels",
"vector" or "state"), which picks the agent's family (`runtime.config.agent_family`). Errors a user
can fix are `latent_ecl.errors.UserError`s (and `envs.EnvError`s from the env); the scripts print
them as one `error:` line.
"""

from __future__ import annotations

from pathlib import Path

from latent_ecl.agents.registry import resolve
from latent_ecl.eval.evaluate import evaluate
from latent_ecl.eval.export import export_trajectories
from latent_ecl.runtime.config import Config, agent_family
from latent_ecl.runtime.loop import train as train_loop

__all__ = ["config", "train", "evaluate", "export_trajectories"]


def config(make_env, agent: str, preset: str = "cpu", seed: int | None = None, steps: int | None = None,
           overrides: list[str] = ()) -> Config:
    """The resolved config of `agent` on the env of `make_env`."""
    spec = resolve(agent, agent_family(make_env.kind))
    return spec.config(make_env.env_id, preset, list(overrides), seed, steps)


def train(make_env, agent: str, logdir: str | Path, preset: str = "cpu", seed: int = 0,
          steps: int | None = None, overrides: list[str] = (), force: bool = False,
          quiet: bool = False, restart_from_replay: bool = False) -> dict[str, int]:
    """Train (or resume) `agent` into `logdir`; the counters at the end. `force` starts over (the old
    contents are moved aside); `restart_from_replay` trains a new agent from the stored replay when
    no checkpoint can be read."""
    spec = resolve(agent, agent_family(make_env.kind))
    cfg = spec.config(make_env.env_id, preset, list(overrides), seed, steps)
    return train_loop(spec, cfg, make_env, logdir, force=force, quiet=quiet,
                      restart_from_replay=restart_from_replay)
