"""Run directories: config, metrics (JSONL + TensorBoard), atomic checkpoints, RNG state.

Layout of a run dir:
    config.yaml  metrics.jsonl  events.*(TensorBoard)  ckpt/latest.pt  ckpt/previous.pt  replay/  videos/
    .lock (runtime/lock.py: one writer at a time)
Rerunning on an existing dir resumes; a different config is refused. `force=True` starts over: the
old contents move to a sibling `NAME.replaced-YYYYmmdd-HHMMSS/`, and the new config is written
once the new run has started.
Checkpoints are written to a temp file, fsynced and renamed; the one before stays as
`previous.pt`, so an unreadable `latest.pt` costs one checkpoint interval, not the run. Beside each
`.pt` a `.json` record keeps its counters and replay lengths, so a run whose checkpoints are both
unreadable can restart a new agent from its replay (`restart_from_replay`).
Checkpoints load with `torch.load(weights_only=True)`: tensors, lists, numbers and strings only.
"""

from __future__ import annotations

import json
import os
import random
import time
import warnings
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import torch
import yaml

from latent_ecl.errors import CheckpointError, ConfigError, ConfigMismatchError
from latent_ecl.runtime.lock import LOCK_FILE

__all__ = ["CheckpointError", "ConfigMismatchError", "MetricsLogger", "RunDir", "read_metrics"]


def seed_everything(seed: int) -> None:
    """Seed python, numpy and torch from one seed."""
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def _cuda_index(device: torch.device) -> int:
    return torch.cuda.current_device() if device.index is None else device.index


def rng_state(device: torch.device | str = "cpu") -> dict[str, Any]:
    """Every RNG state a run draws from: python, numpy, torch's CPU generator and, for a run on a
    GPU, that GPU's generator (the only one the run draws from; other visible GPUs are not its)."""
    device = torch.device(device)
    cuda = [torch.cuda.get_rng_state(_cuda_index(device))] if device.type == "cuda" else []
    return {"python": random.getstate(), "numpy": np.random.get_state(), "torch": torch.get_rng_state(),
            "cuda": cuda}


def set_rng_state(state: dict[str, Any], device: torch.device | str = "cpu") -> None:
    """Restore `rng_state`'s states (CPU tensors: checkpoints load to the CPU). The saved GPU
    generator goes to the run's device, whichever GPU that is now; a checkpoint of a CPU run leaves
    the GPU's alone. Older checkpoints hold every visible GPU's: the run device's index is taken."""
    random.setstate(state["python"])
    np.random.set_state(state["numpy"])
    torch.set_rng_state(state["torch"].cpu())
    device, cuda = torch.device(device), state.get("cuda") or []
    if device.type == "cuda" and cuda:
        index = _cuda_index(device)
        saved = cuda[0] if len(cuda) == 1 else cuda[min(index, len(cuda) - 1)]
        torch.cuda.set_rng_state(saved.cpu(), index)


_ABSENT = object()


def _diff(a: Any, b: Any, prefix: str = "") -> list[str]:
    """Differences of the stored config `a` and the new one `b`, as 'key: old -> new'."""
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for k in sorted(set(a) | set(b)):
            out += _diff(a.get(k, _ABSENT), b.get(k, _ABSENT), f"{prefix}.{k}" if prefix else str(k))
        return out
    if a is _ABSENT:
        return []  # a key the stored run predates (see `_new_keys`)
    return [] if a == b else [f"{prefix}: {a!r} -> {'(removed)' if b is _ABSENT else repr(b)}"]


def _new_keys(a: Any, b: Any, prefix: str = "") -> list[str]:
    """Keys of `b` that the stored config `a` lacks (a newer version of the code added them)."""
    if not (isinstance(a, dict) and isinstance(b, dict)):
        return []
    out = []
    for k in sorted(b):
        key = f"{prefix}.{k}" if prefix else str(k)
        out += [key] if k not in a else _new_keys(a[k], b[k], key)
    return out


