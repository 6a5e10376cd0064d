"""Causal state abstraction phi_c(s | M) (CDL `get_state_abstraction`).

controllable = the action's children and their descendants through M; abstraction = controllable
plus every ancestor of a controllable variable. Mask (d, d+1) [target, input], last column action.
"""

from __future__ import annotations

import torch
from torch import Tensor


def _closure(edges: Tensor) -> Tensor:
    """Reflexive-transitive closure of a bool (d, d) relation by repeated squaring (log2 d products)."""
    d = edges.shape[0]
    reach = (edges | torch.eye(d, dtype=torch.bool, device=edges.device)).float()
    for _ in range(max(1, (d - 1).bit_length())):
        reach = ((reach @ reach) > 0).float()
    return reach > 0


def state_abstraction(mask: Tensor) -> Tensor:
    """bool mask (d, d+1) -> bool (d,): the variables of the causal state abstraction."""
    d = mask.shape[0]
    reach = _closure(mask[:, :d])  # [i, j]: j reaches i (j is i or an ancestor of i)
    controllable = (reach.float() @ mask[:, d].float()) > 0  # descendants of the action's children
    # plus every ancestor of a controllable variable (a product, not reach[controllable]: no host sync)
    return (controllable.float() @ reach.float() > 0) | controllable
