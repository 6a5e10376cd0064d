"""Config sections of ECL's pieces: the factored dynamics model, the mask learner, the reward model
and the pipeline (Steps 1-3 and the ablations). Steps are env steps unless a name says otherwise.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal


@dataclass
class DynamicsConfig:
    # factored: CDL's per-(target, input) extractors and max; relational: objects (variable groups of one
    # layout) and pairwise messages under the same per-variable mask (relational_model.py); mlp, gnn:
    # the dense baselines (no mask)
    kind: Literal["factored", "relational", "mlp", "gnn"] = "factored"
    feature_dims: list[int] = field(default_factory=lambda: [64, 64])  # continuous-input extractors
    head_dims: list[int] = field(default_factory=lambda: [64])  # per-target heads (factored)
    mlp_dims: list[int] = field(default_factory=lambda: [256, 256, 256])  # mlp baseline
    gnn_dim: int = 128  # gnn baseline node/edge width
    gnn_layers: int = 2
    relational_dim: int = 64  # relational: width of the pair messages and of the object update
    lr: float = 1e-3
    # a cosine decay from lr to lr_final over the first lr_decay_updates model updates, then lr_final;
    # lr_decay_updates 0 keeps lr constant
    lr_final: float = 1e-4
    lr_decay_updates: int = 0
    batch_size: int = 128
    pred_steps: int = 2  # multi-step rollout length of the training loss
    drop_action: bool = False  # the masked mode may drop the action too (CDL never does)
    grad_clip: float = 20.0
    logstd_min: float = -10.0
    logstd_max: float = 2.0
    updates_per_step: float = 1.0  # state envs: gradient updates per env step while the model trains
    heldout_fraction: float = 0.1  # state envs: episodes kept out of training (CMI, prediction checks)


@dataclass
class MaskConfig:
    kind: Literal["con", "sco", "cit", "none"] = "con"
    threshold: float = 0.02  # con: CMI edge threshold (nats)
    ema: float = 0.99  # con: EMA factor of the CMI estimate
    every: int = 10  # con: model updates between CMI estimates (0: none; decision=test scores by its own)
    batch: int = 256  # con: held-out transitions per CMI estimate
    # con: how an input is taken away. "drop": out of the max-aggregation (CDL). "permute": shuffled
    # across the batch, its marginal kept (no upward bias on noise targets; costs what the drop costs)
    estimate: Literal["drop", "permute"] = "drop"
    # how the hard mask is decided. threshold: con's CMI >= threshold, sco's sigma > 0.5, cit's tests
    # each at cit_alpha. test: a test calibrated to the estimator's noise (masks/edge_test.py): con and
    # sco keep an edge whose permuted CMI on transitions the model has not trained on is significant at
    # `alpha` after the `correction` over the d x d edges (and >= test_min_cmi); cit corrects its
    # edges' p-values the same way
    decision: Literal["threshold", "test"] = "threshold"
    alpha: float = 0.05  # test: the family's level (holm: family-wise error; bh: false discovery rate)
    correction: Literal["holm", "bh"] = "bh"
    test_draws: int = 4  # test: permutations per transition (the null's spread; >= 2)
    # test: the least CMI (nats) of an edge besides its significance: a model leans on some inputs by
    # 1e-5-1e-4 nats, significant on a large pool (measured on Chemical's root colours)
    test_min_cmi: float = 0.002
    test_every: int = 500  # test, state envs: model updates between tests (con, sco)
    test_samples: int = 5000  # test, state envs: the most held-out transitions per test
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
class PipelineConfig:
    """Steps 1-3 in env steps. State envs start with `init_random_steps` of random actions and step
    `num_envs` envs together; pixel agents start with `train.prefill` random steps and one env."""

    num_envs: int = 8  # envs stepped together; planning is batched over them
    init_random_steps: int = 2000  # Step 1 starts with uniformly random actions
    step1_steps: int = 20000  # env steps of Step 1 (model learning), random ones included
    # Step-1 policy after the random steps: CEM on the prediction gap (state envs) | random | the task
    # policy | the env's scripted contact-seeking policy (Physical; a reference for what data can
    # reveal, never ECL's own collection)
    collection: Literal["random", "pred", "task", "scripted"] = "pred"
    scripted_prob: float = 1.0  # collection=scripted: share of steps it acts; uniform random otherwise
    step2: bool = True  # Step 2 (empowerment-driven model optimisation); off for the baselines
    step2_steps: int = 5000
    empowerment: Literal["gap", "emp"] = "gap"  # pi_e objective: gap KL(causal||dense) | "w/ Emp"
    empowerment_samples: int = 16  # w/ Emp: actions in the marginal of I(s'; a | s)
    step2_horizon: int = 1
    shaping: Literal["cur", "cau", "none"] = "cur"  # Step 3 bonus: curiosity | "w/ Cau" | "w/o Sha"
    curiosity_lambda: float = 1.0
    simultaneous: bool = False  # "w/ Sim": after the random steps run everything at once
    # Step 2 keeps the dynamics network fixed (the paper): Con re-estimates CMI on pi_e's data with it.
    # On Physical that network has not learned the contacts pi_e seeks, so on pi_e's data its estimates
    # fall below zero even for the action edge. True: it keeps learning in Step 2, on pi_e's and Step
    # 1's data half and half.
    step2_train_model: bool = False
    # the data of Step 2's mask statistics: pi_e's alone (the paper), or pi_e's and Step 1's held-out
    # data half and half. pi_e's alone replaces what Step 1 found: with the mask's EMA at 0.99, Step 2's
    # estimates make up ~2/3 of the final mask, and edges pi_e's data does not exercise fade.
    # On Physical neither switch has kept Step 1's mask so far (docs/results/README.md, "Physical").
    step2_mask_data: Literal["pi_e", "all"] = "pi_e"
    step3_train_model: bool = False  # keep training the dynamics model during Step 3

    def trains_model(self, stage: str) -> bool:
        """Whether the dynamics network learns in `stage`: always in Step 1 and "w/ Sim", in Steps 2
        and 3 where switched on."""
        return (stage in ("step1", "sim") or (stage == "step2" and self.step2_train_model)
                or (stage == "step3" and self.step3_train_model))


@dataclass
class LatentConfig:
    """ECL on the latents of a pixel world model."""

    # slot: one variable per stochastic slot (plus h per block); block: one variable per block
    granularity: Literal["slot", "block"] = "slot"
    h_chunk: int = 0  # slot: > 0 cuts each block's GRU state into variables of at most this many values
    policy: Literal["actor_critic", "cem"] = "actor_critic"  # imagination actor-critics | latent MPC
    task_reward: Literal["head", "causal"] = "head"  # r_task: world model's reward head | ECL's reward model
    ecl_ratio: float = 1.0  # ECL updates (model, mask statistics, reward model) per world-model update
    bonus_grad: bool = False  # the actor's dynamics gradient also flows through ECL's rewards in imagination
