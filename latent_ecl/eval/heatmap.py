"""Heatmap PNG of a learned causal mask next to the true graph (scores | binary mask | truth)."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def write_mask_heatmap(path: str | Path, mask: np.ndarray, scores: np.ndarray,
                       true_graph: np.ndarray | None, names: list[str], title: str = "") -> Path:
    """mask, scores, true_graph: (d, d+1) [target, input]; names: the d variable names."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    d = mask.shape[0]
    cols = list(names) + ["action"]
    panels = [("edge scores", np.nan_to_num(np.asarray(scores, float)), "viridis"),
              ("learned mask", np.asarray(mask, float), "Greys")]
    if true_graph is not None:
        panels.append(("true graph", np.asarray(true_graph, float), "Greys"))
    size = max(4.0, 0.32 * d + 2)
    fig, axes = plt.subplots(1, len(panels), figsize=(size * len(panels), size), squeeze=False)
    for ax, (label, data, cmap) in zip(axes[0], panels):
        binary = cmap == "Greys"
        im = ax.imshow(data, cmap=cmap, vmin=0 if binary else None, vmax=1 if binary else None)
        ax.set_title(label)
        ax.set_xticks(range(d + 1))
        ax.set_xticklabels(cols, rotation=90, fontsize=7)
        ax.set_yticks(range(d))
        ax.set_yticklabels(names, fontsize=7)
        ax.set_xlabel("input at t")
        ax.set_ylabel("variable at t+1")
        if cmap != "Greys":
            fig.colorbar(im, ax=ax, fraction=0.046)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
