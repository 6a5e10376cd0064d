"""Env ids -> factories. `make` validates the id and keyword arguments before building anything."""

from __future__ import annotations

import difflib
import importlib
import inspect
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym

from envs.errors import EnvArgumentError, EnvError, UnknownEnvError


@dataclass(frozen=True)
class EnvSpec:
    id: str
    kind: str  # "pixels" | "vector" (observations a world model learns latents of) | "state"
    entry_point: str  # "module:callable"; the callable takes seed=..., fixed kwargs, user kwargs
    fixed_kwargs: dict[str, Any] = field(default_factory=dict)
    doc: str = ""


_REGISTRY: dict[str, EnvSpec] = {}

DMC_TASKS = ("cheetah_run", "walker_walk", "reacher_easy")
DMC_VARIANTS = ("noiseless", "video", "video_noisy_sensor", "video_camera_jitter")
CHEMICAL_GRAPHS = ("chain", "collider", "full", "random")
MANIPULATION_TASKS = ("reach", "pick", "stack")


def register(spec: EnvSpec) -> None:
    if spec.id in _REGISTRY:
        raise ValueError(f"env id {spec.id!r} registered twice")
    _REGISTRY[spec.id] = spec


def _register_builtin() -> None:
    register(EnvSpec("cartpole-distractor", "pixels", "envs.cartpole_distractor:CartpoleDistractorEnv",
                     doc="agent cart-pole + uncontrollable cart-pole + action-driven light (IFactor)"))
    for task in DMC_TASKS:
        domain, task_name = task.split("_", 1)
        for variant in DMC_VARIANTS:
            register(EnvSpec(f"dmc-{task}-{variant}", "pixels", "envs.dmc:DMCVideoEnv",
                             {"domain": domain, "task": task_name, "variant": variant},
                             doc=f"dm_control {domain}-{task_name}, {variant} background (DBC)"))
    register(EnvSpec("robodesk-tv_green_hue", "pixels", "envs.robodesk:TVDeskEnv",
                     doc="arm, desk, TV playing video, green button (Denoised MDP tv_green_hue)"))
    for graph in CHEMICAL_GRAPHS:
        register(EnvSpec(f"chemical-{graph}", "state", "envs.chemical:ChemicalEnv", {"graph_type": graph},
                         doc=f"Chemical colour-change, {graph} graph (Ke et al. 2021)"))
    register(EnvSpec("blocks-synthetic", "vector", "envs.blocks_synthetic:BlockWorldEnv",
                     doc="four latent blocks ar/an/nr/nn through an invertible nonlinear mixing (IFactor)"))
    register(EnvSpec("physical", "state", "envs.physical:PhysicalEnv",
                     doc="weighted block pushing on a 5x5 grid (Ke et al. 2021)"))
    for task in MANIPULATION_TASKS:
        register(EnvSpec(f"manipulation-{task}", "state", "envs.manipulation:ManipulationEnv",
                         {"task": task}, doc=f"robosuite causal manipulation, {task} (CDL)"))


def list_envs(kind: str | None = None) -> list[str]:
    """All registered ids, optionally only those of one kind (`pixels`, `vector` or `state`)."""
    return sorted(i for i, s in _REGISTRY.items() if kind is None or s.kind == kind)


def spec(env_id: str) -> EnvSpec:
    if env_id not in _REGISTRY:
        close = difflib.get_close_matches(env_id, list(_REGISTRY), n=3, cutoff=0.4)
        hint = f" Did you mean {', '.join(close)}?" if close else ""
        raise UnknownEnvError(f"unknown env id {env_id!r}.{hint} Valid ids: {', '.join(list_envs())}")
    return _REGISTRY[env_id]


def _resolve(entry_point: str):
    module, name = entry_point.split(":")
    return getattr(importlib.import_module(module), name)


def valid_kwargs(env_id: str) -> list[str]:
    """User-settable keyword arguments of an id (its fixed ones excluded)."""
    s = spec(env_id)
    params = inspect.signature(_resolve(s.entry_point)).parameters
    return sorted(p for p, v in params.items()
                  if p not in s.fixed_kwargs and p != "self" and v.kind is not v.VAR_KEYWORD)


def make(env_id: str, seed: int | None = None, **kwargs: Any) -> gym.Env:
    """Build env `env_id`. `seed` seeds every random source of the env (physics, distractors,
    video, jitter); the first `reset()` without a seed uses it."""
    s = spec(env_id)
    allowed = valid_kwargs(env_id)
    unknown = [k for k in kwargs if k not in allowed or k == "seed"]
    if unknown:
        hints = []
        for k in unknown:
            close = difflib.get_close_matches(k, allowed, n=1)
            hints.append(f"{k!r}" + (f" (did you mean {close[0]!r}?)" if close else ""))
        raise EnvArgumentError(f"unknown keyword argument(s) for {env_id!r}: {', '.join(hints)}. "
                               f"Valid: {', '.join(a for a in allowed if a != 'seed') or 'none'}")
    try:
        env = _resolve(s.entry_point)(seed=seed, **s.fixed_kwargs, **kwargs)
    except EnvError:
        raise
    except (ValueError, TypeError) as e:  # a value the env's constructor refuses
        raise EnvArgumentError(f"{env_id}: {e}") from e
    env.spec_id = env_id  # plain attribute: the registry id this env was made from
    return env


def factory(env_id: str) -> Callable[..., gym.Env]:
    """make_env(seed=None, **kwargs) for `env_id`, which is checked now; the factory carries
    `env_id` and `kind` ("pixels" | "vector" | "state"). This is what training and evaluation take."""
    kind = spec(env_id).kind

    def make_env(seed: int | None = None, **kwargs: Any) -> gym.Env:
        return make(env_id, seed=seed, **kwargs)

    make_env.env_id, make_env.kind = env_id, kind
    return make_env


_register_builtin()
