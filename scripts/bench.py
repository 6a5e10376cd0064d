#!/usr/bin/env python
"""Throughput benchmarks as JSON. Ratios are measured within this one run (these machines are noisy).

    python scripts/bench.py --out bench.json [--quick] [--sections env_fps,ecl] [--threads 1]
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys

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


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True)
    p.add_argument("--quick", action="store_true", help="fewer steps/envs; for tests")
    p.add_argument("--sections", default=",".join(DEFAULT),
                   help=f"{','.join(SECTIONS)} (default: all but {', '.join(OPT_IN)})")
    p.add_argument("--threads", type=int, default=None,
                   help="torch threads of the pixel sections (default: all cores; `ecl` sets its own)")
    args = p.parse_args(argv)
    if args.threads is not None:
        if args.threads < 1:
            raise SystemExit(f"error: --threads must be >= 1, got {args.threads}")
        import torch

        torch.set_num_threads(args.threads)
    results = {}
    for name in args.sections.split(","):
        if name not in SECTIONS:
            raise SystemExit(f"error: unknown section {name!r}; valid: {', '.join(SECTIONS)}")
        module, fn = SECTIONS[name].split(":")
        print(f"[bench] {name} ...", file=sys.stderr, flush=True)
        results.update(getattr(importlib.import_module(module), fn)(quick=args.quick))
        with open(args.out, "w") as f:
            json.dump(results, f, indent=2)
    print(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
