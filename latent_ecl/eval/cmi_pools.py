"""Where a CMI mask's errors come from: the trained model, or the transitions it is estimated on.

The `con` mask (CDL) thresholds an EMA of CMI estimates, each drawn from one fixed pool: the run's
held-out replay. The EMA removes the per-batch variance but not the pool's own sampling error, so a
small pool can push an irrelevant input over the threshold however long the model trains.

`pool_study` separates the two for a trained state agent. It computes the model's CMI on disjoint
pools of n transitions (the mean estimate over the whole pool, i.e. what the EMA converges to on
it) and scores the mask each pool gives, for several n. The errors that remain on the largest pool
are the model's; the rest are the pool's. It also reports how well the scores on all the
transitions together separate the true edges from the others (ROC AUC, weakest true against
strongest false edge).

Shape legend: M transitions, d variables, J = d + 1 inputs (the last is the action).
"""

from __future__ import annotations

import numpy as np
import torch
from sklearn.metrics import roc_auc_score

from latent_ecl.ecl.masks.con import estimator
from latent_ecl.eval.graph_metrics import offdiagonal, score_graph

CHUNK = 512  # transitions per CMI call (bounds the memory of the (1 + d)-wide head pass)


@torch.no_grad()
def pool_cmi(agent, transitions: dict[str, np.ndarray], chunk: int = CHUNK) -> np.ndarray:
    """The agent's CMI estimate (d, J), with its mask's own estimate (`mask.estimate`), averaged
    over every transition of the pool ({"states", "actions", "next_states"}, M each); diagonal NaN."""
    n = len(transitions["states"])
    if n == 0:
        raise ValueError("the pool holds no transitions")
    view = agent.core.model.view()
    estimate = estimator(agent.masks.estimate)
    total = None
    for start in range(0, n, chunk):
        part = slice(start, min(n, start + chunk))
        x = agent.encode(transitions["states"][part])
        a = agent.encode_action(transitions["actions"][part])
        x_next = agent.encode(transitions["next_states"][part])
        est = estimate(view, x, a, x_next).cpu().numpy().astype(np.float64)
        weighted = est * (part.stop - part.start)
        total = weighted if total is None else total + weighted
    return total / n


def mask_from_cmi(cmi: np.ndarray, threshold: float) -> np.ndarray:
    """(d, J) 0/1: edges whose CMI reaches the threshold, plus the diagonal (as the `con` mask)."""
    d = cmi.shape[0]
    return ((np.nan_to_num(cmi, nan=-np.inf) >= threshold) | np.eye(d, d + 1, dtype=bool)).astype(np.uint8)


def _score(cmi: np.ndarray, truth: np.ndarray, threshold: float) -> dict:
    s = score_graph(mask_from_cmi(cmi, threshold), truth, np.nan_to_num(cmi, nan=0.0))
    return {k: s[k] for k in ("f1", "precision", "recall", "fp", "fn")}


def separation(cmi: np.ndarray, truth: np.ndarray) -> dict:
    """How the scores order the off-diagonal edges: ROC AUC, the weakest true edge's score and the
    strongest false edge's (a threshold between them gives a perfect mask)."""
    off = offdiagonal(cmi.shape[0])
    true, scores = np.asarray(truth, bool)[off], np.nan_to_num(cmi, nan=0.0)[off]
    both = true.any() and (~true).any()
    return {"roc_auc": float(roc_auc_score(true, scores)) if both else None,
            "weakest_true": float(scores[true].min()) if true.any() else None,
            "strongest_false": float(scores[~true].max()) if (~true).any() else None}


def pool_study(agent, transitions: dict[str, np.ndarray], truth: np.ndarray, threshold: float,
               sizes: list[int], chunk: int = CHUNK) -> dict:
    """For each n in `sizes`: the masks of the disjoint pools of n consecutive transitions, scored
    against `truth` (d, J); and for all the transitions as one pool, the scores and their separation.
    -> {"threshold", "transitions", "pools": {n: [score per pool]}, "all": score, "separation"}."""
    m = len(transitions["states"])
    out: dict = {"threshold": float(threshold), "transitions": int(m), "pools": {}}
    for n in sizes:
        if not 0 < n <= m:
            raise ValueError(f"pool size {n} must be in 1..{m} (the transitions given)")
        pools = [{k: v[i:i + n] for k, v in transitions.items()} for i in range(0, m - n + 1, n)]
        out["pools"][int(n)] = [_score(pool_cmi(agent, p, chunk), truth, threshold) for p in pools]
    everything = pool_cmi(agent, transitions, chunk)
    out["all"] = _score(everything, truth, threshold)
    out["separation"] = separation(everything, truth)
    out["cmi"] = np.nan_to_num(everything, nan=0.0).round(5).tolist()
    return out


def study_run(run_dir, make_env, fresh: int = 6000, sizes: tuple[int, ...] = (600, 1500, 3000),
              seed: int = 12345) -> dict:
    """`pool_study` of a trained state run with a CMI mask, on `fresh` new random-action transitions
    of its env, beside the mask the run learned and the mask of its own held-out pool.

    The truth is the env's `true_graph`; for envs that measure each edge's information on given data
    (`empirical_edge_information`, e.g. Physical), it is the detectable graph of the fresh
    transitions (CMI >= the mask threshold): what a perfect CMI learner could find on them."""
    from pathlib import Path

    from latent_ecl.errors import ConfigError
    from latent_ecl.eval.evaluate import load_run
    from latent_ecl.eval.state_checks import (
        collected_transitions,
        detectable_graph,
        random_policy_transitions,
    )

    cfg, _spec, agent, counters = load_run(run_dir, make_env)
    if cfg.family != "state" or agent.masks is None or not hasattr(agent.masks, "cmi"):
        raise ConfigError(f"{run_dir}: the pool study needs a state run with the CMI mask "
                          f"(agents ecl-con, cdl); this one is {cfg.agent!r}")
    threshold = float(cfg.mask.threshold)
    env = make_env(seed=cfg.seed, **cfg.env)
    try:
        data = random_policy_transitions(env, fresh, seed)
        u = env.unwrapped
        truth_kind = "true_graph"
        truth = np.asarray(u.true_graph)
        if hasattr(u, "empirical_edge_information"):
            truth = detectable_graph(u.empirical_edge_information(data["states"], data["actions"]), threshold)
            truth_kind = "detectable graph of the fresh transitions"
    finally:
        env.close()
    out = {"run": str(run_dir), "env_steps": int(counters.get("env_steps", 0)), "truth": truth_kind,
           "learned_mask": _score(agent.masks.scores().cpu().numpy(), truth, threshold)}
    heldout = collected_transitions(Path(run_dir), agent, splits=("heldout",))
    if heldout is not None:
        out["heldout_pool"] = {"transitions": int(len(heldout["states"])),
                               **_score(pool_cmi(agent, heldout), truth, threshold)}
    out["fresh"] = pool_study(agent, data, truth, threshold, [n for n in sizes if n <= fresh])
    return out
