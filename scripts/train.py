#!/usr/bin/env python
"""Train an agent.

    python scripts/train.py --env chemical-chain --agent ecl --preset cpu --seed 0 --logdir runs/x
    python scripts/train.py --env cartpole-distractor --agent ifactor --preset tiny model.deter=64

Rerunning the same command on the same --logdir resumes. Extra key=value arguments are dotted
config overrides; `env.KEY=VALUE` sets an env keyword argument.
"""

from __future__ import annotations

import argparse

from _common import cli

import envs
from latent_ecl import api
from latent_ecl.agents.registry import agents
from latent_ecl.runtime.config import preset_help


@cli
def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", required=True)
    p.add_argument("--agent", required=True, help=", ".join(agents()))
    p.add_argument("--preset", default="cpu", help=preset_help())
    p.add_argument("--steps", type=int, default=None, help="env steps (default: the preset's)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--logdir", default=None, help="run dir (default runs/ENV-AGENT-sSEED)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--force", action="store_true", help="overwrite a run dir holding another config")
    p.add_argument("overrides", nargs="*", help="dotted config overrides, key=value")
    args = p.parse_args(argv)
    make_env = envs.factory(args.env)
    logdir = args.logdir or f"runs/{args.env}-{args.agent}-s{args.seed}"
    return api.train(make_env, args.agent, logdir, args.preset, args.seed, args.steps, args.overrides,
                     force=args.force, quiet=args.quiet)


if __name__ == "__main__":
    main()
