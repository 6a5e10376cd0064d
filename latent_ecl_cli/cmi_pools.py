"""Where a state run's CMI-mask errors come from: its model, or the pool of transitions the mask is
estimated on. Writes RUN/cmi_pools.json and prints the F1 of the mask per pool size.

    latent-ecl cmi-pools --run runs/chain [--fresh 6000] [--sizes 600,1500,3000]
"""

from __future__ import annotations

import json
from pathlib import Path

import envs
from latent_ecl.errors import ConfigError
from latent_ecl.eval.cmi_pools import study_run
from latent_ecl.runtime.typed_config import read_yaml
from latent_ecl_cli.common import cli, parser


@cli
def main(argv=None, prog=None) -> dict:
    p = parser(prog or "latent-ecl cmi-pools", __doc__)
    p.add_argument("--run", required=True, help="run dir of a state agent with a CMI mask")
    p.add_argument("--fresh", type=int, default=6000, help="new random-action transitions to estimate on")
    p.add_argument("--sizes", default="600,1500,3000", help="comma-separated pool sizes")
    p.add_argument("--seed", type=int, default=12345, help="seed of the fresh transitions")
    args = p.parse_args(argv)
    cfg_file = Path(args.run) / "config.yaml"
    if not cfg_file.exists():
        raise ConfigError(f"{args.run} is not a run dir (no config.yaml)")
    try:
        sizes = tuple(int(s) for s in args.sizes.split(","))
    except ValueError:
        raise ConfigError(f"--sizes takes comma-separated integers, not {args.sizes!r}") from None
    out = study_run(args.run, envs.factory(read_yaml(cfg_file)["env_id"]), args.fresh, sizes, args.seed)
    (Path(args.run) / "cmi_pools.json").write_text(json.dumps(out, indent=1))
    fmt = "{f1:.3f} ({fp} false, {fn} missed)"
    print(f"truth: {out['truth']}; threshold {out['fresh']['threshold']}")
    print("the run's mask:            " + fmt.format(**out["learned_mask"]))
    if "heldout_pool" in out:
        pool = out["heldout_pool"]
        print(f"its held-out pool ({pool['transitions']}): " + fmt.format(**pool))
    for n, scores in out["fresh"]["pools"].items():
        print(f"fresh pools of {n}: " + ", ".join(fmt.format(**s) for s in scores))
    sep = out["fresh"]["separation"]
    print(f"all {out['fresh']['transitions']} fresh: " + fmt.format(**out["fresh"]["all"])
          + f"; ROC AUC {sep['roc_auc']}, weakest true {sep['weakest_true']:.4f}, "
          f"strongest false {sep['strongest_false']:.4f}")
    return out
