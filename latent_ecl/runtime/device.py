"""The run device: choosing it, setting up its numerics, and counting host syncs.

    device = resolve_device("auto")            # CUDA when there is one, else the CPU
    configure_device(device, deterministic)    # TF32 and cudnn autotuning on CUDA, or exact kernels
    with HostSyncCounter() as syncs:           # what would make the host wait for a GPU
        agent.update(batch)
    syncs.total, syncs.sites

On a GPU the host queues kernels and runs ahead; it waits when Python needs a value the device
computes (`.item()`, `float()`, `bool()` of a tensor, a data-dependent shape as from `nonzero` or
`torch.unique`, a copy to host memory). Each wait drains the queue, so an update that syncs often
runs at the speed of its launches. `HostSyncCounter` finds these calls on ANY device, the CPU
included, so a CPU-only test can hold the update to a budget.
"""

from __future__ import annotations

import os
import traceback
from collections import Counter
from contextlib import contextmanager, nullcontext

import numpy as np
import torch
import torch.nn.functional as F
from torch.overrides import TorchFunctionMode
from torch.utils._python_dispatch import TorchDispatchMode

PRECISIONS = ("fp32", "bf16", "fp16")


def resolve_device(name: str = "auto") -> torch.device:
    """`auto`: CUDA when available, else the CPU; any other name as torch spells it (cuda:1, cpu)."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def configure_device(device: torch.device, deterministic: bool = False, tf32: bool = True) -> None:
    """Process-wide numerics for a run on `device`.

    By default: TF32 matmuls and convolutions on GPUs that have them (Ampere and later: ~8x the
    fp32 matmul rate; a 10-bit mantissa in the products, fp32 accumulation) unless tf32=False, and
    cudnn's autotuner for the fixed training shapes. deterministic=True: torch's deterministic
    algorithms (an op without one raises), exact fp32 products, no autotuner, so a resumed GPU run
    repeats a straight one; on CUDA this also needs CUBLAS_WORKSPACE_CONFIG, set here if unset."""
    if deterministic:
        os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
    torch.use_deterministic_algorithms(deterministic)
    if device.type == "cuda":
        torch.backends.cuda.matmul.allow_tf32 = tf32 and not deterministic
        torch.backends.cudnn.allow_tf32 = tf32 and not deterministic
        torch.backends.cudnn.benchmark = not deterministic
        torch.backends.cudnn.deterministic = deterministic


@contextmanager
def exact_fp32(device: torch.device):
    """Inside: fp32 arithmetic with exact fp32 products, whatever the agent's precision (autocast
    off, TF32 off on CUDA). For ECL's model, masks and objectives: their CMI edges are differences
    of NLLs of ~0.02 nats, below bf16's resolution of an NLL of a few nats. A no-op on a CPU run
    without autocast."""
    autocast = torch.amp.is_autocast_available(device.type) and torch.is_autocast_enabled(device.type)
    if device.type != "cuda" and not autocast:
        yield
        return
    tf32 = torch.backends.cuda.matmul.allow_tf32
    torch.backends.cuda.matmul.allow_tf32 = False
    try:
        with torch.autocast(device.type, enabled=False):
            yield
    finally:
        torch.backends.cuda.matmul.allow_tf32 = tf32


class Precision:
    """The arithmetic of a pixel agent's world model and actor-critics (`train.precision`):

        fp32  plain fp32 (TF32 products on GPUs that have them; see `configure_device`)
        bf16  autocast to bfloat16: matmuls and convolutions in bf16, reductions, norms and losses
              in fp32 (torch's autocast lists); fp32's range, so no loss scaling
        fp16  autocast to float16 with loss scaling (`torch.amp.GradScaler`): a step whose
              gradients overflowed is skipped and the scale lowered

    Parameters and optimiser states stay fp32. Use: `with p.autocast(): loss = ...`, then
    `p.backward(loss)`, `p.step(opt, params, clip)` per optimiser, `p.update()` once per update."""

    def __init__(self, name: str, device: torch.device):
        if name not in PRECISIONS:
            raise ValueError(f"unknown precision {name!r}; valid: {', '.join(PRECISIONS)}")
        self.name, self.device = name, torch.device(device)
        self.dtype = {"fp32": torch.float32, "bf16": torch.bfloat16, "fp16": torch.float16}[name]
        self.scaler = torch.amp.GradScaler(self.device.type) if name == "fp16" else None

    def autocast(self):
        if self.name == "fp32":
            return nullcontext()
        return torch.autocast(self.device.type, dtype=self.dtype)

    def backward(self, loss: torch.Tensor) -> None:
        (loss if self.scaler is None else self.scaler.scale(loss)).backward()

    def step(self, optimizer: torch.optim.Optimizer, params, max_norm: float) -> torch.Tensor:
        """Clip the (unscaled) gradients of `params` to `max_norm`, step; -> their norm before clipping."""
        if self.scaler is None:
            norm = torch.nn.utils.clip_grad_norm_(params, max_norm)
            optimizer.step()
            return norm
        self.scaler.unscale_(optimizer)
        norm = torch.nn.utils.clip_grad_norm_(params, max_norm)
        self.scaler.step(optimizer)
        return norm

    def update(self) -> None:
        if self.scaler is not None:
            self.scaler.update()

    def state_dict(self) -> dict:
        return {} if self.scaler is None else self.scaler.state_dict()

    def load_state_dict(self, state: dict) -> None:
        if self.scaler is not None and state:
            self.scaler.load_state_dict(state)


def adam(params, lr: float, eps: float, device: torch.device) -> torch.optim.Adam:
    """Adam; on CUDA the fused kernel (one launch for every parameter, and fp16's loss scaling
    without reading the overflow flag back to the host)."""
    return torch.optim.Adam(params, lr, eps=eps, fused=True if torch.device(device).type == "cuda" else None)


def to_device(array, device: torch.device, dtype: torch.dtype | None = None) -> torch.Tensor:
    """A host array (numpy or a CPU tensor) on `device`, cast to `dtype` on the host first. To a
    GPU it goes through pinned memory without blocking the host: the copy queues behind the
    kernels already queued, and the host runs on (a copy from pageable memory waits for them)."""
    t = array if isinstance(array, torch.Tensor) else torch.from_numpy(np.ascontiguousarray(array))
    if dtype is not None:
        t = t.to(dtype)
    if device.type == "cuda":
        return t.pin_memory().to(device, non_blocking=True)
    return t.to(device)


def host_means(values: dict[str, list]) -> dict[str, float]:
    """The mean of each list of metric values (0-d tensors, on any device, or numbers), with ONE
    copy to the host for all the tensors: what the run loop logs every `log_every` env steps."""
    out, keys, means = {}, [], []
    for key, vs in values.items():
        if vs and all(isinstance(v, torch.Tensor) for v in vs):
            keys.append(key)
            means.append(torch.stack([v.detach().reshape(()).double() for v in vs]).mean())
        else:
            out[key] = float(np.mean([float(v) for v in vs]))
    if means:
        device = means[0].device
        out.update(zip(keys, torch.stack([m.to(device) for m in means]).cpu().tolist()))
    return {key: out[key] for key in values}


# ops whose result the host must wait for: a scalar read, or an output shape that depends on data
_SYNC_OPS = {"_local_scalar_dense", "nonzero", "_unique", "_unique2", "unique_dim", "unique_consecutive",
             "masked_select", "equal"}
_REPEATS_BY_TENSOR = (torch.ops.aten.repeat_interleave.Tensor, torch.ops.aten.repeat_interleave.self_Tensor)
# tensors made from host data on the device: a blocking copy there (pinned memory does not block: `to_device`)
_UPLOADS = (torch.tensor, torch.as_tensor, torch.Tensor.new_tensor)
_TORCH_DIR = os.path.dirname(torch.__file__)
_OPTIM_DIR = os.path.join(_TORCH_DIR, "optim")


def _bool_index(indices) -> bool:
    return any(isinstance(i, torch.Tensor) and i.dtype in (torch.bool, torch.uint8) for i in indices or ())


class _Dispatch(TorchDispatchMode):
    def __init__(self, owner: HostSyncCounter):
        super().__init__()
        self.owner = owner

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        name = func._schema.name.split("::")[-1]
        if name in _SYNC_OPS:
            self.owner._record(name)
        elif name in ("index", "index_put", "index_put_") and _bool_index(args[1] if len(args) > 1 else None):
            self.owner._record(f"{name} by a bool mask")
        elif func in _REPEATS_BY_TENSOR and kwargs.get("output_size") is None:
            self.owner._record("repeat_interleave without output_size")
        return func(*args, **kwargs)


class _Function(TorchFunctionMode):
    def __init__(self, owner: HostSyncCounter):
        super().__init__()
        self.owner = owner

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        if func is F.one_hot:
            classes = args[1] if len(args) > 1 else kwargs.get("num_classes", -1)
            if classes == -1:
                self.owner._record("one_hot without num_classes")
            # the CPU kernel range-checks its input with two scalar reads that CUDA's skips
            self.owner._quiet += 1
            try:
                return func(*args, **kwargs)
            finally:
                self.owner._quiet -= 1
        if func in (torch.Tensor.numpy, torch.Tensor.tolist):
            self.owner._record(func.__name__)
        elif func in _UPLOADS and not isinstance(args[0] if args else kwargs.get("data"), torch.Tensor) \
                and (kwargs.get("device") is not None or func is torch.Tensor.new_tensor):
            self.owner._record(f"{func.__name__}(host data, device=...)")
        return func(*args, **kwargs)


class HostSyncCounter:
    """Counts the calls that make the host wait for the device on a GPU, on any device.

    Counted: scalar reads (`.item()`, `float()`, `int()`, `bool()` of a tensor: `_local_scalar_dense`),
    data-dependent shapes (`nonzero`, indexing by a bool mask, `torch.unique`, `masked_select`,
    `repeat_interleave` without `output_size`, `F.one_hot` without `num_classes`), `torch.equal`,
    host reads of tensor data (`.numpy()`, `.tolist()`) and tensors made from Python or NumPy data
    on a device (`torch.tensor(..., device=...)`, `torch.as_tensor(..., device=...)`,
    `.new_tensor(...)`: on a GPU a blocking copy, which waits for the queue; batches go through
    pinned memory instead, `to_device`). Calls made inside
    `torch.optim` are not counted (the CPU optimisers read their step counters; on CUDA those stay
    on the host).
    `counts` maps what to how often, `sites` lists (what, where) in call order."""

    def __init__(self):
        self.counts: Counter[str] = Counter()
        self.sites: list[tuple[str, str]] = []
        self._quiet = 0
        self._modes = (_Function(self), _Dispatch(self))

    @property
    def total(self) -> int:
        return sum(self.counts.values())

    def _record(self, what: str) -> None:
        if self._quiet:
            return
        stack = traceback.extract_stack()
        if any(frame.filename.startswith(_OPTIM_DIR) for frame in stack):
            return
        here = os.path.abspath(__file__)
        site = next((f"{os.path.relpath(f.filename)}:{f.lineno} ({f.name})" for f in reversed(stack)
                     if not f.filename.startswith(_TORCH_DIR) and os.path.abspath(f.filename) != here),
                    "?")
        self.counts[what] += 1
        self.sites.append((what, site))

    def report(self) -> str:
        """One line per call site: count, what, where."""
        lines = Counter(self.sites)
        return "\n".join(f"{n:4d}  {what:<36} {site}" for (what, site), n in lines.most_common())

    def __enter__(self) -> HostSyncCounter:
        for mode in self._modes:
            mode.__enter__()
        return self

    def __exit__(self, *exc) -> None:
        for mode in reversed(self._modes):
            mode.__exit__(*exc)


__all__ = ["PRECISIONS", "HostSyncCounter", "Precision", "adam", "configure_device", "exact_fp32",
           "host_means", "resolve_device", "to_device"]
