#!/usr/bin/env python
"""Evaluate a run: writes DIR/eval.json (or --out FILE).

    python scripts/evaluate.py --run runs/x --episodes 10 [--heatmap] [--policy mode|sample]
                               [--ident-episodes 8] [--out runs/x/eval_mode.json]
"""

from __future__ import annotations

import argparse
from pathlib import Path

from _common import cli

import envs
from latent_ecl import api
from latent_ecl.errors import ConfigError
from latent_ecl.eval.evaluate import POLICIES
from latent_ecl.runtime.typed_config import read_yaml


@cli
def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--run", required=True)
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--heatmap", action="store_true", help="also write the learned mask vs the true graph")
    p.add_argument("--policy", choices=POLICIES, default="mode",
                   help="pixel agents: act with the policy's mode (default) or sample from it")
    p.add_argument("--ident-episodes", type=int, default=None,
                   help="pixel envs with factors: random-action episodes for identifiability (default 8; "
                        "a quarter of them, at least one, are held out)")
    p.add_argument("--out", default=None,
                   help="where to write the result (default RUN/eval.json, the file the report reads)")
    p.add_argument("--quiet", action="store_true")
    args = p.parse_args(argv)
    cfg_file = Path(args.run) / "config.yaml"
    if not cfg_file.exists():
        raise ConfigError(f"{args.run} is not a run dir (no config.yaml)")
    make_env = envs.factory(read_yaml(cfg_file)["env_id"])
    return api.evaluate(args.run, make_env, args.episodes, args.policy, args.ident_episodes, args.heatmap,
                        args.quiet, args.out)


if __name__ == "__main__":
    main()
