"""Identity encoder for state envs: the latent variables are the env's state variables.

No learning. `encode` maps raw state vectors (categorical variables stored as class indices) to
the padded per-variable encoding of `encoders.variables` (one-hot / values); `encode_action` maps
an env action to its model input (one-hot for a discrete action, raw values for a continuous one).
It implements `encoders.latents.LatentEncoder` with no state: the state is the observation.

Shape legend: ... leading dims, R raw state length, d variables, P padded width, A action width.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor, nn

from encoders.variables import Variable, Variables


class IdentityEncoder(nn.Module):
    """A module only for its index buffers: `.to(device)` puts them where the model's tensors are,
    so encoding on a GPU reads no host memory. Inputs are range-checked where they are numpy or
    CPU tensors (free there); a tensor already on a GPU is trusted (checking it would wait for it)."""

    def __init__(self, variables: Variables, action: Variable):
        super().__init__()
        self.variables = variables
        self.action = action
        d, P = len(variables), variables.width
        cont = variables.continuous_indices
        # raw position of every continuous value, and its (variable, slot) in the encoding
        raw_pos = [variables.offsets[i] + k for i in cont for k in range(variables.dims[i])]
        index = lambda values: torch.as_tensor(np.asarray(values, np.int64).reshape(-1))  # noqa: E731
        self.register_buffer("_cont_raw", index(raw_pos), persistent=False)
        self.register_buffer("_cont_var", index([i for i in cont for _ in range(variables.dims[i])]),
                             persistent=False)
        self.register_buffer("_cont_slot", index([k for i in cont for k in range(variables.dims[i])]),
                             persistent=False)
        cat = variables.categorical_indices
        self.register_buffer("_cat_var", index(cat), persistent=False)
        self.register_buffer("_cat_raw", index(variables.offsets[cat]), persistent=False)
        self._cat_raw_np, self._cat_classes_np = variables.offsets[cat], variables.classes[cat]
        self.shape = (d, P)

    @property
    def device(self) -> torch.device:
        return self._cat_var.device

    @property
    def action_width(self) -> int:
        return self.action.width

    def initial(self, envs: int = 1) -> None:
        return None

    def observe(self, obs, state: None = None) -> tuple[Tensor, None]:
        """One step of E envs: (E, R) -> ((E, d, P), None)."""
        return self.encode(obs), None

    def check(self, obs) -> None:
        """ValueError naming the categorical variables whose class index is out of range in `obs`
        (..., R), numpy or a CPU tensor; nothing to check on a tensor elsewhere."""
        if isinstance(obs, Tensor):
            if obs.device.type != "cpu":
                return
            obs = obs.detach().numpy()
        obs = np.asarray(obs)
        if obs.shape[-1] != self.variables.raw_dim:
            raise ValueError(f"observation has {obs.shape[-1]} entries; the variables "
                             f"{self.variables} need {self.variables.raw_dim}")
        if not len(self._cat_raw_np):
            return
        idx = np.round(obs[..., self._cat_raw_np]).reshape(-1, len(self._cat_raw_np))
        bad = ((idx < 0) | (idx >= self._cat_classes_np)).any(0)
        if bad.any():
            names = [self.variables.names[i] for i in self.variables.categorical_indices[bad]]
            raise ValueError(f"categorical class index out of range for {', '.join(names)}")

    def encode(self, obs, check: bool = True) -> Tensor:
        """(..., R) raw float states (e.g. (B, T, R)), numpy or a tensor -> (..., d, P) padded
        encoding on the encoder's device (check=False: the caller has run `check`)."""
        if check:
            self.check(obs)
        if not isinstance(obs, Tensor):
            obs = torch.from_numpy(np.ascontiguousarray(obs, np.float32))
        obs = obs.to(self.device, torch.float32, non_blocking=True)
        lead = obs.shape[:-1]
        out = obs.new_zeros(*lead, *self.shape)
        if len(self._cont_raw):
            out[..., self._cont_var, self._cont_slot] = obs[..., self._cont_raw]
        if len(self._cat_var):
            idx = obs[..., self._cat_raw].round().long()
            out[..., self._cat_var, :] = torch.nn.functional.one_hot(idx, self.shape[1]).float()
        return out

    def raw(self, encoding: Tensor) -> Tensor:
        """Inverse of `observe`: (..., d, P) -> (..., R); categorical = argmax class index."""
        lead = encoding.shape[:-2]
        out = encoding.new_zeros(*lead, self.variables.raw_dim)
        if len(self._cont_raw):
            out[..., self._cont_raw] = encoding[..., self._cont_var, self._cont_slot]
        if len(self._cat_var):
            out[..., self._cat_raw] = encoding[..., self._cat_var, :].argmax(-1).float()
        return out

    def check_action(self, action) -> None:
        """ValueError for a discrete action out of range (numpy or a CPU tensor; see `check`)."""
        if not self.action.categorical:
            return
        if isinstance(action, Tensor):
            if action.device.type != "cpu":
                return
            action = action.detach().numpy()
        action = np.asarray(action)
        if ((action < 0) | (action >= self.action.classes)).any():
            raise ValueError(f"discrete action out of range [0, {self.action.classes})")

    def encode_action(self, action, check: bool = True) -> Tensor:
        """Discrete: (...,) int -> (..., n) one-hot. Continuous: (..., A) -> (..., A) float. Numpy or
        a tensor in, a tensor on the encoder's device out (check=False: the caller has checked)."""
        if check:
            self.check_action(action)
        if not isinstance(action, Tensor):
            action = torch.from_numpy(np.ascontiguousarray(action))
        if self.action.categorical:
            idx = action.to(self.device, torch.long, non_blocking=True)
            return torch.nn.functional.one_hot(idx, self.action.classes).float()
        action = action.to(self.device, torch.float32, non_blocking=True)
        if action.shape[-1] != self.action.dim:
            raise ValueError(f"continuous action has {action.shape[-1]} entries, expected {self.action.dim}")
        return action
