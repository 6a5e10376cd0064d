#!/usr/bin/env python
"""Export visualised trajectories of a pixel run into RUN/videos/.

    python scripts/export_trajectories.py --run runs/x --episodes 2 --format mp4,gif,png

Per episode (greedy policy): `episode_K_blocks.*` (observation | reconstruction | each block
decoded on its own, the others held at their first-step posterior) and `episode_K_openloop.*`
(context frames observed, then imagined from the real actions; truth / prediction / error rows).
The PNGs are frame strips. A run with a learned causal mask also gets `causal_mask.png`.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from _common import cli

import envs
from latent_ecl import api
from latent_ecl.errors import ConfigError
from latent_ecl.runtime.typed_config import read_yaml


@cli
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
    cfg_file = Path(args.run) / "config.yaml"
    if not cfg_file.exists():
        raise ConfigError(f"{args.run} is not a run dir (no config.yaml)")
    make_env = envs.factory(read_yaml(cfg_file)["env_id"])
    written = api.export_trajectories(args.run, make_env, args.episodes, formats, args.max_steps,
                                      args.context, args.reference, args.scale)
    if not args.quiet:
        for path in written:
            print(f"[export] {path}")
    return written


if __name__ == "__main__":
    main()
