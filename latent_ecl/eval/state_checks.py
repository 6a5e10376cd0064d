"""Evaluation checks of the state agents: the learned graph, what of it is detectable, prediction.

- `graph`: the mask scored against the env's `true_graph` (diagonal excluded; the state->state
  block and the action column also apart), with the continuous edge scores for ROC AUC.
- `graph_detectable`: for envs that compute each edge's population CMI (`edge_information`,
  e.g. Physical), the mask scored against the edges whose CMI reaches the threshold, i.e. the part
  of `true_graph` a perfect CMI learner at that threshold can find, plus the F1 such a learner
  would get against `true_graph` (its ceiling). That is under random collection.
- `graph_collected`: the same under the data the run collected (its replays), overall and per
  stage, for envs that measure edge information and contacts on given transitions
  (`empirical_edge_information`, `contacts`, e.g. Physical): each group's contact rate, detectable
  graph, ceiling against `true_graph`, and the mask scored against that detectable graph.
- `prediction`: one-step prediction accuracy on fresh random-policy transitions, in distribution
  and with the spurious variables scaled out of distribution (`eval.ood_scale`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from latent_ecl.eval.graph_metrics import offdiagonal, score_graph
from latent_ecl.runtime.replay import Replay

COLLECTED_SAMPLES = 20_000  # transitions per group for the edge information (seeded subsample)


def detectable_graph(edge_cmi: np.ndarray, threshold: float) -> np.ndarray:
    """(d, d+1) 0/1: the edges whose information reaches the threshold, plus the diagonal."""
    detectable = (np.asarray(edge_cmi) >= threshold).astype(np.uint8)
    np.fill_diagonal(detectable, 1)
    return detectable


def graph_scores(agent) -> dict | None:
    return agent.graph_scores()


def detectable_graph_scores(agent, env, threshold: float, seed: int, samples: int = 5000) -> dict | None:
    u = env.unwrapped
    if agent.masks is None or not hasattr(u, "edge_information"):
        return None
    cmi = np.asarray(u.edge_information(samples, seed))
    detectable = detectable_graph(cmi, threshold)
    true = np.asarray(u.true_graph)
    ceiling = score_graph(detectable, true)
    out = score_graph(agent.mask().cpu().numpy(), detectable, agent.masks.scores().cpu().numpy())
    out.update(threshold=float(threshold), samples=int(samples), edge_cmi=cmi.round(5).tolist(),
               detectable_edges=int(detectable[offdiagonal(len(cmi))].sum()),
               ceiling_vs_true_graph={k: ceiling[k] for k in ("f1", "precision", "recall")})
    return out


def collected_transitions(run_dir: Path, agent, splits: tuple[str, ...] | None = None
                          ) -> dict[str, np.ndarray] | None:
    """Every transition in the run's replays (or in `splits` of them): {"states" (M, R),
    "actions" (M, ...), "next_states" (M, R), "stages" (M,) stage codes (index into the agent's
    stage names), or no "stages" where the replay predates them}. A transition pairs a stored
    step's action and observation with the previous step's observation, within an episode. None
    when the replays hold none."""
    parts: dict[str, list] = {"states": [], "actions": [], "next_states": [], "stages": []}
    has_stage = True
    for split in agent.replay_splits if splits is None else splits:
        directory = Path(run_dir) / "replay" / split
        if not directory.is_dir():
            continue
        replay = Replay(agent.replay_capacity, directory, agent.replay_chunk)
        if len(replay) < 2:
            continue
        steps = replay.held()
        follows = ~steps["is_first"][1:].astype(bool)  # step t+1 continues step t's episode
        parts["states"].append(steps["obs"][:-1][follows])
        parts["actions"].append(steps["action"][1:][follows])
        parts["next_states"].append(steps["obs"][1:][follows])
        if "stage" in steps:
            parts["stages"].append(steps["stage"][1:][follows])
        else:
            has_stage = False
    if not parts["states"] or not sum(map(len, parts["states"])):
        return None
    out = {k: np.concatenate(parts[k]) for k in ("states", "actions", "next_states")}
    if has_stage:
        out["stages"] = np.concatenate(parts["stages"]).astype(np.int64)
    return out


def collected_data_scores(agent, env, transitions: dict[str, np.ndarray], stage_names: list[str],
                          threshold: float, seed: int, max_samples: int = COLLECTED_SAMPLES) -> dict | None:
    """What the collected transitions can reveal, overall and per stage, for envs that measure it on
    given data (`empirical_edge_information`, `contacts`): the contact rate, each edge's CMI, the
    detectable graph (CMI >= threshold) and its F1 against `true_graph` (the ceiling of a perfect
    CMI learner on this data), and the mask against it. The edge information uses at most
    `max_samples` transitions per group (a seeded subsample); the contact rate uses all of them."""
    u = env.unwrapped
    if not (hasattr(u, "empirical_edge_information") and hasattr(u, "contacts")):
        return None
    true = np.asarray(u.true_graph)
    mask = agent.mask().cpu().numpy() if agent.masks is not None else None
    scores = agent.masks.scores().cpu().numpy() if agent.masks is not None else None
    rng = np.random.default_rng(seed)
    states, actions = transitions["states"], transitions["actions"]

    def group(select: np.ndarray) -> dict:
        s, a, s_next = states[select], actions[select], transitions["next_states"][select]
        contact = np.asarray(u.contacts(s, a), bool)
        if len(s) > max_samples:
            keep = np.sort(rng.choice(len(s), max_samples, replace=False))
            s, a, s_next = s[keep], a[keep], s_next[keep]
        cmi = np.asarray(u.empirical_edge_information(s, a))
        detectable = detectable_graph(cmi, threshold)
        ceiling = score_graph(detectable, true)
        entry = {"transitions": int(select.sum()), "samples": int(len(s)),
                 "contact_rate": float(contact.mean()),
                 "detectable_edges": int(detectable[offdiagonal(len(cmi))].sum()),
                 "ceiling_vs_true_graph": {k: ceiling[k] for k in ("f1", "precision", "recall")},
                 "edge_cmi": cmi.round(5).tolist()}
        if mask is not None:
            vs = score_graph(mask, detectable, scores)
            entry["mask_vs_detectable"] = {k: vs[k] for k in ("f1", "precision", "recall", "roc_auc")}
        if hasattr(u, "move_outcomes") and hasattr(u, "outcome_names"):
            entry["prediction_by_outcome"] = prediction_by_outcome(
                agent, s, a, s_next, np.asarray(u.move_outcomes(s, a)), u.outcome_names)
        return entry

    everything = np.ones(len(states), bool)
    out: dict = {"threshold": float(threshold), "max_samples": int(max_samples), "overall": group(everything)}
    codes = transitions.get("stages")
    if codes is None:
        out["per_stage"] = None  # a replay from before stages were stored
    else:
        out["per_stage"] = {name: group(codes == code) for code, name in enumerate(stage_names)
                            if np.any(codes == code)}
    return out


@torch.no_grad()
def prediction_by_outcome(agent, states, actions, next_states, outcomes: np.ndarray,
                          names: tuple[str, ...], chunk: int = 4096) -> dict[str, dict[str, float]]:
    """Per outcome code (`names[code]`, e.g. Physical's free / wall / push / blocked moves): its share
    of the transitions and the share whose next state the agent's model gets entirely right (every
    categorical variable's argmax): `next_state_right` in the mode the agent plans with (causal where
    there is a mask), `next_state_right_full` from every input, the network the CMI estimates come
    from. The edges between objects live in the contacts, so a network that misses them cannot score
    those edges."""
    cat = agent.model.layout.is_cat
    right: dict[str, list] = {"next_state_right": [], "next_state_right_full": []}
    for start in range(0, len(states), chunk):
        part = slice(start, start + chunk)
        x, a = agent.encode(states[part]), agent.encode_action(actions[part])
        target = agent.encode(next_states[part])[:, cat].argmax(-1)
        for key, full in (("next_state_right", False), ("next_state_right_full", True)):
            pred = agent.predict_next(x, a, full=full)
            right[key].append((pred[:, cat].argmax(-1) == target).all(-1).cpu().numpy())
    hits = {key: np.concatenate(v) if v else np.zeros(0, bool) for key, v in right.items()}
    return {name: {"share": float(np.mean(outcomes == code)),
                   **{key: float(hit[outcomes == code].mean()) for key, hit in hits.items()}}
            for code, name in enumerate(names) if np.any(outcomes == code)}


def random_policy_transitions(env, n: int, seed: int) -> dict[str, np.ndarray]:
    """`n` transitions of `env` under uniformly random actions from `seed`:
    {"states" (n, ...), "actions" (n, ...), "next_states" (n, ...)} (episodes restart on their end)."""
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    xs, acts, nxt = [], [], []
    space = env.action_space
    for _ in range(n):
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
    return {"states": np.stack(xs), "actions": np.asarray(acts), "next_states": np.stack(nxt)}


@torch.no_grad()
def prediction_accuracy(agent, env, n: int, tolerance: float, seed: int) -> float:
    """One-step prediction accuracy on `n` random-policy transitions of `env`: argmax accuracy over
    categorical variables (CDL's Chemical metric); for envs without categorical variables, the share
    of continuous predictions within `tolerance`."""
    data = random_policy_transitions(env, n, seed)
    x = agent.encode(data["states"])
    a = agent.encode_action(data["actions"])
    target = agent.encode(data["next_states"])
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
    """`graph`, `graph_detectable` and `graph_collected` (where the env knows edge information),
    `prediction` and, if asked, the heatmap `causal_mask.png`."""
    out: dict = {"graph": graph_scores(agent)}
    probe = make_env(seed=cfg.seed, **cfg.env)
    try:
        detectable = detectable_graph_scores(agent, probe, cfg.mask.threshold, cfg.seed)
        if detectable is not None:
            out["graph_detectable"] = detectable
        if hasattr(probe.unwrapped, "empirical_edge_information"):
            transitions = collected_transitions(Path(run_dir), agent)
            if transitions is not None:
                collected = collected_data_scores(agent, probe, transitions, agent.stages(cfg).names,
                                                  cfg.mask.threshold, cfg.seed)
                if collected is not None:
                    out["graph_collected"] = collected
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
