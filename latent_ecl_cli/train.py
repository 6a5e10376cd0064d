"""Train an agent into a run dir (or resume it).

    latent-ecl train --env chemical-chain --agent ecl --preset cpu --seed 0 --logdir runs/chain
    latent-ecl train --env cartpole-distractor --agent ifactor --preset tiny model.deter=64

Rerunning the same command on the same --logdir resumes. Extra key=value arguments are dotted
config overrides; `env.KEY=VALUE` sets an env keyword argument (docs/usage.md lists them).
"""

from __future__ import annotations

import envs
from latent_ecl import api
from latent_ecl.agents.registry import agents
from latent_ecl.runtime.config import preset_help
from latent_ecl_cli.common import announce_rendering, cli, env_help, parser


@cli
def main(argv=None, prog=None) -> dict:
    p = parser(prog or "latent-ecl train", __doc__)
    p.add_argument("--env", required=True, help=env_help())
    p.add_argument("--agent", required=True, help="agent: " + ", ".join(agents()))
    p.add_argument("--preset", default="cpu", help="budget preset; " + preset_help())
    p.add_argument("--steps", type=int, default=None, help="env steps (default: the preset's)")
    p.add_argument("--seed", type=int, default=0, help="seeds python, numpy, torch and the envs")
    p.add_argument("--logdir", default=None, help="run dir (default: runs/ENV-AGENT-sSEED)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--force", action="store_true",
                   help="start over: the run dir's old contents move to LOGDIR.replaced-TIME/")
    p.add_argument("--restart-from-replay", action="store_true",
                   help="when no checkpoint can be read: a new agent trains on from the stored replay")
    p.add_argument("overrides", nargs="*", metavar="KEY=VALUE", help="dotted config overrides")
    args = p.parse_args(argv)
    make_env = envs.factory(args.env)
    api.config(make_env, args.agent, args.preset, args.seed, args.steps, args.overrides)  # bad input: error
    announce_rendering(make_env, args.quiet)
    logdir = args.logdir or f"runs/{args.env}-{args.agent}-s{args.seed}"
    return api.train(make_env, args.agent, logdir, args.preset, args.seed, args.steps, args.overrides,
                     force=args.force, quiet=args.quiet, restart_from_replay=args.restart_from_replay)
