"""Trajectory videos of a pixel world model: what each block carries, and how far the
model can imagine.

- `block_video`: per step, side by side: observation | reconstruction | each block decoded on its
  own, the other blocks held at a reference (their posterior at the episode's first step, as
  Denoised MDP's "noise held fixed" videos, or their episode mean).
- `open_loop_video`: `context` observed frames, then the prior imagines the rest from the real
  actions; rows truth / prediction / |error|, a green border on observed frames, red on imagined.
- `frame_strip`: a PNG grid, one row per panel, evenly spaced steps as columns.
- `mask_heatmap`: a learned causal mask (`causal_mask.npz`) as a PNG heatmap.

Shape legend: T steps, H/W frame size, P panels, A action dims, D/Z deter/stoch features.
Frames are uint8 (…, H, W, 3) throughout; panels are upscaled by nearest neighbour.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import torch

from latent_ecl.agents.pixel import PixelAgent

GREEN, RED = (40, 200, 40), (220, 40, 40)


def to_uint8(img: torch.Tensor) -> np.ndarray:
    """Decoder output in [-0.5, 0.5] -> uint8."""
    return ((img.detach().cpu().numpy() + 0.5).clip(0, 1) * 255).round().astype(np.uint8)


def record_episode(agent: PixelAgent, env, seed: int, max_steps: int, explore: bool = False) -> dict:
    """Frames (T, H, W, 3), actions (T, A) with action[t] = a_{t-1} (zeros at t = 0), rewards (T,)."""
    obs, _ = env.reset(seed=seed)
    state = agent.initial_state(1)
    frames, actions, rewards = [obs], [np.zeros(env.action_space.shape, np.float32)], [0.0]
    for t in range(max_steps - 1):
        batch = {"obs": np.asarray(obs)[None], "is_first": np.array([t == 0])}
        action, state = agent.act(batch, state, stage="eval", explore=explore)
        action = action[0]
        obs, reward, terminated, truncated, _ = env.step(action)
        frames.append(obs)
        actions.append(action)
        rewards.append(float(reward))
        if terminated or truncated:
            break
    return {"obs": np.stack(frames), "action": np.stack(actions).astype(np.float32),
            "reward": np.asarray(rewards, np.float32)}


def _sequence(agent: PixelAgent, episode: dict) -> dict[str, torch.Tensor]:
    T = len(episode["obs"])
    first = torch.zeros(1, T, dtype=torch.bool, device=agent.device)
    first[0, 0] = True
    return {"obs": torch.as_tensor(episode["obs"], device=agent.device)[None],
            "action": torch.as_tensor(episode["action"], device=agent.device)[None], "is_first": first}


@torch.no_grad()
def block_panels(agent: PixelAgent, episode: dict, reference: str = "first") -> dict[str, np.ndarray]:
    """name -> (T, H, W, 3): observation, reconstruction, and each block decoded on its own."""
    wm = agent.world_model
    rssm = wm.rssm
    post = wm.observe(_sequence(agent, episode), sample=False)
    feat = rssm.features(post)[0]  # (T, X)
    if reference == "first":
        ref = feat[:1].expand_as(feat)
    elif reference == "mean":
        ref = feat.mean(0, keepdim=True).expand_as(feat)
    else:
        raise ValueError(f"unknown reference {reference!r}; valid: first, mean")
    panels = {"observation": episode["obs"], "reconstruction": to_uint8(wm.decode(feat))}
    if len(rssm.names) > 1:
        for name in rssm.names:
            idx = rssm.feature_index((name,), feat.device)
            mixed = ref.clone()
            mixed[:, idx] = feat[:, idx]
            panels[f"block {name}"] = to_uint8(wm.decode(mixed))
    if hasattr(wm, "irrelevant_decoder"):  # what the reward-irrelevant blocks draw on their own
        irr = feat[:, rssm.feature_index(wm.irrelevant, feat.device)]
        panels["+".join(wm.irrelevant) + " decoder"] = to_uint8(wm.irrelevant_decoder(irr))
    return panels


@torch.no_grad()
def open_loop(agent: PixelAgent, episode: dict, context: int = 5) -> dict[str, np.ndarray]:
    """truth / prediction / error (T, H, W, 3): posterior reconstructions for the first `context`
    steps, then the prior of every block rolled out with the recorded actions."""
    wm = agent.world_model
    rssm = wm.rssm
    seq = _sequence(agent, episode)
    T = seq["obs"].shape[1]
    context = max(1, min(context, T))
    post = wm.observe({k: v[:, :context] for k, v in seq.items()}, sample=False)
    feats = [rssm.features(post)[0]]  # (context, X)
    state = {"deter": post["deter"][:, -1], "stoch": post["stoch"][:, -1]}
    w = rssm.step_weights()
    imagined = []
    for t in range(context, T):
        state = rssm.img_step(w, state, seq["action"][:, t], sample=False)
        imagined.append(rssm.features(state)[0])
    if imagined:
        feats.append(torch.stack(imagined))
    pred = to_uint8(wm.decode(torch.cat(feats)))
    truth = episode["obs"]
    error = np.abs(truth.astype(np.int16) - pred.astype(np.int16)).astype(np.uint8)
    return {"truth": truth, "prediction": pred, "error": error, "context": context}


def _upscale(frames: np.ndarray, scale: int) -> np.ndarray:
    return frames.repeat(scale, -3).repeat(scale, -2) if scale > 1 else frames


def _label(width: int, text: str, height: int = 14) -> np.ndarray:
    bar = np.full((height, width, 3), 255, np.uint8)
    cv2.putText(bar, text, (2, height - 4), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (0, 0, 0), 1, cv2.LINE_AA)
    return bar


def _border(frames: np.ndarray, colour, width: int = 2) -> np.ndarray:
    out = frames.copy()
    out[..., :width, :, :] = colour
    out[..., -width:, :, :] = colour
    out[..., :, :width, :] = colour
    out[..., :, -width:, :] = colour
    return out


def block_video(panels: dict[str, np.ndarray], scale: int = 2) -> np.ndarray:
    """(T, 14 + H·s, P·W·s, 3): the panels side by side under their names."""
    cols = []
    for name, frames in panels.items():
        up = _upscale(frames, scale)
        label = np.broadcast_to(_label(up.shape[2], name), (len(up),) + _label(up.shape[2], name).shape)
        cols.append(np.concatenate([label, up], 1))
    return np.concatenate(cols, 2)


def open_loop_video(ol: dict[str, np.ndarray], scale: int = 2) -> np.ndarray:
    """(T, 3·(14 + H·s), W·s, 3): truth / prediction / error stacked; borders mark observed/imagined."""
    T, context = len(ol["truth"]), ol["context"]
    rows = []
    for name in ("truth", "prediction", "error"):
        up = _upscale(ol[name], scale)
        up = np.concatenate([_border(up[:context], GREEN), _border(up[context:], RED)]) if T > context \
            else _border(up, GREEN)
        label = _label(up.shape[2], name)
        rows.append(np.concatenate([np.broadcast_to(label, (T,) + label.shape), up], 1))
    return np.concatenate(rows, 1)


def frame_strip(rows: dict[str, np.ndarray], columns: int = 10, scale: int = 2) -> np.ndarray:
    """A PNG grid: one row per entry of `rows` (name -> (T, H, W, 3)), `columns` evenly spaced steps
    across; the step index above each column, the row name on its left."""
    T = len(next(iter(rows.values())))
    idx = np.linspace(0, T - 1, min(columns, T)).round().astype(int)
    first = _upscale(next(iter(rows.values()))[:1], scale)[0]
    h, w = first.shape[:2]
    name_w, gap = 96, 3
    header = [np.full((14, name_w, 3), 255, np.uint8)]
    for i in idx:
        header += [np.full((14, gap, 3), 255, np.uint8), _label(w, f"t={i}")]
    lines = [np.concatenate(header, 1)]
    for name, frames in rows.items():
        cell = np.full((h, name_w, 3), 255, np.uint8)
        cv2.putText(cell, name, (2, h // 2 + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
        parts = [cell]
        for i in idx:
            parts += [np.full((h, gap, 3), 255, np.uint8), _upscale(frames[i:i + 1], scale)[0]]
        lines += [np.full((gap, lines[0].shape[1], 3), 255, np.uint8), np.concatenate(parts, 1)]
    return np.concatenate(lines, 0)


def open_loop_rows(ol: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """truth / prediction / error frames with the observed (green) / imagined (red) borders."""
    context, out = ol["context"], {}
    for name in ("truth", "prediction", "error"):
        frames = ol[name]
        out[name] = np.concatenate([_border(frames[:context], GREEN, 1), _border(frames[context:], RED, 1)])
    return out


FORMATS = ("mp4", "gif", "png")  # what `write` writes


def write(video: np.ndarray, stem: Path, formats: tuple[str, ...], strip: np.ndarray | None = None,
          fps: int = 15) -> list[Path]:
    """Write (T, H, W, 3) uint8 as stem.mp4 / stem.gif, and `strip` (default: the video's first
    frame) as stem.png."""
    import imageio.v2 as imageio
    written = []
    for fmt in formats:
        path = stem.with_suffix(f".{fmt}")
        if fmt == "mp4":
            h, w = video.shape[1:3]  # yuv420p needs even sizes
            frames = np.pad(video, ((0, 0), (0, h % 2), (0, w % 2), (0, 0)), constant_values=255)
            imageio.mimwrite(path, list(frames), fps=fps, macro_block_size=1, codec="libx264",
                             quality=8, pixelformat="yuv420p")
        elif fmt == "gif":
            imageio.mimwrite(path, list(video), duration=1.0 / fps, loop=0)
        elif fmt == "png":
            imageio.imwrite(path, video[0] if strip is None else strip)
        else:
            raise ValueError(f"unknown format {fmt!r}; valid: {', '.join(FORMATS)}")
        written.append(path)
    return written


def mask_heatmap(npz_path: Path, out: Path) -> Path:
    """Render causal_mask.npz (`mask`, `scores`, `variables`, and `groups` for latent variables)
    as a heatmap PNG: edge scores with the kept edges outlined. With groups (the world model's
    blocks), lines separate the blocks, the axes name them, and a second panel shows the mask
    grouped to blocks (`eval/graph_metrics.group_graph`)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from latent_ecl.eval.graph_metrics import group_graph

    data = np.load(npz_path)
    scores, names, mask = data["scores"], [str(v) for v in data["variables"]], data["mask"]
    groups = [str(g) for g in data["groups"]] if "groups" in data.files else None
    d = len(names)
    panels = 2 if groups else 1
    size = 1 + 0.28 * scores.shape[1]
    fig, axes = plt.subplots(1, panels, figsize=(size * panels + 1, size), squeeze=False,
                             gridspec_kw={"width_ratios": [3, 1] if groups else [1]})
    ax = axes[0, 0]
    shown = np.clip(np.nan_to_num(scores, nan=0.0), 0, None)
    im = ax.imshow(shown, cmap="viridis")
    rows, cols = np.nonzero(mask)
    ax.scatter(cols, rows, marker="s", facecolors="none", edgecolors="white", s=30 if d > 20 else 60)
    fig.colorbar(im, ax=ax, fraction=0.046, label="edge score (CMI, nats)")
    ax.set_xlabel("input at t")
    ax.set_ylabel("variable at t+1")
    labels = names + ["action"]
    ax.set_yticks(range(d), names, fontsize=6 if d > 20 else 7)
    ax.set_xticks(range(scores.shape[1]), labels[:scores.shape[1]], rotation=90, fontsize=6 if d > 20 else 7)
    if groups:
        blocks = list(dict.fromkeys(groups))
        bounds = [i for i in range(1, d) if groups[i] != groups[i - 1]]
        for b in bounds:
            ax.axhline(b - 0.5, color="red", lw=1)
            ax.axvline(b - 0.5, color="red", lw=1)
        ax.axvline(d - 0.5, color="red", lw=1)
        ax.set_title("latent mask, variables grouped by block (red lines)")
        g = group_graph(mask, scores, groups, blocks)
        ax2 = axes[0, 1]
        block_mask = np.asarray(g["mask"], float)
        ax2.imshow(block_mask, cmap="Blues", vmin=0, vmax=1.3)
        for (r, c), v in np.ndenumerate(block_mask):
            ax2.text(c, r, "edge" if v else "-", ha="center", va="center", fontsize=8)
        ax2.set_xticks(range(len(blocks) + 1), blocks + ["action"], rotation=90)
        ax2.set_yticks(range(len(blocks)), blocks)
        ax2.set_title("block graph")
        ax2.set_xlabel("input block at t")
        ax2.set_ylabel("block at t+1")
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out
