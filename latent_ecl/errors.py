"""Errors a user can fix. The library raises them; only `scripts/` turns them into `error:` lines.

Every message names the bad input and the fix (the valid choices, the file to check).
"""

from __future__ import annotations


class UserError(Exception):
    """Base of the errors caused by what the user asked for, not by a bug."""


class ConfigError(UserError, ValueError):
    """Unknown or ill-typed config key, unknown preset / agent / env family combination."""


class ConfigMismatchError(UserError, RuntimeError):
    """A run dir holds a run with a different config."""


class CheckpointError(UserError, RuntimeError):
    """No usable checkpoint: missing, or every candidate file is unreadable."""


class RunDirNotSharedError(UserError, RuntimeError):
    """A sweep trial's node does not see the run dir the sweep's driver planned (no shared filesystem)."""


class Interrupted(UserError):
    """SIGINT or SIGTERM stopped a run after it saved a checkpoint; the exit status is 128 + the signal."""

    def __init__(self, message: str, signum: int):
        super().__init__(message)
        self.exit_code = 128 + int(signum)
