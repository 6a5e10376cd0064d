"""ECL's rewards as objects: r(x, a) for taking action a in state x, on ECL's variables.

Every objective has `raw(x, a)` (the quantity itself) and `score(x, a)`, what a policy maximises:
raw squashed by its own running scale, tanh(raw / s) with s an EMA of mean |raw|, as CDL normalises
its prediction-gap reward; `task` is not squashed. CEM planners call `score` on their candidates;
`latent_ecl.policies.rewards.ObjectiveReward` hands any objective to the actor-critic's `reward_fn`
hook (as Plan2Explore plugs its intrinsic reward into a Dreamer's imagination).

    name  what                                                               where it is used
    gap   empowerment gap  sum_i KL(P_causal(s'^i|s,a;M) || P_dense(s'^i|s,a))  Step 2 pi_e
    emp   causal empowerment I(s'; a | s; M)  ("w/ Emp")                       Step 2 pi_e
    cur   curiosity  E_{s'~dense}[NLL_causal - NLL_dense] = sum_i KL(dense||causal)  Step 3 bonus
    cau   the causal model's expected surprise sum_i H(dense, causal)  ("w/ Cau")  Step 3 bonus
    pred  prediction gap between the dense and causal models (as `cur`)       Step 1 collection
    task  predicted task reward r(E_causal[s'|s,a], a [, goal])                Step 3

Entropy terms of ECL's Eq. 10 are dropped for `gap`, as in the paper. `targets` and `inputs`
restrict an objective to some variables (e.g. the world-model blocks an actor-critic imagines);
the mask is always in the full (d, d+1) coordinates.

Shape legend: x (*batch, d, P) encodings, a (*batch, A); both broadcast (x (E, 1, d, P) with
a (E, N, A) gives (E, N)); K action samples of `emp`.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
import torch.nn.functional as F
from torch import Tensor

from latent_ecl.ecl import distributions as D
from latent_ecl.ecl.core import ECLCore
from latent_ecl.ecl.curiosity import RunningScale, expected_curiosity
from latent_ecl.ecl.empowerment import causal_empowerment, empowerment_gap
from latent_ecl.ecl.factored_model import FactoredView

# The dense mode builds one feature per (input, target, state): at an imagination batch (15 x 256
# states, 25 inputs, 24 targets, width 16) ~150 MB written to main memory and read back, every
# allocation page-faulted afresh. Cut into chunks of ~16 MB of features on CPU, the same work stays in
# cache: 2.0-2.4x faster for the curiosity bonus on 1 and 2 threads (measured on 2 cores, best chunk
# 256-512 states; scripts/bench.py's update_s shows it in the whole update).
CHUNK_BYTES = 16 * 2 ** 20


def in_chunks(fn: Callable[[Tensor, Tensor], Tensor], x: Tensor, a: Tensor, states: int) -> Tensor:
    """fn(x, a) -> (*batch) computed `states` samples at a time (one call when x and a do not
    share their batch shape, e.g. x (E, 1, d, P) broadcast against a (E, N, A), or on CUDA)."""
    batch = x.shape[:-2]
    if a.shape[:-1] != batch or batch.numel() <= states or x.device.type == "cuda":
        return fn(x, a)
    xf, af = x.reshape(-1, *x.shape[-2:]), a.reshape(-1, a.shape[-1])
    return torch.cat([fn(xf[i:i + states], af[i:i + states]) for i in range(0, len(xf), states)]).view(batch)


class Objective:
    name = ""
    normalised = True
    needs_mask = True

    def __init__(self, core: ECLCore, targets: Tensor | None = None, inputs: Tensor | None = None):
        if self.needs_mask and core.masks is None:
            raise ValueError(f"objective {self.name!r} compares the causal and dense models; "
                             "a dynamics model without a mask has no causal mode")
        self.core, self.targets, self.inputs = core, targets, inputs
        self.scale = RunningScale() if self.normalised else None

    def view(self) -> FactoredView:
        return self.core.model.view(self.targets, self.inputs)

    def chunked(self, fn: Callable[[FactoredView, Tensor, Tensor, Tensor], Tensor], x: Tensor, a: Tensor,
                copies: int = 1) -> Tensor:
        """fn(view, x, a, mask) on the current view and mask, in cache-sized chunks (`in_chunks`)."""
        view, mask = self.view(), self.core.mask()
        return in_chunks(lambda xc, ac: fn(view, xc, ac, mask), x, a, self.states_per_chunk(copies))

    def states_per_chunk(self, copies: int = 1) -> int:
        """States whose dense features (`copies` per state) fill `CHUNK_BYTES`."""
        model = self.core.model
        targets = model.d if self.targets is None else len(self.targets)
        inputs = model.d + 1 if self.inputs is None else len(self.inputs)
        return max(1, CHUNK_BYTES // (4 * targets * inputs * model.feature_width * copies))

    def raw(self, x: Tensor, a: Tensor) -> Tensor:
        raise NotImplementedError

    def normalise(self, raw: Tensor, update_scale: bool = True) -> Tensor:
        return raw if self.scale is None else self.scale(raw, update=update_scale)

    def score(self, x: Tensor, a: Tensor, update_scale: bool = True) -> Tensor:
        return self.normalise(self.raw(x, a), update_scale)

    def state_dict(self) -> dict:
        return self.scale.state_dict() if self.scale is not None else {}

    def load_state_dict(self, state: dict) -> None:
        if self.scale is not None:
            self.scale.load_state_dict(state)


class EmpowermentGap(Objective):
    name = "gap"

    def raw(self, x: Tensor, a: Tensor) -> Tensor:
        return self.chunked(empowerment_gap, x, a)


class Curiosity(Objective):
    name = "cur"
    kind = "cur"

    def raw(self, x: Tensor, a: Tensor) -> Tensor:
        kind = self.kind
        return self.chunked(lambda view, xc, ac, mask: expected_curiosity(view, xc, ac, mask, kind), x, a)


class PredictionGap(Curiosity):
    """Step 1's collection reward: the same expected prediction gap as `cur`, its own scale."""

    name = "pred"


