"""Compare runs: learning curves, rliable aggregates (IQM, mean, probability of improvement), per-env
tables and OUT/report.md. Needs the `compare` extra (rliable; `make venv` installs it).

    latent-ecl compare --runs 'runs/SWEEP/**' --out report/ [--allow-mixed-budgets] [--reps N]
    latent-ecl compare --runs 'runs/SWEEP/**' --out report/ --keep-records  # + report/records/
    latent-ecl compare --runs 'report/records/**' --out report/             # regenerate from those

`--keep-records` copies each complete run's record (config.yaml, metrics.jsonl, eval.json, causal_mask.npz,
sweep.json: kilobytes, no checkpoints) to OUT/records/ at its path below the pattern's fixed part
(ENV/AGENT/sSEED for a sweep), so the report can be regenerated without the run dirs. Copied back
under a sweep's --out, the records mark their trials done: a rerun of the sweep trains only the rest.

Quote the pattern: `**` is expanded here (recursively), not by the shell.
"""

from __future__ import annotations

import shlex
import sys

from latent_ecl.eval.compare import compare
from latent_ecl_cli.common import cli, parser


@cli
def main(argv=None, prog=None) -> dict:
    prog = prog or "latent-ecl compare"
    p = parser(prog, __doc__)
    p.add_argument("--runs", required=True, help="glob of run dirs, or of dirs holding run dirs")
    p.add_argument("--out", required=True, help="report dir (created)")
    p.add_argument("--allow-mixed-budgets", action="store_true",
                   help="compare runs of one env that differ in preset or steps")
    p.add_argument("--reps", type=int, default=2000, help="bootstrap resamples")
    p.add_argument("--keep-records", action="store_true",
                   help="also copy each complete run's record files (no checkpoints) to OUT/records/")
    args = p.parse_args(argv)
    words = sys.argv[1:] if argv is None else list(argv)
    command = shlex.join([*shlex.split(prog), *words])  # the report names the command that wrote it
    summary = compare(args.runs, args.out, args.allow_mixed_budgets, args.reps, command, args.keep_records)
    print(f"wrote {summary['report']}: {len(summary['groups'])} groups, "
          f"{len(summary['missing'])} missing or partial runs")
    return summary