class RunDir:
    """One training run on disk. Nothing is written until `create()` (after the caller has
    built the env and the agent, so a start that fails leaves no run dir behind)."""

    # Keys that may change between invocations without changing the experiment.
    RESUME_SAFE_KEYS = ("steps", "device")
    CHECKPOINTS = ("latest.pt", "previous.pt")

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.ckpt_path = self.path / "ckpt" / "latest.pt"
        self.previous_path = self.path / "ckpt" / "previous.pt"

    def check_path(self) -> None:
        """Refuse a path that cannot be a run dir: a file, a place this process cannot write, or a
        folder that holds other runs (a sweep's root). Writes nothing."""
        path = self.path
        if path.exists() and not path.is_dir():
            raise ConfigError(f"--logdir {path} is a file, not a directory; give the run a directory")
        existing = path
        while not existing.exists():
            existing = existing.parent
        if not existing.is_dir():
            raise ConfigError(f"--logdir {path}: {existing} is a file, not a directory")
        if not os.access(existing, os.W_OK | os.X_OK):
            where = "" if existing == path else f" ({existing} cannot be written to)"
            raise ConfigError(f"--logdir {path} is not writable{where}; choose a directory you can write to")
        if path.is_dir():
            nested = sorted({p.parent for name in ("config.yaml", "sweep.json")
                             for p in path.glob(f"*/**/{name}")})
            if nested:
                raise ConfigError(f"--logdir {path} holds other runs ({nested[0]}"
                                  f"{f' and {len(nested) - 1} more' if len(nested) > 1 else ''}): a sweep's "
                                  "root or a folder of runs; give this run a directory of its own")

    def check_config(self, config: dict[str, Any], force: bool = False) -> dict[str, Any] | None:
        """Refuse a stored config that differs from `config` (unless forced); the stored config (None
        when there is none or `force`). Writes nothing."""
        cfg_file = self.path / "config.yaml"
        old = None
        if cfg_file.exists() and not force:
            old = yaml.safe_load(cfg_file.read_text()) or {}
            changes = [d for d in _diff(old, config) if d.split(":")[0] not in self.RESUME_SAFE_KEYS]
            if changes:
                raise ConfigMismatchError(
                    f"{self.path} holds a run with a different config ({'; '.join(changes[:5])}). "
                    "Use another --logdir, or --force to overwrite the stored config.")
        return old

    def create(self, config: dict[str, Any], force: bool = False) -> RunDir:
        """`prepare`, then `write_config`."""
        self.prepare(config, force)
        self.write_config(config)
        return self

    def prepare(self, config: dict[str, Any], force: bool = False) -> Path | None:
        """Refuse a stored config that differs from `config`, or with `force` move the stored run
        aside; make the layout. Writes no config (`write_config`, once the run has started). Returns
        where the old contents went (None when nothing moved). Call it holding the run's lock."""
        moved = None
        if force:
            moved = self.move_aside()
        else:
            stored = self.check_config(config)
            added = _new_keys(stored, config) if stored is not None else []
            if added:  # a key added to the schema since, with a default that keeps the old behaviour
                warnings.warn(f"{self.path / 'config.yaml'} predates the config keys {', '.join(added[:8])}; "
                              "the resumed run takes their current values", stacklevel=2)
        self.path.mkdir(parents=True, exist_ok=True)
        for sub in ("ckpt", "replay", "videos"):
            (self.path / sub).mkdir(exist_ok=True)
        return moved

    def move_aside(self) -> Path | None:
        """Move everything in the run dir (but its lock) into a new sibling `NAME.replaced-TIME`;
        None when there is nothing to move."""
        entries = [p for p in self.path.iterdir() if p.name != LOCK_FILE] if self.path.is_dir() else []
        if not entries:
            return None
        stamp = time.strftime("%Y%m%d-%H%M%S")
        dest = self.path.with_name(f"{self.path.name}.replaced-{stamp}")
        n = 1
        while dest.exists():
            dest, n = self.path.with_name(f"{self.path.name}.replaced-{stamp}-{n}"), n + 1
        dest.mkdir()
        for entry in entries:
            os.replace(entry, dest / entry.name)
        return dest

    def write_config(self, config: dict[str, Any]) -> None:
        tmp = self.path / "config.yaml.tmp"
        tmp.write_text(yaml.safe_dump(config, sort_keys=False))
        os.replace(tmp, self.path / "config.yaml")

    @property
    def resumed(self) -> bool:
        return self.ckpt_path.exists() or self.previous_path.exists()

    def save_checkpoint(self, state: dict[str, Any]) -> None:
        """Atomic: write a temp file, fsync, keep the current one as previous.pt, rename. Its record
        (`latest.json`: the counters and replay lengths) moves with it."""
        tmp = self.ckpt_path.with_suffix(".pt.tmp")
        with open(tmp, "wb") as f:
            torch.save(state, f)
            f.flush()
            os.fsync(f.fileno())
        record_tmp = self.ckpt_path.with_suffix(".json.tmp")
        record = {k: state[k] for k in ("counters", "replay_steps") if k in state}
        record_tmp.write_text(json.dumps(record, default=float))
        if self.ckpt_path.exists():
            os.replace(self.ckpt_path, self.previous_path)
            if self.ckpt_path.with_suffix(".json").exists():
                os.replace(self.ckpt_path.with_suffix(".json"), self.previous_path.with_suffix(".json"))
        os.replace(tmp, self.ckpt_path)
        os.replace(record_tmp, self.ckpt_path.with_suffix(".json"))

    def checkpoint_record(self) -> tuple[Path, dict[str, Any]] | None:
        """The newest readable checkpoint record (ckpt/latest.json, else previous.json) and its path."""
        for pt in (self.ckpt_path, self.previous_path):
            path = pt.with_suffix(".json")
            try:
                record = json.loads(path.read_text())
            except (OSError, ValueError):
                continue
            if isinstance(record, dict) and isinstance(record.get("counters"), dict):
                return path, record
        return None

    def set_aside_checkpoints(self) -> list[Path]:
        """Rename the checkpoint files to `*.damaged` (kept for inspection, never loaded again)."""
        moved = []
        for path in (self.ckpt_path, self.previous_path):
            if path.exists():
                os.replace(path, path.with_name(path.name + ".damaged"))
                moved.append(path.with_name(path.name + ".damaged"))
        return moved

    def load_checkpoint(self, map_location: Any = "cpu") -> dict[str, Any] | None:
        """The newest readable checkpoint, or None for a new run. An unreadable latest.pt falls back
        to previous.pt with a warning; CheckpointError when no checkpoint file can be read."""
        return load_checkpoint_file(self.path / "ckpt", map_location)

    def save_causal_mask(self, mask: np.ndarray, scores: np.ndarray, variables: list[str],
                         **extra: np.ndarray) -> None:
        tmp = self.path / "causal_mask.tmp.npz"
        np.savez(tmp, mask=np.asarray(mask, np.uint8), scores=np.asarray(scores, np.float32),
                 variables=np.asarray(variables), **extra)
        os.replace(tmp, self.path / "causal_mask.npz")


