"""`ECLCore`: ECL's learned pieces on a set of variables, with no encoder and no policy.

- the dynamics model p(s'^i | M_i ⊙ (s, a)) with dense (`full`), `masked` and `causal` modes
  (`FactoredDynamics`), or a dense baseline without a mask (`MLPDynamics`, `GNNDynamics`);
- the mask learner (`con`, `sco` or `cit`, behind one interface);
- the reward model r(s', a [, goal]) on the causal state abstraction phi_c(s | M).

It sees only a `Variables` description, an action `Variable` and tensors in the padded encoding
(`encoders.variables`), so the state agent (identity encoder) and the latent ECL agent (world-model
latents) share it unchanged. Policies read it through `latent_ecl.ecl.objectives`.

Shape legend: B batch, T rollout steps, d variables, P padded width, A action width, G goal width.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from encoders.variables import Variable, Variables
from latent_ecl.ecl import distributions as D
from latent_ecl.ecl.abstraction import state_abstraction
from latent_ecl.ecl.baselines import GNNDynamics, MLPDynamics
from latent_ecl.ecl.config import DynamicsConfig, MaskConfig, RewardConfig
from latent_ecl.ecl.factored_model import FactoredDynamics
from latent_ecl.ecl.masks import CitMask, ConMask, MaskLearner, ScoMask
from latent_ecl.ecl.masks.edge_test import EdgeTestSettings, check_decision
from latent_ecl.ecl.relational_model import RelationalDynamics
from latent_ecl.ecl.reward_model import RewardModel, reward_loss
from latent_ecl.runtime.device import to_device


@dataclass
class GoalSpec:
    """How the env's task goal (info["goal"]) reaches the reward model."""

    mode: str = "none"  # "none" | "aligned" (one class per categorical variable) | "vector"
    width: int = 0  # raw goal length


def goal_spec_from(goal: np.ndarray | None, variables: Variables) -> GoalSpec:
    if goal is None:
        return GoalSpec()
    g = np.asarray(goal).reshape(-1)
    cat = variables.categorical_indices
    aligned = (len(g) == len(cat) and len(cat) > 0 and np.all(g == np.round(g))
               and np.all((g >= 0) & (g < variables.classes[cat])))
    return GoalSpec("aligned" if aligned else "vector", len(g))


def model_lr(cfg: DynamicsConfig, updates: int) -> float:
    """The model's learning rate after `updates` model updates: cosine from lr to lr_final over
    lr_decay_updates, then lr_final (constant lr when lr_decay_updates is 0). A function of the
    checkpointed update count, so a resumed run continues the same schedule."""
    if cfg.lr_decay_updates <= 0:
        return cfg.lr
    progress = min(updates / cfg.lr_decay_updates, 1.0)
    return cfg.lr_final + 0.5 * (cfg.lr - cfg.lr_final) * (1.0 + math.cos(math.pi * progress))


def _dynamics(cfg: DynamicsConfig, variables: Variables, action: Variable):
    if cfg.kind == "factored":
        return FactoredDynamics(variables, action, cfg.feature_dims, cfg.head_dims, cfg.logstd_min,
                                cfg.logstd_max, cfg.drop_action)
    if cfg.kind == "relational":
        return RelationalDynamics(variables, action, cfg.relational_dim, cfg.logstd_min, cfg.logstd_max,
                                  cfg.drop_action)
    if cfg.kind == "mlp":
        return MLPDynamics(variables, action, cfg.mlp_dims, cfg.logstd_min, cfg.logstd_max)
    return GNNDynamics(variables, action, cfg.gnn_dim, cfg.gnn_layers, cfg.logstd_min, cfg.logstd_max)


def edge_test_settings(cfg: MaskConfig) -> EdgeTestSettings | None:
    """The edge test of `mask.decision=test` (None for the threshold); a clear error for bad settings."""
    check_decision(cfg.decision, cfg.correction, cfg.alpha, cfg.test_draws)
    if cfg.decision != "test":
        return None
    return EdgeTestSettings(cfg.alpha, cfg.correction, cfg.test_draws, cfg.test_min_cmi, cfg.test_every,
                            cfg.test_samples)


