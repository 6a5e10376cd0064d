"""Reward model r(s_{t+1}, a_t [, goal]) on the causal state abstraction (ECL, Cao et al. 2025).

Input: the next-state encoding with variables outside the abstraction zeroed, the action, and the
task goal when the env gives one. A goal *aligned* with the variables (one class per categorical
variable, e.g. Chemical's goal colouring) is encoded like the state, and the per-variable agreement
<s_i, g_i> is an extra input; any other goal is a plain vector. The reward the env returns for the
step s_t -a_t-> s_{t+1} is predicted from s_{t+1}, so planning scores predicted next states.

Shape legend: B batch (any leading dims), d variables, P padded width, A action width, G goal width.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

GOAL_MODES = ("none", "aligned", "vector")


def reward_loss(pred: Tensor, target: Tensor, kind: str = "mse") -> Tensor:
    if kind == "l1":
        return (pred - target).abs().mean()
    return F.mse_loss(pred, target)


class RewardModel(nn.Module):
    def __init__(self, d: int, P: int, action_width: int, hidden=(128, 128), goal_mode: str = "none",
                 goal_width: int = 0):
        super().__init__()
        if goal_mode not in GOAL_MODES:
            raise ValueError(f"goal_mode {goal_mode!r} is not one of {', '.join(GOAL_MODES)}")
        self.d, self.P, self.goal_mode, self.action_width = d, P, goal_mode, action_width
        width = d * P + action_width
        if goal_mode == "aligned":
            width += d * P + d
        elif goal_mode == "vector":
            width += goal_width
        layers, prev = [], width
        for h in hidden:
            layers += [nn.Linear(prev, h), nn.ReLU()]
            prev = h
        layers.append(nn.Linear(prev, 1))
        self.net = nn.Sequential(*layers)
        self.register_buffer("abstraction", torch.ones(d, dtype=torch.bool))

    def set_abstraction(self, keep: Tensor) -> None:
        self.abstraction.copy_(keep.to(self.abstraction.device))

    def compact(self, keep: Tensor, goal: Tensor | None, idx: Tensor | None = None):
        """The model for planning on the abstraction's encodings only: f(x (E, N, t, P), a (E, N, A))
        -> (E, N), equal to forward() with the other variables zeroed; the goal (E, ...) is fixed, so
        its contribution to the first layer is computed once. `idx`: keep's indices, when the caller
        has them (finding them waits for a GPU)."""
        d, P = self.d, self.P
        first, rest = self.net[0], self.net[1:]
        w, b = first.weight, first.bias  # (h, in)
        idx = keep.nonzero().squeeze(-1) if idx is None else idx
        t = len(idx)
        w_state = w[:, :d * P].view(-1, d, P)[:, idx].reshape(w.shape[0], t * P)  # (h, t P)
        col = d * P
        w_act = w[:, col:col + self.action_width]
        col += self.action_width
        const = b
        w_match, g_keep = None, None
        if self.goal_mode == "aligned":
            g = goal.expand(goal.shape[0], d, P) if goal.dim() == 3 else goal
            const = b + g.reshape(g.shape[0], -1) @ w[:, col:col + d * P].T  # (E, h)
            w_match = w[:, col + d * P:col + d * P + d][:, idx]  # (h, t)
            g_keep = g[:, None, idx]  # (E, 1, t, P)
        elif self.goal_mode == "vector":
            const = b + goal.reshape(goal.shape[0], -1) @ w[:, col:].T
        const = const.unsqueeze(-2) if const.dim() == 2 else const  # (E, 1, h) or (h,)

        def reward(x: Tensor, a: Tensor) -> Tensor:
            h = x.flatten(-2) @ w_state.T + a @ w_act.T + const
            if w_match is not None:
                h = h + (x * g_keep).sum(-1) @ w_match.T
            return rest(h).squeeze(-1)
        return reward

    def forward(self, x_next: Tensor, action: Tensor, goal: Tensor | None = None) -> Tensor:
        """x_next (..., d, P), action (..., A), goal (..., d, P) aligned | (..., G) | None -> (...)."""
        x = x_next * self.abstraction[:, None].to(x_next.dtype)
        lead = x.shape[:-2]
        parts = [x.reshape(*lead, -1), action.expand(*lead, action.shape[-1])]
        if self.goal_mode == "aligned":
            g = goal.expand(*lead, *goal.shape[-2:])
            parts += [g.reshape(*lead, -1), (x * g).sum(-1)]
        elif self.goal_mode == "vector":
            parts.append(goal.expand(*lead, goal.shape[-1]))
        return self.net(torch.cat(parts, -1)).squeeze(-1)
