"""One writer per run dir: an advisory lock on `RUN/.lock`, held while a process trains, evaluates or
runs the run as a sweep trial.

    with run_lock("runs/x", "train"):
        ...  # no other process holds runs/x now

The lock is `flock` on the file, so the OS releases it when the holder exits, however it exits (a
killed run never leaves a stale lock; the file stays, with the last holder's pid, and is harmless).
A second process is refused at once with `RunDirBusy`, which names the holder. Within one process
the lock is reentrant: a sweep trial holds it and the training and evaluation it calls take it
again. On a cluster the run dir must be on a filesystem whose locks every node sees (local disks,
NFSv4).
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import socket
import time
from collections.abc import Iterator
from pathlib import Path

from latent_ecl.errors import UserError

LOCK_FILE = ".lock"

_held: dict[Path, list] = {}  # resolved run dir -> [fd, depth] of the locks this process holds


class RunDirBusy(UserError):
    """Another process holds the run dir's lock."""

    def __init__(self, path: Path, holder: dict):
        self.path, self.holder = path, holder
        who = f"pid {holder.get('pid', '?')}"
        if holder.get("host") and holder["host"] != socket.gethostname():
            who += f" on {holder['host']}"
        what = f" ({holder['what']}, since {holder['since']})" if holder.get("what") else ""
        super().__init__(f"{path} is in use by {who}{what}; wait for it to finish, stop it, or use "
                         "another --logdir")


def _holder(fd: int) -> dict:
    with contextlib.suppress(OSError, ValueError):
        data = json.loads(os.pread(fd, 4096, 0).decode())
        if isinstance(data, dict):
            return data
    return {}


@contextlib.contextmanager
def run_lock(path: str | Path, what: str) -> Iterator[None]:
    """Hold the lock of run dir `path` (made if missing) for the `with` block; `what` (e.g. "train")
    is what a refused process is told the holder does."""
    path = Path(path)
    key = path.resolve()
    if key in _held:
        _held[key][1] += 1
        try:
            yield
        finally:
            _held[key][1] -= 1
        return
    path.mkdir(parents=True, exist_ok=True)
    fd = os.open(path / LOCK_FILE, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise RunDirBusy(path, _holder(fd)) from None
        record = {"pid": os.getpid(), "host": socket.gethostname(), "what": what,
                  "since": time.strftime("%Y-%m-%d %H:%M:%S")}
        os.ftruncate(fd, 0)
        os.pwrite(fd, json.dumps(record).encode(), 0)
        _held[key] = [fd, 1]
        try:
            yield
        finally:
            del _held[key]
    finally:
        os.close(fd)  # releases the lock
