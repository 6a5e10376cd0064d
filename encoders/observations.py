"""What an observation space asks of a world model: its encoder, its decoder, its reconstruction target.

Two kinds, chosen by the observation's shape:
    image   uint8 (S, S, 3) frames: conv encoder/decoder, targets in [-0.5, 0.5] (`image_to_float`)
    vector  float (O,) vectors: MLP encoder/decoder, targets in symlog space (DreamerV3)
The reconstruction loss is the squared error summed over an observation's values (`sse`), so the
number of values (`numel`) is what a KL weight "per observation value" scales with.

Shape legend: O vector dims, S image size, F features; "..." any leading dims (e.g. B, T).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from torch import Tensor, nn

from encoders.distributions import symlog
from encoders.losses import squared_error
from encoders.networks import ConvDecoder, ConvEncoder, VectorDecoder, VectorEncoder, image_to_float


@dataclass(frozen=True)
class ObsSpace:
    shape: tuple[int, ...]

    @classmethod
    def of(cls, shape: int | tuple[int, ...]) -> ObsSpace:
        """An int is a square RGB frame's size; a tuple is (S, S, 3) or (O,). Anything else: ValueError."""
        shape = (int(shape), int(shape), 3) if isinstance(shape, (int, np.integer)) else \
            tuple(int(s) for s in shape)
        image = len(shape) == 3 and shape[0] == shape[1] and shape[2] == 3
        if not image and len(shape) != 1:
            raise ValueError(f"world models take square RGB frames (S, S, 3) or vectors (O,); got {shape}")
        return cls(shape)

    @property
    def kind(self) -> str:
        return "image" if len(self.shape) == 3 else "vector"

    @property
    def numel(self) -> int:
        return int(np.prod(self.shape))

    def encoder(self, cfg) -> nn.Module:
        """The encoder (..., *shape) -> (..., E), with `out_dim` = E; `cfg` a WorldModelConfig."""
        if self.kind == "image":
            return ConvEncoder(self.shape[0], cfg.cnn_depth, cfg.cnn_min_res)
        return VectorEncoder(self.shape[0], cfg.vector_units, cfg.vector_layers)

    def decoder(self, in_dim: int, cfg) -> nn.Module:
        """A decoder (..., in_dim) -> (..., *shape) in the target's space."""
        if self.kind == "image":
            return ConvDecoder(in_dim, self.shape[0], cfg.cnn_depth, cfg.cnn_min_res)
        return VectorDecoder(in_dim, self.shape[0], cfg.vector_units, cfg.vector_layers)

    def target(self, obs: Tensor) -> Tensor:
        """Observations (..., *shape) as the decoder predicts them."""
        return image_to_float(obs) if self.kind == "image" else symlog(obs.float())

    def sse(self, pred: Tensor, target: Tensor) -> Tensor:
        """Squared error summed over an observation's values: (..., *shape) -> (...)."""
        return squared_error(pred, target, len(self.shape))
