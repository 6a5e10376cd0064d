"""List the env ids: kind (pixels, state, ...) and what each is.

    latent-ecl envs [--kind pixels]

The same ids as `envs.list_envs()`; `envs.make(id, seed=0)` builds one.
"""

from __future__ import annotations

import envs
from latent_ecl_cli.common import cli, parser


@cli
def main(argv=None, prog=None) -> list[str]:
    p = parser(prog or "latent-ecl envs", __doc__)
    kinds = sorted({envs.spec(i).kind for i in envs.list_envs()})
    p.add_argument("--kind", choices=kinds, default=None,
                   help="only the envs of one kind (default: every env)")
    args = p.parse_args(argv)
    ids = envs.list_envs(args.kind)
    width = max(map(len, ids))
    for env_id in ids:
        s = envs.spec(env_id)
        print(f"{env_id:<{width}}  {s.kind:<6}  {s.doc}")
    return ids
