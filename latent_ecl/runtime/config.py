"""The one config schema of every agent, and the one loader that assembles it.

A run's config is a `Config`: run-level keys (env, agent, seed, budget, logging) plus sections.
Which sections an agent uses is declared in its registry entry (`latent_ecl.agents.registry`):

    env           env keyword arguments (checked by the env itself)      every agent
    eval          evaluation episodes and prediction checks               every agent
    model         the pixel world model (encoders.world_model)            pixel agents
    actor_critic  the imagination actor-critic                            pixel agents
    train         world-model optimisation and the replay                 pixel agents
    dynamics      ECL's factored dynamics model (or a dense baseline)     ECL agents and state baselines
    mask          the mask learner: con | sco | cit                       ECL agents and state baselines
    reward        ECL's reward model on the causal state abstraction      ECL agents and state baselines
    planner       CEM                                                     ECL agents and state baselines
    pipeline      Steps 1-3, collection, shaping, the ablations           ECL agents and state baselines
    latent        ECL on world-model latents (variables, policies)        pixel ECL agents

Layers, later wins: the dataclass defaults -> the agent's layer (registry) ->
`configs/<family>/<preset>.yaml` -> that file's `agents: {<name>: ...}` sections the agent reads ->
`configs/<family>/env/<env family>.yaml` (its `common` section, then its `<preset>` section) ->
the command line (`--seed`, `--steps`, then dotted overrides such as `model.deter=256`).
A preset file may say `extends: <base preset>`: the base's layers then come before its own, at each
level (`published` is `cpu` plus the published Chemical benchmark's setting).

Step units: `steps`, `log_every`, `ckpt_every`, `eval.every`, `train.prefill` and the pipeline's
stage lengths count ENV steps (action repeat included); `train.train_ratio` and
`dynamics.updates_per_step` count gradient updates per env step; `train.replay_capacity` counts
agent steps (one replay entry per agent step).
"""

from __future__ import annotations

import difflib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from encoders.world_model import WorldModelConfig
from latent_ecl.ecl.config import DynamicsConfig, LatentConfig, MaskConfig, PipelineConfig, RewardConfig
from latent_ecl.errors import ConfigError
from latent_ecl.policies.actor_critic import ActorCriticConfig
from latent_ecl.policies.cem import PlannerConfig
from latent_ecl.runtime.ranges import check_ranges
from latent_ecl.runtime.typed_config import from_dict, load, parse_overrides, read_yaml, to_dict

CONFIG_DIR = Path(__file__).resolve().parents[1] / "configs"
FAMILIES = ("state", "pixels")
# the agent family an env kind takes: world-model agents learn latents of frames and of vectors alike
ENV_KIND_FAMILIES = {"pixels": "pixels", "vector": "pixels", "state": "state"}
PRESETS = ("tiny", "cpu", "small", "paper")  # the budgets of both families
RUN_KEYS = ("env_id", "agent", "family", "preset", "seed", "steps", "device", "threads", "deterministic",
            "log_every", "ckpt_every")
FIXED_KEYS = ("env_id", "agent", "family", "preset")  # set by command-line flags, never by overrides
COMMON_SECTIONS = ("env", "eval")


@dataclass
class TrainConfig:
    """World-model optimisation and the replay of the pixel agents."""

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
    # torch.compile (inductor) of the world model's filter and the actor-critic's rollout in the
    # update: 1.6-1.9x faster world-model steps measured on a 2-core CPU; the first compile of a
    # config takes minutes, then inductor's disk cache serves later runs and resumes (encoders/compile.py)
    compile: bool = False
    # the world model's and the actor-critics' arithmetic: fp32 | bf16 (autocast; Ampere GPUs and
    # later) | fp16 (autocast with loss scaling; older GPUs). ECL's model, masks and objectives stay
    # fp32 in every setting (runtime/device.py: exact_fp32)
    precision: Literal["fp32", "bf16", "fp16"] = "fp32"


@dataclass
class EvalConfig:
    every: int = 0  # env steps between evaluations during training; 0 = none during training
    episodes: int = 5  # episodes of each evaluation during training
    prediction_transitions: int = 2000  # state envs: fresh random-policy transitions for prediction accuracy
    ood_scale: float = 5.0  # state envs: scale of the spurious variables in the OOD prediction check
    tolerance: float = 0.05  # continuous prediction counts as right within this absolute error


