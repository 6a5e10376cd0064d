"""Cross-entropy-method planner, batched over envs x candidates x horizon (CDL's CEM).

Discrete actions: one categorical per horizon step, initialised uniform, refit to the counts of the
top sequences; the executed action is the argmax of step 0 (epsilon-random). Continuous actions:
a Normal per step and dimension, refit to the top sequences; the executed action is the step-0 mean
plus N(0, action_noise^2), clipped to the bounds.

`score_fn(actions) -> returns` gets every candidate of every env at once: actions (E, N, H, A) as
model inputs (one-hot for discrete) and returns (E, N). Shape legend: E envs, N candidates,
H horizon, A action width, K top candidates, n discrete actions.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

from encoders.variables import Variable


@dataclass
class PlannerConfig:
    candidates: int = 64
    iterations: int = 5
    top: int = 32
    horizon: int = 3
    action_noise: float = 0.03  # continuous: Gaussian noise on the executed action
    eps: float = 0.05  # discrete: probability of a uniformly random action
    std_scale: float = 1.0  # continuous: initial std of the sampling distribution


class CEM:
    def __init__(self, action: Variable, candidates: int = 64, iterations: int = 5, top: int = 32,
                 horizon: int = 3, action_noise: float = 0.03, eps: float = 0.05, std_scale: float = 1.0,
                 low: float | Tensor = -1.0, high: float | Tensor = 1.0):
        if not 0 < top <= candidates:
            raise ValueError(f"CEM needs 0 < top ({top}) <= candidates ({candidates})")
        self.action = action
        self.candidates, self.iterations, self.top, self.horizon = candidates, iterations, top, horizon
        self.action_noise, self.eps, self.std_scale = action_noise, eps, std_scale
        self.low, self.high = low, high
        self._bounds: dict[torch.device, tuple[Tensor, Tensor]] = {}

    def plan(self, score_fn: Callable[[Tensor], Tensor], envs: int, device="cpu",
             generator: torch.Generator | None = None, explore: bool = True) -> Tensor:
        """-> (E,) long discrete actions or (E, A) float continuous actions."""
        with torch.no_grad():
            if self.action.categorical:
                return self._discrete(score_fn, envs, torch.device(device), generator, explore)
            return self._continuous(score_fn, envs, torch.device(device), generator, explore)

    def _discrete(self, score_fn, E, device, gen, explore) -> Tensor:
        n, N, H, K = self.action.classes, self.candidates, self.horizon, self.top
        probs = torch.full((E * H, n), 1.0 / n, device=device)
        for _ in range(self.iterations):
            idx = torch.multinomial(probs, N, replacement=True, generator=gen)  # (E*H, N)
            idx = idx.view(E, H, N).transpose(1, 2)  # (E, N, H)
            returns = score_fn(F.one_hot(idx, n).float())  # (E, N)
            best = returns.topk(K, dim=1).indices  # (E, K)
            elite = idx.gather(1, best[..., None].expand(E, K, H))  # (E, K, H)
            probs = F.one_hot(elite, n).float().mean(1).reshape(E * H, n)
        action = probs.view(E, H, n)[:, 0].argmax(-1)
        if explore and self.eps > 0:
            rand = torch.rand(E, device=device, generator=gen) < self.eps
            action = torch.where(rand, torch.randint(0, n, (E,), device=device, generator=gen), action)
        return action

    def _continuous(self, score_fn, E, device, gen, explore) -> Tensor:
        A, N, H, K = self.action.dim, self.candidates, self.horizon, self.top
        if device not in self._bounds:  # uploaded once per device, not at every plan
            self._bounds[device] = (torch.as_tensor(self.low, dtype=torch.float32, device=device),
                                    torch.as_tensor(self.high, dtype=torch.float32, device=device))
        low, high = self._bounds[device]
        mean = torch.zeros(E, 1, H, A, device=device).clamp(low, high)
        std = torch.full((E, 1, H, A), float(self.std_scale), device=device)
        for _ in range(self.iterations):
            noise = torch.randn(E, N, H, A, device=device, generator=gen)
            cand = torch.maximum(torch.minimum(mean + std * noise, high), low)  # (E, N, H, A)
            returns = score_fn(cand)
            best = returns.topk(K, dim=1).indices
            elite = cand.gather(1, best[:, :, None, None].expand(E, K, H, A))  # (E, K, H, A)
            mean = elite.mean(1, keepdim=True)
            std = elite.std(1, keepdim=True).clamp_min(1e-6)
        action = mean[:, 0, 0]
        if explore and self.action_noise > 0:
            action = action + self.action_noise * torch.randn(E, A, device=device, generator=gen)
        return torch.maximum(torch.minimum(action, high), low)
