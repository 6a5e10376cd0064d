"""Export visualised trajectories of a pixel run into RUN/videos/.

    latent-ecl export --run runs/cp --episodes 2 --format mp4,gif,png

Per episode (greedy policy): `episode_K_blocks.*` (observation | reconstruction | each block
decoded on its own, the others held at their first-step posterior) and `episode_K_openloop.*`
(context frames observed, then imagined from the real actions; truth / prediction / error rows).
The PNGs are frame strips. A run with a learned causal mask also gets `causal_mask.png`.
"""

from __future__ import annotations

from pathlib import Path

import envs
from latent_ecl import api
from latent_ecl.errors import ConfigError
from latent_ecl.eval.export import FORMATS
from latent_ecl.runtime.typed_config import read_yaml
from latent_ecl_cli.common import announce_rendering, cli, parser


@cli
def main(argv=None, prog=None) -> list[Path]:
    p = parser(prog or "latent-ecl export", __doc__)
    p.add_argument("--run", required=True, help="run dir of a pixel agent: a `latent-ecl train --logdir`")
    p.add_argument("--episodes", type=int, default=1, help="episodes to export")
    p.add_argument("--format", default=",".join(FORMATS), help=f"comma list of {', '.join(FORMATS)}")
    p.add_argument("--max-steps", type=int, default=200, help="agent steps per exported episode")
    p.add_argument("--context", type=int, default=5, help="observed frames before open-loop imagination")
    p.add_argument("--reference", choices=("first", "mean"), default="first",
                   help="where the other blocks are held in a block's panel: the first step's posterior "
                        "or the episode's mean")
    p.add_argument("--scale", type=int, default=2, help="panel upscaling factor")
    p.add_argument("--quiet", action="store_true", help="do not list the files written")
    args = p.parse_args(argv)
    formats = tuple(f.strip() for f in args.format.split(",") if f.strip())
    cfg_file = Path(args.run) / "config.yaml"
    if not cfg_file.exists():
        raise ConfigError(f"{args.run} is not a run dir (no config.yaml)")
    make_env = envs.factory(read_yaml(cfg_file)["env_id"])
    announce_rendering(make_env, args.quiet)
    written = api.export_trajectories(args.run, make_env, args.episodes, formats, args.max_steps,
                                      args.context, args.reference, args.scale)
    if not args.quiet:
        for path in written:
            print(f"[export] {path}")
    return written
