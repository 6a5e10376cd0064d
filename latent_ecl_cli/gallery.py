"""Render a short random-action episode of every pixel env (or the ones named) as videos.

    latent-ecl gallery --out runs/gallery [--steps 100] [--ids cartpole-distractor]

Each env gives ID.mp4 (upscaled x4) and ID.png (a strip of frames). Actions are uniform random from
a seeded generator, so reruns are identical.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

import envs
from envs.gallery import render_episode
from latent_ecl.errors import ConfigError
from latent_ecl.eval import visualize
from latent_ecl_cli.common import announce_rendering, cli, parser


@cli
def main(argv=None, prog=None) -> list[Path]:
    p = parser(prog or "latent-ecl gallery", __doc__)
    p.add_argument("--out", default="runs/demo/videos/envs", help="output dir")
    p.add_argument("--steps", type=int, default=100, help="agent steps per env")
    p.add_argument("--ids", nargs="*", default=None, metavar="ID",
                   help="env ids (default: every pixel env: " + ", ".join(envs.list_envs("pixels")) + ")")
    p.add_argument("--format", default="mp4,png", help="comma list of mp4, gif, png")
    args = p.parse_args(argv)
    ids = args.ids or envs.list_envs("pixels")
    formats = tuple(f.strip() for f in args.format.split(",") if f.strip())
    unknown = [f for f in formats if f not in visualize.FORMATS]
    if unknown or not formats:
        raise ConfigError(f"--format: unknown {', '.join(map(repr, unknown)) or 'empty list'}; "
                          f"valid: {', '.join(visualize.FORMATS)} (a comma list)")
    for env_id in ids:
        if envs.spec(env_id).kind != "pixels":
            raise envs.EnvArgumentError(f"{env_id!r} has no frames to show; pixel envs: "
                                        f"{', '.join(envs.list_envs('pixels'))}")
    announce_rendering(envs.factory(ids[0]))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for env_id in ids:
        frames = render_episode(env_id, args.steps)
        video = frames.repeat(4, axis=1).repeat(4, axis=2)
        picks = frames[:: max(1, len(frames) // 8)][:8]
        strip = np.concatenate(list(picks), axis=1).repeat(2, axis=0).repeat(2, axis=1)
        written += visualize.write(video, out / env_id, formats, strip)
        print(f"[gallery] {env_id}: {len(frames)} frames -> {out / env_id}.*", flush=True)
    return written
