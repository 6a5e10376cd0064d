"""Evaluate a run's latest checkpoint: writes RUN/eval.json (or --out FILE).

    latent-ecl evaluate --run runs/chain --episodes 10 --heatmap
    latent-ecl evaluate --run runs/cp --policy sample --out runs/cp/eval_sample.json

Every agent: the return over --episodes (and random actions' on the same episode seeds). State
agents: the learned graph against the true one, and one-step prediction. Pixel agents on envs with
ground-truth factors: which latent block holds which factor (identifiability, intervention test).
A bar shows each stage; its table prints as the stage finishes.
"""

from __future__ import annotations

from pathlib import Path

import envs
from latent_ecl import api
from latent_ecl.errors import ConfigError
from latent_ecl.eval.evaluate import POLICIES
from latent_ecl.eval.pixel_checks import IDENT_EPISODES
from latent_ecl.runtime.typed_config import read_yaml
from latent_ecl_cli.common import announce_rendering, cli, parser


@cli
def main(argv=None, prog=None) -> dict:
    p = parser(prog or "latent-ecl evaluate", __doc__)
    p.add_argument("--run", required=True, help="run dir: a `latent-ecl train --logdir`")
    p.add_argument("--episodes", type=int, default=10, help="evaluation episodes")
    p.add_argument("--heatmap", action="store_true",
                   help="state agents: also write RUN/causal_mask.png, the learned mask vs the true graph")
    p.add_argument("--policy", choices=POLICIES, default="mode",
                   help="pixel agents: act with the policy's mode or sample from it")
    p.add_argument("--ident-episodes", type=int, default=IDENT_EPISODES,
                   help="pixel envs with factors: random-action episodes for identifiability; "
                        "a quarter of them, at least one, are held out")
    p.add_argument("--out", default=None,
                   help="where to write the result (default: RUN/eval.json, the file the report reads)")
    p.add_argument("--quiet", action="store_true", help="no progress bars or tables")
    args = p.parse_args(argv)
    cfg_file = Path(args.run) / "config.yaml"
    if not cfg_file.exists():
        raise ConfigError(f"{args.run} is not a run dir (no config.yaml)")
    make_env = envs.factory(read_yaml(cfg_file)["env_id"])
    announce_rendering(make_env, args.quiet)
    return api.evaluate(args.run, make_env, args.episodes, args.policy, args.ident_episodes, args.heatmap,
                        args.quiet, args.out)
