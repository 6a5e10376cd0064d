"""World model: encoder -> block RSSM -> decoder + reward/continue heads (+ IFactor terms).

Frames (S, S, 3) take the conv encoder and decoder, vector observations (O,) MLPs
(`encoders/observations.py`).

Loss = mean over (B, T) of
    image_scale · Σ_values (decoded − x)²                (one decoder over all blocks)
  + reward_scale · two-hot NLL of r_t                  (head over reward-relevant blocks [+ a_{t-1}])
  + cont_scale · Bernoulli NLL of 1 − terminal_t       (head over reward-relevant blocks [+ a_{t-1}])
  + c · Σ_k kl_scale_k · [dyn · max(KL(sg q_k || p_k), free_k) + rep · max(KL(q_k || sg p_k), free_k)]
  + the information terms of `encoders.info_terms` (each switchable), including
  + irrelevant_recon_scale · Σ_pixels (decoded from the reward-irrelevant blocks alone − x)²
  + parent_l1 · Σ_{k, j ∈ parents(k), j ≠ k} ‖W_{j→k}‖ (the GRU input weights from block j into k).
The heads read a_{t-1} only with `action_input=prior_head`; c, the price of a nat, is
`kl_image_coef` unless `kl_image_norm` ties it to the observation (see the config).

Shape legend: B batch, T time, H/W image size, O vector dims, A action dims, X features (D + Z),
K blocks. A batch is a dict of tensors: obs uint8 (B, T, H, W, 3) or float (B, T, O), action
(B, T, A) = a_{t-1}, reward (B, T), is_first (B, T), is_terminal (B, T).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import torch
from torch import Tensor, nn

from encoders.compile import Compiled
from encoders.distributions import Bernoulli, TwoHot, twohot_bins
from encoders.info_terms import InfoTerms, InfoTermsConfig
from encoders.layouts import make_layout
from encoders.losses import kl_balance, twohot_nll
from encoders.networks import MLP
from encoders.observations import ObsSpace
from encoders.rssm import BlockRSSM

KL_IMAGE_NORMS = ("off", "pixels", "running")


@dataclass
class WorldModelConfig:
    # Block structure (encoders/layouts.py). `diagonal`: each block's prior reads only its own block
    # (ar/an also a_{t-1}), so no GRU state can copy another block's content for free.
    layout: Literal["dreamer", "ifactor", "diagonal"] = "ifactor"
    strict: bool = False  # ifactor: uncontrollable blocks get no controllable parents
    # Where a_{t-1} enters the controllable blocks (ar, an; dreamer: its one block). `gru`: their GRU
    # input, so h^k, which pays no KL, keeps a copy of it, and a controllability term on z^k is met
    # by copying it. `prior_head`: only their prior heads (the MLP after the GRU), and the reward and
    # continue heads read a_{t-1} themselves: the reward's control cost is what made ar keep it. In
    # imagination the heads read the action that led to each state.
    action_input: Literal["gru", "prior_head"] = "gru"
    block_weights: dict = field(default_factory=dict)  # relative block sizes, e.g. {ar: 2}
    # block -> the blocks its prior reads, replacing the layout's sets (e.g. a world's known graph)
    block_parents: dict = field(default_factory=dict)
    # Group-lasso weight on the weights through which a block's GRU reads another block (one group per
    # (parent, block) pair the layout allows). The layout says which blocks a prior MAY read; a
    # read the dynamics do not need still copies the parent's content into the block's memory h^k,
    # where no KL term prices it, and every later step of the block then depends on the parent.
    parent_l1: float = 0.0
    deter: int = 512  # sizes are totals over all blocks
    stoch: int = 32
    classes: int = 32
    hidden: int = 512
    latent: Literal["discrete", "gaussian"] = "discrete"
    unimix: float = 0.01
    cnn_depth: int = 32
    cnn_min_res: int = 4  # spatial size where the encoder stops and the decoder starts
    vector_units: int = 256  # vector observations: the MLP encoder's and decoder's width and depth
    vector_layers: int = 2
    mlp_units: int = 512
    mlp_layers: int = 2
    reward_bins: int = 255
    kl_dyn: float = 0.5
    kl_rep: float = 0.1
    free_nats: float = 1.0
    block_kl_scale: dict = field(default_factory=dict)  # block -> KL weight (default 1)
    block_free_nats: dict = field(default_factory=dict)  # block -> free nats (default free_nats)
    # The price of a nat. The reconstruction loss is squared error SUMMED over an observation's
    # values (H·W·3 for a frame), so against it the KL (in nats, rep weight 0.1) is weak and the
    # per-block KL discounts barely change where content goes. This multiplies the whole KL term
    # (dyn and rep, every block, after block_kl_scale and free nats) by a constant-in-the-gradient
    # c, so one nat of block k's representation KL costs c · kl_rep · block_kl_scale[k] units of
    # image_scale · squared error (Denoised MDP, 0.5 · SSE + 1 · KL_x + 0.25 · KL_y: 2 units for x,
    # 0.5 for y; DreamerV3's weighting, c = 1: 0.1):
    #   off:     c = kl_image_coef;
    #   pixels:  c = kl_image_coef · (values of an observation, H·W·3 or O): in units of
    #            kl_image_coef × the squared error per value, the same at any image size;
    #   running: c = kl_image_coef · sg(EMA of the batch's mean image loss per frame; decay
    #            kl_image_decay, started at the first batch's value, moved only in training mode):
    #            in units of kl_image_coef × the current image loss of a frame.
    kl_image_norm: Literal["off", "pixels", "running"] = "off"
    kl_image_coef: float = 1.0
    kl_image_decay: float = 0.99
    image_scale: float = 1.0
    reward_scale: float = 1.0
    cont_scale: float = 1.0
    info: InfoTermsConfig = field(default_factory=InfoTermsConfig)


class WorldModel(nn.Module):
    def __init__(self, cfg: WorldModelConfig, obs_shape: int | tuple[int, ...], action_dim: int):
        """`obs_shape`: (S, S, 3) frames (an int S for short) or (O,) vectors."""
        super().__init__()
        self.obs_space = ObsSpace.of(obs_shape)
        self.cfg, self.action_dim = cfg, action_dim
        blocks = make_layout(cfg.layout, cfg.deter, cfg.stoch, cfg.hidden, cfg.strict,
                             cfg.block_weights or None, cfg.action_input, cfg.block_parents or None)
        if cfg.kl_image_norm not in KL_IMAGE_NORMS:
            raise ValueError(f"model.kl_image_norm: unknown {cfg.kl_image_norm!r}; "
                             f"valid: {', '.join(KL_IMAGE_NORMS)}")
        if cfg.kl_image_norm == "running" and not 0.0 <= cfg.kl_image_decay < 1.0:
            raise ValueError(f"model.kl_image_decay must be in [0, 1), got {cfg.kl_image_decay}")
        self.encoder = self.obs_space.encoder(cfg)
        self.rssm = BlockRSSM(blocks, action_dim, self.encoder.out_dim, cfg.classes,
                              cfg.latent == "discrete", cfg.unimix)
        self.compiled_filter: Compiled | None = None  # set by `compile_training`
        names = self.rssm.names
        for what, table in (("block_kl_scale", cfg.block_kl_scale), ("block_free_nats", cfg.block_free_nats)):
            unknown = [k for k in table if k not in names]
            if unknown:
                raise ValueError(f"model.{what}: unknown block(s) {unknown}; blocks of "
                                 f"layout {cfg.layout!r}: {', '.join(names)}")
        self.register_buffer("kl_scale", torch.tensor([float(cfg.block_kl_scale.get(n, 1.0)) for n in names]))
        self.register_buffer("free_nats", torch.tensor([float(cfg.block_free_nats.get(n, cfg.free_nats))
                                                        for n in names]))
        self.relevant = tuple(b.name for b in blocks if b.reward_relevant)
        if not self.relevant:
            raise ValueError("the layout has no reward-relevant block")
        self.decoder = self.obs_space.decoder(self.rssm.feat_dim, cfg)
        self.heads_read_action = cfg.action_input == "prior_head"
        head_dim = self.rssm.feature_dim(self.relevant) + (action_dim if self.heads_read_action else 0)
        self.reward_head = MLP(head_dim, cfg.reward_bins, cfg.mlp_units, cfg.mlp_layers, zero_out=True)
        self.cont_head = MLP(head_dim, 1, cfg.mlp_units, cfg.mlp_layers)
        self.register_buffer("bins", twohot_bins(cfg.reward_bins))
        self.info = InfoTerms(cfg.info, self.rssm, action_dim)
        self.irrelevant = tuple(b.name for b in blocks if not b.reward_relevant)
        if cfg.info.irrelevant_recon and self.irrelevant:
            irr_dim = self.rssm.feature_dim(self.irrelevant)
            self.irrelevant_decoder = self.obs_space.decoder(irr_dim, cfg)
        if cfg.kl_image_norm == "running":  # only then: the default's state dict is unchanged
            self.register_buffer("image_loss_ema", torch.zeros(()))
            self.register_buffer("image_loss_ema_init", torch.zeros((), dtype=torch.bool))

    # -- heads on reward-relevant features ------------------------------------------------------
    def relevant_features(self, state: dict[str, Tensor]) -> Tensor:
        """(…, X_rel) features of the reward-relevant blocks of a full-layout state."""
        return self.rssm.features(self.rssm.select(state, self.relevant))

    def head_input(self, rel_feat: Tensor, prev_action: Tensor | None = None) -> Tensor:
        """Input of the reward and continue heads: (…, X_rel) features of a state and, with
        `action_input=prior_head`, the action that led to it, a_{t-1} (…, A), appended."""
        if not self.heads_read_action:
            return rel_feat
        if prev_action is None:
            raise ValueError("with model.action_input=prior_head the reward and continue heads read "
                             "a_{t-1}: pass prev_action")
        return torch.cat([rel_feat, prev_action], -1)

    def reward(self, rel_feat: Tensor, prev_action: Tensor | None = None) -> TwoHot:
        return TwoHot(self.reward_head(self.head_input(rel_feat, prev_action)), self.bins)

    def cont(self, rel_feat: Tensor, prev_action: Tensor | None = None) -> Bernoulli:
        return Bernoulli(self.cont_head(self.head_input(rel_feat, prev_action)).squeeze(-1))

    def kl_weight(self, image_loss: Tensor) -> Tensor | float:
        """The factor c on the KL term given this batch's (B, T) reconstruction losses; in `running`
        mode a training call first updates the EMA it returns."""
        cfg = self.cfg
        if cfg.kl_image_norm == "off":
            return cfg.kl_image_coef
        if cfg.kl_image_norm == "pixels":
            return cfg.kl_image_coef * self.obs_space.numel
        if self.training:
            with torch.no_grad():  # torch.where, not an `if`: no host sync on CUDA
                batch_mean = image_loss.mean()
                ema = self.image_loss_ema
                moved = ema.lerp(batch_mean, 1.0 - cfg.kl_image_decay)
                ema.copy_(torch.where(self.image_loss_ema_init, moved, batch_mean))
                self.image_loss_ema_init.fill_(True)
        return cfg.kl_image_coef * self.image_loss_ema

    def rollout_reward_nll(self, post: dict[str, Tensor], batch: dict[str, Tensor], steps: int) -> Tensor:
        """Mean two-hot NLL of r_{t+k}, k = 1..steps, predicted by the reward head from the reward-relevant
        blocks' prior rolled open-loop from the posterior at t with the batch's actions, over the starts
        whose `steps` next steps lie inside the batch and one episode (0 if none)."""
        rssm = self.rssm
        blocks = rssm.closure(self.relevant)  # what the relevant blocks' priors read
        B, T = batch["reward"].shape
        n = T - steps
        if n <= 0:
            return torch.zeros((), device=batch["reward"].device)
        w = rssm.step_weights(blocks)
        start = rssm.select({k: post[k][:, :n] for k in ("deter", "stoch")}, blocks)
        state = {k: v.reshape(B * n, -1) for k, v in start.items()}
        rel_idx = rssm.subset_index(blocks, self.relevant, batch["reward"].device)
        starts = torch.cat([torch.zeros_like(batch["is_first"][:, :1], dtype=torch.long),
                            batch["is_first"].long().cumsum(1)], 1)  # (B, T+1)
        t = torch.arange(n, device=starts.device)
        inside = (starts[:, t + steps + 1] - starts[:, t + 1] == 0).float().reshape(B * n)  # (B·n,)
        total = torch.zeros((), device=inside.device)
        for k in range(1, steps + 1):
            action = batch["action"][:, k:n + k].reshape(B * n, -1)  # a_{t+k-1}, stored at t+k
            state = rssm.img_step(w, state, action)
            rel = torch.cat([state["deter"][:, rel_idx["deter"]], state["stoch"][:, rel_idx["stoch"]]], -1)
            target = batch["reward"][:, k:n + k].reshape(B * n)
            nll = twohot_nll(self.reward_head(self.head_input(rel, action)), target, self.bins)
            total = total + (nll * inside).sum()
        return total / (inside.sum().clamp(min=1) * steps)

    def decode(self, feat: Tensor) -> Tensor:
        """(…, X) full-layout features -> (…, *obs_shape): an image in [-0.5, 0.5], a vector in symlog
        space."""
        return self.decoder(feat)

    # -- training -------------------------------------------------------------------------------
    def observe(self, batch: dict[str, Tensor], sample: bool = True) -> dict[str, Tensor]:
        embed = self.encoder(batch["obs"])
        return self.rssm.observe(embed, batch["action"], batch["is_first"], sample=sample)

    def compile_training(self) -> None:
        """Compile the RSSM filter of `loss` (the training batch's fixed shape); acting and
        evaluation keep the eager filter, whose shapes vary."""
        self.compiled_filter = Compiled(self.rssm.observe, "the RSSM filter")

    def loss(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict[str, Tensor], dict[str, Tensor]]:
        """Returns (scalar loss, metrics, posterior states (B, T, ·))."""
        cfg = self.cfg
        filter_ = self.compiled_filter or self.rssm.observe
        embed = self.encoder(batch["obs"])
        post = filter_(embed, batch["action"], batch["is_first"])
        feat = self.rssm.features(post)  # (B, T, X)
        recon = self.decoder(feat)
        target = self.obs_space.target(batch["obs"])
        image = self.obs_space.sse(recon, target)  # (B, T)
        rel = feat[..., self.rssm.feature_index(self.relevant, feat.device)]
        prev_action = None
        if self.heads_read_action:  # zero at episode starts, as the RSSM reads it
            prev_action = batch["action"] * (~batch["is_first"].bool()).unsqueeze(-1).float()
        reward = twohot_nll(self.reward_head(self.head_input(rel, prev_action)), batch["reward"], self.bins)
        cont_target = 1.0 - batch["is_terminal"].float()
        cont = -self.cont(rel, prev_action).log_prob(cont_target)
        dyn, rep = self.rssm.block_kl(post["post"], post["prior"])  # (B, T, K)
        kl = (kl_balance(dyn, rep, cfg.kl_dyn, cfg.kl_rep, self.free_nats) * self.kl_scale).sum(-1)
        kl_weight = self.kl_weight(image)
        kl = kl_weight * kl
        info_loss, info_metrics = self.info(post, batch["action"], batch["reward"], batch["is_first"], embed)
        if hasattr(self, "irrelevant_decoder"):
            irr = feat[..., self.rssm.feature_index(self.irrelevant, feat.device)].flatten(0, 1)  # (B·T, ·)
            frames = target.flatten(0, 1)
            n = max(1, int(round(cfg.info.irrelevant_recon_fraction * len(irr))))
            if n < len(irr):  # an unbiased, cheaper estimate of the same mean loss
                pick = torch.randperm(len(irr), device=irr.device)[:n]
                irr, frames = irr[pick], frames[pick]
            irr_image = self.obs_space.sse(self.irrelevant_decoder(irr), frames).mean()
            info_loss = info_loss + cfg.info.irrelevant_recon_scale * irr_image
            info_metrics["info/irrelevant_image_loss"] = irr_image.detach()
        if cfg.info.reward_rollout > 0:
            rollout = self.rollout_reward_nll(post, batch, cfg.info.reward_rollout)
            info_loss = info_loss + cfg.info.reward_rollout_scale * rollout
            info_metrics["info/rollout_reward_loss"] = rollout.detach()
        total = (cfg.image_scale * image + cfg.reward_scale * reward + cfg.cont_scale * cont + kl).mean()
        total = total + info_loss
        cross = self.rssm.cross_block_norms() if cfg.parent_l1 > 0 else None
        if cross is not None:
            total = total + cfg.parent_l1 * cross.sum()
        metrics = {"wm/loss": total.detach(), "wm/image_loss": image.mean().detach(),
                   "wm/reward_loss": reward.mean().detach(), "wm/cont_loss": cont.mean().detach(),
                   "wm/info_loss": info_loss.detach()}
        for k, name in enumerate(self.rssm.names):
            metrics[f"wm/kl_{name}"] = rep[..., k].mean().detach()
        if cross is not None:
            metrics["wm/cross_block_norm"] = cross.sum().detach()
        if cfg.kl_image_norm != "off":
            metrics["wm/kl_weight"] = kl_weight.detach() if torch.is_tensor(kl_weight) else \
                torch.full((), kl_weight, device=total.device)  # a fill: no host-to-GPU copy
        metrics.update(info_metrics)
        return total, metrics, post
