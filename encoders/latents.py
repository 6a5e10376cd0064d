"""Latent encoders: observations -> ECL's variables, in the padded encoding of `encoders.variables`.

    class LatentEncoder(Protocol):
        variables: Variables                      # names, kinds, classes, groups
        def initial(self, envs): ...              # the filter state of E envs (None if stateless)
        def observe(self, obs, state): ...        # one step -> (x (E, d, P), next state)
        def encode(self, batch): ...              # a sequence batch -> (B, T, d, P)

`IdentityEncoder` (state envs) is one: the state is the observation. `RSSMLatents` turns a block
RSSM's posterior into variables (`BlockRSSM.variables`): per block, one categorical variable per
stochastic slot (its sampled one-hot, what the RSSM's next step reads) and one continuous variable
for the GRU state h, or one continuous [h, z] variable per block. Encodings never carry gradients:
ECL learns beside the world model and never changes it.

Shape legend: E envs, B batch, T time, d variables, P padded width, D'/Z' deter/stoch features
of a state's blocks.
"""

from __future__ import annotations

from typing import Any, Protocol

import numpy as np
import torch
from torch import Tensor

from encoders.rssm import h_chunks
from encoders.variables import Variables


class LatentEncoder(Protocol):
    variables: Variables

    def initial(self, envs: int = 1) -> Any: ...

    def observe(self, obs, state) -> tuple[Tensor, Any]: ...

    def encode(self, batch) -> Tensor: ...


class RSSMLatents:
    def __init__(self, world_model, granularity: str = "slot", h_chunk: int = 0):
        self._wm = [world_model]  # a list: not a submodule of whoever holds this encoder
        rssm = world_model.rssm
        self.granularity = granularity
        self.variables = rssm.variables(granularity, h_chunk)
        self.names = rssm.names
        self.d, self.P = len(self.variables), self.variables.width
        zk = rssm.classes if rssm.discrete else 1
        # For each block: where its deter / stoch features land in the flat (d * P) encoding.
        self._plan: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        var = {v.name: i for i, v in enumerate(self.variables)}
        for b in rssm.blocks:
            if granularity == "block":
                base = var[b.name] * self.P
                deter_pos = base + np.arange(b.deter)
                stoch_pos = base + b.deter + np.arange(b.stoch * zk)
            else:
                sizes = h_chunks(b.deter, h_chunk)
                names = [f"{b.name}.h"] if len(sizes) == 1 and h_chunk <= 0 else \
                    [f"{b.name}.h{k}" for k in range(len(sizes))]
                deter_pos = np.concatenate([var[n] * self.P + np.arange(size)
                                            for n, size in zip(names, sizes)])
                stoch_pos = np.concatenate([var[f"{b.name}.z{j}"] * self.P + np.arange(zk)
                                            for j in range(b.stoch)])
            self._plan[b.name] = (deter_pos, stoch_pos)
        self._cache: dict = {}

    @property
    def world_model(self):
        return self._wm[0]

    def indices(self, blocks: tuple[str, ...]) -> Tensor:
        """Variable indices (long) of the given blocks' variables."""
        keep = [i for i, v in enumerate(self.variables) if v.group in blocks]
        return torch.as_tensor(keep, dtype=torch.long)

    def _positions(self, blocks: tuple[str, ...], device) -> tuple[Tensor, Tensor]:
        key = (blocks, str(device))
        if key not in self._cache:
            deter = np.concatenate([self._plan[b][0] for b in blocks])
            stoch = np.concatenate([self._plan[b][1] for b in blocks])
            self._cache[key] = (torch.as_tensor(deter, device=device), torch.as_tensor(stoch, device=device))
        return self._cache[key]

    def encode_state(self, deter: Tensor, stoch: Tensor, blocks: tuple[str, ...] | None = None) -> Tensor:
        """A state (..., D') + (..., Z') in the layout of `blocks` (default all) -> (..., d, P);
        the variables of blocks the state does not hold are zero. Differentiable (the caller
        decides: `encode` detaches, an actor-critic reward backpropagates into imagined states)."""
        blocks = self.names if blocks is None else tuple(b for b in self.names if b in blocks)
        deter, stoch = deter.float(), stoch.float()  # fp32 also from a world model under autocast
        deter_pos, stoch_pos = self._positions(blocks, deter.device)
        lead = deter.shape[:-1]
        flat = deter.new_zeros(*lead, self.d * self.P)
        flat = flat.index_copy(-1, deter_pos, deter).index_copy(-1, stoch_pos, stoch)
        return flat.view(*lead, self.d, self.P)

    def initial(self, envs: int = 1) -> dict[str, Tensor]:
        wm = self.world_model
        device = wm.bins.device
        state = wm.rssm.initial(envs, device)
        state["action"] = torch.zeros(envs, wm.action_dim, device=device)
        return state

    @torch.no_grad()
    def observe(self, obs, state: dict[str, Tensor], is_first=None) -> tuple[Tensor, dict[str, Tensor]]:
        """Frames (E, H, W, 3) after `state["action"]` -> (x (E, d, P), the posterior state)."""
        wm = self.world_model
        device = wm.bins.device
        embed = wm.encoder(torch.as_tensor(obs, device=device))
        first = torch.zeros(len(embed), dtype=torch.bool, device=device) if is_first is None else \
            torch.as_tensor(np.asarray(is_first), dtype=torch.bool, device=device)
        prev = {"deter": state["deter"], "stoch": state["stoch"]}
        post = wm.rssm.obs_step(prev, state["action"], embed, first)
        post["action"] = state["action"]
        return self.encode_state(post["deter"], post["stoch"]), post

    def encode(self, batch: dict[str, Tensor]) -> Tensor:
        """Posterior states {"deter": (B, T, D), "stoch": (B, T, Z)} (e.g. what the world-model loss
        returns) -> (B, T, d, P), detached."""
        return self.encode_state(batch["deter"].detach(), batch["stoch"].detach())
