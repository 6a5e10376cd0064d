"""Rewards of imagined trajectories, for the actor-critic's `reward_fn` hook and the latent CEM.

A reward function takes an imagined trajectory (`policies/actor_critic.py`: deter/stoch
(H+1, N, ·) of the rolled blocks, rel_feat (H+1, N, X_rel), action (H, N, A), blocks) and returns
(H, N): the reward of each transition t -> t+1.

- `HeadReward`: the world model's reward head on the states reached (the task reward).
- `ObjectiveReward`: an ECL objective (`latent_ecl.ecl.objectives`) on the imagined latents,
  r_t = objective.score(x_t, a_t), with x_t the ECL variables of state t (`encoders.latents`).
  This is the adapter that hands any objective to the actor-critic: the same score CEM planners
  call on their candidates. With `grad=True` the actor's dynamics gradient also flows through
  the objective into the imagined states and actions (never into ECL's weights); by default the
  reward is a plain signal the critic learns, as most intrinsic rewards are: backpropagating
  through ECL's factored model in imagination quadrupled the actor-critic update (measured in
  scripts/bench.py's ecl section, docs/ARCHITECTURE.md).
- `ShapedReward`: task + lambda * bonus, the bonus switched on per stage.
"""

from __future__ import annotations

import torch
from torch import Tensor

from latent_ecl.ecl.objectives import Objective
from latent_ecl.policies.actor_critic import frozen
from latent_ecl.runtime.device import exact_fp32


class HeadReward:
    def __init__(self, world_model):
        self._wm = [world_model]

    def __call__(self, traj: dict[str, Tensor]) -> Tensor:
        return self._wm[0].reward(traj["rel_feat"][1:], traj["action"]).mean  # a_t led to state t+1


class ObjectiveReward:
    def __init__(self, objective: Objective, latents, update_scale: bool = True, grad: bool = False):
        self.objective, self.latents, self.update_scale, self.grad = objective, latents, update_scale, grad

    def __call__(self, traj: dict[str, Tensor]) -> Tensor:
        """(H, N) rewards, computed in fp32 whatever the imagination's precision (`exact_fp32`)."""
        action = traj["action"]
        with exact_fp32(action.device):
            if not self.grad:
                with torch.no_grad():
                    x = self.variables(traj)
                    return self.objective.score(x[:-1], action.float(), update_scale=self.update_scale)
            x = self.variables(traj)
            with frozen(self.objective.core.model):
                return self.objective.score(x[:-1], action.float(), update_scale=self.update_scale)

    def variables(self, traj: dict[str, Tensor]) -> Tensor:
        """(H+1, N, d, P): ECL's variables of the imagined states (blocks not rolled are zero), fp32."""
        return self.latents.encode_state(traj["deter"], traj["stoch"], traj["blocks"])


class ShapedReward:
    """task(traj) + lam * bonus(traj) while `shaping` is on (the bonus is not computed otherwise)."""

    def __init__(self, task, bonus: ObjectiveReward | None, lam: float):
        self.task, self.bonus, self.lam = task, bonus, float(lam)
        self.shaping = False
        self.last_bonus: Tensor | None = None

    def __call__(self, traj: dict[str, Tensor]) -> Tensor:
        reward = self.task(traj)
        if self.shaping and self.bonus is not None and self.lam != 0:
            bonus = self.bonus(traj)
            self.last_bonus = bonus.detach()
            reward = reward + self.lam * bonus
        return reward
