"""Scoring a learned causal mask against a true graph (ECL Table 1), and grouping a mask to blocks.

Both are (d, d+1) [target, input], last column = action. The diagonal (a variable's dependence on
its own past) is excluded: models force it on, so it is trivially right. Scores are reported over
every off-diagonal entry, and apart for the state->state block and the action column.
Undefined values are None: ROC AUC when the truth has a single class (Physical's one-step graph is
all ones), with `roc_auc_reason` saying why.
"""

from __future__ import annotations

import numpy as np
from sklearn.metrics import roc_auc_score


def _binary_scores(pred: np.ndarray, true: np.ndarray, scores: np.ndarray | None) -> dict:
    pred, true = pred.astype(bool), true.astype(bool)
    tp = int((pred & true).sum())
    fp = int((pred & ~true).sum())
    fn = int((~pred & true).sum())
    tn = int((~pred & ~true).sum())
    n = tp + fp + fn + tn
    precision = tp / (tp + fp) if tp + fp else (1.0 if fn == 0 else 0.0)
    recall = tp / (tp + fn) if tp + fn else 1.0
    f1 = 2 * precision * recall / (precision + recall) if precision + recall else 0.0
    auc, why = None, None
    if scores is None:
        why = "no edge scores"
    elif not true.any():
        why = "undefined: the true graph has no edges here (no positives)"
    elif true.all():
        why = "undefined: the true graph has every edge here (no negatives)"
    else:
        auc = float(roc_auc_score(true, np.nan_to_num(scores.astype(np.float64), nan=0.0)))
    out = {"accuracy": (tp + tn) / n if n else None, "recall": recall, "precision": precision,
           "f1": f1, "roc_auc": auc, "tp": tp, "fp": fp, "fn": fn, "tn": tn}
    if why is not None:
        out["roc_auc_reason"] = why
    return out


def offdiagonal(d: int) -> np.ndarray:
    """bool (d, d+1): True everywhere except the diagonal (i, i)."""
    return ~np.eye(d, d + 1, dtype=bool)


def score_graph(mask: np.ndarray, true_graph: np.ndarray, scores: np.ndarray | None = None) -> dict:
    """mask (d, d+1) 0/1, true_graph (d, d+1) 0/1, scores (d, d+1) continuous or None ->
    {accuracy, recall, precision, f1, roc_auc, tp, fp, fn, tn, state: {...}, action: {...}}."""
    mask, true = np.asarray(mask), np.asarray(true_graph)
    if mask.shape != true.shape or mask.ndim != 2 or mask.shape[1] != mask.shape[0] + 1:
        raise ValueError(f"mask {mask.shape} and true graph {true.shape} must both be (d, d+1)")
    d = mask.shape[0]
    off = offdiagonal(d)
    sc = None if scores is None else np.asarray(scores)
    state_sel = off.copy()
    state_sel[:, d] = False
    action_sel = np.zeros_like(off)
    action_sel[:, d] = True

    def part(sel):
        return _binary_scores(mask[sel], true[sel], None if sc is None else sc[sel])

    out = part(off)
    out["state"] = part(state_sel)
    out["action"] = part(action_sel)
    return out


def group_graph(mask: np.ndarray, scores: np.ndarray, groups: list[str], names: list[str]) -> dict:
    """A variable-level mask (d, d+1) grouped to K groups (e.g. the world model's blocks).

    Block k <- block j iff some variable of k depends on some variable of j (edges between distinct
    variables: a variable's own past does not count, so a block's self-edge needs two of its
    variables); k <- action iff some variable of k does. Scores: the largest edge score of the
    group pair. -> {"blocks": names, "mask": (K, K+1) 0/1, "scores": (K, K+1)} (JSON-ready)."""
    mask = np.asarray(mask, bool) & offdiagonal(len(groups))
    d = mask.shape[0]
    member = np.asarray([[g == name for g in groups] for name in names])  # (K, d)
    cols = np.concatenate([member, np.zeros((len(names), 1), bool)], 1)  # (K, d+1) input groups
    cols = np.concatenate([cols, np.eye(1, d + 1, d, dtype=bool)], 0)  # + the action column
    pair = member[:, None, :, None] & cols[None, :, None, :]  # (K, K+1, d, d+1)
    edges = pair & mask[None, None]
    raw = np.nan_to_num(np.asarray(scores, np.float64), nan=-np.inf)
    valid = pair & offdiagonal(d)[None, None]
    best = np.where(valid, raw[None, None], -np.inf).max((2, 3))
    return {"blocks": list(names), "mask": edges.any((2, 3)).astype(np.uint8).tolist(),
            "scores": np.where(np.isfinite(best), best, 0.0).round(5).tolist()}
