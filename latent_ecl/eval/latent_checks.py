"""Evaluation check of ECL on world-model latents: the learned mask at the level of the blocks.

The world model's block layout is the only ground truth on pixels: block k's prior reads its
parent blocks, and only the controllable blocks (ar, an) see the action. `graph_blocks` holds the
learned variable-level mask grouped to blocks (`eval/graph_metrics.group_graph`), the layout's
graph, their agreement (precision / recall / F1, a block's self-edge excluded), the action column
per block, and where the variable-level action edges land. An env that knows its true block graph
(`true_block_graph` over its `blocks` and the action, e.g. blocks-synthetic) is scored too:
`true_graph` (in the model's block order) and `vs_true_graph`, with the edges the layout allows and
the world lacks among its negatives.
"""

from __future__ import annotations

import numpy as np

from latent_ecl.eval.graph_metrics import score_graph


def layout_graph(rssm) -> np.ndarray:
    """(K, K+1) 0/1: block k <- block j iff j is a parent of k's prior; k <- action iff k sees it."""
    names = list(rssm.names)
    K = len(names)
    g = np.zeros((K, K + 1), np.uint8)
    for k, block in enumerate(rssm.blocks):
        for p in block.parents:
            g[k, names.index(p)] = 1
        g[k, K] = int(block.sees_action)
    return g


def true_graph_in_order(env, names: list[str]) -> np.ndarray | None:
    """The env's `true_block_graph` (rows and columns in its `blocks` order, then the action) in the
    order `names`, or None when the env has none or its blocks are not the model's."""
    graph = getattr(env, "true_block_graph", None)
    blocks = list(getattr(env, "blocks", ()))
    if graph is None or sorted(blocks) != sorted(names):
        return None
    order = [blocks.index(n) for n in names]
    graph = np.asarray(graph)
    return graph[np.ix_(order, order + [len(blocks)])]


def graph_blocks_check(agent, env=None) -> dict:
    rssm = agent.world_model.rssm
    out = agent.block_graph()
    names, K = out["blocks"], len(out["blocks"])
    learned, layout = np.asarray(out["mask"]), layout_graph(rssm)
    out["layout"] = layout.tolist()
    out["layout_parents"] = {b.name: list(b.parents) for b in rssm.blocks}
    out["agreement"] = score_graph(learned, layout, np.asarray(out["scores"]))
    truth = None if env is None else true_graph_in_order(env.unwrapped, names)
    if truth is not None:
        out["true_graph"] = truth.tolist()
        out["vs_true_graph"] = score_graph(learned, truth, np.asarray(out["scores"]))
    out["action_column"] = {name: bool(learned[k, K]) for k, name in enumerate(names)}
    out["state_parents"] = {name: [names[j] for j in range(K) if learned[k, j] and j != k]
                            for k, name in enumerate(names)}
    mask = agent.core.mask().cpu().numpy()
    d = mask.shape[0]
    groups = np.asarray(agent.latents.variables.groups)
    controllable = [b.name for b in rssm.blocks if b.sees_action]
    action_edges = mask[:, d].astype(bool)
    in_ctrl = int((action_edges & np.isin(groups, controllable)).sum())
    out["action_edges"] = {"total": int(action_edges.sum()), "in_controllable": in_ctrl,
                           "share_in_controllable": in_ctrl / max(1, int(action_edges.sum())),
                           "per_block": {n: int(action_edges[groups == n].sum()) for n in names},
                           "variables_per_block": {n: int((groups == n).sum()) for n in names}}
    return out