def restore_agent(agent, state: dict[str, Any], where: Path) -> None:
    """`agent.restore(state)`; CheckpointError when the checkpoint at `where` does not fit the agent
    the run's config builds (a config.yaml edited by hand, or another version of the code)."""
    try:
        agent.restore(state)
    except (RuntimeError, KeyError, ValueError, TypeError) as e:
        first = (str(e).strip().splitlines() or [""])[0][:200]
        raise CheckpointError(f"{where} does not fit the agent its config.yaml builds ({type(e).__name__}: "
                              f"{first}); use the code it was trained with, or --force to start "
                              "over") from None


def load_checkpoint_file(ckpt_dir: str | Path, map_location: Any = "cpu") -> dict[str, Any] | None:
    ckpt_dir = Path(ckpt_dir)
    candidates = [ckpt_dir / name for name in RunDir.CHECKPOINTS if (ckpt_dir / name).exists()]
    if not candidates:
        return None
    failures = []
    for path in candidates:
        try:
            state = torch.load(path, map_location=map_location, weights_only=True)
            if not isinstance(state, dict) or "counters" not in state:
                raise ValueError("not a latent-ecl checkpoint (no counters)")
        except Exception as e:  # torch raises RuntimeError / EOFError / UnpicklingError on damage
            failures.append(f"{path.name}: {_damage(e)}")
            continue
        if failures:
            warnings.warn(f"{failures[0]}; resuming from {path} (one checkpoint interval earlier)",
                          stacklevel=2)
        return state
    raise CheckpointError(f"no readable checkpoint in {ckpt_dir} ({'; '.join(failures)}). The replay and "
                          "metrics are kept: rerun with --restart-from-replay to train a new agent from the "
                          "stored replay, or with --force to start over.")


def _damage(error: Exception) -> str:
    """What is wrong with a checkpoint file, in one line: the error's type and what it means, never
    torch's advice to load with weights_only=False (unsafe for a damaged file or one of unknown origin)."""
    text = str(error)
    if isinstance(error, EOFError):
        return "EOFError: the file is empty or truncated"
    if isinstance(error, zipfile.BadZipFile) or "zip archive" in text or "PytorchStreamReader" in text:
        return f"{type(error).__name__}: the file is truncated or corrupted"
    if "weights_only" in text:
        unsupported = next((line.strip() for line in text.splitlines() if "Unsupported global" in line), None)
        if unsupported:
            return (f"{type(error).__name__}: it holds objects beyond tensors and plain data, which are "
                    f"not loaded ({unsupported[:160]})")
        return f"{type(error).__name__}: the file is corrupted (not a checkpoint torch can read)"
    lines = [line.strip() for line in text.splitlines() if line.strip()]
    return f"{type(error).__name__}: {lines[0][:200] if lines else 'unreadable'}"


