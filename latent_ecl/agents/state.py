"""The state agent: ECL on a state env's own variables (identity encoder), acting by CEM planning.

One class serves ECL (con / sco / cit masks) and the baselines: CDL and REG are the same pieces
with Step 2 and the curiosity bonus switched off, MLP and GNN swap the factored model for a dense
one (no mask). The learned pieces are an `ECLCore`; the policies are CEM on its objectives:

    stage   policy                                                           objective(s)
    random  uniform actions (the run loop)
    step1   CEM on the prediction gap (`pipeline.collection=pred`) or random   pred
            (or the env's scripted contact seeker: `collection=scripted`, a reference only)
    step2   pi_e: CEM on the empowerment gap (or causal empowerment, w/ Emp)  gap | emp
    step3   CEM on the predicted task reward over the horizon, plus           task + lambda cur | cau
            lambda * the normalised bonus of the first step (where both models see the real state)
    sim     "w/ Sim": the step3 policy while everything learns at once
    eval    the step3 policy without exploration noise and without the bonus

Pipeline, in env steps:
  Step 1  [0, step1_steps): random actions for `init_random_steps`, then the collection policy;
          the dynamics model, the mask and the reward model learn.
  Step 2  [step1, step1 + step2_steps) if enabled: pi_e collects; the dynamics network is frozen
          (`pipeline.step2_train_model` lets it learn on pi_e's and Step 1's data); the mask (CMI on
          pi_e's data / sco logits) and the reward model learn.
  Step 3  afterwards; the reward model keeps learning. Baselines without Step 2 spend its budget
          in Step 1.
Replays: `train` and `heldout` (a share of the Step-1 episodes, for CMI estimates), `step2` (pi_e's).
Every stored step carries the index of the stage that took it (`stage`, into `stages(cfg).names`),
so evaluation can split the collected data by stage.

Shape legend: B batch, E envs, N candidates, H horizon, d variables, P padded width, A action width.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass

import gymnasium as gym
import numpy as np
import torch
from torch import Tensor

from encoders.identity import IdentityEncoder
from encoders.variables import Variable, Variables
from latent_ecl.agents.base import Agent
from latent_ecl.ecl import distributions as D
from latent_ecl.ecl.abstraction import state_abstraction
from latent_ecl.ecl.core import ECLCore, GoalSpec, goal_spec_from
from latent_ecl.ecl.objectives import Objective, action_sampler, make_objective
from latent_ecl.errors import ConfigError
from latent_ecl.eval.graph_metrics import score_graph
from latent_ecl.policies.cem import CEM
from latent_ecl.runtime.config import Config
from latent_ecl.runtime.device import to_device
from latent_ecl.runtime.loop import StageSchedule, UniformRandomPolicy, UpdateRatio, mixed_source

REPLAY_CAPACITY = 1_000_000


@dataclass
class EnvInfo:
    """What the agent needs to know of a state env: its variables, action, goal and true graph."""

    variables: Variables
    action: Variable
    goal: GoalSpec
    action_space: gym.Space
    true_graph: np.ndarray | None = None
    scripted_policy: Callable | None = None  # seed -> the env's scripted collection policy, if it has one

    @property
    def low(self) -> np.ndarray:
        return np.asarray(getattr(self.action_space, "low", -1.0), np.float32)

    @property
    def high(self) -> np.ndarray:
        return np.asarray(getattr(self.action_space, "high", 1.0), np.float32)

    @classmethod
    def from_env(cls, env) -> EnvInfo:
        u = env.unwrapped
        for attr in ("variables", "action_variables"):
            if not hasattr(u, attr):
                raise TypeError(f"{type(u).__name__} is not a state env: it has no `{attr}`")
        variables = Variables.from_dicts(u.variables)
        if len(u.action_variables) != 1:
            raise ValueError("state envs describe their action as ONE action variable")
        true_graph = np.asarray(u.true_graph) if getattr(u, "true_graph", None) is not None else None
        _, info = env.reset()
        action = Variable.from_dict(u.action_variables[0])
        return cls(variables, action, goal_spec_from(info.get("goal"), variables),
                   env.action_space, true_graph, getattr(u, "scripted_policy", None))


class StateAgent(Agent):
    replay_splits = ("train", "heldout", "step2")
    replay_capacity = REPLAY_CAPACITY
    stage_in_replay = True

    def __init__(self, cfg: Config, info: EnvInfo, device: torch.device | str = "cpu"):
        self.cfg, self.info = cfg, info
        self.variables, self.action, self.goal = info.variables, info.action, info.goal
        self.device = torch.device(device)
        self.encoder = IdentityEncoder(info.variables, info.action).to(self.device)
        self.core = ECLCore(info.variables, info.action, cfg.dynamics, cfg.mask, cfg.reward, info.goal,
                            self.device)
        self.d = len(info.variables)
        self.num_envs = self.eval_parallel = cfg.pipeline.num_envs
        self.info_keys = ("goal",) if info.goal.mode != "none" else ()
        p, pipe = cfg.planner, cfg.pipeline
        self.cem = CEM(info.action, p.candidates, p.iterations, p.top, p.horizon, p.action_noise, p.eps,
                       p.std_scale, info.low, info.high)
        self.cem_explore = CEM(info.action, p.candidates, p.iterations, p.top, pipe.step2_horizon,
                               p.action_noise, p.eps, p.std_scale, info.low, info.high)
        self.random = UniformRandomPolicy(info.action_space, cfg.seed + 1)
        self.scripted, self.scripted_rng = None, None
        if pipe.collection == "scripted":
            if info.scripted_policy is None:
                raise ConfigError("pipeline.collection=scripted needs an env with a scripted contact-seeking "
                                  "policy (`scripted_policy`); envs with one: physical")
            if not 0.0 <= pipe.scripted_prob <= 1.0:
                raise ConfigError(f"pipeline.scripted_prob must be in [0, 1]; got {pipe.scripted_prob}")
            self.scripted = info.scripted_policy(cfg.seed + 2)
            self.scripted_rng = np.random.default_rng(cfg.seed + 3)  # which steps it takes
        self.objectives: dict[str, Objective] = {}
        if self.core.masks is not None:
            self.objectives["pred"] = make_objective("pred", self.core)
            if pipe.empowerment == "emp":
                sampler = action_sampler(info.action, info.low, info.high, self.device)
                self.objectives["explore"] = make_objective("emp", self.core, action_sampler=sampler,
                                                            samples=pipe.empowerment_samples)
            else:
                self.objectives["explore"] = make_objective("gap", self.core)
            if pipe.shaping != "none":
                self.objectives["bonus"] = make_objective(pipe.shaping, self.core)
        self.model_ratio = UpdateRatio(cfg.dynamics.updates_per_step)
        self.reward_ratio = UpdateRatio(cfg.reward.updates_per_step)
        self.mask_clock = 0
        self._plan_cache = None

    # shortcuts used by evaluation and the benchmarks
    @property
    def model(self):
        return self.core.model

    @property
    def masks(self):
        return self.core.masks

    def mask(self) -> Tensor | None:
        return self.core.mask()

    # -- tensors from replay batches ---------------------------------------------------------------
    def encode(self, obs) -> Tensor:
        """Raw states (..., R), numpy or a tensor -> (..., d, P) on the agent's device; range-checked
        on the host before the upload."""
        self.encoder.check(obs)
        return self.encoder.encode(to_device(obs, self.device, torch.float32), check=False)

    def encode_action(self, action) -> Tensor:
        self.encoder.check_action(action)
        return self.encoder.encode_action(to_device(action, self.device), check=False)

    def sample_window(self, replay, batch: int, length: int, rng: np.random.Generator, replace: bool = True):
        """(B, T+1, d, P) encodings, (B, T, A) actions, (B, T) rewards, goals of the transitions.
        replace=False: distinct windows, B capped at the number the replay holds."""
        b = replay.sample(batch, length, rng, within_episode=True, replace=replace)
        xs = self.encode(b["obs"])
        actions = self.encode_action(b["action"][:, 1:])
        rewards = to_device(b["reward"][:, 1:], self.device)
        goals = self.core.encode_goal(b["goal"][:, 1:]) if "goal" in b else None
        return xs, actions, rewards, goals

    # -- the run loop's interface ------------------------------------------------------------------
    def stages(self, cfg: Config) -> StageSchedule:
        p = cfg.pipeline
        if p.simultaneous:
            return StageSchedule([("random", p.init_random_steps), ("sim", None)])
        step1_end = p.step1_steps if p.step2 else p.step1_steps + p.step2_steps  # baselines: no Step 2
        stages = [("random", p.init_random_steps), ("step1", step1_end)]
        if p.step2:
            stages.append(("step2", p.step1_steps + p.step2_steps))
        return StageSchedule(stages + [("step3", None)])

    def episode_split(self, stage: str, rng: np.random.Generator) -> str:
        if stage == "step2":
            return "step2"
        return "heldout" if rng.random() < self.cfg.dynamics.heldout_fraction else "train"

    def act(self, batch: dict[str, np.ndarray], state=None, stage: str = "eval", explore: bool = True):
        """obs (E, R) raw states [, goal (E, G)] -> actions (E,) int | (E, A) float, numpy."""
        pipe, has_mask = self.cfg.pipeline, self.core.masks is not None
        policy = {"step1": pipe.collection, "step2": "explore",
                  "step3": "task", "sim": "task", "eval": "task"}.get(stage)
        if policy is None:
            raise ValueError(f"unknown stage {stage!r}; valid: step1, step2, step3, sim, eval")
        if policy == "scripted":
            return self._scripted_act(batch), None
        if policy == "random" or (policy != "task" and not has_mask):
            return self.random.act(batch)
        x0 = self.encode(batch["obs"])  # (E, d, P)
        E = len(x0)
        with torch.no_grad():
            if policy == "task":
                goal = self.core.encode_goal(batch.get("goal"))
                lam = 0.0 if stage == "eval" or "bonus" not in self.objectives else pipe.curiosity_lambda
                actions = self.cem.plan(self._task_score(x0, goal, lam), E, self.device,
                                        explore=explore and stage != "eval")
            else:
                score = self._explore_score(x0, self.objectives[policy])
                actions = self.cem_explore.plan(score, E, self.device, explore=explore)
        return actions.cpu().numpy(), None

    def _scripted_act(self, batch: dict[str, np.ndarray]) -> np.ndarray:
        """The env's scripted policy on every env (it keeps its plans), a uniform random action
        instead on a (1 - scripted_prob) share of them."""
        actions = np.asarray(self.scripted.act(batch["obs"], batch.get("is_first")))
        random_actions, _ = self.random.act(batch)
        take_random = self.scripted_rng.random(len(actions)) >= self.cfg.pipeline.scripted_prob
        return np.where(take_random, random_actions, actions)

    def learn(self, stage: str, env_steps: int, replays, rng: np.random.Generator) -> list[dict[str, float]]:
        """The learning that follows `env_steps` env steps in `stage`: model updates at
        `dynamics.updates_per_step` (a mask estimate every `mask.every` of them) and reward-model
        updates at `reward.updates_per_step`."""
        train, heldout, step2 = replays["train"], replays["heldout"], replays["step2"]
        if stage == "random" or not _has_window(train, self.cfg.dynamics.pred_steps + 1):
            return []
        cfg, masks, core = self.cfg, self.core.masks, self.core
        T = cfg.dynamics.pred_steps + 1
        train_model = cfg.pipeline.trains_model(stage)
        in_step2 = stage == "step2" and _has_window(step2, T)
        if masks is not None and masks.distinct_samples:
            # model-free tests (cit): every transition the replay holds counts, each one once -- a
            # p-value on resampled duplicates is overconfident (every edge looked significant)
            step1_source = train
        else:
            step1_source = heldout if _has_window(heldout, 2) else train
        mask_source = step2 if in_step2 else step1_source
        mask_learns = masks is not None and stage in ("step1", "step2", "sim")
        out = []
        for _ in range(self.model_ratio.add(env_steps)):
            logs: dict[str, float] = {}
            if train_model or (stage == "step2" and core.mask_opt is not None):
                # Step 2 with sco: only the mask logits learn, on pi_e's data (dense network frozen);
                # a network that learns in Step 2 takes pi_e's and Step 1's data half and half
                source = mixed_source(rng, train_model, step2, train) if in_step2 else train
                xs, acts, _, _ = self.sample_window(source, cfg.dynamics.batch_size, T, rng)
                logs.update(core.update_model(xs, acts, train_model=train_model))
            self.mask_clock += 1
            if mask_learns and masks.update_every and self.mask_clock % masks.update_every == 0:
                source = mixed_source(rng, in_step2 and cfg.pipeline.step2_mask_data == "all", mask_source,
                                      step1_source)
                xs, acts, _, _ = self.sample_window(source, masks.update_batch, 2, rng,
                                                    replace=not masks.distinct_samples)
                logs.update(core.update_mask(xs[:, 0], acts[:, 0], xs[:, 1]))
            if mask_learns and masks.test_every and self.mask_clock % masks.test_every == 0:
                pool = self._test_pool(stage, replays, rng)
                if pool is not None:
                    logs.update(core.test_mask(*pool))
            out.append(logs)
        for _ in range(self.reward_ratio.add(env_steps)):
            source = mixed_source(rng, in_step2, train, step2)
            xs, acts, rewards, goals = self.sample_window(source, cfg.reward.batch_size, 2, rng)
            reward_logs = core.update_reward(xs[:, 1], acts[:, 0], rewards[:, 0],
                                             None if goals is None else goals[:, 0])
            if out:
                out[-1].update(reward_logs)
            else:
                out.append(reward_logs)
        return [logs for logs in out if logs]

    def _test_pool(self, stage: str, replays, rng: np.random.Generator
                   ) -> tuple[Tensor, Tensor, Tensor] | None:
        """Distinct transitions the dynamics network has not trained on, for the edge test, at most
        `mask.test_samples`: Step 1's held-out episodes and, once Step 2 has begun with the network
        frozen, pi_e's (each replay's share in proportion to its size). -> x, a, x_next; None while
        nothing is held out."""
        sources = [replays["heldout"]]
        if stage != "step1" and not self.cfg.pipeline.step2_train_model:
            sources.append(replays["step2"])
        counts = [r.windows(2) if len(r) >= 2 else 0 for r in sources]
        total, cap = sum(counts), self.cfg.mask.test_samples
        if total < 2:  # nothing held out yet: no test (training data would be biased by the fit)
            return None
        take = [c if total <= cap else int(cap * c / total) for c in counts]
        parts = [self.sample_window(r, k, 2, rng, replace=False)[:2] for r, k in zip(sources, take) if k > 0]
        xs = torch.cat([p[0] for p in parts])
        acts = torch.cat([p[1] for p in parts])
        return xs[:, 0], acts[:, 0], xs[:, 1]

    def graph_scores(self) -> dict | None:
        if self.core.masks is None or self.info.true_graph is None:
            return None
        return score_graph(self.mask().cpu().numpy(), self.info.true_graph, self.core.scores().cpu().numpy())

    def log_extras(self) -> dict[str, float]:
        row = {"model_updates": self.core.model_updates}
        g = self.graph_scores()
        if g is not None:
            row.update({f"graph_{k}": g[k] for k in ("f1", "precision", "recall", "roc_auc")
                        if g[k] is not None})
        return row

    def progress(self, row: dict) -> dict[str, str]:
        if "graph_f1" not in row:
            return {}
        return {"stage": str(row.get("stage", "")), "f1": f"{row['graph_f1']:.3f}"}

    def save_artifacts(self, run) -> None:
        if self.core.masks is not None:
            test = self.core.masks.last_test
            extra = {} if test is None else {"test_pvalue": test.pvalue.cpu().numpy(),
                                             "test_estimate": test.estimate.cpu().numpy()}
            run.save_causal_mask(self.mask().cpu().numpy(), self.core.scores().cpu().numpy(),
                                 self.variables.names, **extra)

    # -- planning ----------------------------------------------------------------------------------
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

    def _explore_score(self, x0: Tensor, objective: Objective):
        """Candidates' sum of the objective's normalised score along a causal mean rollout."""
        view, mask = self.model.view(), self.mask()
        table = self._first_step_table(x0, objective.raw)
        if table is not None:
            objective.scale.update(table)

        def score(actions: Tensor) -> Tensor:  # (E, N, H, A) -> (E, N)
            first = self._bonus(x0, actions[:, :, 0], table, objective.raw)
            total = objective.normalise(first, update_scale=table is None)
            x = x0[:, None]
            for h in range(1, actions.shape[2]):  # longer horizons: causal mean rollout
                x = D.expected(view.predict(x, actions[:, :, h - 1], mask), view.layout)
                total = total + objective.score(x, actions[:, :, h], update_scale=False)
            return total
        return score

    def _rollout_model(self):
        """(abstraction (d,) bool, targets (t,), predict_mean(x (E, N, t, P), a) -> (E, N, t, P))
        for the planner, cached while neither the mask nor the weights change (the sliced weights
        of a CausalView are copies). Without a mask: every variable and the dense model."""
        mask = self.mask()
        # the mask learner hands out one tensor until its mask changes: compared by identity and
        # version, not by value (reading it back would wait for a GPU at every step)
        key = (self.core.model_updates, None if mask is None else mask._version)
        cached = self._plan_cache
        if cached is None or cached[0] != key or cached[1] is not mask:
            if mask is None:
                keep = torch.ones(self.d, dtype=torch.bool, device=self.device)
                layout = self.model.layout
                predict = lambda x, a: D.expected(self.model.predict(x, a), layout)  # noqa: E731
            else:
                keep = state_abstraction(mask)
                view = self.model.causal_view(mask, keep.nonzero().squeeze(-1), compact=True)
                predict = view.predict_mean if bool(keep.any()) else None
            self._plan_cache = (key, mask, keep, keep.nonzero().squeeze(-1), predict)
        return self._plan_cache[2:]

    def _task_score(self, x0: Tensor, goal: Tensor | None, lam: float):
        """Planning return of candidates: the `task` objective (predicted reward of the causal mean
        next state) summed over a mean rollout on the abstraction, computed on the abstraction's
        variables only, plus lam * the normalised bonus objective of the first step."""
        keep, targets, predict = self._rollout_model()
        reward_model = self.core.reward_model
        reward_model.set_abstraction(keep)
        reward = reward_model.compact(keep, goal, targets)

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
        table, bonus = None, self.objectives.get("bonus") if lam > 0 else None
        if bonus is not None:
            table = self._first_step_table(x0, bonus.raw)
            if table is not None:
                bonus.scale.update(table)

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
            if bonus is not None:
                raw = self._bonus(x0, actions[:, :, 0], table, bonus.raw)
                total = total + lam * bonus.normalise(raw, update_scale=table is None)
            return total
        return score

    # -- evaluation helpers ------------------------------------------------------------------------
    def predict_next(self, x: Tensor, a: Tensor, full: bool = False) -> Tensor:
        return self.core.predict_next(x, a, full)

    # -- checkpoint --------------------------------------------------------------------------------
    def checkpoint(self) -> dict:
        state = {**self.core.state_dict(),
                 "objectives": {k: o.state_dict() for k, o in self.objectives.items()},
                 "model_ratio": self.model_ratio.state_dict(), "reward_ratio": self.reward_ratio.state_dict(),
                 "mask_clock": self.mask_clock, "random": json.dumps(self.random.rng.bit_generator.state)}
        if self.scripted is not None:  # its plans restart with the episodes a resume restarts
            state["scripted"] = json.dumps([self.scripted.rng.bit_generator.state,
                                            self.scripted_rng.bit_generator.state])
        return state

    def restore(self, state: dict) -> None:
        self.core.load_state_dict(state)
        for k, o in self.objectives.items():
            o.load_state_dict(state["objectives"][k])
        self.model_ratio.load_state_dict(state["model_ratio"])
        self.reward_ratio.load_state_dict(state["reward_ratio"])
        self.mask_clock = int(state["mask_clock"])
        self.random.rng.bit_generator.state = json.loads(state["random"])
        if self.scripted is not None and "scripted" in state:
            self.scripted.rng.bit_generator.state, self.scripted_rng.bit_generator.state = \
                json.loads(state["scripted"])


def _has_window(replay, length: int) -> bool:
    return len(replay) >= length * 4 and replay.windows(length) > 0


def build(cfg: Config, env, device) -> StateAgent:
    return StateAgent(cfg, EnvInfo.from_env(env), device)