@dataclass
class Config:
    env_id: str = ""
    agent: str = ""
    family: str = ""  # "state" | "pixels": the kind of env, hence of the agent's inputs
    preset: str = "cpu"
    seed: int = 0
    steps: int = 100_000  # env steps
    device: str = "auto"
    threads: int = 0  # torch CPU threads; 0 = torch's default
    # torch's deterministic algorithms and no TF32 or cudnn autotuning: on a GPU a resume then repeats
    # a straight run exactly (CPU runs are deterministic either way), at some speed
    deterministic: bool = False
    log_every: int = 1000  # env steps
    ckpt_every: int = 10_000  # env steps
    env: dict = field(default_factory=dict)
    eval: EvalConfig = field(default_factory=EvalConfig)
    model: WorldModelConfig = field(default_factory=WorldModelConfig)
    actor_critic: ActorCriticConfig = field(default_factory=ActorCriticConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    dynamics: DynamicsConfig = field(default_factory=DynamicsConfig)
    mask: MaskConfig = field(default_factory=MaskConfig)
    reward: RewardConfig = field(default_factory=RewardConfig)
    planner: PlannerConfig = field(default_factory=PlannerConfig)
    pipeline: PipelineConfig = field(default_factory=PipelineConfig)
    latent: LatentConfig = field(default_factory=LatentConfig)


SECTIONS = tuple(k for k in to_dict(Config()) if k not in RUN_KEYS)


def presets(family: str) -> tuple[str, ...]:
    """The presets of `family`: the shared budgets (PRESETS), then its own files (`state/published.yaml`)."""
    extra = sorted(f.stem for f in (CONFIG_DIR / family).glob("*.yaml") if f.stem not in PRESETS)
    return PRESETS + tuple(extra)


def preset_help() -> str:
    """The `--preset` help of the commands: each family's presets, named by the env kinds it takes."""
    kinds = {family: " and ".join(k for k, f in ENV_KIND_FAMILIES.items() if f == family)
             for family in FAMILIES}
    return "; ".join(f"{kinds[family]} envs: {' | '.join(presets(family))}" for family in FAMILIES)


def agent_family(env_kind: str) -> str:
    """The agent family ("state" | "pixels") of an env kind ("state" | "pixels" | "vector")."""
    if env_kind not in ENV_KIND_FAMILIES:
        raise ConfigError(f"unknown env kind {env_kind!r}; valid: {', '.join(ENV_KIND_FAMILIES)}")
    return ENV_KIND_FAMILIES[env_kind]


def env_family(env_id: str) -> str:
    """`dmc-cheetah_run-video` -> `dmc`; `chemical-chain` -> `chemical`."""
    return env_id.split("-")[0]


def _choice(kind: str, value: str, valid: tuple[str, ...]) -> None:
    if value not in valid:
        close = difflib.get_close_matches(value, valid, n=1)
        hint = f" Did you mean {close[0]!r}?" if close else ""
        raise ConfigError(f"unknown {kind} {value!r}.{hint} Valid {kind}s: {', '.join(valid)}")


def _check_sections(layer: dict[str, Any], sections: tuple[str, ...], agent: str, family: str,
                    where: str) -> None:
    for key in layer:
        if key in SECTIONS and key not in sections:
            used = ", ".join(sections)
            raise ConfigError(f"{where}: config section {key!r} does not apply to agent {agent!r} on "
                              f"{family} envs (its sections: {used})")


def load_config(agent: str, family: str, sections: tuple[str, ...], agent_layer: dict[str, Any],
                preset_sections: tuple[str, ...], env_id: str, preset: str, overrides: list[str] = (),
                seed: int | None = None, steps: int | None = None) -> Config:
    """Assemble the config of `agent` (its registry data: sections, layer, preset sections)."""
    _choice("preset", preset, presets(family))
    family_dir = CONFIG_DIR / family
    chain = _preset_chain(family_dir, preset, env_id)
    layers = [agent_layer]
    for _, preset_layer in chain:
        per_agent = preset_layer.pop("agents", {}) or {}
        layers += [preset_layer] + [per_agent.get(k) or {} for k in preset_sections]
    env_file = family_dir / "env" / f"{env_family(env_id)}.yaml"
    if env_file.exists():
        env_layer = read_yaml(env_file)
        layers += [env_layer.get(name) or {} for name in ("common",) + tuple(name for name, _ in chain)]
    top: dict[str, Any] = {"env_id": env_id, "agent": agent, "family": family, "preset": preset}
    if seed is not None:
        top["seed"] = seed
    if steps is not None:
        top["steps"] = steps
    _check_sections(parse_overrides(Config, list(overrides)), sections + COMMON_SECTIONS, agent, family,
                    "override")
    cfg = load(Config, layers + [top], list(overrides))
    # `env.KEY: null` in a layer (or `env.KEY=null` on the command line) unsets a keyword an earlier
    # layer set, so the env's own default applies (e.g. a preset's image_size on a vector env)
    cfg.env = {k: v for k, v in cfg.env.items() if v is not None}
    for fixed in FIXED_KEYS:
        if getattr(cfg, fixed) != top[fixed]:
            raise ConfigError(f"{fixed} is set by the command line flag, not by an override")
    check_ranges(to_dict(cfg))
    return cfg


def _preset_chain(family_dir: Path, preset: str, env_id: str) -> list[tuple[str, dict[str, Any]]]:
    """`preset`'s file and the files it `extends`, base first, each as (name, layer).

    A preset may name the env families it is made for (`env_families: [chemical]`); any other env is
    refused rather than given a setting tuned for another benchmark."""
    chain: list[tuple[str, dict[str, Any]]] = []
    name: str | None = preset
    while name is not None:
        if name in (n for n, _ in chain):
            raise ConfigError(f"preset {preset!r}: 'extends' loops back to {name!r}")
        layer = read_yaml(family_dir / f"{name}.yaml")
        base, families = layer.pop("extends", None), layer.pop("env_families", None)
        if families and env_family(env_id) not in families:
            raise ConfigError(f"preset {name!r} is made for {', '.join(families)} envs, not {env_id!r}; "
                              f"use one of the budgets: {', '.join(PRESETS)}")
        chain.insert(0, (name, layer))
        name = base
    return chain


def config_dict(cfg: Config, sections: tuple[str, ...]) -> dict[str, Any]:
    """The run-level keys and the agent's sections: what `config.yaml` holds."""
    data = to_dict(cfg)
    keep = set(RUN_KEYS) | set(sections) | set(COMMON_SECTIONS)
    return {k: v for k, v in data.items() if k in keep}


def config_from_dict(data: dict[str, Any]) -> Config:
    """A stored `config.yaml` back to a `Config` (sections it lacks take their defaults)."""
    return from_dict(Config, data)
