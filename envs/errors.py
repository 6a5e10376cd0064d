"""Errors of bad env requests: an unknown id, a bad keyword or value, a video source that cannot be
used, no off-screen renderer. Each message names the problem and the valid choices or the fix."""

from __future__ import annotations


class EnvError(Exception):
    """Base of the env errors a user can fix."""


class UnknownEnvError(EnvError, KeyError):
    def __str__(self) -> str:  # KeyError would print the message in quotes
        return str(self.args[0]) if self.args else ""


class EnvArgumentError(EnvError, ValueError, TypeError):
    """An unknown keyword argument, or a value the env refuses."""
