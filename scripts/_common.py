"""Shared CLI plumbing of the thin scripts: one-line `error:` messages for errors a user can fix."""

from __future__ import annotations

import functools
import sys

from envs import EnvError
from latent_ecl.errors import UserError


def cli(main):
    """Run `main`; a UserError / EnvError exits with `error: <message>` (status 2), no traceback."""
    @functools.wraps(main)
    def wrapper(argv=None):
        try:
            return main(argv)
        except (UserError, EnvError) as e:
            print(f"error: {e}", file=sys.stderr)
            raise SystemExit(2) from None
    return wrapper
