"""Imagination actor-critic shared by the pixel agents (DreamerV3 recipe).

From every posterior state of a training batch, the blocks it is given (default: the
reward-relevant ones; all blocks for `dreamer`; `ar` rolled with actions and `nr` rolled without
them for `ifactor`: the prior of each block reads only its own parents) are imagined `horizon`
steps ahead, closed under prior parents. The actor and the critic read the features of those
blocks. Rewards come from a PLUGGABLE callable (default: the world model's reward head), as
Plan2Explore plugs its intrinsic reward into a Dreamer's imagination, so ECL can add its shaped
reward or train an exploration policy; continues come from the continue head. Targets are TD(λ)
returns; the critic is a two-hot symlog head trained towards them and regularised towards a slow
(EMA) copy; the actor maximises returns scaled by an EMA of their 5–95 percentile range (floored
at 1), by backpropagating through the dynamics (`actor_grad=dynamics`, continuous actions) or by
REINFORCE, plus an entropy bonus.

As in DreamerV3, REINFORCE weighs each action by the advantage (R − V(s)) / S with V from the slow
critic (`actor_baseline=slow`; `fast` is the trained critic), and the EMA S starts at zero, so the
first batches are scaled by the floor rather than by one batch's spread (`retnorm_init=zero`;
`first_batch` copies the first spread). The pathwise objective has no baseline: one held constant
changes no pathwise gradient, and one that is not held constant changes the objective.

Shape legend: H horizon, N start states (= B·T), X policy features, A action dims, K bins.
An imagined trajectory is a dict: feat (H+1, N, X) of the rolled blocks, rel_feat (H+1, N, X_rel)
of the reward-relevant ones, deter/stoch (H+1, N, ·), action (H, N, A), blocks (their names).
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Literal

import torch
from torch import Tensor, nn

from encoders.compile import Compiled
from encoders.distributions import BoundedNormal, TwoHot, twohot_bins
from encoders.losses import twohot_nll
from encoders.networks import MLP
from encoders.world_model import WorldModel
from latent_ecl.policies.returns import lambda_returns, percentile_range
from latent_ecl.runtime.device import Precision, adam

RewardFn = Callable[[dict[str, Tensor]], Tensor]  # trajectory -> (H, N) rewards of transitions 1..H


@dataclass
class ActorCriticConfig:
    horizon: int = 15
    starts: int = 0  # imagined start states per update, drawn from the B·T posteriors; 0 = all
    discount: float = 0.997
    lam: float = 0.95
    entropy: float = 3e-4
    actor_grad: Literal["dynamics", "reinforce"] = "dynamics"
    units: int = 512
    layers: int = 2
    bins: int = 255
    min_std: float = 0.1
    max_std: float = 1.0
    actor_lr: float = 3e-5
    critic_lr: float = 3e-5
    eps: float = 1e-5
    grad_clip: float = 100.0
    slow_critic_rate: float = 0.02
    slow_critic_reg: float = 1.0
    retnorm_rate: float = 0.01
    retnorm_limit: float = 1.0
    retnorm_init: Literal["zero", "first_batch"] = "zero"  # the return-scale EMA's start
    actor_baseline: Literal["slow", "fast"] = "slow"  # the critic whose value REINFORCE subtracts


@contextmanager
def frozen(*modules: nn.Module):
    """Parameters of `modules` need no gradient inside the block (gradients still flow through)."""
    params = [p for m in modules for p in m.parameters() if p.requires_grad]
    for p in params:
        p.requires_grad_(False)
    try:
        yield
    finally:
        for p in params:
            p.requires_grad_(True)


class ActorCritic(nn.Module):
    """`device`: where its networks live (and Adam's fused kernel on CUDA); `precision` (set by the
    agent, shared with its world model): the autocast region and loss scaling of `update`."""

    def __init__(self, cfg: ActorCriticConfig, world_model: WorldModel, action_dim: int,
                 reward_fn: RewardFn | None = None, blocks: tuple[str, ...] | None = None,
                 device: torch.device | str = "cpu"):
        super().__init__()
        self.cfg = cfg
        self.wm = [world_model]  # a list: not a submodule (its parameters belong to the agent)
        rssm = world_model.rssm
        wanted = world_model.relevant if blocks is None else tuple(blocks)
        self.blocks = rssm.closure(wanted)
        if blocks is None and self.blocks != world_model.relevant:
            raise ValueError(f"the reward-relevant blocks {world_model.relevant} are not closed under prior "
                             f"parents (imagination would need {self.blocks})")
        if not set(world_model.relevant) <= set(self.blocks):
            raise ValueError(f"imagined blocks {self.blocks} must include the reward-relevant blocks "
                             f"{world_model.relevant} (the reward and continue heads read them)")
        rel = rssm.subset_index(self.blocks, world_model.relevant, torch.device("cpu"))
        self.register_buffer("rel_deter", rel["deter"], persistent=False)  # relevant parts of a rolled state
        self.register_buffer("rel_stoch", rel["stoch"], persistent=False)
        feat_dim = rssm.feature_dim(self.blocks)
        self.actor = MLP(feat_dim, 2 * action_dim, cfg.units, cfg.layers)
        self.critic = MLP(feat_dim, cfg.bins, cfg.units, cfg.layers, zero_out=True)
        self.slow_critic = copy.deepcopy(self.critic).requires_grad_(False)
        self.register_buffer("bins", twohot_bins(cfg.bins))
        self.register_buffer("return_scale", torch.zeros(()))  # S, before its floor
        self.register_buffer("return_scale_init", torch.zeros((), dtype=torch.bool))  # S was updated once
        self.reward_fn = reward_fn or self.model_reward
        device = torch.device(device)
        self.to(device)
        self.actor_opt = adam(self.actor.parameters(), cfg.actor_lr, cfg.eps, device)
        self.critic_opt = adam(self.critic.parameters(), cfg.critic_lr, cfg.eps, device)
        self.precision = Precision("fp32", device)
        self.compiled_imagine: Compiled | None = None  # set by `compile_imagination`

    def compile_imagination(self) -> None:
        """Compile the rollout of `update` (its start batch has a fixed size: `starts`)."""
        self.compiled_imagine = Compiled(self.imagine, "the imagination rollout")

    @property
    def world_model(self) -> WorldModel:
        return self.wm[0]

    # -- policy ---------------------------------------------------------------------------------
    def policy(self, feat: Tensor) -> BoundedNormal:
        return BoundedNormal(self.actor(feat), self.cfg.min_std, self.cfg.max_std)

    def value(self, feat: Tensor, slow: bool = False) -> TwoHot:
        return TwoHot((self.slow_critic if slow else self.critic)(feat), self.bins)

    def advantage(self, feat: Tensor, returns: Tensor) -> Tensor:
        """REINFORCE's weights (R − V(s)) / max(S, limit) -> (H, N), no gradient. feat (H, N, X) of
        the states the returns (H, N) start from; V from the critic that `actor_baseline` names."""
        with torch.no_grad():
            baseline = self.value(feat, slow=self.cfg.actor_baseline == "slow").mean
            return (returns - baseline) / self.floored_scale()

    def floored_scale(self) -> Tensor:
        """S = max(return-scale EMA, retnorm_limit): what returns and advantages are divided by."""
        return torch.clamp(self.return_scale, min=self.cfg.retnorm_limit)

    def model_reward(self, traj: dict[str, Tensor]) -> Tensor:
        """Default reward: the world model's reward head on states 1..H (and the actions that led
        to them, if the head reads a_{t-1}) -> (H, N)."""
        return self.world_model.reward(traj["rel_feat"][1:], traj["action"]).mean

    # -- imagination ----------------------------------------------------------------------------
    def imagine(self, start: dict[str, Tensor], horizon: int | None = None) -> dict[str, Tensor]:
        """Roll the policy blocks from full-layout start states (N, ·)."""
        rssm = self.world_model.rssm
        horizon = self.cfg.horizon if horizon is None else horizon
        w = rssm.step_weights(self.blocks)
        state = rssm.select(start, self.blocks)
        feats, deters, stochs, actions = [rssm.features(state)], [state["deter"]], [state["stoch"]], []
        for _ in range(horizon):
            action = self.policy(feats[-1].detach()).rsample()
            state = rssm.img_step(w, state, action)
            feats.append(rssm.features(state))
            deters.append(state["deter"])
            stochs.append(state["stoch"])
            actions.append(action)
        deter, stoch = torch.stack(deters), torch.stack(stochs)
        rel_feat = torch.cat([deter[..., self.rel_deter], stoch[..., self.rel_stoch]], -1)
        return {"feat": torch.stack(feats), "rel_feat": rel_feat, "deter": deter, "stoch": stoch,
                "action": torch.stack(actions), "blocks": self.blocks}

    # -- update ---------------------------------------------------------------------------------
    def update(self, start: dict[str, Tensor]) -> dict[str, Tensor]:
        """One actor and one critic step from (N, ·) posterior start states (detached here)."""
        cfg = self.cfg
        start = {k: v.detach() for k, v in start.items()}
        n = start["deter"].shape[0]
        if 0 < cfg.starts < n:
            pick = torch.randperm(n, device=start["deter"].device)[:cfg.starts]
            start = {k: v[pick] for k, v in start.items()}
        wm, precision = self.world_model, self.precision
        with frozen(wm, self.critic), precision.autocast():
            traj = (self.compiled_imagine or self.imagine)(start)
            feat = traj["feat"]  # (H+1, N, X)
            reward = self.reward_fn(traj)  # (H, N)
            cont = wm.cont(traj["rel_feat"][1:], traj["action"]).mean  # (H, N)
            value = self.value(feat).mean  # (H+1, N)
            returns = lambda_returns(reward, value, cont, cfg.discount, cfg.lam)  # (H, N)
            # weight of step t: probability the imagined episode is still running there
            alive = torch.cat([torch.ones_like(cont[:1]), cfg.discount * cont[:-1]])
            weight = torch.cumprod(alive, 0).detach()
            self._update_return_scale(returns)
            scale = self.floored_scale()
            policy = self.policy(feat[:-1].detach())
            entropy = policy.entropy()  # (H, N)
            if cfg.actor_grad == "dynamics":  # gradients flow through the imagined dynamics
                objective = returns / scale
            else:  # REINFORCE with a critic as baseline
                objective = policy.log_prob(traj["action"].detach()) * self.advantage(feat[:-1], returns)
            actor_loss = -(weight * (objective + cfg.entropy * entropy)).mean()
        self.actor_opt.zero_grad(set_to_none=True)
        precision.backward(actor_loss)
        actor_norm = precision.step(self.actor_opt, self.actor.parameters(), cfg.grad_clip)

        with precision.autocast():
            feat_sg, target = feat[:-1].detach(), returns.detach()
            dist = TwoHot(self.critic(feat_sg), self.bins)
            slow_target = self.value(feat_sg, slow=True).mean.detach()
            critic_loss = twohot_nll(dist.logits, target, self.bins) \
                + cfg.slow_critic_reg * twohot_nll(dist.logits, slow_target, self.bins)
            critic_loss = (weight * critic_loss).mean()
        self.critic_opt.zero_grad(set_to_none=True)
        precision.backward(critic_loss)
        critic_norm = precision.step(self.critic_opt, self.critic.parameters(), cfg.grad_clip)
        with torch.no_grad():
            for slow, fast in zip(self.slow_critic.parameters(), self.critic.parameters()):
                slow.lerp_(fast, cfg.slow_critic_rate)
        return {"ac/actor_loss": actor_loss.detach(), "ac/critic_loss": critic_loss.detach(),
                "ac/imag_reward": reward.mean().detach(), "ac/imag_return": returns.mean().detach(),
                "ac/return_scale": self.return_scale.clone(), "ac/entropy": entropy.mean().detach(),
                "ac/action_std": policy.std.mean().detach(), "ac/actor_grad_norm": actor_norm.detach(),
                "ac/critic_grad_norm": critic_norm.detach()}

    @torch.no_grad()
    def _update_return_scale(self, returns: Tensor) -> None:
        spread = percentile_range(returns).to(self.return_scale.dtype)
        moved = self.return_scale.lerp(spread, self.cfg.retnorm_rate)  # from zero: S = rate · spread
        if self.cfg.retnorm_init == "first_batch":  # torch.where, not an `if`: no host sync on CUDA
            moved = torch.where(self.return_scale_init, moved, spread)
        self.return_scale.copy_(moved)
        self.return_scale_init.fill_(True)

    def optim_state_dict(self) -> dict:
        return {"actor": self.actor_opt.state_dict(), "critic": self.critic_opt.state_dict()}

    def load_optim_state_dict(self, state: dict) -> None:
        self.actor_opt.load_state_dict(state["actor"])
        self.critic_opt.load_state_dict(state["critic"])
