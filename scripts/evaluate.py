#!/usr/bin/env python
"""Evaluate a run: writes DIR/eval.json (SPEC §7).

    python scripts/evaluate.py --run runs/x --episodes 10 [--heatmap] [--policy mode|sample]
                               [--ident-episodes 8]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import _common
import yaml


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--run", required=True)
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--heatmap", action="store_true", help="also write the learned mask vs the true graph")
    p.add_argument("--policy", choices=("mode", "sample"), default="mode",
                   help="pixel agents: act with the policy's mode (default) or sample from it")
    p.add_argument("--ident-episodes", type=int, default=None,
                   help="pixel envs with factors: random-action episodes for identifiability (default 8; "
                        "a quarter of them, at least one, are held out)")
    p.add_argument("--quiet", action="store_true")
    args = p.parse_args(argv)
    cfg_file = Path(args.run) / "config.yaml"
    if not cfg_file.exists():
        raise SystemExit(f"error: {args.run} is not a run dir (no config.yaml)")
    cfg = yaml.safe_load(cfg_file.read_text())
    make_env = _common.env_factory(cfg["env_id"])
    if cfg["agent"] in _common.STATE_AGENTS:
        if args.policy != "mode":
            raise SystemExit("error: --policy applies to pixel agents; state agents act by CEM planning")
        from latent_ecl.state_runner import evaluate
    else:
        from latent_ecl.pixel_runner import evaluate
    evaluate(args, make_env)


if __name__ == "__main__":
    main()
