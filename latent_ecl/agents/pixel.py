"""Pixel agent = world model + imagination actor-critic (+ their optimisers); acts from frames (or
from vector observations, which the world model encodes with MLPs).

`dreamer` and `ifactor` are this class with different world-model layouts; the latent ECL agent
(`agents/latent.py`) extends it with ECL's causal model and shaped rewards.

Stages: "random" for the prefill (`train.prefill` env steps of uniform actions), then "train":
every agent step earns `train.train_ratio * action_repeat` updates of credit (plus
`train.pretrain` updates once, right after the prefill); one update is a world-model step on a
(B, T) replay batch and an actor-critic step from its posteriors.

Shape legend: B batch, T time, E envs, H/W image size, A action dims.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor, nn

from encoders.world_model import WorldModel
from latent_ecl.agents.base import Agent
from latent_ecl.policies.actor_critic import ActorCritic, RewardFn
from latent_ecl.runtime.config import Config
from latent_ecl.runtime.device import Precision, adam, to_device
from latent_ecl.runtime.loop import StageSchedule, UpdateRatio


def batch_to_torch(batch: dict[str, np.ndarray], device: torch.device) -> dict[str, Tensor]:
    """Replay batch (numpy, (B, T, ...)) -> tensors on `device` (to a GPU through pinned memory,
    without blocking the host); frames stay uint8 until the encoder."""
    out = {}
    for key, value in batch.items():
        t = torch.from_numpy(np.ascontiguousarray(value))
        out[key] = to_device(t, device, None if t.dtype in (torch.uint8, torch.bool) else torch.float32)
    return out


def env_shapes(env) -> tuple[tuple[int, ...], int]:
    """(observation shape: (S, S, 3) frames or (O,) vectors, action dims A) of an env a world model
    learns latents of, or a ValueError saying what is wrong."""
    shape, action_shape = env.observation_space.shape, env.action_space.shape
    image = shape is not None and len(shape) == 3 and shape[0] == shape[1] and shape[2] == 3
    if not image and (shape is None or len(shape) != 1):
        raise ValueError(f"world-model agents need square RGB frames (S, S, 3) or vectors (O,); "
                         f"the env gives {shape}")
    if action_shape is None or len(action_shape) != 1:
        raise ValueError("world-model agents need a 1-D continuous (Box) action space")
    return tuple(shape), action_shape[0]


class PixelAgent(nn.Module, Agent):
    def __init__(self, cfg: Config, obs_shape: int | tuple[int, ...], action_dim: int, device: torch.device,
                 reward_fn: RewardFn | None = None):
        super().__init__()
        self.cfg, self.action_dim, self.device = cfg, action_dim, torch.device(device)
        self.world_model = WorldModel(cfg.model, obs_shape, action_dim)
        self.actor_critic = ActorCritic(cfg.actor_critic, self.world_model, action_dim, reward_fn,
                                        device=self.device)
        self.to(self.device)  # moves parameters in place: optimisers made before or after see the same ones
        t = cfg.train
        self.model_opt = adam(self.world_model.parameters(), t.model_lr, t.model_eps, self.device)
        # the world model's and the actor-critics' arithmetic (autocast, fp16's loss scale): one for all
        self.precision = self.actor_critic.precision = Precision(t.precision, self.device)
        self.replay_capacity, self.replay_chunk = t.replay_capacity, t.replay_chunk
        self.ratio = UpdateRatio(t.train_ratio)
        self.pretrained = False
        if t.compile:
            self.world_model.compile_training()
            self.actor_critic.compile_imagination()

    # -- the run loop's interface ------------------------------------------------------------------
    def stages(self, cfg: Config) -> StageSchedule:
        return StageSchedule([("random", cfg.train.prefill), ("train", None)])

    def learn(self, stage: str, env_steps: int, replays, rng: np.random.Generator) -> list[dict[str, Tensor]]:
        if stage == "random":
            return []
        out = []
        if not self.pretrained:
            out += [self.train_step(stage, replays, rng) for _ in range(self.cfg.train.pretrain)]
            self.pretrained = True
        out += [self.train_step(stage, replays, rng) for _ in range(self.ratio.add(env_steps))]
        return out

    def sample_batch(self, replays, rng: np.random.Generator) -> dict[str, Tensor]:
        t = self.cfg.train
        return batch_to_torch(replays["train"].sample(t.batch_size, t.batch_length, rng), self.device)

    def train_step(self, stage: str, replays, rng: np.random.Generator) -> dict[str, Tensor]:
        return self.update(self.sample_batch(replays, rng))

    def progress(self, row: dict) -> dict[str, str]:
        if "wm/image_loss" not in row:
            return {}
        return {"img": f"{row['wm/image_loss']:.1f}", "rew": f"{row['wm/reward_loss']:.2f}"}

    # -- learning -------------------------------------------------------------------------------
    def update(self, batch: dict[str, Tensor], train_policy: bool = True) -> dict[str, Tensor]:
        """One world-model step and (optionally) one actor-critic step on a (B, T) batch. The metrics
        are 0-d tensors on the device: reading them is the caller's (the run loop reads them once per
        log), so an update queues its kernels without waiting for a GPU."""
        metrics, post = self.world_model_step(batch)
        if train_policy:
            metrics.update(self.actor_critic.update(self.starts(post)))
        self.precision.update()
        return metrics

    def world_model_step(self, batch: dict[str, Tensor]) -> tuple[dict[str, Tensor], dict[str, Tensor]]:
        """One gradient step of the world model -> (its metrics, the batch's posterior states)."""
        with self.precision.autocast():
            loss, metrics, post = self.world_model.loss(batch)
        self.model_opt.zero_grad(set_to_none=True)
        self.precision.backward(loss)
        metrics["wm/grad_norm"] = self.precision.step(self.model_opt, self.world_model.parameters(),
                                                      self.cfg.train.model_grad_clip)
        return metrics, post

    @staticmethod
    def starts(post: dict[str, Tensor]) -> dict[str, Tensor]:
        """Posterior states (B, T, ·) -> imagination start states (B·T, ·)."""
        return {k: post[k].reshape(-1, post[k].shape[-1]) for k in ("deter", "stoch")}

    # -- acting ---------------------------------------------------------------------------------
    def initial_state(self, envs: int = 1) -> dict[str, Tensor]:
        state = self.world_model.rssm.initial(envs, self.device)
        state["action"] = torch.zeros(envs, self.action_dim, device=self.device)
        return state

    @torch.no_grad()
    def observe(self, obs: np.ndarray, state: dict[str, Tensor], is_first) -> dict[str, Tensor]:
        """Fold frames (E, H, W, 3) into the posterior state (action = the last one taken)."""
        wm = self.world_model
        embed = wm.encoder(to_device(np.asarray(obs), self.device))
        first = to_device(np.asarray(is_first, bool), self.device)
        prev = {"deter": state["deter"], "stoch": state["stoch"]}
        post = wm.rssm.obs_step(prev, state["action"], embed, first)
        return {"deter": post["deter"], "stoch": post["stoch"], "post": post["post"],
                "action": state["action"]}

    def observe_step(self, obs: np.ndarray, state: dict[str, Tensor], is_first: bool = False
                     ) -> dict[str, Tensor]:
        """One env's frame (H, W, 3) -> the next posterior state (batch of one)."""
        return self.observe(np.asarray(obs)[None], state, [is_first])

    def policy_features(self, state: dict[str, Tensor]) -> Tensor:
        return self.world_model.relevant_features(state)

    @torch.no_grad()
    def act(self, batch: dict[str, np.ndarray], state: dict[str, Tensor], stage: str = "train",
            explore: bool = True) -> tuple[np.ndarray, dict[str, Tensor]]:
        """Observe the frames, pick actions (E, A) float32 in [-1, 1]; the next acting state."""
        state = self.observe(batch["obs"], state, batch["is_first"])
        action = self.choose(state, stage, explore)
        state["action"] = action
        return action.cpu().numpy().astype(np.float32), state

    def choose(self, state: dict[str, Tensor], stage: str, explore: bool) -> Tensor:
        policy = self.actor_critic.policy(self.policy_features(state))
        action = policy.rsample() if explore else policy.mode()
        if explore and self.cfg.train.expl_noise > 0:
            action = action + self.cfg.train.expl_noise * torch.randn_like(action)
        return action.clamp(-1, 1)

    # -- identifiability features -----------------------------------------------------------------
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

    def posterior_means(self, features: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """`block_features` (…, F_k) per block -> the posterior mean of z^k: the class probabilities of
        a discrete latent (the mean of its one-hot), the means of a Gaussian one (its stds dropped)."""
        post = self.posterior_features(features)
        if self.world_model.rssm.discrete:
            return post
        return {name: v[..., : v.shape[-1] // 2] for name, v in post.items()}  # [means, stds] per block

    # -- persistence ----------------------------------------------------------------------------
    def checkpoint(self) -> dict:
        return {"modules": self.state_dict(), "model_opt": self.model_opt.state_dict(),
                **{f"ac_{k}": v for k, v in self.actor_critic.optim_state_dict().items()},
                "ratio": self.ratio.state_dict(), "pretrained": self.pretrained,
                "precision": self.precision.state_dict()}

    def restore(self, state: dict) -> None:
        """From a checkpoint on any device (the run loop loads it to the CPU): `load_state_dict`
        copies every tensor to where the agent's are."""
        self.load_state_dict(state["modules"])
        self.model_opt.load_state_dict(state["model_opt"])
        self.actor_critic.load_optim_state_dict({k[3:]: v for k, v in state.items() if k.startswith("ac_")})
        self.ratio.load_state_dict(state["ratio"])
        self.pretrained = bool(state["pretrained"])
        self.precision.load_state_dict(state.get("precision", {}))  # older checkpoints: fp32 only


def build(cfg: Config, env, device) -> PixelAgent:
    obs_shape, action_dim = env_shapes(env)
    return PixelAgent(cfg, obs_shape, action_dim, device)
