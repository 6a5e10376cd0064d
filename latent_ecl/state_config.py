"""Typed config of the state-env agents (ECL, CDL, REG, MLP, GNN) and how it is assembled.

Layers, later wins: dataclass defaults -> `configs/state/<preset>.yaml` -> the env family's
`configs/state/env/<family>.yaml` (its `common` section, then its `<preset>` section) -> the
agent's entry in `configs/state/agents.yaml` -> CLI overrides (`model.lr=3e-4`, `env.num_objects=10`).
Steps are env steps unless a name says otherwise (`*_updates` count gradient updates).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from latent_ecl.config import CONFIG_DIR, ConfigError, load, read_yaml

STATE_CONFIG_DIR = CONFIG_DIR / "state"
PRESETS = ("cpu", "paper")


@dataclass
class ModelConfig:
    kind: Literal["factored", "mlp", "gnn"] = "factored"
    feature_dims: list[int] = field(default_factory=lambda: [64, 64])  # continuous-input extractors
    head_dims: list[int] = field(default_factory=lambda: [64])  # per-target heads (factored)
    mlp_dims: list[int] = field(default_factory=lambda: [256, 256, 256])  # mlp baseline
    gnn_dim: int = 128  # gnn baseline node/edge width
    gnn_layers: int = 2
    lr: float = 1e-3
    batch_size: int = 128
    pred_steps: int = 2  # multi-step rollout length of the training loss
    grad_clip: float = 20.0
    logstd_min: float = -10.0
    logstd_max: float = 2.0
    updates_per_step: float = 1.0  # gradient updates per env step while the model trains
    heldout_fraction: float = 0.1  # episodes kept out of training (CMI, prediction checks)


@dataclass
class MaskConfig:
    kind: Literal["con", "sco", "cit", "none"] = "con"
    threshold: float = 0.02  # con: CMI edge threshold (nats)
    ema: float = 0.99  # con: EMA factor of the CMI estimate
    every: int = 10  # con: model updates between CMI estimates
    batch: int = 256  # con: held-out transitions per CMI estimate
    sco_l1: float = 0.02  # sco: lambda_M, a threshold in nats under the score-function gradient
    sco_warmup: int = 2000  # sco: model updates before the L1 penalty switches on
    sco_init_prob: float = 0.7
    sco_action_init_prob: float = 0.9
    sco_lr: float = 0.05  # Adam on the edge logits
    cit_alpha: float = 0.001  # ~250-400 tests per round on Chemical: 0.01 admits a few edges by chance
    cit_max_depth: int = 2
    cit_max_subsets: int = 8
    cit_method: Literal["auto", "gsq", "chisq", "fisherz", "kci"] = "auto"
    cit_bins: int = 5
    cit_every: int = 5000  # model updates between test rounds
    cit_samples: int = 5000  # transitions per test round


@dataclass
class RewardConfig:
    hidden: list[int] = field(default_factory=lambda: [64, 64])
    lr: float = 1e-3
    batch_size: int = 128
    loss: Literal["l1", "mse"] = "mse"
    updates_per_step: float = 0.25


@dataclass
class PlannerConfig:
    candidates: int = 64
    iterations: int = 5
    top: int = 32
    horizon: int = 3
    action_noise: float = 0.03  # continuous: Gaussian noise on the executed action
    eps: float = 0.05  # discrete: probability of a uniformly random action
    std_scale: float = 1.0  # continuous: initial std of the sampling distribution


@dataclass
class PipelineConfig:
    num_envs: int = 8  # envs stepped together; planning is batched over them
    init_random_steps: int = 2000  # Step 1 starts with uniformly random actions
    step1_steps: int = 20000  # env steps of Step 1 (model learning), random ones included
    collection: Literal["random", "gap"] = "gap"  # Step-1 policy after the random steps
    collection_eps: float = 0.3  # share of random actions while collecting with the gap reward
    step2: bool = True  # Step 2 (empowerment-driven model optimisation); off for the baselines
    step2_steps: int = 5000
    empowerment: Literal["gap", "emp"] = "gap"  # pi_e objective: gap KL(causal||dense) | "w/ Emp"
    empowerment_samples: int = 16  # w/ Emp: actions in the marginal of I(s'; a | s)
    step2_horizon: int = 1
    shaping: Literal["cur", "cau", "none"] = "cur"  # Step 3 bonus: curiosity | "w/ Cau" | "w/o Sha"
    curiosity_lambda: float = 1.0
    simultaneous: bool = False  # "w/ Sim": after the random steps run everything at once
    step3_train_model: bool = False  # keep training the dynamics model during Step 3


@dataclass
class EvalConfig:
    prediction_transitions: int = 2000  # fresh random-policy transitions for prediction accuracy
    ood_scale: float = 5.0
    tolerance: float = 0.05  # continuous prediction counts as right within this absolute error


@dataclass
class StateConfig:
    env_id: str = ""
    agent: str = "ecl-con"
    preset: str = "cpu"
    seed: int = 0
    steps: int = 30000
    device: str = "auto"
    torch_threads: int = 0  # 0: torch's default
    log_every: int = 1000
    ckpt_every: int = 10000
    env: dict = field(default_factory=dict)
    model: ModelConfig = field(default_factory=ModelConfig)
    mask: MaskConfig = field(default_factory=MaskConfig)
    reward: RewardConfig = field(default_factory=RewardConfig)
    planner: PlannerConfig = field(default_factory=PlannerConfig)
    pipeline: PipelineConfig = field(default_factory=PipelineConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)


def env_family(env_id: str) -> str:
    return env_id.split("-")[0]


def agent_layers() -> dict:
    return read_yaml(STATE_CONFIG_DIR / "agents.yaml")


def build_config(env_id: str, agent: str, preset: str, seed: int, steps: int | None,
                 overrides: list[str]) -> StateConfig:
    if preset not in PRESETS:
        raise ConfigError(f"unknown preset {preset!r} for state agents; valid: {', '.join(PRESETS)}")
    agents = agent_layers()
    if agent not in agents:
        raise ConfigError(f"unknown state agent {agent!r}; valid: {', '.join(agents)}")
    layers = [read_yaml(STATE_CONFIG_DIR / f"{preset}.yaml")]
    family_file = STATE_CONFIG_DIR / "env" / f"{env_family(env_id)}.yaml"
    if family_file.exists():
        family = read_yaml(family_file)
        layers += [family.get("common") or {}, family.get(preset) or {}]
    layers.append(agents[agent] or {})
    run = {"env_id": env_id, "agent": agent, "preset": preset, "seed": seed}
    if steps is not None:
        run["steps"] = steps
    layers.append(run)
    return load(StateConfig, layers, overrides)
