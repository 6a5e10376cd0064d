"""An evaluation's progress: one bar per stage on stderr, each stage's table on stdout as the stage
finishes. `Progress(quiet=True)` shows neither (the sweep's workers, the tests)."""

from __future__ import annotations

import contextlib
import sys

from tqdm import tqdm


class Progress:
    def __init__(self, quiet: bool = False):
        self.quiet = quiet

    @contextlib.contextmanager
    def stage(self, name: str, total: int | None = None, unit: str = "step"):
        """A bar `[eval] NAME` for the body; filled at its end (episodes may end before their length)."""
        # a stage of unknown length shows its time only
        shape = {} if total is not None else {"bar_format": "{desc}: {elapsed}"}
        bar = tqdm(total=total, desc=f"[eval] {name}", unit=unit, disable=self.quiet, dynamic_ncols=True,
                   mininterval=0.5, file=sys.stderr, **shape)
        try:
            yield bar
            if bar.total is not None and bar.n < bar.total:
                bar.update(bar.total - bar.n)
        finally:
            bar.close()

    def table(self, text: str) -> None:
        """Print a finished stage's lines (between the bars)."""
        if text and not self.quiet:
            tqdm.write(text, file=sys.stdout)
            sys.stdout.flush()


QUIET = Progress(quiet=True)
