"""IFactor's information terms on top of the ELBO (Liu et al. 2023; a reconstruction: the paper's code
is unreleased). Each term is switchable and its estimator swappable, so ablations are one flag.

Controllability (blocks that see the action are "controllable", the others are not):
    maximise I(a_{t-1}; z^k_t | s_{t-1}) for controllable k,
    minimise it for uncontrollable k.
  Estimators share per-block inverse-dynamics predictors q_k(a_{t-1} | z^k_t, sg(s_{t-1})) and a
  baseline q_0(a_{t-1} | sg(s_{t-1})); E[log q_k − log q_0] is a conditional-MI lower bound (the
  logged estimate). `inverse_dynamics` (max): the encoder ascends log q_k. `adversarial` (min):
  q_k trains as usual and the encoder gets the reversed gradient. `club` (min): the encoder
  descends the CLUB upper bound E[log q_k(a|·)] − E[log q_k(a'|·)], a' = actions shuffled in
  the batch, through frozen predictor weights.
  `action_max_mode=joint` maximises the joint I(a_{t-1}; z^{controllable}_t | s_{t-1}) instead, with
  one more predictor q_J(a_{t-1} | z^{controllable}_t, sg(s_{t-1})): the per-block terms reward a
  copy of the action in every controllable block (two copies score twice), the joint one counts it
  once. The per-block predictors still train, for their logged estimates, but send the encoder
  nothing.
Reward relevance: maximise I(s^{relevant}; R_t) and minimise I(s^{irrelevant}_t; R_t [| sg(s^{relevant}_t)])
  with an adversarial or CLUB reward predictor, R_t the discounted reward of the next
  `relevance_horizon` steps (H = 1: r_t, whose maximising term is the reward head of the ELBO; H > 1:
  a relevance head on the relevant blocks, beside the reward head).
  Here s^k = (h^k, z^k), the whole block state: the GRU of an/nn reads the other blocks, so h^k
  could otherwise copy reward information from ar/nr.
Minimality (`irrelevant_recon`, computed by the world model because it needs a decoder): the
  reward-irrelevant blocks alone reconstruct the observation (as TIA's distractor model), so
  content the reward does not need is pulled into them rather than into ar/nr.
Redundancy (`redundancy_min`): minimise I(s^{relevant}_t; z^{irrelevant}_t) with an adversarial
  predictor of the irrelevant blocks' posterior from the relevant blocks' states. Whatever an/nn
  already hold (the light, the distractor) is then pushed out of ar/nr, including out of their GRU
  memory, which otherwise keeps any action-driven quantity (an action filter) for free.
Where the minimising terms push (`adversary_scope`): `local` hands them each block's state as
  `BlockRSSM.local_step` recomputes it, so the gradient that makes block k forget reaches block k's
  own GRU and posterior head only. With `global` (the filter's states) it also flows through k's GRU
  into the blocks k's prior reads (under the `ifactor` layout an and nn read every block: the
  reward adversary on an/nn then pushes ar and nr to forget the reward) and into the shared encoder.
  The maximising terms keep the filter's states: the encoder must learn to see what they ask for.

Shape legend: B batch, T time, A action dims, Z stoch features, X = D + Z state features,
G predictor groups (one per block, then the joint one if on, then the baseline).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch
from torch import Tensor, nn

from encoders.distributions import symlog
from encoders.losses import gaussian_nll, window_return
from encoders.networks import BlockMLP, scale_grad
from encoders.rssm import BlockRSSM

ACTION_MAX_ESTIMATORS = ("inverse_dynamics",)
ACTION_MAX_MODES = ("per_block", "joint")
MIN_ESTIMATORS = ("adversarial", "club")
ADVERSARY_SCOPES = ("local", "global")


@dataclass
class InfoTermsConfig:
    action_max: bool = True  # maximise I(a; z^k | s) for blocks that see the action
    action_min: bool = True  # minimise it for blocks that do not
    reward_min: bool = True  # minimise I(s^irrelevant; r)
    action_max_scale: float = 1.0
    action_min_scale: float = 1.0
    reward_min_scale: float = 1.0
    action_max_estimator: Literal["inverse_dynamics"] = "inverse_dynamics"
    # per_block: maximise I(a; z^k | s) for each controllable block k; joint: I(a; z^ar, z^an | s),
    # which does not pay twice for the same action signal held in two blocks.
    action_max_mode: Literal["per_block", "joint"] = "per_block"
    action_min_estimator: Literal["adversarial", "club"] = "adversarial"
    reward_min_estimator: Literal["adversarial", "club"] = "adversarial"
    reward_condition: Literal["none", "relevant"] = "none"  # condition the reward term on sg(s^relevant)
    # The reward target of the relevance terms: R_t = Σ_{k<H} relevance_discount^k r_{t+k}. A block is
    # reward-relevant when it shapes rewards to come, not only this step's: one step's reward reads
    # a summary of the state (e.g. a distance to a goal, or nothing while a pole hangs down), so with
    # H = 1 the reward head needs only that summary in the relevant blocks, and the rest of a
    # reward-relevant factor may sit in an irrelevant block. With H > 1 a relevance head on the
    # relevant blocks predicts R_t (the maximising term, `relevance_scale`) and the reward adversary
    # targets R_t too; the reward head keeps predicting r_t for imagination.
    relevance_horizon: int = 1
    relevance_discount: float = 0.9
    relevance_scale: float = 1.0
    # Open-loop reward prediction (computed by the world model: it needs the reward head): from every
    # posterior state, the reward-relevant blocks' PRIOR is rolled `reward_rollout` steps with the
    # batch's actions and the reward head predicts each step's reward (weight `reward_rollout_scale`
    # on the mean NLL). The relevant blocks must then be a closed, reward-sufficient system, as the
    # task policy imagines them: a reward-relevant factor whose dynamics sit partly in an irrelevant
    # block (one step's reward needs only a summary of it) cannot be rolled forward. 0: off.
    reward_rollout: int = 0
    reward_rollout_scale: float = 1.0
    # Minimality (TIA-style): the reward-irrelevant blocks ALONE also reconstruct the frame through
    # their own decoder, so they take up everything the reward does not need and the reward-
    # relevant blocks keep the rest (see encoders/world_model.py). Off (`model.info.
    # irrelevant_recon=false`) it builds no decoder. Why one may turn it off: to decode the whole
    # frame, an/nn must also hold what ar holds (the agent's own cart on distractor Cartpole), and
    # the reward adversary cannot push that out where the reward is ~0 (pole hanging down).
    irrelevant_recon: bool = True
    irrelevant_recon_scale: float = 1.0
    irrelevant_recon_fraction: float = 1.0  # share of the (B, T) frames it decodes (a random subset)
    redundancy_min: bool = False  # minimise I(s^relevant; z^irrelevant) (adversarial)
    redundancy_scale: float = 1.0
    # local: the minimising terms train only the block they push (its own GRU and posterior head);
    # global: their gradient also reaches the blocks its prior reads and the shared encoder
    adversary_scope: Literal["local", "global"] = "global"
    units: int = 128
    layers: int = 2
    min_log_std: float = -4.0


def _masked_mean(x: Tensor, mask: Tensor) -> Tensor:
    return (x * mask).sum() / mask.sum().clamp(min=1)


class InfoTerms(nn.Module):
    """Loss and metrics of the information terms for a `BlockRSSM` with any layout."""

    def __init__(self, cfg: InfoTermsConfig, rssm: BlockRSSM, action_dim: int):
        super().__init__()
        self.cfg, self.rssm, self.action_dim = cfg, rssm, action_dim
        names = rssm.names
        self.controllable = tuple(b.name for b in rssm.blocks if b.sees_action)
        self.uncontrollable = tuple(b.name for b in rssm.blocks if not b.sees_action)
        self.relevant = tuple(b.name for b in rssm.blocks if b.reward_relevant)
        self.irrelevant = tuple(b.name for b in rssm.blocks if not b.reward_relevant)
        Z, X = rssm.stoch_dim, rssm.feat_dim
        if cfg.action_max_mode not in ACTION_MAX_MODES:
            raise ValueError(f"model.info.action_max_mode: unknown {cfg.action_max_mode!r}; "
                             f"valid: {', '.join(ACTION_MAX_MODES)}")
        if cfg.adversary_scope not in ADVERSARY_SCOPES:
            raise ValueError(f"model.info.adversary_scope: unknown {cfg.adversary_scope!r}; "
                             f"valid: {', '.join(ADVERSARY_SCOPES)}")
        self.use_action = (cfg.action_max and self.controllable) or (cfg.action_min and self.uncontrollable)
        self.joint = bool(cfg.action_max and self.controllable and cfg.action_max_mode == "joint")
        self.use_reward = bool(cfg.reward_min and self.irrelevant)
        if self.use_action:
            # input [z_t (Z) | z^controllable_t (Zc, joint only) | sg(s_{t-1}) (X)]; group k reads z^k
            # and s, the joint group z^controllable and s, the baseline (last) s alone.
            ctrl = [k for k, b in enumerate(rssm.blocks) if b.sees_action]
            ctrl_z = torch.as_tensor(np.concatenate([rssm.z_idx[k] for k in ctrl]) if self.joint else [],
                                     dtype=torch.long)
            Zc = len(ctrl_z)
            mask = torch.zeros(Z + Zc + X, len(names) + 1 + int(self.joint))
            for k in range(len(names)):
                mask[rssm.z_idx[k], k] = 1
            if self.joint:
                mask[Z:Z + Zc, len(names)] = 1
                self.register_buffer("ctrl_z_idx", ctrl_z, persistent=False)
                self.register_buffer("joint_grad_scale", torch.tensor(cfg.action_max_scale), persistent=False)
            mask[Z + Zc:, :] = 1
            self.action_pred = BlockMLP(mask, 2 * action_dim, cfg.units, cfg.layers)
            scale = torch.zeros(Z)
            for k, b in enumerate(rssm.blocks):
                if b.sees_action and cfg.action_max and not self.joint:
                    scale[rssm.z_idx[k]] = cfg.action_max_scale
                if not b.sees_action and cfg.action_min and cfg.action_min_estimator == "adversarial":
                    scale[rssm.z_idx[k]] = -cfg.action_min_scale
            self.register_buffer("action_grad_scale", scale)
            pushed = torch.zeros(Z, dtype=torch.bool)  # z features the action-min term pushes
            if cfg.action_min:
                for k, b in enumerate(rssm.blocks):
                    pushed[rssm.z_idx[k]] = not b.sees_action
            self.register_buffer("action_min_z", pushed, persistent=False)
        self.use_relevance = cfg.relevance_horizon > 1 and bool(self.relevant)
        if self.use_relevance:  # the relevance head: sees the relevant blocks, predicts R_t
            self.relevance_pred = BlockMLP(torch.ones(rssm.feature_dim(self.relevant), 1), 2, cfg.units,
                                           cfg.layers)
        if self.use_reward:
            n_irr = rssm.feature_dim(self.irrelevant)
            n_cond = rssm.feature_dim(self.relevant) if cfg.reward_condition == "relevant" else 0
            mask = torch.zeros(n_irr + n_cond, 2)
            mask[:, 0] = 1  # adversary: irrelevant block states (+ condition)
            mask[n_irr:, 1] = 1  # baseline: the condition only (a learned constant without one)
            self.reward_pred = BlockMLP(mask, 2, cfg.units, cfg.layers)
        self.use_redundancy = bool(cfg.redundancy_min and self.irrelevant and self.relevant)
        self.local = cfg.adversary_scope == "local" and bool(
            (cfg.action_min and self.uncontrollable) or self.use_reward or self.use_redundancy)
        if self.use_redundancy:
            self.irr_vars = torch.cat([torch.as_tensor(rssm.var_idx[names.index(b)])
                                       for b in self.irrelevant])
            per_var = rssm.classes if rssm.discrete else 2
            self.redundancy_pred = BlockMLP(torch.ones(rssm.feature_dim(self.relevant), 1),
                                            per_var * len(self.irr_vars), cfg.units, cfg.layers)

    def _redundancy(self, post: dict[str, Tensor], pushed: dict[str, Tensor], metrics: dict[str, Tensor]
                    ) -> Tensor:
        """Predict the irrelevant blocks' posterior (B, T, S_irr[, C]) from the relevant blocks' states
        (`pushed`: as the adversaries see them) through a gradient-reversal layer: the predictor
        learns, the relevant blocks unlearn."""
        rssm, cfg = self.rssm, self.cfg
        rel = rssm.features(rssm.select(pushed, self.relevant))  # (B, T, X_rel)
        scale = torch.full((), -cfg.redundancy_scale, device=rel.device)  # a fill: no host-to-GPU copy
        out = self.redundancy_pred(scale_grad(rel, scale))[..., 0, :]  # (B, T, ·)
        idx = self.irr_vars.to(rel.device)
        if rssm.discrete:
            target = torch.softmax(post["post"].reshape(*rel.shape[:2], -1, rssm.classes), -1)[..., idx, :]
            logits = out.reshape(target.shape)
            nll = -(target.detach() * torch.log_softmax(logits, -1)).sum((-1, -2))  # (B, T)
        else:
            target = rssm.dist(post["post"]).mean[..., idx]
            mean, log_std = self._split(out)
            nll = gaussian_nll(mean, log_std, target.detach())
        metrics["info/redundancy_nll"] = nll.mean().detach()
        return nll.mean()

    def _action_input(self, z: Tensor, prev: Tensor, encoder_grad: bool = True) -> Tensor:
        """The inverse-dynamics predictors' input (B, T-1, Z [+ Zc] + X) from z_t and sg(s_{t-1});
        with `encoder_grad`, the gradient into z carries each group's sign and scale."""
        parts = [scale_grad(z, self.action_grad_scale) if encoder_grad else z]
        if self.joint:
            zc = z[..., self.ctrl_z_idx]
            parts.append(scale_grad(zc, self.joint_grad_scale) if encoder_grad else zc)
        return torch.cat(parts + [prev], -1)

    def _split(self, out: Tensor) -> tuple[Tensor, Tensor]:
        mean, log_std = out.chunk(2, -1)
        return mean, log_std.clamp(self.cfg.min_log_std, 2.0)

    def forward(self, post: dict[str, Tensor], action: Tensor, reward: Tensor, is_first: Tensor,
                embed: Tensor | None = None) -> tuple[Tensor, dict[str, Tensor]]:
        """post: posterior states (B, T, ·) of the filter run on embed (B, T, E; needed by the local
        adversary scope); action (B, T, A) = a_{t-1}; reward (B, T); is_first (B, T). Returns
        (scalar loss, metrics). Step t's terms need s_{t-1}: t = 0 and episode starts are masked."""
        cfg, names = self.cfg, self.rssm.names
        loss = torch.zeros((), device=action.device)
        metrics: dict[str, Tensor] = {}
        valid = (~is_first.bool()).float()  # (B, T)
        # the states the minimising terms push: equal to the filter's, with their gradients kept local
        if self.local and embed is None:
            raise ValueError("model.info.adversary_scope=local recomputes the filter's steps: pass embed")
        pushed = self.rssm.local_step(post, embed, action, is_first) if self.local else post
        if self.use_action:
            z = post["stoch"][:, 1:]  # (B, T-1, Z)
            if self.local:
                z = torch.where(self.action_min_z, pushed["stoch"][:, 1:], z)
            prev = self.rssm.features({k: post[k][:, :-1] for k in ("deter", "stoch")}).detach()
            a = action[:, 1:].unsqueeze(-2)  # (B, T-1, 1, A)
            mask = valid[:, 1:]
            out = self.action_pred(self._action_input(z, prev))
            mean, log_std = self._split(out)  # (B, T-1, G, A)
            nll = gaussian_nll(mean, log_std, a)  # (B, T-1, G)
            loss = loss + sum(_masked_mean(nll[..., g], mask) for g in range(nll.shape[-1]))
            for k, name in enumerate(names):
                metrics[f"info/action_mi_{name}"] = _masked_mean(nll[..., -1] - nll[..., k], mask).detach()
            if self.joint:
                joint = nll[..., len(names)]
                metrics["info/action_mi_joint"] = _masked_mean(nll[..., -1] - joint, mask).detach()
            if cfg.action_min and self.uncontrollable and cfg.action_min_estimator == "club":
                x_enc = self._action_input(z, prev, encoder_grad=False)
                out_enc = self.action_pred(x_enc, detach_params=True)
                shuffled = a[torch.randperm(a.shape[0], device=a.device)]
                m, s = self._split(out_enc)
                club = gaussian_nll(m, s, shuffled) - gaussian_nll(m, s, a)  # (B, T-1, G)
                for name in self.uncontrollable:
                    loss = loss + cfg.action_min_scale * _masked_mean(club[..., names.index(name)], mask)
        if self.use_redundancy:
            loss = loss + self._redundancy(post, pushed, metrics)
        rssm = self.rssm
        returns, defined = window_return(reward, is_first, cfg.relevance_horizon, cfg.relevance_discount)
        target = symlog(returns).unsqueeze(-1).unsqueeze(-1)  # (B, T, 1, 1)
        valid = valid * defined.float()  # steps whose reward window is whole
        if self.use_relevance:
            rel = rssm.features(rssm.select(post, self.relevant))  # (B, T, X_rel)
            mean, log_std = self._split(self.relevance_pred(rel))  # (B, T, 1, 1)
            nll = gaussian_nll(mean, log_std, target)[..., 0]  # (B, T)
            loss = loss + cfg.relevance_scale * _masked_mean(nll, valid)
            metrics["info/relevance_nll"] = _masked_mean(nll, valid).detach()
        if self.use_reward:
            irr = rssm.features(rssm.select(pushed, self.irrelevant))  # (B, T, X_irr)
            adversarial = cfg.reward_min_estimator == "adversarial"
            parts = [scale_grad(irr, torch.full((), -cfg.reward_min_scale if adversarial else 0.0,
                                                device=irr.device))]  # a fill: no host-to-GPU copy
            if cfg.reward_condition == "relevant":
                parts.append(rssm.features(rssm.select(post, self.relevant)).detach())
            x = torch.cat(parts, -1)
            mean, log_std = self._split(self.reward_pred(x))  # (B, T, 2, 1)
            nll = gaussian_nll(mean, log_std, target)  # (B, T, 2)
            loss = loss + _masked_mean(nll[..., 0], valid) + _masked_mean(nll[..., 1], valid)
            metrics["info/reward_mi_irrelevant"] = _masked_mean(nll[..., 1] - nll[..., 0], valid).detach()
            if not adversarial:
                x_enc = torch.cat([irr] + parts[1:], -1)
                m, s = self._split(self.reward_pred(x_enc, detach_params=True))
                shuffled = target[torch.randperm(target.shape[0], device=irr.device)]
                club = gaussian_nll(m, s, shuffled)[..., 0] - gaussian_nll(m, s, target)[..., 0]
                loss = loss + cfg.reward_min_scale * _masked_mean(club, valid)
        return loss, metrics
