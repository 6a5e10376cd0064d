"""Shared networks: conv and vector encoders/decoders, MLPs, and the block-masked layers of the block RSSM.

Shape legend: N flattened batch (e.g. B·T), H/W image size, E embedding, F features, K blocks.
Images enter as uint8 (..., H, W, 3) and are scaled to [-0.5, 0.5]; decoders predict that scale.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from encoders.distributions import symlog


def image_to_float(obs: Tensor) -> Tensor:
    """uint8 (..., H, W, 3) -> float (..., H, W, 3) in [-0.5, 0.5]."""
    return obs.float() / 255.0 - 0.5


def _num_stages(size: int, min_res: int) -> int:
    stages = int(round(math.log2(size / min_res)))
    if stages < 1 or min_res * 2 ** stages != size:
        raise ValueError(f"image size {size} must be min_res ({min_res}) times a power of two")
    return stages


class ChannelNorm(nn.Module):
    """LayerNorm over channels of an NCHW tensor (per pixel, as DreamerV3)."""

    def __init__(self, channels: int):
        super().__init__()
        self.norm = nn.LayerNorm(channels, eps=1e-3)

    def forward(self, x: Tensor) -> Tensor:
        return self.norm(x.permute(0, 2, 3, 1)).permute(0, 3, 1, 2)


class ConvEncoder(nn.Module):
    """(..., H, W, 3) uint8 -> (..., E). Stride-2 4x4 convs, channels depth·[1, 2, 4, 8, ...]."""

    def __init__(self, image_size: int, depth: int = 32, min_res: int = 4):
        super().__init__()
        layers, ch_in = [], 3
        for i in range(_num_stages(image_size, min_res)):
            ch_out = depth * 2 ** i
            layers += [nn.Conv2d(ch_in, ch_out, 4, 2, 1), ChannelNorm(ch_out), nn.SiLU()]
            ch_in = ch_out
        self.net = nn.Sequential(*layers)
        self.out_dim = ch_in * min_res * min_res

    def forward(self, obs: Tensor) -> Tensor:
        lead = obs.shape[:-3]
        x = image_to_float(obs).reshape(-1, *obs.shape[-3:]).permute(0, 3, 1, 2)  # (N, 3, H, W)
        return self.net(x).reshape(*lead, self.out_dim)


class ConvDecoder(nn.Module):
    """(..., F) -> (..., H, W, 3) image mean in [-0.5, 0.5] scale; mirror of ConvEncoder."""

    def __init__(self, in_dim: int, image_size: int, depth: int = 32, min_res: int = 4):
        super().__init__()
        stages = _num_stages(image_size, min_res)
        self.min_res = min_res
        self.ch0 = depth * 2 ** (stages - 1)
        self.linear = nn.Linear(in_dim, self.ch0 * min_res * min_res)
        layers, ch_in = [], self.ch0
        for i in reversed(range(stages)):
            last = i == 0
            ch_out = 3 if last else depth * 2 ** (i - 1)
            layers.append(nn.ConvTranspose2d(ch_in, ch_out, 4, 2, 1))
            if not last:
                layers += [ChannelNorm(ch_out), nn.SiLU()]
            ch_in = ch_out
        self.net = nn.Sequential(*layers)

    def forward(self, feat: Tensor) -> Tensor:
        lead = feat.shape[:-1]
        x = self.linear(feat.reshape(-1, feat.shape[-1])).reshape(-1, self.ch0, self.min_res, self.min_res)
        img = self.net(x).permute(0, 2, 3, 1)  # (N, H, W, 3)
        return img.reshape(*lead, *img.shape[1:])


class MLP(nn.Module):
    """(..., in) -> (..., out): `layers` x [Linear, LayerNorm, SiLU], then a Linear.

    `zero_out` zero-initialises the output layer (DreamerV3's reward/value heads start at 0).
    """

    def __init__(self, in_dim: int, out_dim: int, units: int, layers: int, zero_out: bool = False):
        super().__init__()
        mods, d = [], in_dim
        for _ in range(layers):
            mods += [nn.Linear(d, units), nn.LayerNorm(units, eps=1e-3), nn.SiLU()]
            d = units
        self.body = nn.Sequential(*mods)
        self.out = nn.Linear(d, out_dim)
        if zero_out:
            nn.init.zeros_(self.out.weight)
            nn.init.zeros_(self.out.bias)

    def forward(self, x: Tensor) -> Tensor:
        return self.out(self.body(x))


class VectorEncoder(nn.Module):
    """(..., O) float vector observation -> (..., E): symlog, then an MLP (DreamerV3's vector encoder)."""

    def __init__(self, obs_dim: int, units: int, layers: int):
        super().__init__()
        self.net = MLP(obs_dim, units, units, max(0, layers - 1))
        self.norm = nn.LayerNorm(units, eps=1e-3)
        self.out_dim = units

    def forward(self, obs: Tensor) -> Tensor:
        return F.silu(self.norm(self.net(symlog(obs.float()))))


class VectorDecoder(nn.Module):
    """(..., F) -> (..., O): the observation's mean in symlog space (DreamerV3's vector decoder)."""

    def __init__(self, in_dim: int, obs_dim: int, units: int, layers: int):
        super().__init__()
        self.net = MLP(in_dim, obs_dim, units, layers)

    def forward(self, feat: Tensor) -> Tensor:
        return self.net(feat)


class BlockLinear(nn.Module):
    """y = x @ (W ⊙ M) + b with a fixed 0/1 connectivity mask M (in, out).

    One dense matmul computes every block at once; masked entries give exactly zero output
    dependence and exactly zero gradient. Callers that apply the layer at many time steps take
    `masked_weight()` once and pass it to `forward` (the mask product then costs one pass).
    """

    def __init__(self, mask: Tensor, bias: bool = True):
        super().__init__()
        mask = mask.float()
        self.register_buffer("mask", mask)
        fan_in = mask.sum(0).clamp(min=1)  # (out,)
        self.weight = nn.Parameter(torch.randn(mask.shape) / fan_in.sqrt() * mask)
        self.bias = nn.Parameter(torch.zeros(mask.shape[1])) if bias else None

    def masked_weight(self) -> Tensor:
        return self.weight * self.mask

    def forward(self, x: Tensor, weight: Tensor | None = None, bias: Tensor | None = None) -> Tensor:
        w = self.masked_weight() if weight is None else weight
        b = self.bias if bias is None else bias
        if b is not None and x.dim() == 2:
            return torch.addmm(b, x, w)
        y = x @ w
        return y if b is None else y + b


class BlockNorm(nn.Module):
    """LayerNorm applied separately to each group of features; groups (F,) holds block ids.

    With one group it is a plain LayerNorm. When the groups are R repeats of K contiguous runs of S
    features (equal blocks, and the GRU's [reset | candidate | update] gates over them), the
    statistics come from one fused `layer_norm` over each group's R * S features (`pattern`; 2-3x
    faster forward and backward on CPU than the matmuls below; a `var_mean` over the strided view
    was slower than them). Otherwise they come from small matmuls with the (F, K) averaging matrix
    and its (K, F) membership transpose (matmuls, not index gathers, whose backward is a slow
    scatter on CPU), so any block sizes and orders work. `fused = False` forces the matmul path
    (the reference the tests compare against).
    """

    def __init__(self, groups: Tensor, eps: float = 1e-3):
        super().__init__()
        groups = groups.long()
        self.eps = eps
        self.num_groups = int(groups.max()) + 1
        self.weight = nn.Parameter(torch.ones(len(groups)))
        self.bias = nn.Parameter(torch.zeros(len(groups)))
        member = F.one_hot(groups, self.num_groups).float()  # (F, K)
        self.register_buffer("groups", groups)
        self.register_buffer("average", member / member.sum(0, keepdim=True))
        self.register_buffer("member_t", member.T.contiguous())
        self.pattern = self.find_pattern(groups)
        self.fused = True

    @staticmethod
    def find_pattern(groups: Tensor) -> tuple[int, int, int] | None:
        """(R, K, S) when groups (F,) = R repeats of [0]*S + [1]*S + ... + [K-1]*S, else None."""
        g = groups.detach().cpu().long()
        n = len(g)
        K = int(g.max()) + 1 if n else 0
        S = int((g == g[0]).long().cumprod(0).sum()) if n else 0  # length of the first run
        if K < 2 or n % (K * S):
            return None
        R = n // (K * S)
        expected = torch.arange(K).repeat_interleave(S).repeat(R)
        return (R, K, S) if torch.equal(g, expected) else None

    def forward(self, x: Tensor, weight: Tensor | None = None, bias: Tensor | None = None,
                average: Tensor | None = None, member_t: Tensor | None = None,
                pattern: tuple[int, int, int] | None | str = "own") -> Tensor:
        w = self.weight if weight is None else weight
        b = self.bias if bias is None else bias
        avg = self.average if average is None else average
        if avg.shape[1] == 1:
            return F.layer_norm(x, x.shape[-1:], w, b, self.eps)
        pattern = self.pattern if isinstance(pattern, str) else pattern
        if self.fused and pattern is not None:
            R, K, S = pattern
            lead = x.shape[:-1]
            v = x.view(*lead, R, K, S).transpose(-3, -2)  # (..., K, R, S): each group's features together
            y = F.layer_norm(v.reshape(*lead, K, R * S), (R * S,), eps=self.eps)
            return y.view(*lead, K, R, S).transpose(-3, -2).reshape(x.shape) * w + b
        spread = self.member_t if member_t is None else member_t
        centred = x - (x @ avg) @ spread  # (N, F)
        var = ((centred * centred) @ avg) @ spread
        return centred * torch.rsqrt(var + self.eps) * w + b


class ScaleGrad(torch.autograd.Function):
    """Identity forward; backward multiplies the gradient by `scale` (a tensor broadcastable to x).

    A negative entry is a gradient-reversal layer for those features (adversarial estimators)."""

    @staticmethod
    def forward(ctx, x: Tensor, scale: Tensor) -> Tensor:
        ctx.save_for_backward(scale)
        return x.view_as(x)

    @staticmethod
    def backward(ctx, grad: Tensor):
        (scale,) = ctx.saved_tensors
        return grad * scale, None


def scale_grad(x: Tensor, scale: Tensor) -> Tensor:
    return ScaleGrad.apply(x, scale)


class BlockMLP(nn.Module):
    """G small MLPs evaluated as one: group g reads the input features where in_mask[:, g] is 1.

    (N, in) -> (N, G, out). Each group has `units` hidden units per layer; layers are masked
    block-diagonally (`BlockLinear`), so groups share no parameters and no signal.
    `detach_params=True` evaluates with detached parameters: gradients reach the input only
    (used by estimators whose encoder term must not train the predictor).
    """

    def __init__(self, in_mask: Tensor, out_dim: int, units: int, layers: int):
        super().__init__()
        in_mask = in_mask.float()
        G = in_mask.shape[1]
        self.groups, self.out_dim = G, out_dim
        hidden_groups = torch.arange(G).repeat_interleave(units)
        eye = F.one_hot(hidden_groups, G).float()  # (G·units, G)
        mods = []
        d_mask = in_mask
        for _ in range(layers):
            mods.append(BlockLinear(d_mask @ eye.T))
            mods.append(BlockNorm(hidden_groups))
            d_mask = eye
        self.hidden = nn.ModuleList(mods)
        self.out = BlockLinear(d_mask @ F.one_hot(torch.arange(G).repeat_interleave(out_dim), G).float().T)

    def forward(self, x: Tensor, detach_params: bool = False) -> Tensor:
        lead = x.shape[:-1]
        x = x.reshape(-1, x.shape[-1])
        d = (lambda t: t.detach()) if detach_params else (lambda t: t)
        for lin, norm in zip(self.hidden[0::2], self.hidden[1::2]):
            x = lin(x, d(lin.masked_weight()), d(lin.bias))
            x = F.silu(norm(x, d(norm.weight), d(norm.bias)))
        x = self.out(x, d(self.out.masked_weight()), d(self.out.bias))
        return x.reshape(*lead, self.groups, self.out_dim)
