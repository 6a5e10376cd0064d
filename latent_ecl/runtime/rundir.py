"""Run directories: config, metrics (JSONL + TensorBoard), atomic checkpoints, RNG state.

Layout of a run dir:
    config.yaml  metrics.jsonl  events.*(TensorBoard)  ckpt/latest.pt  ckpt/previous.pt  replay/  videos/
Rerunning on an existing dir resumes; a different config is refused unless `force=True`.
Checkpoints are written to a temp file, fsynced and renamed; the one before stays as
`previous.pt`, so an unreadable `latest.pt` costs one checkpoint interval, not the run.
Checkpoints load with `torch.load(weights_only=True)`: tensors, lists, numbers and strings only.
"""

from __future__ import annotations

import json
import os
import random
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch
import yaml

from latent_ecl.errors import CheckpointError, ConfigMismatchError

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
        stored = self.check_config(config, force)
        if stored is not None:
            added = _new_keys(stored, config)
            if added:  # a key added to the schema since, with a default that keeps the old behaviour
                warnings.warn(f"{self.path / 'config.yaml'} predates the config keys {', '.join(added[:8])}; "
                              "the resumed run takes their current values", stacklevel=2)
        self.path.mkdir(parents=True, exist_ok=True)
        for sub in ("ckpt", "replay", "videos"):
            (self.path / sub).mkdir(exist_ok=True)
        (self.path / "config.yaml").write_text(yaml.safe_dump(config, sort_keys=False))
        return self

    @property
    def resumed(self) -> bool:
        return self.ckpt_path.exists() or self.previous_path.exists()

    def save_checkpoint(self, state: dict[str, Any]) -> None:
        """Atomic: write a temp file, fsync, keep the current one as previous.pt, rename."""
        tmp = self.ckpt_path.with_suffix(".pt.tmp")
        with open(tmp, "wb") as f:
            torch.save(state, f)
            f.flush()
            os.fsync(f.fileno())
        if self.ckpt_path.exists():
            os.replace(self.ckpt_path, self.previous_path)
        os.replace(tmp, self.ckpt_path)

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
            failures.append(f"{path.name}: {type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}")
            continue
        if failures:
            warnings.warn(f"{failures[0]}; resuming from {path} (one checkpoint interval earlier)",
                          stacklevel=2)
        return state
    raise CheckpointError(f"no readable checkpoint in {ckpt_dir} ({'; '.join(failures)}). "
                          "Delete the run dir to start over, or use another --logdir.")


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
            lines = len(self.path.read_text().splitlines()) if self.path.exists() else 0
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
    the checkpoint it resumed from, before the kill)."""
    path = Path(run_path) / "metrics.jsonl"
    if not path.exists():
        return []
    rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    marks_file = Path(run_path) / "resumes.json"
    if raw or not marks_file.exists():
        return rows
    keep = [True] * len(rows)
    for mark in json.loads(marks_file.read_text()):
        for i in range(min(mark["line"], len(rows))):
            if rows[i]["step"] > mark["step"]:
                keep[i] = False
    return [r for r, k in zip(rows, keep) if k]
