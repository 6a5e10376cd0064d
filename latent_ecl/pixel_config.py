"""Typed config of the pixel agents (`dreamer`, `ifactor`) and how it is assembled.

Layers, later wins: dataclass defaults -> the agent's entry in `configs/pixel/agents.yaml` ->
`configs/pixel/<preset>.yaml` (then its `agents: {<agent>: ...}` section) -> the env's
`configs/pixel/env/<env family>.yaml` (its `common` section, then its `<preset>` section) -> CLI
overrides (`model.deter=256`, `env.image_size=32`, `train.batch_size=8`).

Step units: `steps`, `train.prefill`, `train.*_every` count ENV steps (action repeat included);
`train.train_ratio` is gradient steps per env step; `train.replay_capacity` counts agent steps
(one replay entry per agent step).
"""

from __future__ import annotations

import difflib
from dataclasses import dataclass, field
from typing import Literal

from encoders.world_model import WorldModelConfig
from latent_ecl.actor_critic import ActorCriticConfig
from latent_ecl.config import CONFIG_DIR, ConfigError, load, read_yaml

PIXEL_CONFIG_DIR = CONFIG_DIR / "pixel"
PRESETS = ("tiny", "cpu", "small", "paper")
PIXEL_AGENTS = ("dreamer", "ifactor")


@dataclass
class TrainConfig:
    prefill: int = 5000  # env steps of uniformly random actions before the first update
    pretrain: int = 0  # extra gradient steps right after the prefill
    train_ratio: float = 0.125  # gradient steps per env step after the prefill
    batch_size: int = 16
    batch_length: int = 64
    model_lr: float = 1e-4
    model_eps: float = 1e-8
    model_grad_clip: float = 1000.0
    expl_noise: float = 0.0  # Gaussian noise added to the policy's actions while collecting
    replay_capacity: int = 1_000_000  # agent steps
    replay_chunk: int = 1024
    log_every: int = 1000  # env steps
    eval_every: int = 10_000  # env steps; 0 = only at the end
    eval_episodes: int = 5
    ckpt_every: int = 10_000  # env steps
    threads: int = 0  # torch CPU threads; 0 = torch's default


@dataclass
class PixelConfig:
    env_id: str = ""
    agent: Literal["dreamer", "ifactor"] = "ifactor"
    preset: str = "cpu"
    seed: int = 0
    steps: int = 100_000  # env steps
    device: str = "auto"
    env: dict = field(default_factory=dict)  # env keyword arguments
    model: WorldModelConfig = field(default_factory=WorldModelConfig)
    actor_critic: ActorCriticConfig = field(default_factory=ActorCriticConfig)
    train: TrainConfig = field(default_factory=TrainConfig)


def _choice(kind: str, value: str, valid: tuple[str, ...]) -> None:
    if value not in valid:
        close = difflib.get_close_matches(value, valid, n=1)
        hint = f" Did you mean {close[0]!r}?" if close else ""
        raise ConfigError(f"unknown {kind} {value!r}.{hint} Valid {kind}s: {', '.join(valid)}")


def env_family(env_id: str) -> str:
    """`dmc-cheetah_run-video` -> `dmc`; `cartpole-distractor` -> itself."""
    return env_id.split("-")[0] if env_id.startswith(("dmc-", "robodesk-")) else env_id


def load_pixel_config(env_id: str, agent: str, preset: str, overrides: list[str] = (),
                      seed: int | None = None, steps: int | None = None) -> PixelConfig:
    _choice("agent", agent, PIXEL_AGENTS)
    _choice("preset", preset, PRESETS)
    agents = read_yaml(PIXEL_CONFIG_DIR / "agents.yaml")
    preset_layer = read_yaml(PIXEL_CONFIG_DIR / f"{preset}.yaml")
    per_agent = preset_layer.pop("agents", {}) or {}
    layers = [agents.get(agent, {}), preset_layer, per_agent.get(agent, {})]
    env_file = PIXEL_CONFIG_DIR / "env" / f"{env_family(env_id)}.yaml"
    if env_file.exists():
        env_layer = read_yaml(env_file)
        layers += [env_layer.get("common", {}) or {}, env_layer.get(preset, {}) or {}]
    top = {"env_id": env_id, "agent": agent, "preset": preset}
    if seed is not None:
        top["seed"] = seed
    if steps is not None:
        top["steps"] = steps
    cfg = load(PixelConfig, layers + [top], list(overrides))
    for fixed in ("env_id", "agent", "preset"):
        if getattr(cfg, fixed) != top[fixed]:
            raise ConfigError(f"{fixed} is set by the command line flag, not by an override")
    return cfg
