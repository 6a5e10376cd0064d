"""Pixel agent = world model + imagination actor-critic (+ their optimisers); acts from frames.

Both `dreamer` and `ifactor` are this class with different world-model layouts; ECL's pixel
agent later plugs its shaped reward in through `reward_fn`.

Shape legend: B batch, T time, H/W image size, A action dims.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor, nn

from encoders.world_model import WorldModel
from latent_ecl.actor_critic import ActorCritic, RewardFn
from latent_ecl.pixel_config import PixelConfig


def batch_to_torch(batch: dict[str, np.ndarray], device: torch.device) -> dict[str, Tensor]:
    """Replay batch (numpy, (B, T, ...)) -> tensors; frames stay uint8 until the encoder."""
    out = {}
    for key, value in batch.items():
        t = torch.from_numpy(np.ascontiguousarray(value))
        out[key] = t.to(device) if t.dtype in (torch.uint8, torch.bool) else t.float().to(device)
    return out


class PixelAgent(nn.Module):
    def __init__(self, cfg: PixelConfig, image_size: int, action_dim: int, device: torch.device,
                 reward_fn: RewardFn | None = None):
        super().__init__()
        self.cfg, self.action_dim, self.device = cfg, action_dim, device
        self.world_model = WorldModel(cfg.model, image_size, action_dim)
        self.actor_critic = ActorCritic(cfg.actor_critic, self.world_model, action_dim, reward_fn)
        self.to(device)  # moves parameters in place: optimisers made before or after see the same ones
        t = cfg.train
        self.model_opt = torch.optim.Adam(self.world_model.parameters(), t.model_lr, eps=t.model_eps)

    # -- learning -------------------------------------------------------------------------------
    def update(self, batch: dict[str, Tensor], train_policy: bool = True) -> dict[str, float]:
        """One world-model step and (optionally) one actor-critic step on a (B, T) batch."""
        loss, metrics, post = self.world_model.loss(batch)
        self.model_opt.zero_grad(set_to_none=True)
        loss.backward()
        metrics["wm/grad_norm"] = nn.utils.clip_grad_norm_(self.world_model.parameters(),
                                                           self.cfg.train.model_grad_clip)
        self.model_opt.step()
        if train_policy:
            start = {k: post[k].reshape(-1, post[k].shape[-1]) for k in ("deter", "stoch")}
            metrics.update(self.actor_critic.update(start))
        return {k: float(v) for k, v in metrics.items()}

    # -- acting ---------------------------------------------------------------------------------
    def initial_state(self) -> dict[str, Tensor]:
        state = self.world_model.rssm.initial(1, self.device)
        state["action"] = torch.zeros(1, self.action_dim, device=self.device)
        state["is_first"] = torch.ones(1, dtype=torch.bool, device=self.device)
        return state

    @torch.no_grad()
    def observe_step(self, obs: np.ndarray, state: dict[str, Tensor]) -> dict[str, Tensor]:
        """Fold one frame (H, W, 3) into the posterior state (action = the last one taken)."""
        wm = self.world_model
        embed = wm.encoder(torch.as_tensor(obs, device=self.device)[None])
        post = wm.rssm.obs_step({"deter": state["deter"], "stoch": state["stoch"]}, state["action"],
                                embed, state["is_first"])
        return {"deter": post["deter"], "stoch": post["stoch"], "post": post["post"],
                "action": state["action"], "is_first": torch.zeros_like(state["is_first"])}

    def block_features(self, state: dict[str, Tensor]) -> dict[str, np.ndarray]:
        """Per block: [h^k, posterior probabilities (or mean/std) of z^k] of an acting state, (F_k,)."""
        rssm = self.world_model.rssm
        if rssm.discrete:
            stats = torch.softmax(state["post"].reshape(-1, rssm.num_vars, rssm.classes), -1).reshape(1, -1)
        else:
            dist = rssm.dist(state["post"])
            stats = torch.cat([dist.mean, dist.std], -1)
        per_var = stats.shape[-1] // rssm.num_vars
        out = {}
        for k, name in enumerate(rssm.names):
            idx = rssm.var_idx[k]
            cols = np.concatenate([np.arange(i * per_var, (i + 1) * per_var) for i in idx]) \
                if rssm.discrete else np.concatenate([idx, rssm.num_vars + idx])
            out[name] = torch.cat([state["deter"][0, rssm.deter_idx[k]], stats[0, cols]]).cpu().numpy()
        return out

    def posterior_features(self, features: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """`block_features` (…, F_k) per block -> the posterior part alone, without h^k."""
        rssm = self.world_model.rssm
        return {name: features[name][..., len(rssm.deter_idx[k]):] for k, name in enumerate(rssm.names)}

    @torch.no_grad()
    def act(self, obs: np.ndarray, state: dict[str, Tensor], explore: bool = True,
            ) -> tuple[np.ndarray, dict[str, Tensor]]:
        """Observe `obs`, pick an action: (A,) float32 in [-1, 1], and the next acting state."""
        state = self.observe_step(obs, state)
        feat = self.world_model.relevant_features(state)
        policy = self.actor_critic.policy(feat)
        action = policy.rsample() if explore else policy.mode()
        if explore and self.cfg.train.expl_noise > 0:
            action = action + self.cfg.train.expl_noise * torch.randn_like(action)
        action = action.clamp(-1, 1)
        state["action"] = action
        return action[0].cpu().numpy().astype(np.float32), state

    # -- persistence ----------------------------------------------------------------------------
    def optim_state_dict(self) -> dict:
        return {"model": self.model_opt.state_dict(), **self.actor_critic.optim_state_dict()}

    def load_optim_state_dict(self, state: dict) -> None:
        self.model_opt.load_state_dict(state["model"])
        self.actor_critic.load_optim_state_dict(state)
