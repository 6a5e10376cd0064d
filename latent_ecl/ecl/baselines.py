"""Dense baselines for state envs (as in CDL and ECL): a monolithic MLP and a message-passing GNN.

Same predictive distributions and API as `FactoredDynamics` minus the mask: `predict(x, a)` and a
multi-step NLL `loss`. (CDL and REG are not here: they are configs of the factored pipeline.)
Shape legend: B batch (any leading dims), d variables, P padded width, A action width, H hidden.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from encoders.variables import Variable, Variables
from latent_ecl.ecl import distributions as D


def rollout_loss(predict, layout: D.VariableLayout, xs: Tensor, actions: Tensor) -> tuple[Tensor, dict]:
    """Multi-step NLL of a dense model: xs (B, T+1, d, P), actions (B, T, A); own sampled inputs."""
    T = actions.shape[1]
    x, total = xs[:, 0], 0.0
    for k in range(T):
        params = predict(x, actions[:, k])
        total = total + D.nll(params, xs[:, k + 1], layout).sum(-1).mean()
        if k < T - 1:
            x = D.sample(params, layout)
    return total, {"nll_full": total.detach() / T}


class MLPDynamics(nn.Module):
    has_mask = False

    def __init__(self, variables: Variables, action: Variable, dims=(256, 256, 256),
                 logstd_min: float = -10.0, logstd_max: float = 2.0):
        super().__init__()
        self.variables, self.action, self.d = variables, action, len(variables)
        self.layout = D.VariableLayout(variables, logstd_min, logstd_max)
        layers, prev = [], self.d * variables.width + action.width
        for h in dims:
            layers += [nn.Linear(prev, h), nn.ReLU()]
            prev = h
        layers.append(nn.Linear(prev, self.d * self.layout.param_width))
        self.net = nn.Sequential(*layers)

    def _apply(self, fn, recurse=True):
        out = super()._apply(fn, recurse)
        self.layout.to(next(self.parameters()).device)
        return out

    def predict(self, x: Tensor, a: Tensor, mask: Tensor | None = None) -> Tensor:
        lead = torch.broadcast_shapes(x.shape[:-2], a.shape[:-1])
        inp = torch.cat([x.expand(*lead, *x.shape[-2:]).flatten(-2), a.expand(*lead, a.shape[-1])], -1)
        raw = self.net(inp).view(*lead, self.d, self.layout.param_width)
        return self.layout.make_params(raw, x)

    def loss(self, xs: Tensor, actions: Tensor, causal_mask=None) -> tuple[Tensor, dict]:
        return rollout_loss(self.predict, self.layout, xs, actions)


class GNNDynamics(nn.Module):
    """Nodes = the d variables + the action; dense messages m_ij = MLP(h_i, h_j) summed over j,
    node update h_i <- h_i + MLP(h_i, sum_j m_ij); per-variable output heads."""

    has_mask = False

    def __init__(self, variables: Variables, action: Variable, dim: int = 128, layers: int = 2,
                 logstd_min: float = -10.0, logstd_max: float = 2.0):
        super().__init__()
        self.variables, self.action, self.d = variables, action, len(variables)
        self.layout = D.VariableLayout(variables, logstd_min, logstd_max)
        P, H = variables.width, dim
        self.node_w = nn.Parameter(torch.randn(self.d, P, H) / P ** 0.5)  # per-variable encoders
        self.node_b = nn.Parameter(torch.zeros(self.d, H))
        self.act_in = nn.Linear(action.width, H)
        self.msg_target = nn.ModuleList([nn.Linear(H, H) for _ in range(layers)])
        self.msg_source = nn.ModuleList([nn.Linear(H, H, bias=False) for _ in range(layers)])
        self.msg_out = nn.ModuleList([nn.Linear(H, H) for _ in range(layers)])
        self.update = nn.ModuleList([nn.Sequential(nn.Linear(2 * H, H), nn.ReLU(), nn.Linear(H, H))
                                     for _ in range(layers)])
        self.head_w = nn.Parameter(torch.randn(self.d, H, self.layout.param_width) / H ** 0.5 * 0.1)
        self.head_b = nn.Parameter(torch.zeros(self.d, self.layout.param_width))

    def _apply(self, fn, recurse=True):
        out = super()._apply(fn, recurse)
        self.layout.to(self.node_w.device)
        return out

    def predict(self, x: Tensor, a: Tensor, mask: Tensor | None = None) -> Tensor:
        lead = torch.broadcast_shapes(x.shape[:-2], a.shape[:-1])
        xe = x.expand(*lead, *x.shape[-2:])
        h = torch.einsum("...dp,dph->...dh", xe, self.node_w) + self.node_b  # (*, d, H)
        act = self.act_in(a.expand(*lead, a.shape[-1])).unsqueeze(-2)  # (*, 1, H)
        for tgt, src, out, upd in zip(self.msg_target, self.msg_source, self.msg_out, self.update):
            nodes = torch.cat([h, act], -2)  # (*, d+1, H)
            pair = (tgt(h).unsqueeze(-2) + src(nodes).unsqueeze(-3)).relu_()  # (*, d, d+1, H)
            # sum_j out(pair_ij) = W_out (sum_j pair_ij) + (d+1) b_out: the message layer is linear,
            # so sum the d+1 messages first and run one (*, d, H) matmul, not a (*, d, d+1, H) one
            msg = F.linear(pair.sum(-2), out.weight) + pair.shape[-2] * out.bias  # (*, d, H)
            h = h + upd(torch.cat([h, msg], -1))
        raw = torch.einsum("...dh,dho->...do", h, self.head_w) + self.head_b
        return self.layout.make_params(raw, x)

    def loss(self, xs: Tensor, actions: Tensor, causal_mask=None) -> tuple[Tensor, dict]:
        return rollout_loss(self.predict, self.layout, xs, actions)
