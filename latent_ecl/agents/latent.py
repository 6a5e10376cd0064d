"""ECL on the latents of an IFactor world model: the pixel `ecl` agent.

The world model and the task actor-critic are IFactor's (`agents/pixel.py`). Beside them, on the
posterior latents of every world-model batch (gradients stopped, `encoders/latents.py`), ECL's
`ECLCore` learns a factored dynamics model with dense and causal modes, a causal mask over the
latent variables and the action, and a reward model on the causal state abstraction. Its
objectives (`ecl/objectives.py`) shape the policies through the actor-critic's `reward_fn` hook:

    stage   acts with                       learns (besides the world model, every update)
    random  uniform actions (prefill)        -
    step1   the task policy                  ECL model + mask + reward model; task AC on r_task
    step2   pi_e, an actor-critic on the     mask (CMI) and reward model on pi_e's data, the dense
            empowerment gap (or w/ Emp)      ECL model frozen; pi_e over the controllable blocks
    step3   the task policy                  task AC on r_task + lambda * r_cur; ECL model + mask
    sim     "w/ Sim": step3 from the start   everything at once

r_cur = KL(P_dense || P_causal) of the imagined transition, normalised by its running scale, over
the blocks the task policy imagines (ar, nr); pi_e imagines the controllable blocks and their
parents (an included) and maximises the gap KL(P_causal || P_dense) summed over the controllable
blocks' variables. `latent.policy=cem` replaces both actor-critics by latent MPC on the
prior (`policies/latent_cem.py`) with the same rewards. `latent.task_reward=causal` takes r_task
from ECL's reward model instead of the world model's reward head.

The ECL model keeps learning in Step 3 (`pipeline.step3_train_model`, on by default here): the
world model, hence the meaning of its latents, keeps changing after Step 2.

Shape legend: B batch, T time, M windows, L window length, d variables, P padded width, A action dims.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from encoders.latents import RSSMLatents
from encoders.variables import Variable
from latent_ecl.agents.pixel import PixelAgent, batch_to_torch, env_shapes
from latent_ecl.ecl.core import ECLCore
from latent_ecl.ecl.objectives import TaskReward, action_sampler, make_objective
from latent_ecl.errors import ConfigError
from latent_ecl.policies.actor_critic import ActorCritic
from latent_ecl.policies.latent_cem import LatentCEM
from latent_ecl.policies.rewards import HeadReward, ObjectiveReward, ShapedReward
from latent_ecl.runtime.config import Config
from latent_ecl.runtime.device import exact_fp32
from latent_ecl.runtime.loop import StageSchedule, UpdateRatio, mixed_source


def window_index(is_first: Tensor, length: int) -> tuple[Tensor, Tensor]:
    """Where the windows of `length` steps inside one episode of a (B, T) batch are: batch rows
    (M,) and time steps (M, L). M depends on the data: finding it is one host sync on a GPU."""
    B, T = is_first.shape[:2]
    n = T - length + 1
    device = is_first.device
    if n <= 0:
        empty = torch.zeros(0, dtype=torch.long, device=device)
        return empty, empty[:, None].expand(0, length)
    first = is_first.bool().long()
    csum = torch.cat([torch.zeros_like(first[:, :1]), first.cumsum(1)], 1)  # (B, T+1)
    t = torch.arange(n, device=device)
    inside = csum[:, t + length] - csum[:, t + 1]  # episode starts after a window's first step
    b_idx, t_idx = (inside == 0).nonzero(as_tuple=True)
    return b_idx, t_idx[:, None] + torch.arange(length, device=device)  # (M,), (M, L)


def transition_windows(x: Tensor, action: Tensor, is_first: Tensor, length: int,
                       index: tuple[Tensor, Tensor] | None = None) -> tuple[Tensor, Tensor]:
    """All windows of `length` steps inside one episode of a (B, T) sequence batch.

    x (B, T, d, P), action (B, T, A) with action[t] = a_{t-1} (the replay convention), is_first
    (B, T) -> xs (M, L, d, P) and the actions between them (M, L-1, A). `index`: the batch's
    `window_index` when the caller has it (several windows of one batch, one host sync)."""
    b_idx, steps = window_index(is_first, length) if index is None else index
    return x[b_idx[:, None], steps], action[b_idx[:, None], steps[:, 1:]]


class LatentECLAgent(PixelAgent):
    def __init__(self, cfg: Config, obs_shape: int | tuple[int, ...], action_dim: int, device: torch.device):
        super().__init__(cfg, obs_shape, action_dim, device)
        if cfg.mask.kind not in ("con", "sco"):
            raise ConfigError(f"mask.kind={cfg.mask.kind!r} does not run on world-model latents; "
                              "valid there: con, sco (cit's conditional-independence tests do not "
                              "scale to ~50 latent variables and their continuous GRU states)")
        if cfg.pipeline.collection in ("pred", "scripted"):
            raise ConfigError(f"pipeline.collection={cfg.pipeline.collection} is for state envs; on pixels "
                              "Step 1 collects with the task policy (task) or randomly (random)")
        wm, lat, pipe = self.world_model, cfg.latent, cfg.pipeline
        self.latents = RSSMLatents(wm, lat.granularity, lat.h_chunk)
        variables = self.latents.variables
        d = len(variables)
        action = Variable("action", "continuous", dim=action_dim)
        self.core = ECLCore(variables, action, cfg.dynamics, cfg.mask, cfg.reward, None, self.device)
        # the task policy: the reward head (or ECL's reward model) + lambda * bonus on the blocks it imagines
        task_blocks = self.actor_critic.blocks
        task_vars = self.latents.indices(task_blocks)  # on the host: the views select on the host
        bonus = None
        if pipe.shaping != "none":
            objective = make_objective(pipe.shaping, self.core, targets=task_vars,
                                       inputs=torch.cat([task_vars, task_vars.new_tensor([d])]))
            bonus = ObjectiveReward(objective, self.latents, grad=lat.bonus_grad)
        task = HeadReward(wm) if lat.task_reward == "head" else \
            ObjectiveReward(TaskReward(self.core), self.latents, grad=lat.bonus_grad)
        self.shaped = ShapedReward(task, bonus, pipe.curiosity_lambda)
        self.actor_critic.reward_fn = self.shaped
        # pi_e: the controllable blocks, closed under parents, with the reward-relevant ones (the
        # imagination's continue head reads them)
        rssm = wm.rssm
        controllable = tuple(b.name for b in rssm.blocks if b.sees_action)
        explore_blocks = rssm.closure(controllable + wm.relevant)
        explore_vars = self.latents.indices(explore_blocks)
        # the gap is summed over the controllable variables (the ones empowerment is about), each
        # predicted from every variable pi_e imagines
        scope = {"targets": self.latents.indices(controllable),
                 "inputs": torch.cat([explore_vars, explore_vars.new_tensor([d])])}
        if pipe.empowerment == "emp":
            sampler = action_sampler(self.core.action, -1.0, 1.0, self.device)
            explore_objective = make_objective("emp", self.core, action_sampler=sampler,
                                               samples=pipe.empowerment_samples, **scope)
        else:
            explore_objective = make_objective("gap", self.core, **scope)
        self.explore_reward = ObjectiveReward(explore_objective, self.latents, grad=lat.bonus_grad)
        self.explorer = ActorCritic(cfg.actor_critic, wm, action_dim, self.explore_reward,
                                    blocks=explore_blocks, device=self.device)
        self.explorer.precision = self.precision
        if cfg.train.compile:
            self.explorer.compile_imagination()
        self.planners = None
        if lat.policy == "cem":
            self.planners = {
                "task": LatentCEM(wm, task_blocks, self.shaped, cfg.planner, action_dim),
                "explore": LatentCEM(wm, explore_blocks, self.explore_reward, cfg.planner, action_dim)}
        self.ecl_ratio = UpdateRatio(lat.ecl_ratio)
        self.mask_clock = 0
        self.step2_since: int | None = None  # replay step where Step 2 began: pi_e's data follow it

    # -- stages ------------------------------------------------------------------------------------
    def stages(self, cfg: Config) -> StageSchedule:
        p, prefill = cfg.pipeline, cfg.train.prefill
        if p.simultaneous:
            return StageSchedule([("random", prefill), ("sim", None)])
        step1_end = p.step1_steps if p.step2 else p.step1_steps + p.step2_steps
        stages = [("random", prefill), ("step1", step1_end)]
        if p.step2:
            stages.append(("step2", p.step1_steps + p.step2_steps))
        return StageSchedule(stages + [("step3", None)])

    # -- learning ----------------------------------------------------------------------------------
    def learn(self, stage: str, env_steps: int, replays, rng: np.random.Generator) -> list[dict[str, float]]:
        if stage == "step2" and self.step2_since is None:
            self.step2_since = replays["train"].total_steps - 1  # the first pi_e step was just added
        return super().learn(stage, env_steps, replays, rng)

    def train_step(self, stage: str, replays, rng: np.random.Generator) -> dict[str, float]:
        return self.update(self.sample_batch(replays, rng), stage=stage, replays=replays, rng=rng)

    def update(self, batch: dict[str, Tensor], train_policy: bool = True, stage: str = "step3", replays=None,
               rng: np.random.Generator | None = None) -> dict[str, Tensor]:
        """One world-model step, the ECL updates it earns, and the policies' steps (`stage` says which)
        on a (B, T) batch. Without replays, Step 2's ECL statistics use the batch itself."""
        self.shaped.shaping = stage in ("step3", "sim")
        metrics, post = self.world_model_step(batch)
        for _ in range(self.ecl_ratio.add(1)):
            metrics.update(self.ecl_step(post, batch, stage, replays, rng))
        if self.planners is None and train_policy:
            starts = self.starts(post)
            metrics.update(self.actor_critic.update(starts))
            if self.shaped.last_bonus is not None and self.shaped.shaping:
                metrics["ecl/bonus"] = self.shaped.last_bonus.mean()
            if stage == "step2":
                metrics.update({f"explore/{k[3:]}": v for k, v in self.explorer.update(starts).items()})
        self.precision.update()
        return metrics

    def _pi_e_data(self, replays, rng) -> tuple[Tensor, dict[str, Tensor]] | None:
        """Posterior latents (B, T, d, P) of a batch of pi_e's data (Step 2), encoded by the
        current world model, and the batch; None while pi_e has too few steps."""
        t = self.cfg.train
        if replays is None or self.step2_since is None:
            return None
        replay = replays["train"]
        if replay.steps_since(self.step2_since) < 2 * t.batch_length:
            return None
        batch = batch_to_torch(replay.sample(t.batch_size, t.batch_length, rng, since=self.step2_since),
                               self.device)
        with torch.no_grad():
            post = self.world_model.observe(batch)
        return self.latents.encode(post), batch

    def ecl_step(self, post: dict[str, Tensor], batch: dict[str, Tensor], stage: str, replays, rng) -> dict:
        """One update of ECL's pieces on the posterior latents of the world model's batch (in Step 2
        on pi_e's data instead), in fp32 whatever the world model's precision (`exact_fp32`)."""
        with exact_fp32(self.device):
            return self._ecl_step(post, batch, stage, replays, rng)

    def _ecl_step(self, post: dict[str, Tensor], batch: dict[str, Tensor], stage: str, replays, rng) -> dict:
        cfg, core = self.cfg, self.core
        x, data = self.latents.encode(post), batch
        model_x, model_data = x, data
        train_model = cfg.pipeline.trains_model(stage)
        if stage == "step2":
            fresh = self._pi_e_data(replays, rng)
            if fresh is not None:
                # pi_e's data, or the world model's batch half the time: for a network that learns in
                # Step 2, and for the mask statistics with step2_mask_data=all
                world = (x, data)
                model_x, model_data = mixed_source(rng, train_model, fresh, world)
                x, data = mixed_source(rng, cfg.pipeline.step2_mask_data == "all", fresh, world)
        indexes: dict[tuple[int, int], tuple[Tensor, Tensor]] = {}

        def windows(v: Tensor, d: dict[str, Tensor], length: int) -> tuple[Tensor, Tensor]:
            """`transition_windows` of the batch d, its window index found once per (batch, length)."""
            key = (id(d["is_first"]), length)
            if key not in indexes:
                indexes[key] = window_index(d["is_first"], length)
            return transition_windows(v, d["action"], d["is_first"], length, indexes[key])

        logs: dict[str, float] = {}
        if train_model or (stage == "step2" and core.mask_opt is not None):
            xs, acts = windows(model_x, model_data, cfg.dynamics.pred_steps + 1)
            if len(xs):
                pick = torch.randint(0, len(xs), (cfg.dynamics.batch_size,), device=xs.device)
                logs.update(core.update_model(xs[pick], acts[pick], train_model=train_model))
        pairs, pair_acts = windows(x, data, 2)
        self.mask_clock += 1
        masks = core.masks
        if len(pairs) and masks.update_every and self.mask_clock % masks.update_every == 0:
            pick = torch.randperm(len(pairs), device=pairs.device)[:masks.update_batch]
            logs.update(core.update_mask(pairs[pick, 0], pair_acts[pick, 0], pairs[pick, 1]))
            # mask.decision=test: the edge test on the same batch, its statistics an EMA over the batches
            logs.update(core.test_mask(pairs[pick, 0], pair_acts[pick, 0], pairs[pick, 1], keep=cfg.mask.ema))
        if len(pairs):
            rewards = windows(data["reward"][..., None, None], data, 2)[0]
            pick = torch.randint(0, len(pairs), (cfg.reward.batch_size,), device=pairs.device)
            logs.update(core.update_reward(pairs[pick, 1], pair_acts[pick, 0], rewards[pick, 1, 0, 0]))
        return {f"ecl/{k}": v for k, v in logs.items()}

    # -- acting ------------------------------------------------------------------------------------
    def choose(self, state: dict[str, Tensor], stage: str, explore: bool) -> Tensor:
        if self.planners is not None:
            if stage == "step2":
                return self.planners["explore"].plan(state, explore)
            shaping = self.shaped.shaping
            self.shaped.shaping = shaping and stage != "eval"
            try:
                return self.planners["task"].plan(state, explore)
            finally:
                self.shaped.shaping = shaping
        if stage != "step2":
            return super().choose(state, stage, explore)
        rssm = self.world_model.rssm
        policy = self.explorer.policy(rssm.features(rssm.select(state, self.explorer.blocks)))
        action = policy.rsample() if explore else policy.mode()
        return action.clamp(-1, 1)

    # -- logging, artifacts --------------------------------------------------------------------------
    def block_graph(self) -> dict:
        """The learned mask grouped to blocks (see `eval/graph_metrics.group_graph`)."""
        from latent_ecl.eval.graph_metrics import group_graph
        return group_graph(self.core.mask().cpu().numpy(), self.core.scores().cpu().numpy(),
                           self.latents.variables.groups, list(self.world_model.rssm.names))

    def log_extras(self) -> dict[str, float]:
        mask = self.core.mask().cpu().numpy()
        d = mask.shape[0]
        groups = np.asarray(self.latents.variables.groups)
        row = {"ecl/model_updates": self.core.model_updates,
               "ecl/edges": int(mask[:, :d].sum() - d), "ecl/action_edges": int(mask[:, d].sum())}
        for name in self.world_model.rssm.names:
            row[f"ecl/action_edges_{name}"] = int(mask[groups == name, d].sum())
        return row

    def save_artifacts(self, run) -> None:
        v = self.latents.variables
        run.save_causal_mask(self.core.mask().cpu().numpy(), self.core.scores().cpu().numpy(), v.names,
                             groups=np.asarray(v.groups))

    # -- persistence -------------------------------------------------------------------------------
    def checkpoint(self) -> dict:
        objectives = {"explore": self.explore_reward.objective.state_dict()}
        if self.shaped.bonus is not None:
            objectives["bonus"] = self.shaped.bonus.objective.state_dict()
        return {**super().checkpoint(), "core": self.core.state_dict(), "objectives": objectives,
                **{f"explorer_{k}": v for k, v in self.explorer.optim_state_dict().items()},
                "ecl_ratio": self.ecl_ratio.state_dict(), "mask_clock": self.mask_clock,
                "step2_since": -1 if self.step2_since is None else self.step2_since}

    def restore(self, state: dict) -> None:
        super().restore({k: v for k, v in state.items() if not k.startswith("explorer_")})
        self.core.load_state_dict(state["core"])
        self.explore_reward.objective.load_state_dict(state["objectives"]["explore"])
        if self.shaped.bonus is not None:
            self.shaped.bonus.objective.load_state_dict(state["objectives"]["bonus"])
        self.explorer.load_optim_state_dict({k[9:]: v for k, v in state.items() if k.startswith("explorer_")})
        self.ecl_ratio.load_state_dict(state["ecl_ratio"])
        self.mask_clock = int(state["mask_clock"])
        self.step2_since = None if int(state["step2_since"]) < 0 else int(state["step2_since"])


def build(cfg: Config, env, device) -> LatentECLAgent:
    obs_shape, action_dim = env_shapes(env)
    return LatentECLAgent(cfg, obs_shape, action_dim, device)
