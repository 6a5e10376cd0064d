#!/usr/bin/env python
"""Export visualised trajectories of a pixel run into RUN/videos/ (SPEC §7).

    python scripts/export_trajectories.py --run runs/x --episodes 2 --format mp4,gif,png

Per episode (greedy policy): `episode_K_blocks.*` (observation | reconstruction | each block
decoded on its own, the others held at their first-step posterior) and `episode_K_openloop.*`
(context frames observed, then imagined from the real actions; truth / prediction / error rows).
The PNGs are frame strips. A run with a learned causal mask also gets `causal_mask.png`.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import _common
import yaml


def main(argv=None) -> list[Path]:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--run", required=True)
    p.add_argument("--episodes", type=int, default=1)
    p.add_argument("--format", default="mp4,gif,png", help="comma list of mp4, gif, png")
    p.add_argument("--max-steps", type=int, default=200, help="agent steps per exported episode")
    p.add_argument("--context", type=int, default=5, help="observed frames before open-loop imagination")
    p.add_argument("--reference", default="first", help="first | mean: where the other blocks are held")
    p.add_argument("--scale", type=int, default=2, help="panel upscaling factor")
    p.add_argument("--quiet", action="store_true")
    args = p.parse_args(argv)
    formats = tuple(f.strip() for f in args.format.split(",") if f.strip())
    bad = [f for f in formats if f not in ("mp4", "gif", "png")]
    if bad or not formats:
        raise SystemExit(f"error: unknown format(s) {bad or args.format!r}; valid: mp4, gif, png")
    run = Path(args.run)
    cfg_file = run / "config.yaml"
    if not cfg_file.exists():
        raise SystemExit(f"error: {run} is not a run dir (no config.yaml)")
    cfg = yaml.safe_load(cfg_file.read_text())
    if cfg["agent"] not in _common.PIXEL_AGENTS:
        raise SystemExit(f"error: trajectory export is for pixel agents ({', '.join(_common.PIXEL_AGENTS)}); "
                         f"{run} holds {cfg['agent']!r}")
    make_env = _common.env_factory(cfg["env_id"])

    from latent_ecl import visualize
    from latent_ecl.pixel_runner import load_run
    from latent_ecl.trainer import EVAL_SEED_OFFSET

    pcfg, agent, _ = load_run(run, make_env)
    env = make_env(seed=pcfg.seed + EVAL_SEED_OFFSET, **pcfg.env)
    out_dir = run / "videos"
    out_dir.mkdir(exist_ok=True)
    written = []
    for k in range(args.episodes):
        episode = visualize.record_episode(agent, env, EVAL_SEED_OFFSET + k, args.max_steps)
        panels = visualize.block_panels(agent, episode, args.reference)
        written += visualize.write(visualize.block_video(panels, args.scale), out_dir / f"episode_{k}_blocks",
                                   formats, visualize.frame_strip(panels, scale=args.scale))
        ol = visualize.open_loop(agent, episode, args.context)
        rows = visualize.open_loop_rows(ol)
        strip_ol = visualize.frame_strip({k: v[:2 * args.context + 20] for k, v in rows.items()},
                                         scale=args.scale)
        written += visualize.write(visualize.open_loop_video(ol, args.scale),
                                   out_dir / f"episode_{k}_openloop", formats, strip_ol)
    env.close()
    if (run / "causal_mask.npz").exists():
        written.append(visualize.mask_heatmap(run / "causal_mask.npz", out_dir / "causal_mask.png"))
    if not args.quiet:
        for path in written:
            print(f"[export] {path}")
    return written


if __name__ == "__main__":
    main()
