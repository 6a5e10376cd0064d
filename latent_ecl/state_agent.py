"""The state agent: dynamics model + mask learner + reward model + CEM policies (SPEC §6).

One class serves ECL (con / sco / cit masks) and the baselines: CDL and REG are the same pieces
with Step 2 and the curiosity bonus switched off, MLP and GNN swap the factored model for a dense
one (no mask). Policies, all CEM on learned models:
- "random": uniform actions (Step 1 start);
- "gap":    Step-1 collection, reward tanh(prediction gap between dense and causal models);
- "emp":    Step 2's pi_e, reward = empowerment gap KL(causal || dense) (or causal empowerment, w/ Emp);
- "task":   Step 3, predicted task reward over the horizon on the causal model and reward model, plus
            lambda * normalised curiosity for the first step (where both models see the real state).

Shape legend: B batch, E envs, N candidates, H horizon, d variables, P padded width, A action width.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from encoders.identity import IdentityEncoder
from encoders.variables import Variable, Variables
from latent_ecl import distributions as D
from latent_ecl.abstraction import state_abstraction
from latent_ecl.baselines import GNNDynamics, MLPDynamics
from latent_ecl.cem import CEM
from latent_ecl.curiosity import RunningScale, expected_curiosity
from latent_ecl.empowerment import causal_empowerment, empowerment_gap
from latent_ecl.factored_model import CausalView, FactoredDynamics
from latent_ecl.masks import CitMask, ConMask, MaskLearner, ScoMask
from latent_ecl.reward_model import RewardModel, reward_loss
from latent_ecl.state_config import StateConfig

POLICIES = ("random", "gap", "emp", "task")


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


class StateAgent:
    def __init__(self, cfg: StateConfig, variables: Variables, action: Variable, goal: GoalSpec,
                 action_low=-1.0, action_high=1.0, device: torch.device | str = "cpu"):
        self.cfg, self.variables, self.action, self.goal = cfg, variables, action, goal
        self.device = torch.device(device)
        self.encoder = IdentityEncoder(variables, action)
        d, P = len(variables), variables.width
        self.d = d
        m = cfg.model
        if m.kind == "factored":
            self.model = FactoredDynamics(variables, action, m.feature_dims, m.head_dims,
                                          m.logstd_min, m.logstd_max)
        elif m.kind == "mlp":
            self.model = MLPDynamics(variables, action, m.mlp_dims, m.logstd_min, m.logstd_max)
        else:
            self.model = GNNDynamics(variables, action, m.gnn_dim, m.gnn_layers, m.logstd_min, m.logstd_max)
        self.model.to(self.device)
        self.masks = self._mask_learner() if self.model.has_mask else None
        self.model_opt = torch.optim.Adam(self.model.parameters(), lr=m.lr)
        mask_params = self.masks.parameters() if self.masks is not None else []
        self.mask_opt = torch.optim.Adam(mask_params, lr=cfg.mask.sco_lr) if mask_params else None
        self.reward_model = RewardModel(d, P, action.width, cfg.reward.hidden, goal.mode, goal.width)
        self.reward_model.to(self.device)
        self.reward_opt = torch.optim.Adam(self.reward_model.parameters(), lr=cfg.reward.lr)
        p = cfg.planner
        self.cem = CEM(action, p.candidates, p.iterations, p.top, p.horizon, p.action_noise, p.eps,
                       p.std_scale, action_low, action_high)
        h1 = cfg.pipeline.step2_horizon
        self.cem_explore = CEM(action, p.candidates, p.iterations, p.top, h1, p.action_noise, p.eps,
                               p.std_scale, action_low, action_high)
        self.action_low = torch.as_tensor(action_low, dtype=torch.float32, device=self.device)
        self.action_high = torch.as_tensor(action_high, dtype=torch.float32, device=self.device)
        self.scales = {k: RunningScale() for k in ("gap", "emp", "cur")}
        self.model_updates = 0
        self.reward_updates = 0
        self._plan_cache = None

    def _mask_learner(self) -> MaskLearner:
        c, d = self.cfg.mask, self.d
        if c.kind == "con":
            return ConMask(d, c.threshold, c.ema, c.every, c.batch, self.device)
        if c.kind == "sco":
            return ScoMask(d, c.sco_l1, c.sco_warmup, c.sco_init_prob, c.sco_action_init_prob, self.device)
        if c.kind == "cit":
            return CitMask(self.variables, self.action, c.cit_alpha, c.cit_max_depth, c.cit_max_subsets,
                           c.cit_method, c.cit_bins, c.cit_every, c.cit_samples, self.device)
        raise ValueError(f"mask kind {c.kind!r} needs a factored model; valid: con, sco, cit")

    # -- tensors from replay batches ---------------------------------------------------------------
    def encode(self, obs) -> Tensor:
        return self.encoder.observe(torch.as_tensor(obs, device=self.device))

    def encode_action(self, action) -> Tensor:
        return self.encoder.encode_action(torch.as_tensor(action, device=self.device))

    def encode_goal(self, goal) -> Tensor | None:
        """(..., G) raw goal -> (..., d, P) aligned encoding or (..., G) float; None without a goal."""
        if self.goal.mode == "none" or goal is None:
            return None
        g = torch.as_tensor(goal, dtype=torch.float32, device=self.device)
        if self.goal.mode == "vector":
            return g
        cat = torch.as_tensor(self.variables.categorical_indices, device=self.device)
        out = g.new_zeros(*g.shape[:-1], self.d, self.variables.width)
        out[..., cat, :] = F.one_hot(g.round().long(), self.variables.width).float()
        return out

    # -- masks -------------------------------------------------------------------------------------
    def mask(self) -> Tensor | None:
        return self.masks.mask() if self.masks is not None else None

    def abstraction(self) -> Tensor:
        m = self.mask()
        return torch.ones(self.d, dtype=torch.bool, device=self.device) if m is None else state_abstraction(m)

    # -- updates -----------------------------------------------------------------------------------
    def update_model(self, xs: Tensor, actions: Tensor, train_model: bool = True) -> dict[str, float]:
        """One gradient step on a window xs (B, T+1, d, P), actions (B, T, A). With
        train_model=False only the mask logits (sco) learn, from the causal mode (Step 2)."""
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
            logs["mask_penalty"] = float(penalty.detach())
        else:
            loss, logs = self.model.loss(xs, actions)
        self.model_opt.zero_grad(set_to_none=True)
        if self.mask_opt is not None:
            self.mask_opt.zero_grad(set_to_none=True)
        loss.backward()
        if train_model:
            torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.cfg.model.grad_clip)
            self.model_opt.step()
            self.model_updates += 1
        if self.mask_opt is not None:
            self.mask_opt.step()
        return logs

    def update_mask(self, x: Tensor, a: Tensor, x_next: Tensor) -> dict[str, float]:
        if self.masks is None:
            return {}
        return self.masks.update(self.model, {"x": x, "action": a, "x_next": x_next})

    def update_reward(self, x_next: Tensor, a: Tensor, reward: Tensor,
                      goal: Tensor | None) -> dict[str, float]:
        self.reward_model.set_abstraction(self.abstraction())
        pred = self.reward_model(x_next, a, goal)
        loss = reward_loss(pred, reward, self.cfg.reward.loss)
        self.reward_opt.zero_grad(set_to_none=True)
        loss.backward()
        self.reward_opt.step()
        self.reward_updates += 1
        return {"reward_loss": float(loss.detach())}

    # -- acting ------------------------------------------------------------------------------------
    def random_actions(self, E: int) -> Tensor:
        if self.action.categorical:
            return torch.randint(0, self.action.classes, (E,), device=self.device)
        u = torch.rand(E, self.action.dim, device=self.device)
        return self.action_low + u * (self.action_high - self.action_low)

    def act(self, obs, goal, policy: str, explore: bool = True, bonus_lambda: float | None = None) -> Tensor:
        """obs (E, R) raw states, goal (E, G) or None -> (E,) long | (E, A) float actions."""
        if policy not in POLICIES:
            raise ValueError(f"unknown policy {policy!r}; valid: {', '.join(POLICIES)}")
        E = len(obs)
        if policy == "random" or (policy in ("gap", "emp") and self.masks is None):
            return self.random_actions(E)
        x0 = self.encode(obs)  # (E, d, P)
        with torch.no_grad():
            if policy == "task":
                g = self.encode_goal(goal)
                lam = self.cfg.pipeline.curiosity_lambda if bonus_lambda is None else bonus_lambda
                score = self._task_score(x0, g, lam if self.masks is not None else 0.0)
                return self.cem.plan(score, E, self.device, explore=explore)
            score = self._explore_score(x0, policy)
            return self.cem_explore.plan(score, E, self.device, explore=explore)

    def _first_step_table(self, x0: Tensor, fn) -> Tensor | None:
        """Discrete actions: fn(x (E, 1, d, P), a (1, n, A)) for every action once -> (E, n)."""
        if not self.action.categorical:
            return None
        n = self.action.classes
        return fn(x0[:, None], torch.eye(n, device=self.device)[None])

    def _bonus(self, x0: Tensor, a0: Tensor, table: Tensor | None, fn) -> Tensor:
        """Bonus of each candidate's first action a0 (E, N, A) -> (E, N)."""
        if table is not None:
            return table.gather(1, a0.argmax(-1))
        return fn(x0[:, None], a0)

    def _explore_score(self, x0: Tensor, policy: str):
        view, mask = self.model.view(), self.mask()
        pipe = self.cfg.pipeline
        if policy == "gap":
            raw = lambda x, a: expected_curiosity(view, x, a, mask, "cur")  # noqa: E731
            scale = self.scales["gap"]
        elif pipe.empowerment == "gap":
            raw = lambda x, a: empowerment_gap(view, x, a, mask)  # noqa: E731
            scale = self.scales["emp"]
        else:
            samples = self._action_samples(pipe.empowerment_samples)
            raw = lambda x, a: causal_empowerment(view, x, a, mask, samples)  # noqa: E731
            scale = self.scales["emp"]
        table = self._first_step_table(x0, raw)
        if table is not None:
            scale.update(table)

        def score(actions: Tensor) -> Tensor:  # (E, N, H, A) -> (E, N)
            total = scale(self._bonus(x0, actions[:, :, 0], table, raw), update=table is None)
            x = x0[:, None]
            for h in range(1, actions.shape[2]):  # longer horizons: causal mean rollout
                x = D.expected(view.predict(x, actions[:, :, h - 1], mask), view.layout)
                total = total + scale(raw(x, actions[:, :, h]), update=False)
            return total
        return score

    def _action_samples(self, K: int) -> Tensor:
        if self.action.categorical:
            n = self.action.classes
            idx = torch.randperm(n, device=self.device)[:K] if K <= n else torch.randint(0, n, (K,))
            return F.one_hot(idx, n).float()
        return self.random_actions(K)

    def _rollout_model(self):
        """(abstraction (d,) bool, targets (t,), predict_mean(x (E, N, t, P), a) -> (E, N, t, P))
        for the planner, cached while neither the mask nor the weights change (the sliced weights
        of a CausalView are copies). Without a mask: every variable and the dense model."""
        mask = self.mask()
        key = (self.model_updates, None if mask is None else mask.cpu().numpy().tobytes())
        if self._plan_cache is None or self._plan_cache[0] != key:
            if mask is None:
                keep = torch.ones(self.d, dtype=torch.bool, device=self.device)
                layout = self.model.layout
                predict = lambda x, a: D.expected(self.model.predict(x, a), layout)  # noqa: E731
            else:
                keep = state_abstraction(mask)
                view = CausalView(self.model, mask, keep.nonzero().squeeze(-1), compact=True)
                predict = view.predict_mean if bool(keep.any()) else None
            self._plan_cache = (key, keep, keep.nonzero().squeeze(-1), predict)
        return self._plan_cache[1:]

    def _task_score(self, x0: Tensor, goal: Tensor | None, lam: float):
        """Planning return of candidates: predicted rewards of a mean rollout on the abstraction,
        plus lam * normalised curiosity of the first step."""
        keep, targets, predict = self._rollout_model()
        self.reward_model.set_abstraction(keep)
        reward = self.reward_model.compact(keep, goal)
        mask = self.mask()

        def step(x: Tensor, a: Tensor) -> tuple[Tensor, Tensor]:
            """x (E, 1|N, t, P), a (E, N, A) -> next mean encoding (E, N, t, P), reward (E, N)."""
            if predict is not None:  # an empty abstraction: nothing the actions change is modelled
                x = predict(x, a)
            else:
                x = x.expand(max(x.shape[0], a.shape[0]), a.shape[1], *x.shape[2:])
            return x, reward(x, a)

        x_abs = x0[:, targets][:, None]  # (E, 1, t, P)
        first = None
        if self.action.categorical:  # the first step takes one of n actions: model it once for each
            first = step(x_abs, torch.eye(self.action.classes, device=self.device)[None])
        table, bonus_fn = None, None
        if lam > 0:
            kind = self.cfg.pipeline.shaping
            full_view = self.model.view()
            bonus_fn = lambda x, a: expected_curiosity(full_view, x, a, mask, kind)  # noqa: E731
            table = self._first_step_table(x0, bonus_fn)
            if table is not None:
                self.scales["cur"].update(table)

        def score(actions: Tensor) -> Tensor:  # (E, N, H, A) -> (E, N)
            E, N, H = actions.shape[:3]
            if first is not None:
                idx = actions[:, :, 0].argmax(-1)  # (E, N)
                x = first[0].gather(1, idx[:, :, None, None].expand(E, N, *first[0].shape[2:]))
                total = first[1].gather(1, idx)
            else:
                x, total = step(x_abs, actions[:, :, 0])
            for h in range(1, H):
                x, r = step(x, actions[:, :, h])
                total = total + r
            if lam > 0:
                bonus = self._bonus(x0, actions[:, :, 0], table, bonus_fn)
                total = total + lam * self.scales["cur"](bonus, update=table is None)
            return total
        return score

    # -- evaluation helpers ------------------------------------------------------------------------
    @torch.no_grad()
    def predict_next(self, x: Tensor, a: Tensor) -> Tensor:
        """Most likely next encoding under the agent's model (causal mode when it has a mask)."""
        params = self.model.predict(x, a, self.mask()) if self.masks is not None else self.model.predict(x, a)
        return D.mode(params, self.model.layout)

    # -- checkpoint --------------------------------------------------------------------------------
    def state_dict(self) -> dict:
        return {"model": self.model.state_dict(), "model_opt": self.model_opt.state_dict(),
                "mask": self.masks.state_dict() if self.masks is not None else {},
                "mask_opt": self.mask_opt.state_dict() if self.mask_opt is not None else {},
                "reward_model": self.reward_model.state_dict(), "reward_opt": self.reward_opt.state_dict(),
                "scales": {k: s.state_dict() for k, s in self.scales.items()},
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
        for k, s in self.scales.items():
            s.load_state_dict(state["scales"][k])
        self.model_updates = int(state["model_updates"])
        self.reward_updates = int(state["reward_updates"])
