"""Export visualised trajectories of a pixel run into RUN/videos/.

Per episode (greedy policy): `episode_K_blocks.*` (observation | reconstruction | each block
decoded on its own, the others held at their first-step posterior) and `episode_K_openloop.*`
(context frames observed, then imagined from the real actions; truth / prediction / error rows).
The PNGs are frame strips. A run with a learned causal mask also gets `causal_mask.png`.
"""

from __future__ import annotations

from pathlib import Path

from latent_ecl.errors import ConfigError
from latent_ecl.eval import visualize
from latent_ecl.eval.evaluate import load_run
from latent_ecl.runtime.loop import EVAL_SEED_OFFSET

FORMATS = ("mp4", "gif", "png")


def export_trajectories(run_dir: str | Path, make_env, episodes: int = 1, formats: tuple[str, ...] = FORMATS,
                        max_steps: int = 200, context: int = 5, reference: str = "first",
                        scale: int = 2) -> list[Path]:
    bad = [f for f in formats if f not in FORMATS]
    if bad or not formats:
        raise ConfigError(f"unknown format(s) {bad or formats!r}; valid: {', '.join(FORMATS)}")
    run = Path(run_dir)
    cfg, spec, agent, _ = load_run(run, make_env)
    if spec.family != "pixels":
        raise ConfigError(f"trajectory export is for pixel agents; {run} holds {cfg.agent!r} on a state env")
    env = make_env(seed=cfg.seed + EVAL_SEED_OFFSET, **cfg.env)
    out_dir = run / "videos"
    out_dir.mkdir(exist_ok=True)
    written: list[Path] = []
    try:
        for k in range(episodes):
            episode = visualize.record_episode(agent, env, EVAL_SEED_OFFSET + k, max_steps)
            panels = visualize.block_panels(agent, episode, reference)
            written += visualize.write(visualize.block_video(panels, scale), out_dir / f"episode_{k}_blocks",
                                       formats, visualize.frame_strip(panels, scale=scale))
            ol = visualize.open_loop(agent, episode, context)
            rows = visualize.open_loop_rows(ol)
            strip_ol = visualize.frame_strip({name: v[:2 * context + 20] for name, v in rows.items()},
                                             scale=scale)
            written += visualize.write(visualize.open_loop_video(ol, scale),
                                       out_dir / f"episode_{k}_openloop", formats, strip_ol)
    finally:
        env.close()
    if (run / "causal_mask.npz").exists():
        written.append(visualize.mask_heatmap(run / "causal_mask.npz", out_dir / "causal_mask.png"))
    return written
