"""Causal state abstraction phi_c(s | M) (CDL `get_state_abstraction`, SPEC §6.3).

controllable = the action's children and their descendants through M; abstraction = controllable
plus every ancestor of a controllable variable. Mask (d, d+1) [target, input], last column action.
"""

from __future__ import annotations

from torch import Tensor


def state_abstraction(mask: Tensor) -> Tensor:
    """bool mask (d, d+1) -> bool (d,): the variables of the causal state abstraction."""
    d = mask.shape[0]
    edges = mask[:, :d].clone()  # [child, parent]
    edges.fill_diagonal_(False)
    edges = edges.float()
    reach = mask[:, d].clone()
    for _ in range(d):  # descendants: fixed point of "children of the reached set"
        reach = reach | ((edges @ reach.float()) > 0)
    keep = reach.clone()
    for _ in range(d):  # ancestors: fixed point of "parents of the kept set"
        keep = keep | ((keep.float() @ edges) > 0)
    return keep
