"""Throughput benchmarks as JSON. Ratios are measured within this one run (these machines are noisy).

    latent-ecl bench --out bench.json [--quick] [--sections envs,ecl] [--threads 1]

The sections (docs/results/README.md has what they measured): envs (env_fps, compositing_overhead),
replay, update_s (the pixel agents' update, ECL's against IFactor's), ecl_scaling, update_profile,
ecl (the state ECL); opt-in: update_compiled (torch.compile against eager; a cold compile takes
minutes), update_shape, update_bound.
"""

from __future__ import annotations

import importlib
import json
import sys

from latent_ecl.errors import UserError
from latent_ecl_cli.common import cli, parser

# section name -> "module:function"; each function takes quick: bool and returns a dict of keys
SECTIONS = {
    "envs": "envs.benchmark:bench_envs",  # env_fps, compositing_overhead
    "replay": "latent_ecl.bench.pixels:bench_replay",  # replay_bytes_per_frame
    "update_s": "latent_ecl.bench.pixels:bench_update",  # update_s incl. ecl, ratio_ecl_ifactor
    "ecl_scaling": "latent_ecl.bench.pixels:bench_ecl_scaling",
    "update_profile": "latent_ecl.bench.pixels:bench_update_profile",  # top ops, GFLOP/s, share of peak
    "ecl": "latent_ecl.bench.ecl:bench_ecl",
    # torch.compile against eager; not in the default list: a cold compile takes minutes
    "update_compiled": "latent_ecl.bench.pixels:bench_update_compiled",
    # (2B, T/2) against the preset's (B, T): a preset change, not a pure speed-up; not in the default list
    "update_shape": "latent_ecl.bench.pixels:bench_update_shape",
    # the update's matmuls and convolutions replayed alone: the most that removing every other op gives
    "update_bound": "latent_ecl.bench.pixels:bench_update_bound",
}
OPT_IN = ("update_compiled", "update_shape", "update_bound")
DEFAULT = [name for name in SECTIONS if name not in OPT_IN]


@cli
def main(argv=None, prog=None) -> dict:
    p = parser(prog or "latent-ecl bench", __doc__)
    p.add_argument("--out", required=True, help="JSON file (rewritten after each section)")
    p.add_argument("--quick", action="store_true", help="fewer steps and envs; for tests")
    p.add_argument("--sections", default=",".join(DEFAULT),
                   help=f"comma list of {', '.join(SECTIONS)} (default: all but {', '.join(OPT_IN)})")
    p.add_argument("--threads", type=int, default=None,
                   help="torch threads of the pixel sections (default: all cores; `ecl` sets its own)")
    args = p.parse_args(argv)
    if args.threads is not None:
        if args.threads < 1:
            raise UserError(f"--threads must be >= 1, got {args.threads}")
        import torch

        torch.set_num_threads(args.threads)
    sections = args.sections.split(",")
    unknown = [name for name in sections if name not in SECTIONS]
    if unknown:
        raise UserError(f"unknown section(s) {', '.join(unknown)}; valid: {', '.join(SECTIONS)}")
    results = {}
    for name in sections:
        module, fn = SECTIONS[name].split(":")
        print(f"[bench] {name} ...", file=sys.stderr, flush=True)
        results.update(getattr(importlib.import_module(module), fn)(quick=args.quick))
        with open(args.out, "w") as f:
            json.dump(results, f, indent=2)
    print(json.dumps(results, indent=2))
    return results