def pack_rng(state: dict[str, Any]) -> dict[str, Any]:
    """RNG state in a form torch.load(weights_only=True) accepts (tensors, lists, numbers)."""
    py = state["python"]
    np_state = state["numpy"]
    return {"python": [py[0], list(py[1]), py[2]],
            "numpy": [np_state[0], torch.from_numpy(np_state[1].astype(np.int64)), int(np_state[2]),
                      int(np_state[3]), float(np_state[4])],
            "torch": state["torch"], "cuda": list(state["cuda"])}


def unpack_rng(packed: dict[str, Any]) -> dict[str, Any]:
    py = packed["python"]
    n = packed["numpy"]
    return {"python": (py[0], tuple(py[1]), py[2]),
            "numpy": (n[0], n[1].numpy().astype(np.uint32), n[2], n[3], n[4]),
            "torch": packed["torch"], "cuda": packed["cuda"]}


class MetricsLogger:
    """Appends one JSON object per line to metrics.jsonl (always with `step` in env steps and
    `wall_s`) and mirrors scalars to TensorBoard. `wall_s` continues across resumes.

    The file is append-only. A run resumed from the checkpoint at env step S (`resume_step`)
    repeats the steps after S that were logged before the kill; `resumes.json` records S and the
    line where the resumed run starts, and `read_metrics` drops the superseded rows (TensorBoard
    purges them itself: `purge_step`)."""

    def __init__(self, run_path: str | Path, wall_offset: float = 0.0, tensorboard: bool = True,
                 resume_step: int | None = None):
        self.run_path = Path(run_path)
        self.path = self.run_path / "metrics.jsonl"
        self._start = time.time() - wall_offset
        if resume_step is not None:
            text = self.path.read_text(errors="replace") if self.path.exists() else ""
            if text and not text.endswith("\n"):  # a row cut short: the next one starts on a line of its own
                with open(self.path, "a") as f:
                    f.write("\n")
            lines = len(text.splitlines())
            marks_file = self.run_path / "resumes.json"
            marks = json.loads(marks_file.read_text()) if marks_file.exists() else []
            marks.append({"step": int(resume_step), "line": lines})
            marks_file.write_text(json.dumps(marks))
        self._tb = None
        if tensorboard:
            from torch.utils.tensorboard import SummaryWriter
            purge = None if resume_step is None else int(resume_step) + 1
            self._tb = SummaryWriter(str(run_path), purge_step=purge)

    @property
    def wall_s(self) -> float:
        return time.time() - self._start

    def log(self, step: int, **metrics: float) -> dict[str, Any]:
        row = {"step": int(step), "wall_s": round(self.wall_s, 3)}
        row.update({k: (float(v) if isinstance(v, (int, float, np.floating, np.integer)) else v)
                    for k, v in metrics.items()})
        with open(self.path, "a") as f:
            f.write(json.dumps(row) + "\n")
        if self._tb is not None:
            for k, v in row.items():
                if k != "step" and isinstance(v, float):
                    self._tb.add_scalar(k, v, step)
            self._tb.flush()
        return row

    def close(self) -> None:
        if self._tb is not None:
            self._tb.close()


def read_metrics(run_path: str | Path, raw: bool = False) -> list[dict[str, Any]]:
    """The rows of metrics.jsonl; unless `raw`, without the rows a resume superseded (logged after
    the checkpoint it resumed from, before the kill). Lines that are not JSON rows (a write cut
    short) are skipped with a warning."""
    path = Path(run_path) / "metrics.jsonl"
    if not path.exists():
        return []
    numbered, bad = metrics_rows(path)
    if bad:
        warnings.warn(f"{path}: line{'s' * (len(bad) > 1)} {', '.join(map(str, bad[:5]))}"
                      f"{' ...' if len(bad) > 5 else ''} not a JSON row (a write cut short?); skipped",
                      stacklevel=2)
    marks_file = Path(run_path) / "resumes.json"
    if raw or not marks_file.exists():
        return [row for _, row in numbered]
    marks = json.loads(marks_file.read_text())
    # a row is superseded when a later resume went back to a step before it
    return [row for line, row in numbered
            if not any(line < mark["line"] and row["step"] > mark["step"] for mark in marks)]


def metrics_rows(path: Path) -> tuple[list[tuple[int, dict[str, Any]]], list[int]]:
    """(0-based line index, row) of each JSON row of a metrics.jsonl, and the 1-based numbers of
    the lines that are not JSON rows."""
    rows, bad = [], []
    for index, line in enumerate(path.read_text(errors="replace").splitlines()):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
        except ValueError:
            row = None
        if isinstance(row, dict) and isinstance(row.get("step"), (int, float)):
            rows.append((index, row))
        else:
            bad.append(index + 1)
    return rows, bad