class CausalSurprise(Curiosity):
    name = "cau"
    kind = "cau"


class CausalEmpowerment(Objective):
    """I(s'; a | s; M) with K actions a_k from `action_sampler(K)` (K, A) in the marginal."""

    name = "emp"

    def __init__(self, core: ECLCore, action_sampler: Callable[[int], Tensor], samples: int = 16,
                 targets: Tensor | None = None, inputs: Tensor | None = None):
        super().__init__(core, targets, inputs)
        self.action_sampler, self.samples = action_sampler, int(samples)

    def raw(self, x: Tensor, a: Tensor) -> Tensor:
        actions = self.action_sampler(self.samples)  # drawn once: every chunk marginalises the same K
        return self.chunked(lambda view, xc, ac, mask: causal_empowerment(view, xc, ac, mask, actions), x, a,
                            self.samples)


class TaskReward(Objective):
    """Predicted task reward of the step: the reward model on the causal model's mean next state,
    restricted to the causal state abstraction. `goal` (E, ...) encoded goal, or None."""

    name = "task"
    normalised = False
    needs_mask = False  # a dense baseline plans on its dense model

    def __init__(self, core: ECLCore, goal: Tensor | None = None):
        super().__init__(core)
        self.goal = goal

    def raw(self, x: Tensor, a: Tensor) -> Tensor:
        core, mask = self.core, self.core.mask()
        core.reward_model.set_abstraction(core.abstraction())
        if mask is None:
            x_next = D.expected(core.model.predict(x, a), core.model.layout)
        else:
            x_next = core.model.causal_view(mask).predict_mean(x, a)
        goal = self.goal
        if goal is not None:  # (E, ...) per env -> (E, 1, ..., goal dims) against x_next (E, N, ..., d, P)
            rank = x_next.dim() if core.goal.mode == "aligned" else x_next.dim() - 1
            goal = goal.view(goal.shape[0], *([1] * (rank - goal.dim())), *goal.shape[1:])
        return core.reward_model(x_next, a, goal)


OBJECTIVES: dict[str, type[Objective]] = {cls.name: cls for cls in (
    EmpowermentGap, CausalEmpowerment, Curiosity, CausalSurprise, PredictionGap, TaskReward)}


def make_objective(name: str, core: ECLCore, **kwargs) -> Objective:
    """The objective called `name` (see the table above) on `core`."""
    if name not in OBJECTIVES:
        raise ValueError(f"unknown objective {name!r}; valid: {', '.join(OBJECTIVES)}")
    return OBJECTIVES[name](core, **kwargs)


def action_sampler(action, low=-1.0, high=1.0, device="cpu", generator: torch.Generator | None = None
                   ) -> Callable[[int], Tensor]:
    """K model-input actions: distinct one-hots for a discrete action (with repeats only when K
    exceeds the number of actions), uniform in [low, high] for a continuous one."""
    low = torch.as_tensor(low, dtype=torch.float32, device=device)
    high = torch.as_tensor(high, dtype=torch.float32, device=device)

    def sample(K: int) -> Tensor:
        if action.categorical:
            n = action.classes
            idx = (torch.randperm(n, device=device, generator=generator)[:K] if K <= n
                   else torch.randint(0, n, (K,), device=device, generator=generator))
            return F.one_hot(idx, n).float()
        u = torch.rand(K, action.dim, device=device, generator=generator)
        return low + u * (high - low)
    return sample
