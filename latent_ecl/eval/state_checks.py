"""Evaluation checks of the state agents: the learned graph, what of it is detectable, prediction.

- `graph`: the mask scored against the env's `true_graph` (diagonal excluded; the state->state
  block and the action column also apart), with the continuous edge scores for ROC AUC.
- `graph_detectable`: for envs that compute each edge's population CMI (`edge_information`,
  e.g. Physical), the mask scored against the edges whose CMI reaches the threshold, i.e. the part
  of `true_graph` a perfect CMI learner at that threshold can find, plus the F1 such a learner
  would get against `true_graph` (its ceiling).
- `prediction`: one-step prediction accuracy on fresh random-policy transitions, in distribution
  and with the spurious variables scaled out of distribution (`eval.ood_scale`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from latent_ecl.eval.graph_metrics import offdiagonal, score_graph


def graph_scores(agent) -> dict | None:
    return agent.graph_scores()


def detectable_graph_scores(agent, env, threshold: float, seed: int, samples: int = 5000) -> dict | None:
    u = env.unwrapped
    if agent.masks is None or not hasattr(u, "edge_information"):
        return None
    cmi = np.asarray(u.edge_information(samples, seed))
    detectable = (cmi >= threshold).astype(np.uint8)
    np.fill_diagonal(detectable, 1)
    true = np.asarray(u.true_graph)
    ceiling = score_graph(detectable, true)
    out = score_graph(agent.mask().cpu().numpy(), detectable, agent.masks.scores().cpu().numpy())
    out.update(threshold=float(threshold), samples=int(samples), edge_cmi=cmi.round(5).tolist(),
               detectable_edges=int(detectable[offdiagonal(len(cmi))].sum()),
               ceiling_vs_true_graph={k: ceiling[k] for k in ("f1", "precision", "recall")})
    return out


@torch.no_grad()
def prediction_accuracy(agent, env, n: int, tolerance: float, seed: int) -> float:
    """One-step prediction accuracy on `n` random-policy transitions of `env`: argmax accuracy over
    categorical variables (CDL's Chemical metric); for envs without categorical variables, the share
    of continuous predictions within `tolerance`."""
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    xs, acts, nxt = [], [], []
    for _ in range(n):
        space = env.action_space
        if hasattr(space, "n"):
            a = int(rng.integers(space.n))
        else:
            a = rng.uniform(space.low, space.high).astype(np.float32)
        o2, _, term, trunc, _ = env.step(a)
        xs.append(obs)
        acts.append(a)
        nxt.append(o2)
        obs = o2
        if term or trunc:
            obs, _ = env.reset()
    x = agent.encode(np.stack(xs))
    a = agent.encode_action(np.asarray(acts))
    target = agent.encode(np.stack(nxt))
    pred = agent.predict_next(x, a)
    layout = agent.model.layout
    cat = layout.is_cat
    if bool(cat.any()):
        hit = (pred[:, cat].argmax(-1) == target[:, cat].argmax(-1)).float()
        return float(hit.mean())
    err = (pred - target).abs()
    valid = layout.cont_valid
    return float(((err <= tolerance) & valid).sum() / (valid.sum() * len(pred)))


def _ood_env(make_env, cfg, seed: int):
    kwargs = dict(cfg.env)
    kwargs["ood_scale"] = cfg.eval.ood_scale
    try:
        return make_env(seed=seed, **kwargs)
    except TypeError:
        return None  # the env has no spurious variables to scale


def state_checks(agent, make_env, cfg, eval_seed: int, run_dir: Path, heatmap: bool = False) -> dict:
    """`graph`, `graph_detectable` (where the env knows edge information), `prediction` and, if
    asked, the heatmap `causal_mask.png`."""
    out: dict = {"graph": graph_scores(agent)}
    probe = make_env(seed=cfg.seed, **cfg.env)
    try:
        detectable = detectable_graph_scores(agent, probe, cfg.mask.threshold, cfg.seed)
        if detectable is not None:
            out["graph_detectable"] = detectable
        n = cfg.eval.prediction_transitions
        pred = {"id": prediction_accuracy(agent, probe, n, cfg.eval.tolerance, eval_seed + 1)}
    finally:
        probe.close()
    ood = _ood_env(make_env, cfg, cfg.seed)
    if ood is not None:
        pred["ood"] = prediction_accuracy(agent, ood, n, cfg.eval.tolerance, eval_seed + 2)
    else:
        pred["ood"] = None
    if ood is not None:
        ood.close()
    out["prediction"] = pred
    if heatmap and agent.masks is not None:
        from latent_ecl.eval.heatmap import write_mask_heatmap
        path = Path(run_dir) / "causal_mask.png"
        write_mask_heatmap(path, agent.mask().cpu().numpy(), agent.masks.scores().cpu().numpy(),
                           agent.info.true_graph, agent.variables.names, title=f"{cfg.env_id} {cfg.agent}")
        out["heatmap"] = str(path)
    return out
