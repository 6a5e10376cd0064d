#!/usr/bin/env python
"""Train an agent.

    python scripts/train.py --env chemical-chain --agent ecl --preset cpu --seed 0 --logdir runs/x
    python scripts/train.py --env cartpole-distractor --agent ifactor --preset tiny model.deter=64

Rerunning the same command on the same --logdir resumes. Extra key=value arguments are dotted
config overrides; `env.KEY=VALUE` sets an env keyword argument.
"""

from __future__ import annotations

import argparse

import _common


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", required=True)
    p.add_argument("--agent", required=True, help=", ".join(_common.AGENTS))
    p.add_argument("--preset", default="cpu", help="tiny | cpu | small | paper")
    p.add_argument("--steps", type=int, default=None, help="env steps (default: the preset's)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--logdir", default=None, help="run dir (default runs/ENV-AGENT-sSEED)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--force", action="store_true", help="overwrite a run dir holding another config")
    p.add_argument("overrides", nargs="*", help="dotted config overrides, key=value")
    args = p.parse_args(argv)
    _common.check_agent(args.agent)
    make_env = _common.env_factory(args.env)
    if args.logdir is None:
        args.logdir = f"runs/{args.env}-{args.agent}-s{args.seed}"
    if args.agent in _common.STATE_AGENTS:
        if make_env.kind != "state":
            raise SystemExit(f"error: agent {args.agent!r} runs on state envs; {args.env!r} is a pixel env. "
                             f"Pixel agents: {', '.join(_common.PIXEL_AGENTS)}")
        from latent_ecl.state_runner import train
    else:
        if make_env.kind != "pixels":
            raise SystemExit(f"error: agent {args.agent!r} runs on pixel envs; {args.env!r} is a state env. "
                             f"State agents: {', '.join(_common.STATE_AGENTS)}")
        from latent_ecl.pixel_runner import train
    train(args, make_env)


if __name__ == "__main__":
    main()
