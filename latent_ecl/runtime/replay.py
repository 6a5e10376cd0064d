"""Replay of env steps: a bounded in-memory ring, persisted to disk in fixed-size chunks.

Each step is a dict of arrays (key -> array for ONE step), stored in the dtype given, so pixel
frames stay uint8 (H·W·3 bytes per frame). Full chunks are written once as uncompressed .npz files
(`chunk_00000012.npz`); `save()` also writes the open, partial chunk (`open.npz`), so a run killed
after a checkpoint restarts with exactly the steps it had. Capacity is in steps: the ring overwrites
the oldest steps and chunk files that fall out of it are deleted.

`Replay(..., upto=N)` loads only the first N steps of what is on disk and drops the rest there: a
run resuming from an older checkpoint (the newest one was unreadable) gets the replay that
checkpoint saw.

Shapes: a sampled batch maps key -> (B, T, ...). Windows are contiguous in time; they may cross an
episode boundary (marked by `is_first`, the DreamerV3 convention) unless `within_episode=True`.
`since=G` draws only windows that start at or after global step G (e.g. the data of one stage).
The starts of the within-episode windows of each length are kept and extended as steps arrive, so a
sample reads the new steps only, not the whole replay (`windows(length)` counts them).
`held()` returns every step held, oldest first (e.g. to measure the data a run collected).
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path

import numpy as np

_OPEN = "open.npz"


class Replay:
    def __init__(self, capacity: int, directory: str | Path | None = None, chunk_size: int = 1024,
                 upto: int | None = None):
        if capacity < 1 or chunk_size < 1:
            raise ValueError("capacity and chunk_size must be positive")
        self.chunk_size = int(chunk_size)
        # Whole chunks only, so eviction on disk and in memory stay aligned.
        self.capacity = -(-int(capacity) // self.chunk_size) * self.chunk_size
        self.directory = Path(directory) if directory is not None else None
        self._data: dict[str, np.ndarray] = {}
        self._total = 0  # steps ever added (global index of the next step)
        self._starts: dict[int, _Starts] = {}  # window length -> starts of within-episode windows
        self.losses: list[str] = []  # what the load could not read: one line per file, naming the steps lost
        if self.directory is not None:
            self.directory.mkdir(parents=True, exist_ok=True)
            lost = self._load(upto)
            if upto is not None:
                self._truncate(int(upto) - _lost_below(lost, int(upto)))
            if lost:
                self._rewrite_from(lost[0][0] // self.chunk_size)

    # -- adding ---------------------------------------------------------------------------------
    def _allocate(self, step: dict[str, np.ndarray]) -> None:
        for key, value in step.items():
            value = np.asarray(value)
            self._data[key] = np.zeros((self.capacity,) + value.shape, value.dtype)

    def add(self, step: dict[str, np.ndarray]) -> None:
        if not self._data:
            self._allocate(step)
        if step.keys() != self._data.keys():
            raise KeyError(f"step keys {sorted(step)} differ from the replay's {sorted(self._data)}")
        pos = self._total % self.capacity
        for key, value in step.items():
            self._data[key][pos] = value
        self._total += 1
        if self._total % self.chunk_size == 0 and self.directory is not None:
            self._write_chunk(self._total // self.chunk_size - 1)

    # -- persistence ----------------------------------------------------------------------------
    def _chunk_slice(self, index: int) -> slice:
        start = (index * self.chunk_size) % self.capacity
        return slice(start, start + self.chunk_size)

    def _write_chunk(self, index: int) -> None:
        sl = self._chunk_slice(index)
        arrays = {k: v[sl] for k, v in self._data.items()}
        self._atomic_savez(self.directory / f"chunk_{index:08d}.npz", arrays)
        stale = index - self.capacity // self.chunk_size
        if stale >= 0:
            (self.directory / f"chunk_{stale:08d}.npz").unlink(missing_ok=True)

    @staticmethod
    def _atomic_savez(path: Path, arrays: dict[str, np.ndarray]) -> None:
        tmp = path.with_name(path.name + ".tmp")
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)

    def save(self) -> None:
        """Persist the open (partial) chunk; full chunks are already on disk."""
        if self.directory is None or not self._data:
            return
        n_open = self._total % self.chunk_size
        start = self._total - n_open
        arrays = {k: v[self._chunk_slice(start // self.chunk_size)][:n_open] for k, v in self._data.items()}
        arrays["__total__"] = np.asarray(self._total, np.int64)
        arrays["__capacity__"] = np.asarray(self.capacity, np.int64)
        self._atomic_savez(self.directory / _OPEN, arrays)

    def _read(self, path: Path, rows: int | None) -> dict[str, np.ndarray] | str:
        """The arrays of a chunk file (`rows` steps each, when given), or why they cannot be used."""
        try:
            with np.load(path) as f:
                arrays = {k: f[k] for k in f.files}
        except Exception as e:  # zipfile / numpy / OS errors of a damaged file
            return f"{type(e).__name__}: {(str(e).splitlines() or [''])[0][:120]}"
        steps = {k: v for k, v in arrays.items() if not k.startswith("__")}
        if self._data and steps.keys() != self._data.keys():
            return f"its keys {sorted(steps)} differ from the other chunks' {sorted(self._data)}"
        if rows is not None and any(len(v) != rows for v in steps.values()):
            return f"it holds {min(len(v) for v in steps.values())} steps, not {rows}"
        return arrays

    def _lose(self, path: Path, lo: int, hi: int, why: str, upto: int | None) -> None:
        """Record steps [lo, hi) of `path` as lost (`why`); only those the checkpoint saw are reported."""
        hi_seen = hi if upto is None else min(hi, upto)
        if hi_seen > lo:
            message = (f"{path} {why}: replay steps {lo}-{hi_seen - 1} ({hi_seen - lo} steps) lost; "
                       "the run goes on with the rest")
            self.losses.append(message)
            warnings.warn(message, stacklevel=4)

    @staticmethod
    def _set_aside(path: Path, why: str) -> str:
        """Rename an unreadable file out of the replay's way (kept for inspection); the loss's wording."""
        os.replace(path, path.with_name(path.name + ".damaged"))
        return f"is unreadable ({why}; kept as {path.name}.damaged)"

    def _load(self, upto: int | None) -> list[tuple[int, int]]:
        """Load what is on disk; a missing or unreadable file loses its steps (warned about, and
        returned as [(first, end), ...] global ranges, ascending); the steps after a loss move down
        to close the gap, and the first of them starts an episode."""
        chunk = self.chunk_size
        chunks = {int(p.stem[6:]): p for p in self.directory.glob("chunk_*.npz")}
        open_path = self.directory / _OPEN
        lost: list[tuple[int, int]] = []
        total, capacity, open_arrays, open_why = None, self.capacity, None, "is missing"
        if open_path.exists():
            got = self._read(open_path, None)
            if isinstance(got, str):
                open_why = self._set_aside(open_path, got)
            else:
                total = int(got.pop("__total__"))
                capacity = min(capacity, int(got.pop("__capacity__", capacity)))
                open_arrays = got
        if open_why != "is missing" and total is None and upto is None:
            message = f"{open_path} {open_why}: the steps after the last full chunk it held are lost"
            self.losses.append(message)
            warnings.warn(message, stacklevel=3)
        if not chunks and total is None and not upto:
            return lost
        n_full = total // chunk if total is not None else (max(chunks) + 1 if chunks else 0)
        if total is None and upto is not None:
            n_full = max(n_full, upto // chunk)  # chunk files of steps the checkpoint saw are due
        # the chunks the ring holds: the newest ones, as many as the ring that wrote them had room for
        first = max(0, n_full - capacity // chunk)
        if total is not None and total % chunk and n_full >= capacity // chunk and first not in chunks:
            # the oldest chunk's slot is partly the open chunk's: a chunk written after the last save
            # (then cut off to it) may have evicted its file, with no step it held still in the ring
            first += 1
        position = first * chunk  # where the next loaded step goes (global, after the losses so far)
        for index in range(first, n_full):
            path = chunks.get(index, self.directory / f"chunk_{index:08d}.npz")
            got = self._read(path, chunk) if index in chunks else "is missing"
            if isinstance(got, str):
                why = got if got == "is missing" else self._set_aside(path, got)
                self._lose(path, index * chunk, (index + 1) * chunk, why, upto)
                lost.append((index * chunk, (index + 1) * chunk))
                continue
            self._place(position, got, starts_episode=bool(lost) and lost[-1][1] == index * chunk)
            position += chunk
        end = n_full * chunk  # global end (before the losses) of what is loaded so far
        if open_arrays is not None and self._data and open_arrays.keys() != self._data.keys():
            open_why, open_arrays = self._set_aside(open_path, "its keys differ from the chunks'"), None
        if open_arrays is not None and total > end:
            self._place(position, open_arrays, starts_episode=bool(lost) and lost[-1][1] == end)
            position += total - end
        elif open_arrays is None and upto is not None and upto > end:
            self._lose(open_path, end, upto, open_why, upto)
            lost.append((end, upto))
        self._total = position
        self._oldest_loaded = first * chunk
        return lost

    def _place(self, position: int, arrays: dict[str, np.ndarray], starts_episode: bool) -> None:
        """Put loaded steps at global `position` (within one chunk's slot); after a gap the first one
        starts an episode, so no window joins the steps on either side of it."""
        arrays = {k: v for k, v in arrays.items() if not k.startswith("__")}
        n = len(next(iter(arrays.values())))
        if n == 0:
            return
        if not self._data:
            self._allocate({k: v[0] for k, v in arrays.items()})
        start = position % self.capacity
        for k in self._data:
            self._data[k][start:start + n] = arrays[k]
        if starts_episode and "is_first" in self._data:
            self._data["is_first"][start] = True

    def _rewrite_from(self, index: int) -> None:
        """After a loss: write the chunks from `index` on and the open one from memory in their new
        places, and delete the chunk files after them, so the next load finds a whole replay."""
        n_full = self._total // self.chunk_size
        held_from = -(-(self._total - len(self)) // self.chunk_size)
        for i in range(max(index, held_from), n_full):
            self._atomic_savez(self.directory / f"chunk_{i:08d}.npz",
                               {k: v[self._chunk_slice(i)] for k, v in self._data.items()})
        self.save()
        for path in self.directory.glob("chunk_*.npz"):
            if int(path.stem[6:]) >= n_full:
                path.unlink()

    def _truncate(self, upto: int) -> None:
        """Keep the first `upto` steps ever added; persist that state, then delete later chunk files."""
        self._starts.clear()
        if upto > self._total:
            raise RuntimeError(f"replay at {self.directory} holds {self._total} steps, fewer than the "
                               f"{upto} its checkpoint expects: the run dir is inconsistent")
        if upto == self._total:
            return
        # the oldest step still in the ring: steps loaded after `upto` may have overwritten older ones
        self._oldest_loaded = min(self._total - len(self), upto)
        self._total = upto
        self.save()  # open.npz now says `upto`: the chunk files after it are ignored from here on
        for path in self.directory.glob("chunk_*.npz"):
            if int(path.stem[6:]) >= upto // self.chunk_size:
                path.unlink()

    # -- reading --------------------------------------------------------------------------------
    def __len__(self) -> int:
        return min(self._total, self.capacity, self._total - getattr(self, "_oldest_loaded", 0))

    @property
    def total_steps(self) -> int:
        return self._total

    def keys(self) -> list[str]:
        return list(self._data)

    def steps_since(self, since: int) -> int:
        """Steps held that were added at or after global step `since`."""
        return max(0, self._total - max(self._total - len(self), int(since)))

    def held(self, keys: list[str] | None = None) -> dict[str, np.ndarray]:
        """Every step the replay holds, oldest first: key -> (N, ...) copies (all keys by default)."""
        idx = (self._total - len(self) + np.arange(len(self))) % self.capacity
        return {k: self._data[k][idx] for k in (self._data if keys is None else keys)}

    def nbytes_per_step(self, key: str) -> int:
        v = self._data[key]
        return v.itemsize * int(np.prod(v.shape[1:], dtype=np.int64))

    def sample(self, batch_size: int, length: int, rng: np.random.Generator,
               within_episode: bool = False, replace: bool = True, since: int = 0) -> dict[str, np.ndarray]:
        """`batch_size` windows of `length` consecutive steps: key -> (B, T, ...).

        replace=False draws distinct windows, at most as many as there are (B may come out smaller).
        since: only windows starting at global step >= since."""
        oldest = max(self._total - len(self), int(since))
        n = self._total - oldest
        if n < length:
            raise ValueError(f"replay holds {n} steps{' since step ' + str(since) if since else ''}, "
                             f"fewer than the window length {length}")
        n_starts = n - length + 1
        if within_episode:
            starts = self._within_episode_starts(length, oldest)
            if starts.size == 0:
                raise ValueError(f"no episode in the replay is {length} steps long")
            global_starts = (rng.choice(starts, size=batch_size) if replace else
                             rng.choice(starts, size=min(batch_size, starts.size), replace=False))
        elif replace:
            global_starts = oldest + rng.integers(0, n_starts, size=batch_size)
        else:
            global_starts = oldest + rng.choice(n_starts, size=min(batch_size, n_starts), replace=False)
        idx = (global_starts[:, None] + np.arange(length)[None, :]) % self.capacity  # (B, T)
        return {k: v[idx] for k, v in self._data.items()}

    def windows(self, length: int, since: int = 0) -> int:
        """How many windows of `length` steps inside one episode the replay holds (starting at or
        after global step `since`)."""
        oldest = max(self._total - len(self), int(since))
        if self._total - oldest < length:
            return 0
        return int(self._within_episode_starts(length, oldest).size)

    def _within_episode_starts(self, length: int, oldest: int) -> np.ndarray:
        """Sorted global starts >= oldest of the windows of `length` with no episode start after
        their first step; the kept list is extended by the steps added since the last call."""
        kept = self._starts.get(length)
        first_new = 0 if kept is None else max(kept.upto - length + 1, 0)
        held_from = self._total - len(self)
        if kept is None or first_new < held_from:  # new, or the ring has overwritten steps it needs
            kept = self._starts[length] = _Starts()
            first_new = held_from
        n_new = self._total - length + 1 - first_new
        if n_new > 0:
            kept.extend(self._valid_starts(first_new, n_new, length))
        kept.upto = self._total
        return kept.since(oldest, held_from)

    def _valid_starts(self, oldest: int, n_starts: int, length: int) -> np.ndarray:
        """Global start indices whose window has no episode start after its first step."""
        firsts = self._data["is_first"][(oldest + np.arange(n_starts + length - 1)) % self.capacity]
        firsts = firsts.astype(np.int64).reshape(-1)
        csum = np.concatenate([[0], np.cumsum(firsts)])
        # is_first count in window positions 1..length-1 must be zero
        inside = csum[np.arange(n_starts) + length] - csum[np.arange(n_starts) + 1]
        return oldest + np.flatnonzero(inside == 0)


class _Starts:
    """A growing sorted array of window starts: appended at the end, read from any start on (the
    ring drops the oldest steps), in a buffer that doubles, so each start is copied O(1) times."""

    def __init__(self):
        self.buffer = np.zeros(1024, np.int64)
        self.lo = self.hi = 0
        self.upto = 0  # the replay's total when the starts were last extended

    def extend(self, starts: np.ndarray) -> None:
        n = len(starts)
        if self.hi + n > len(self.buffer):
            live = self.buffer[self.lo:self.hi]
            grown = np.zeros(max(2 * len(live) + n, 1024), np.int64)
            grown[:len(live)] = live
            self.buffer, self.lo, self.hi = grown, 0, len(live)
        self.buffer[self.hi:self.hi + n] = starts
        self.hi += n

    def since(self, oldest: int, held_from: int) -> np.ndarray:
        """The starts >= oldest; those before `held_from` (out of the ring) are dropped for good."""
        self.lo += int(np.searchsorted(self.buffer[self.lo:self.hi], held_from))
        live = self.buffer[self.lo:self.hi]
        return live[int(np.searchsorted(live, oldest)):]


def _lost_below(lost: list[tuple[int, int]], step: int) -> int:
    """Steps of the lost ranges before global step `step`."""
    return sum(max(0, min(hi, step) - lo) for lo, hi in lost)
