"""The valid range of every numeric config key, checked once a config is assembled (before anything
is built or written), so `steps=0`, `dynamics.lr=-1` or `threads=-2` is a one-line error naming the
key instead of a run on NaN losses or a traceback deep in torch.

    check_ranges(cfg)   # ConfigError: "dynamics.lr must be > 0 (a learning rate); got -1.0"

Budgets, counts and sizes are at least 1; periods at least 0 (0: never, e.g. `eval.every`);
learning rates, epsilons and clip norms > 0; rates and probabilities within [0, 1]. `threads` is
at least 0, where 0 keeps torch's default number of threads. A key of a list (`dynamics.feature_dims`)
or mapping (`model.block_kl_scale`) applies its range to each value. Keys without a range (signed
bounds such as `dynamics.logstd_min`) are listed in `UNBOUNDED`; `tests/test_faults.py` checks that
every numeric key of the schema is in one of the two.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from latent_ecl.errors import ConfigError


@dataclass(frozen=True)
class Range:
    low: float | None = None
    high: float | None = None
    low_open: bool = False  # low itself is outside
    high_open: bool = False
    what: str = ""  # why, in the message: "a learning rate"

    def holds(self, value: float) -> bool:
        if not math.isfinite(value):
            return False
        if self.low is not None and (value < self.low or (self.low_open and value == self.low)):
            return False
        return not (self.high is not None and (value > self.high or (self.high_open and value == self.high)))

    def __str__(self) -> str:
        if self.high is None:
            return f"{'>' if self.low_open else '>='} {self.low:g}"
        left, right = "(" if self.low_open else "[", ")" if self.high_open else "]"
        return f"in {left}{self.low:g}, {self.high:g}{right}"


COUNT = Range(1, what="a count or size")
PERIOD = Range(0, what="env steps or updates; 0: never")
NON_NEGATIVE = Range(0)
POSITIVE = Range(0, low_open=True)
LR = Range(0, low_open=True, what="a learning rate")
FRACTION = Range(0, 1)
BELOW_ONE = Range(0, 1, high_open=True)
OPEN_FRACTION = Range(0, 1, low_open=True, high_open=True)
RATE = Range(0, 1, low_open=True)
BINS = Range(2, what="bins")

RANGES: dict[str, Range] = {
    "seed": Range(0),
    "steps": Range(1, what="the env-step budget"),
    "threads": Range(0, what="torch CPU threads; 0: torch's default"),
    "log_every": PERIOD, "ckpt_every": PERIOD,
    "eval.every": PERIOD, "eval.episodes": COUNT, "eval.prediction_transitions": COUNT,
    "eval.ood_scale": POSITIVE, "eval.tolerance": NON_NEGATIVE,
    # the pixel world model
    "model.block_weights": POSITIVE, "model.deter": COUNT, "model.stoch": COUNT, "model.classes": COUNT,
    "model.hidden": COUNT, "model.unimix": BELOW_ONE, "model.cnn_depth": COUNT, "model.cnn_min_res": COUNT,
    "model.vector_units": COUNT, "model.vector_layers": COUNT, "model.mlp_units": COUNT,
    "model.mlp_layers": COUNT, "model.reward_bins": BINS, "model.kl_dyn": NON_NEGATIVE,
    "model.kl_rep": NON_NEGATIVE, "model.free_nats": NON_NEGATIVE, "model.block_kl_scale": NON_NEGATIVE,
    "model.block_free_nats": NON_NEGATIVE, "model.kl_image_coef": NON_NEGATIVE,
    "model.kl_image_decay": BELOW_ONE, "model.image_scale": NON_NEGATIVE, "model.reward_scale": NON_NEGATIVE,
    "model.cont_scale": NON_NEGATIVE,
    "model.info.action_max_scale": NON_NEGATIVE, "model.info.action_min_scale": NON_NEGATIVE,
    "model.info.reward_min_scale": NON_NEGATIVE, "model.info.irrelevant_recon_scale": NON_NEGATIVE,
    "model.info.irrelevant_recon_fraction": RATE, "model.info.redundancy_scale": NON_NEGATIVE,
    "model.info.units": COUNT, "model.info.layers": COUNT,
    "model.parent_l1": NON_NEGATIVE, "model.info.relevance_horizon": Range(1, what="env steps"),
    "model.info.relevance_discount": FRACTION, "model.info.relevance_scale": NON_NEGATIVE,
    "model.info.reward_rollout": Range(0, what="imagined steps; 0: off"),
    "model.info.reward_rollout_scale": NON_NEGATIVE,
    # the imagination actor-critic
    "actor_critic.horizon": COUNT, "actor_critic.starts": Range(0, what="start states; 0: all"),
    "actor_critic.discount": RATE, "actor_critic.lam": FRACTION, "actor_critic.entropy": NON_NEGATIVE,
    "actor_critic.units": COUNT, "actor_critic.layers": COUNT, "actor_critic.bins": BINS,
    "actor_critic.min_std": POSITIVE, "actor_critic.max_std": POSITIVE, "actor_critic.actor_lr": LR,
    "actor_critic.critic_lr": LR, "actor_critic.eps": POSITIVE, "actor_critic.grad_clip": POSITIVE,
    "actor_critic.slow_critic_rate": RATE, "actor_critic.slow_critic_reg": NON_NEGATIVE,
    "actor_critic.retnorm_rate": RATE, "actor_critic.retnorm_limit": POSITIVE,
    # world-model optimisation and the replay
    "train.prefill": PERIOD, "train.pretrain": Range(0, what="gradient steps"),
    "train.train_ratio": Range(0, low_open=True, what="gradient steps per env step"),
    "train.batch_size": Range(1, what="a batch size"), "train.batch_length": COUNT, "train.model_lr": LR,
    "train.model_eps": POSITIVE, "train.model_grad_clip": POSITIVE, "train.expl_noise": NON_NEGATIVE,
    "train.replay_capacity": COUNT, "train.replay_chunk": COUNT,
    # ECL's dynamics, mask, reward model, planner and pipeline
    "dynamics.feature_dims": COUNT, "dynamics.head_dims": COUNT, "dynamics.mlp_dims": COUNT,
    "dynamics.gnn_dim": COUNT, "dynamics.gnn_layers": COUNT, "dynamics.relational_dim": COUNT,
    "dynamics.lr": LR, "dynamics.lr_final": LR,
    "dynamics.lr_decay_updates": Range(0, what="updates; 0: a constant lr"),
    "dynamics.batch_size": Range(1, what="a batch size"), "dynamics.pred_steps": COUNT,
    "dynamics.grad_clip": POSITIVE,
    "dynamics.updates_per_step": Range(0, low_open=True, what="gradient updates per env step"),
    "dynamics.heldout_fraction": BELOW_ONE,
    "mask.threshold": NON_NEGATIVE, "mask.ema": BELOW_ONE,
    "mask.every": Range(0, what="model updates; 0: no CMI estimates (the edge test's alone)"),
    "mask.alpha": OPEN_FRACTION, "mask.test_draws": Range(2, what="permutation draws"),
    "mask.test_min_cmi": NON_NEGATIVE, "mask.test_every": COUNT,
    "mask.test_samples": Range(2, what="transitions"),
    "mask.batch": Range(1, what="a batch size"), "mask.sco_l1": NON_NEGATIVE, "mask.sco_warmup": PERIOD,
    "mask.sco_init_prob": OPEN_FRACTION, "mask.sco_action_init_prob": OPEN_FRACTION, "mask.sco_lr": LR,
    "mask.cit_alpha": OPEN_FRACTION, "mask.cit_max_depth": NON_NEGATIVE, "mask.cit_max_subsets": COUNT,
    "mask.cit_bins": BINS, "mask.cit_every": COUNT, "mask.cit_samples": COUNT,
    "reward.hidden": COUNT, "reward.lr": LR, "reward.batch_size": Range(1, what="a batch size"),
    "reward.updates_per_step": Range(0, low_open=True, what="gradient updates per env step"),
    "planner.candidates": COUNT, "planner.iterations": COUNT, "planner.top": COUNT, "planner.horizon": COUNT,
    "planner.action_noise": NON_NEGATIVE, "planner.eps": FRACTION, "planner.std_scale": POSITIVE,
    "pipeline.num_envs": COUNT, "pipeline.init_random_steps": PERIOD, "pipeline.step1_steps": PERIOD,
    "pipeline.scripted_prob": FRACTION, "pipeline.step2_steps": PERIOD, "pipeline.empowerment_samples": COUNT,
    "pipeline.step2_horizon": COUNT, "pipeline.curiosity_lambda": NON_NEGATIVE,
    "latent.h_chunk": Range(0, what="values per variable; 0: one variable per block"),
    "latent.ecl_ratio": Range(0, low_open=True, what="ECL updates per world-model update"),
}

# keys whose every value is valid (signed log-std bounds), or whose values are not numbers
# (model.block_parents: lists of block names, checked against the layout's blocks)
UNBOUNDED = ("model.info.min_log_std", "dynamics.logstd_min", "dynamics.logstd_max", "model.block_parents")

# pairs that must be ordered: (smaller key, larger key)
ORDERED = (("planner.top", "planner.candidates"), ("actor_critic.min_std", "actor_critic.max_std"),
           ("dynamics.logstd_min", "dynamics.logstd_max"))


def _value(data: dict[str, Any], key: str) -> Any:
    for part in key.split("."):
        if not isinstance(data, dict) or part not in data:
            return None
        data = data[part]
    return data


def _numbers(value: Any) -> list[tuple[str, float]]:
    """(suffix, number) of a value, a list or a mapping of values."""
    def number(v: Any) -> bool:
        return isinstance(v, (int, float)) and not isinstance(v, bool)
    if number(value):
        return [("", value)]
    if isinstance(value, (list, tuple)):
        return [(f"[{i}]", v) for i, v in enumerate(value) if number(v)]
    if isinstance(value, dict):
        return [(f".{k}", v) for k, v in value.items() if number(v)]
    return []


def check_ranges(data: dict[str, Any]) -> None:
    """ConfigError naming the first key of `data` (a config as a nested dict) outside its range."""
    for key, valid in RANGES.items():
        for suffix, number in _numbers(_value(data, key)):
            if not valid.holds(float(number)):
                why = f" ({valid.what})" if valid.what else ""
                raise ConfigError(f"{key}{suffix} must be {valid}{why}; got {number!r}")
    for small, large in ORDERED:
        a, b = _value(data, small), _value(data, large)
        if isinstance(a, (int, float)) and isinstance(b, (int, float)) and a > b:
            raise ConfigError(f"{small} ({a!r}) must not exceed {large} ({b!r})")
