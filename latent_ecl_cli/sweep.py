"""Run a grid of env x agent x seed trials on Ray; each trial trains and evaluates one run dir.

    latent-ecl sweep --envs chemical-chain,chemical-full --agents ecl,cdl --seeds 0,1,2 --preset cpu
    latent-ecl sweep ... --dry-run                  # list the trials and their state
    latent-ecl sweep ... --policy sample,mode       # pixel agents: eval.json, then eval_mode.json
    latent-ecl sweep ... --address HEAD_IP:6379     # join a cluster (`ray start --head` there)

Trials land in OUT/ENV/AGENT/sSEED (on a cluster OUT must be a path every node sees). Rerunning
the same command skips the finished trials and resumes the others from their checkpoints; the exit
status is 1 when a trial failed. `latent-ecl train`'s options pass through (`--preset`,
`--steps`, key=value overrides). Needs Ray (`make sweep-venv`, or pip install -e '.[sweep]') unless
--inline.
"""

from __future__ import annotations

from functools import partial

import envs
from latent_ecl.agents.registry import agents
from latent_ecl.errors import UserError
from latent_ecl.eval.evaluate import POLICIES
from latent_ecl.runtime.config import preset_help
from latent_ecl.runtime.sweep import check_trials, plan, run_sweep, status, train_and_evaluate
from latent_ecl_cli.common import cli, env_families, parser


def _list(text: str) -> list[str]:
    return [v.strip() for v in text.split(",") if v.strip()]


@cli
def main(argv=None, prog=None) -> dict:
    p = parser(prog or "latent-ecl sweep", __doc__)
    p.add_argument("--envs", required=True,
                   help=f"comma-separated env ids. {env_families()}. Every id: `latent-ecl envs`")
    p.add_argument("--agents", required=True, help="comma-separated: " + ", ".join(agents()))
    p.add_argument("--seeds", default="0,1,2", help="comma-separated seeds")
    p.add_argument("--preset", default="cpu", help="budget preset; " + preset_help())
    p.add_argument("--steps", type=int, default=None, help="env steps (default: the preset's)")
    p.add_argument("--out", default="runs/sweep", help="the sweep's root")
    p.add_argument("--eval-episodes", type=int, default=10, help="evaluation episodes per trial")
    p.add_argument("--policy", default="mode",
                   help=f"pixel agents' evaluation: {' or '.join(POLICIES)} (act with the policy's mode or "
                        "sample from it); a list (sample,mode) also evaluates by the others, into "
                        "RUN/eval_POLICY.json")
    p.add_argument("--cpus-per-trial", type=float, default=1.0, help="CPUs Ray gives each trial")
    p.add_argument("--gpus-per-trial", type=float, default=None,
                   help="GPU fraction per trial (default: the Ray cluster's GPUs shared among the trials its "
                        "CPUs run at once, at most one each)")
    p.add_argument("--address", default=None, help="an existing Ray cluster (default: a local Ray)")
    p.add_argument("--inline", action="store_true", help="no Ray: run the trials one after another here")
    p.add_argument("--dry-run", action="store_true", help="list the trials and exit")
    p.add_argument("overrides", nargs="*", metavar="KEY=VALUE",
                   help="dotted config overrides, for every trial")
    args = p.parse_args(argv)
    try:
        seeds = [int(s) for s in _list(args.seeds)]
    except ValueError:
        raise UserError(f"--seeds takes comma-separated integers; got {args.seeds!r}") from None
    policies = _list(args.policy)
    unknown = [v for v in policies if v not in POLICIES]
    if not policies or unknown:
        raise UserError(f"--policy: unknown {', '.join(unknown) or 'empty list'}; "
                        f"valid: {', '.join(POLICIES)}")
    trials = plan(_list(args.envs), _list(args.agents), seeds, args.out, args.preset, args.steps,
                  args.overrides, args.eval_episodes, policies[0], policies[1:])
    check_trials(trials, envs.factory)  # a bad env, agent, override or policy fails before any trial
    if args.dry_run:
        for t in trials:
            print(f"{status(t):>8}  {t.name:<40} {t.command()}")
        return {"trials": [t.name for t in trials]}
    summary = run_sweep(trials, partial(train_and_evaluate, env_factory=envs.factory),
                        executor="inline" if args.inline else "ray", cpus_per_trial=args.cpus_per_trial,
                        gpus_per_trial=args.gpus_per_trial, address=args.address)
    if summary["failed"]:  # a script or CI sees the failure
        raise SystemExit(f"error: {summary['failed']} of {len(trials)} trials failed")
    return summary
