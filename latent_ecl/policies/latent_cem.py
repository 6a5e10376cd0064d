"""Latent MPC on a world model's prior (PlaNet-style): CEM over action sequences imagined from the
current posterior state, scored by a reward function of imagined trajectories (the same functions
the actor-critic takes, `policies/rewards.py`: the reward head plus an ECL bonus, or an ECL
objective alone).

Each iteration rolls every candidate's H actions through the prior of `blocks` (the blocks the
reward needs, closed under parents) with mean latents (no sampling), sums the H rewards, and
refits a Normal per step and action dimension to the top candidates (`policies/cem.py`).

Shape legend: E envs, N candidates, H horizon, A action dims.
"""

from __future__ import annotations

import torch
from torch import Tensor

from encoders.variables import Variable
from latent_ecl.policies.cem import CEM, PlannerConfig


class LatentCEM:
    def __init__(self, world_model, blocks: tuple[str, ...], reward_fn, cfg: PlannerConfig, action_dim: int):
        self._wm = [world_model]
        rssm = world_model.rssm
        self.blocks = rssm.closure(blocks)
        self.reward_fn = reward_fn
        rel = rssm.subset_index(self.blocks, world_model.relevant, world_model.bins.device)
        self.rel_deter, self.rel_stoch = rel["deter"], rel["stoch"]
        action = Variable("action", "continuous", dim=action_dim)
        self.cem = CEM(action, cfg.candidates, cfg.iterations, cfg.top, cfg.horizon, cfg.action_noise,
                       cfg.eps, cfg.std_scale, -1.0, 1.0)

    @torch.no_grad()
    def plan(self, state: dict[str, Tensor], explore: bool = True) -> Tensor:
        """Full-layout posterior state (E, ·) -> actions (E, A)."""
        rssm = self._wm[0].rssm
        start = rssm.select(state, self.blocks)
        w = rssm.step_weights(self.blocks)
        E = start["deter"].shape[0]
        dev = start["deter"].device

        def score(actions: Tensor) -> Tensor:  # (E, N, H, A) -> (E, N)
            N, H = actions.shape[1:3]
            s = {k: v[:, None].expand(E, N, v.shape[-1]).reshape(E * N, -1) for k, v in start.items()}
            deters, stochs = [s["deter"]], [s["stoch"]]
            for h in range(H):
                s = rssm.img_step(w, s, actions[:, :, h].reshape(E * N, -1), sample=False)
                deters.append(s["deter"])
                stochs.append(s["stoch"])
            deter, stoch = torch.stack(deters), torch.stack(stochs)
            traj = {"deter": deter, "stoch": stoch, "action": actions.reshape(E * N, H, -1).transpose(0, 1),
                    "rel_feat": torch.cat([deter[..., self.rel_deter], stoch[..., self.rel_stoch]], -1),
                    "blocks": self.blocks}
            return self.reward_fn(traj).sum(0).view(E, N)

        return self.cem.plan(score, E, dev, explore=explore)
