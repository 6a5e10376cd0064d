"""`train.compile`: the compiled training paths, their eager fallback, and the same learning."""

import warnings

import pytest
import torch
from torch._dynamo.exc import BackendCompilerFailed, Unsupported
from torch._inductor.exc import InvalidCxxCompiler

from encoders.compile import Compiled, is_compile_failure
from latent_ecl.bench.pixels import _agent, preset_batch


def test_compiled_runs_eagerly_first_then_compiled_and_falls_back_once_on_failure():
    calls = []

    def fn(x):
        calls.append("eager")
        return x + 1

    def broken(x):
        calls.append("compiled")
        raise InvalidCxxCompiler("no C++ compiler")

    wrapped = Compiled(fn, "the test fn")
    wrapped.compiled = broken
    assert wrapped(1) == 2 and calls == ["eager"]  # the first call fills caches eagerly
    with pytest.warns(RuntimeWarning, match="torch.compile of the test fn failed.*no C\\+\\+ compiler"):
        assert wrapped(2) == 3
    assert calls == ["eager", "compiled", "eager"] and wrapped.failed
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no second warning, and the compiled path is not tried again
        assert wrapped(3) == 4
    assert calls == ["eager", "compiled", "eager", "eager"]


def _past_the_first_call(compiled):
    wrapped = Compiled(lambda x: x, "fn")
    wrapped.calls, wrapped.compiled = 1, compiled
    return wrapped


@pytest.mark.parametrize("error", [ValueError("bad input"), RuntimeError("shape mismatch"),
                                   torch.OutOfMemoryError("CUDA out of memory")])
def test_an_error_of_the_compiled_function_at_run_time_is_raised_and_keeps_it_compiled(error):
    calls = []

    def compiled(x):
        calls.append(x)
        if x == 0:
            raise error
        return x

    wrapped = _past_the_first_call(compiled)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no fallback warning
        with pytest.raises(type(error), match=str(error)):
            wrapped(0)
    assert not wrapped.failed
    assert wrapped(5) == 5 and calls == [0, 5]  # the next call runs compiled again


def test_an_out_of_memory_while_compiling_is_raised_not_taken_for_a_compile_failure():
    def compiled(x):
        try:
            raise torch.OutOfMemoryError("CUDA out of memory (autotuning)")
        except torch.OutOfMemoryError as oom:
            raise BackendCompilerFailed(compiled, oom, None) from oom

    wrapped = _past_the_first_call(compiled)
    with pytest.raises(BackendCompilerFailed):
        wrapped(0)
    assert not wrapped.failed


@pytest.mark.parametrize("error", [Unsupported("graph break in an op"), InvalidCxxCompiler(),
                                   BackendCompilerFailed(None, RuntimeError("lowering"), None)])
def test_compile_failures_are_told_from_run_time_errors(error):
    assert is_compile_failure(error)
    assert not is_compile_failure(RuntimeError("CUDA error: an illegal memory access"))
    assert not is_compile_failure(torch.OutOfMemoryError("CUDA out of memory"))


@pytest.mark.parametrize("agent", ["ifactor", "ecl"])
def test_the_switch_compiles_the_update_paths_only(agent):
    on, _ = _agent(agent, "tiny", torch.device("cpu"), ["train.compile=true"])
    off, _ = _agent(agent, "tiny", torch.device("cpu"))
    policies = [on.actor_critic] + ([on.explorer] if agent == "ecl" else [])
    assert isinstance(on.world_model.compiled_filter, Compiled)
    assert all(isinstance(p.compiled_imagine, Compiled) for p in policies)
    assert off.world_model.compiled_filter is None and off.actor_critic.compiled_imagine is None
    # acting and evaluation keep the eager filter (their shapes vary)
    assert on.world_model.observe.__func__ is off.world_model.observe.__func__


@pytest.mark.compile
def test_compiled_updates_learn_as_the_eager_ones():
    import torch._inductor.config as inductor

    over = ["train.batch_length=4", "actor_critic.horizon=3"]
    eager, cfg = _agent("ifactor", "tiny", torch.device("cpu"), over)
    fast, _ = _agent("ifactor", "tiny", torch.device("cpu"), over + ["train.compile=true"])
    batch = preset_batch(cfg, torch.device("cpu"))
    runs = []
    old = inductor.fallback_random
    inductor.fallback_random = True  # the compiled code draws the same random numbers as eager
    try:
        for agent in (eager, fast):
            torch.manual_seed(1)
            runs.append([{k: float(v) for k, v in agent.update(batch).items()} for _ in range(20)])
    finally:
        inductor.fallback_random = old
    assert not fast.world_model.compiled_filter.failed and not fast.actor_critic.compiled_imagine.failed
    for key in ("wm/loss", "ac/actor_loss", "ac/critic_loss"):
        assert [r[key] for r in runs[1]] == pytest.approx([r[key] for r in runs[0]], rel=1e-3, abs=1e-5), key
    assert runs[1][-1]["wm/loss"] < runs[1][0]["wm/loss"]