def _mask_learner(cfg: MaskConfig, variables: Variables, action: Variable, device) -> MaskLearner:
    d = len(variables)
    test = edge_test_settings(cfg)
    learners = {
        "con": lambda: ConMask(d, cfg.threshold, cfg.ema, cfg.every, cfg.batch, device, cfg.estimate, test),
        "sco": lambda: ScoMask(d, cfg.sco_l1, cfg.sco_warmup, cfg.sco_init_prob, cfg.sco_action_init_prob,
                               device, test),
        "cit": lambda: CitMask(variables, action, cfg.cit_alpha, cfg.cit_max_depth, cfg.cit_max_subsets,
                               cfg.cit_method, cfg.cit_bins, cfg.cit_every, cfg.cit_samples, device,
                               test),
    }
    if cfg.kind not in learners:
        raise ValueError(f"mask kind {cfg.kind!r} needs a factored model; valid: {', '.join(learners)}")
    return learners[cfg.kind]()


class ECLCore:
    def __init__(self, variables: Variables, action: Variable, dynamics: DynamicsConfig, mask: MaskConfig,
                 reward: RewardConfig, goal: GoalSpec | None = None, device: torch.device | str = "cpu"):
        self.variables, self.action = variables, action
        self.goal = goal or GoalSpec()
        self.dynamics_cfg, self.reward_cfg = dynamics, reward
        self.device = torch.device(device)
        if dynamics.lr_decay_updates < 0 or not dynamics.lr_final > 0:
            raise ValueError("dynamics.lr_decay_updates must be >= 0 (0: constant lr) and dynamics.lr_final "
                             f"> 0; got {dynamics.lr_decay_updates} and {dynamics.lr_final}")
        self.d = d = len(variables)
        self.model = _dynamics(dynamics, variables, action).to(self.device)
        self.masks = _mask_learner(mask, variables, action, self.device) if self.model.has_mask else None
        self.model_opt = torch.optim.Adam(self.model.parameters(), lr=dynamics.lr)
        mask_params = self.masks.parameters() if self.masks is not None else []
        self.mask_opt = torch.optim.Adam(mask_params, lr=mask.sco_lr) if mask_params else None
        self.reward_model = RewardModel(d, variables.width, action.width, reward.hidden, self.goal.mode,
                                        self.goal.width).to(self.device)
        self.reward_opt = torch.optim.Adam(self.reward_model.parameters(), lr=reward.lr)
        self.model_updates = 0
        self.reward_updates = 0
        self._goal_cat = torch.as_tensor(variables.categorical_indices, device=self.device)

    # -- masks -------------------------------------------------------------------------------------
    def mask(self) -> Tensor | None:
        """bool (d, d+1) [target, input], last column the action; None for a dense baseline."""
        return self.masks.mask() if self.masks is not None else None

    def scores(self) -> Tensor | None:
        return self.masks.scores() if self.masks is not None else None

    def abstraction(self) -> Tensor:
        """bool (d,): the causal state abstraction (every variable without a mask)."""
        m = self.mask()
        return torch.ones(self.d, dtype=torch.bool, device=self.device) if m is None else state_abstraction(m)

    def encode_goal(self, goal) -> Tensor | None:
        """(..., G) raw goal -> (..., d, P) aligned encoding or (..., G) float; None without a goal."""
        if self.goal.mode == "none" or goal is None:
            return None
        g = to_device(goal, self.device, torch.float32)
        if self.goal.mode == "vector":
            return g
        out = g.new_zeros(*g.shape[:-1], self.d, self.variables.width)
        out[..., self._goal_cat, :] = F.one_hot(g.round().long(), self.variables.width).float()
        return out

    # -- updates -----------------------------------------------------------------------------------
    def update_model(self, xs: Tensor, actions: Tensor, train_model: bool = True) -> dict[str, Tensor]:
        """One gradient step on windows xs (B, T+1, d, P), actions (B, T, A). With
        train_model=False only the mask logits (sco) learn, from the causal mode (Step 2). Metrics
        are 0-d tensors on the device (the run loop reads them once per log)."""
        if not train_model and self.mask_opt is None:
            return {}
        if self.masks is not None:
            cmask = self.masks.training_mask(xs.shape[0])
            modes = ("full", "masked", "causal") if train_model else ("full", "causal")
            out: dict = {}
            loss, logs = self.model.loss(xs, actions, cmask, modes, out)
            penalty = self.masks.penalty(self.model_updates)
            loss = loss + penalty
            if self.mask_opt is not None:
                loss = loss + self.masks.mask_loss(out["causal_nll"], out["full_nll"])
            logs["mask_penalty"] = penalty.detach()
        else:
            loss, logs = self.model.loss(xs, actions)
        self.model_opt.zero_grad(set_to_none=True)
        if self.mask_opt is not None:
            self.mask_opt.zero_grad(set_to_none=True)
        loss.backward()
        if train_model:
            torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.dynamics_cfg.grad_clip)
            for group in self.model_opt.param_groups:
                group["lr"] = model_lr(self.dynamics_cfg, self.model_updates)
            self.model_opt.step()
            self.model_updates += 1
        if self.mask_opt is not None:
            self.mask_opt.step()
        return logs

    def update_mask(self, x: Tensor, a: Tensor, x_next: Tensor) -> dict[str, Tensor | float]:
        """Mask statistics from transitions x (N, d, P), a (N, A), x_next (N, d, P)."""
        if self.masks is None:
            return {}
        return self.masks.update(self.model, {"x": x, "action": a, "x_next": x_next})

    def test_mask(self, x: Tensor, a: Tensor, x_next: Tensor, keep: float = 0.0) -> dict[str, Tensor]:
        """The mask's edge test (`mask.decision=test`) on transitions x (N, d, P), a (N, A),
        x_next (N, d, P) the model has not trained on; keep > 0 merges it with the earlier tests'
        statistics (fresh batches). Nothing without a test."""
        if self.masks is None or self.masks.test_settings is None:
            return {}
        return self.masks.run_test(self.model, {"x": x, "action": a, "x_next": x_next}, keep)

    def update_reward(self, x_next: Tensor, a: Tensor, reward: Tensor, goal: Tensor | None = None
                      ) -> dict[str, Tensor]:
        self.reward_model.set_abstraction(self.abstraction())
        pred = self.reward_model(x_next, a, goal)
        loss = reward_loss(pred, reward, self.reward_cfg.loss)
        self.reward_opt.zero_grad(set_to_none=True)
        loss.backward()
        self.reward_opt.step()
        self.reward_updates += 1
        return {"reward_loss": loss.detach()}

    # -- predictions -------------------------------------------------------------------------------
    @torch.no_grad()
    def predict_next(self, x: Tensor, a: Tensor, full: bool = False) -> Tensor:
        """Most likely next encoding under the model: its causal mode when it has a mask, unless
        `full` (every input, the network the CMI estimates come from)."""
        params = self.model.predict(x, a, None if full else self.mask())  # mask None: every input
        return D.mode(params, self.model.layout)

    # -- checkpoint --------------------------------------------------------------------------------
    def state_dict(self) -> dict:
        return {"model": self.model.state_dict(), "model_opt": self.model_opt.state_dict(),
                "mask": self.masks.state_dict() if self.masks is not None else {},
                "mask_opt": self.mask_opt.state_dict() if self.mask_opt is not None else {},
                "reward_model": self.reward_model.state_dict(), "reward_opt": self.reward_opt.state_dict(),
                "model_updates": self.model_updates, "reward_updates": self.reward_updates}

    def load_state_dict(self, state: dict) -> None:
        self.model.load_state_dict(state["model"])
        self.model_opt.load_state_dict(state["model_opt"])
        if self.masks is not None:
            self.masks.load_state_dict(state["mask"])
        if self.mask_opt is not None:
            self.mask_opt.load_state_dict(state["mask_opt"])
        self.reward_model.load_state_dict(state["reward_model"])
        self.reward_opt.load_state_dict(state["reward_opt"])
        self.model_updates = int(state["model_updates"])
        self.reward_updates = int(state["reward_updates"])
