"""Step-2 quantities of the exploration policy pi_e, as pure functions (`objectives.py` wraps them).

- `empowerment_gap`: sum_i KL(P_causal(s'^i | s, a; M) || P_dense(s'^i | s, a)), closed form; the
  gap ECL's pi_e maximises (the entropy terms of Eq. 10 dropped, as in the paper).
- `causal_empowerment` ("w/ Emp"): I(s'; a | s; M) ~ E_{s' ~ P_causal(.|s,a)}[log P_causal(s'|s,a)
  - log (1/K) sum_k P_causal(s'|s,a_k)] with K random actions a_k.

Both take a `FactoredView` and broadcast like its `predict`: x (E, 1, d, P) with a (E, N, A) -> (E, N).
They are differentiable in x and a (an actor-critic backpropagates through them); planners call
them under `torch.no_grad()`.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from latent_ecl.ecl import distributions as D
from latent_ecl.ecl.factored_model import FactoredView


def empowerment_gap(view: FactoredView, x: Tensor, a: Tensor, mask: Tensor) -> Tensor:
    causal, dense = view.predict_many(x, a, [mask, None])
    return D.kl(causal, dense, view.layout).sum(-1)


def causal_empowerment(view: FactoredView, x: Tensor, a: Tensor, mask: Tensor,
                       action_samples: Tensor) -> Tensor:
    """action_samples (K, A): the actions of the marginal. -> (*batch)."""
    p = view.predict(x, a, mask)  # (*batch, t, 2P)
    s_next = D.sample(p, view.layout, straight_through=False)  # (*batch, t, P)
    log_p = -D.nll(p, s_next, view.layout).sum(-1)  # (*batch)
    K = action_samples.shape[0]
    batch = p.shape[:-2]
    xk = x.unsqueeze(-3)  # (*, 1, d, P) broadcast over the K actions
    ak = action_samples.view(*([1] * len(batch)), K, -1)
    pk = view.predict(xk, ak, mask)  # (*batch, K, t, 2P)
    log_pk = -D.nll(pk, s_next.unsqueeze(-3), view.layout).sum(-1)  # (*batch, K)
    return log_p - (torch.logsumexp(log_pk, -1) - math.log(K))
