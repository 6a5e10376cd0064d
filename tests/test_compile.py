"""`train.compile`: the compiled training paths, their eager fallback, and the same learning."""

import warnings

import pytest
import torch

from encoders.compile import Compiled
from latent_ecl.bench.pixels import _agent, preset_batch


def test_compiled_runs_eagerly_first_then_compiled_and_falls_back_once_on_failure():
    calls = []

    def fn(x):
        calls.append("eager")
        return x + 1

    def broken(x):
        calls.append("compiled")
        raise RuntimeError("no C++ compiler")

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


def test_compiled_raises_the_functions_own_error():
    def fn(x):
        raise ValueError("bad input")

    wrapped = Compiled(fn, "fn")
    wrapped.calls = 1  # past the eager first call

    def compiled(x):
        raise ValueError("bad input")

    wrapped.compiled = compiled
    with pytest.warns(RuntimeWarning), pytest.raises(ValueError, match="bad input"):
        wrapped(0)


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
            runs.append([agent.update(batch) for _ in range(20)])
    finally:
        inductor.fallback_random = old
    assert not fast.world_model.compiled_filter.failed and not fast.actor_critic.compiled_imagine.failed
    for key in ("wm/loss", "ac/actor_loss", "ac/critic_loss"):
        assert [r[key] for r in runs[1]] == pytest.approx([r[key] for r in runs[0]], rel=1e-3, abs=1e-5), key
    assert runs[1][-1]["wm/loss"] < runs[1][0]["wm/loss"]
