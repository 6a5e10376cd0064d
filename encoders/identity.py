"""Identity encoder for state envs: the latent variables are the env's state variables.

No learning. `encode` maps raw state vectors (categorical variables stored as class indices) to
the padded per-variable encoding of `encoders.variables` (one-hot / values); `encode_action` maps
an env action to its model input (one-hot for a discrete action, raw values for a continuous one).
It implements `encoders.latents.LatentEncoder` with no state: the state is the observation.

Shape legend: ... leading dims, R raw state length, d variables, P padded width, A action width.
"""

from __future__ import annotations

import torch
from torch import Tensor

from encoders.variables import Variable, Variables


class IdentityEncoder:
    def __init__(self, variables: Variables, action: Variable):
        self.variables = variables
        self.action = action
        d, P = len(variables), variables.width
        cont = variables.continuous_indices
        # raw position of every continuous value, and its (variable, slot) in the encoding
        raw_pos = [variables.offsets[i] + k for i in cont for k in range(variables.dims[i])]
        self._cont_raw = torch.tensor(raw_pos, dtype=torch.long)
        self._cont_var = torch.tensor([i for i in cont for _ in range(variables.dims[i])], dtype=torch.long)
        self._cont_slot = torch.tensor([k for i in cont for k in range(variables.dims[i])], dtype=torch.long)
        cat = variables.categorical_indices
        self._cat_var = torch.as_tensor(cat, dtype=torch.long)
        self._cat_raw = torch.as_tensor(variables.offsets[cat], dtype=torch.long)
        self._cat_classes = torch.as_tensor(variables.classes[cat], dtype=torch.long)
        self.shape = (d, P)

    @property
    def action_width(self) -> int:
        return self.action.width

    def initial(self, envs: int = 1) -> None:
        return None

    def observe(self, obs: Tensor, state: None = None) -> tuple[Tensor, None]:
        """One step of E envs: (E, R) -> ((E, d, P), None)."""
        return self.encode(obs), None

    def encode(self, obs: Tensor) -> Tensor:
        """(..., R) raw float states (e.g. (B, T, R)) -> (..., d, P) padded encoding."""
        obs = torch.as_tensor(obs, dtype=torch.float32)
        if obs.shape[-1] != self.variables.raw_dim:
            raise ValueError(f"observation has {obs.shape[-1]} entries; the variables "
                             f"{self.variables} need {self.variables.raw_dim}")
        lead = obs.shape[:-1]
        out = obs.new_zeros(*lead, *self.shape)
        if len(self._cont_raw):
            out[..., self._cont_var, self._cont_slot] = obs[..., self._cont_raw]
        if len(self._cat_var):
            idx = obs[..., self._cat_raw].round().long()
            bad = ((idx < 0) | (idx >= self._cat_classes)).reshape(-1, len(self._cat_var)).any(0)
            if bad.any():
                names = [self.variables.names[i] for i in self._cat_var[bad].tolist()]
                raise ValueError(f"categorical class index out of range for {', '.join(names)}")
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

    def encode_action(self, action: Tensor) -> Tensor:
        """Discrete: (...,) int -> (..., n) one-hot. Continuous: (..., A) -> (..., A) float."""
        action = torch.as_tensor(action)
        if self.action.categorical:
            idx = action.long()
            if ((idx < 0) | (idx >= self.action.classes)).any():
                raise ValueError(f"discrete action out of range [0, {self.action.classes})")
            return torch.nn.functional.one_hot(idx, self.action.classes).float()
        action = action.float()
        if action.shape[-1] != self.action.dim:
            raise ValueError(f"continuous action has {action.shape[-1]} entries, expected {self.action.dim}")
        return action
