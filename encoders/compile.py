"""`torch.compile` for the fixed-shape training paths, falling back to eager where it cannot compile.

The pixel update is bound by the number of small ops, not by arithmetic: the RSSM filter steps T
times over a few rows, and each step is ~30 ops. Inductor fuses the whole unrolled sequence, which
measured 1.6-1.9x faster for the world-model step on this 2-core CPU. Shapes are static (one
compile per training batch shape), so use it only where the shapes do not change between calls.

The first compile of a configuration takes minutes on CPU. Inductor keeps the result in its on-disk
cache (`TORCHINDUCTOR_CACHE_DIR`, by default /tmp/torchinductor_$USER), so a resumed or repeated run
loads it in under a minute. On CUDA the same code compiles to Triton kernels.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable

import torch


def is_compile_failure(error: BaseException) -> bool:
    """Whether `error` is torch.compile failing to compile (dynamo cannot trace the function, the
    backend or its C++/Triton toolchain fails), not the function failing at run time: an
    out-of-memory (even one raised while compiling, e.g. by autotuning) or any other error of the
    computation itself is not."""
    from torch._dynamo.exc import TorchDynamoException
    from torch._inductor import exc as inductor

    seen, chain = set(), [error]
    while chain:  # an OOM anywhere in the chain (cause, context, the backend's inner error) is an OOM
        e = chain.pop()
        if e is None or id(e) in seen:
            continue
        seen.add(id(e))
        if isinstance(e, torch.OutOfMemoryError):
            return False
        chain += [e.__cause__, e.__context__, getattr(e, "inner_exception", None)]
    compile_errors = (TorchDynamoException, inductor.OperatorIssue, inductor.InvalidCxxCompiler,
                      inductor.CppCompileError, inductor.CppWrapperCodegenError,
                      inductor.SubgraphLoweringException)
    return isinstance(error, compile_errors)


class Compiled:
    """`fn` compiled (inductor, static shapes) from its second call on: the first runs eagerly, which
    fills the model's index caches (compiled code would trace their construction as graph breaks).
    If compiling fails (no C++ toolchain, an op inductor cannot handle: `is_compile_failure`), one
    warning, then `fn` runs eagerly from then on. Any other error, e.g. a GPU out of memory, is
    raised as it is: a run never goes on eagerly at a fraction of its speed because of it."""

    def __init__(self, fn: Callable, name: str):
        self.fn, self.name = fn, name
        self.compiled = torch.compile(fn, dynamic=False)
        self.calls = 0
        self.failed = False

    def __call__(self, *args, **kwargs):
        self.calls += 1
        if self.calls > 1 and not self.failed:
            try:
                return self.compiled(*args, **kwargs)
            except Exception as error:
                if not is_compile_failure(error):
                    raise
                self.failed = True
                warnings.warn(f"torch.compile of {self.name} failed ({type(error).__name__}: {error}); "
                              "running it eagerly", RuntimeWarning, stacklevel=2)
        return self.fn(*args, **kwargs)
