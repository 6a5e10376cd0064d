"""Env benchmark section (envs/benchmark.py): structure and honesty of the numbers."""

import math

import envs
from envs import benchmark
from envs.registry import DMC_TASKS, EnvSpec


def test_quick_ids_are_one_per_family():
    ids = benchmark.bench_ids(quick=True)
    families = [benchmark._family(i) for i in ids]
    assert len(families) == len(set(families))
    assert set(families) == {benchmark._family(i) for i in envs.list_envs("pixels")}
    assert any(i.startswith("dmc-") and i.endswith("-video") for i in ids)
    assert benchmark.bench_ids(quick=False) == envs.list_envs("pixels")


def test_bench_envs_quick(monkeypatch):
    # an env whose module is not written reports an error instead of a number
    monkeypatch.setitem(envs.registry._REGISTRY, "zz-missing",
                        EnvSpec("zz-missing", "pixels", "envs.not_written_yet:Env"))
    out = benchmark.bench_envs(quick=True)
    assert set(out) == {"env_fps", "compositing_overhead", "replay_bytes_per_frame_uint8"}
    assert set(out["env_fps"]) == set(benchmark.bench_ids(quick=True))
    assert "not_written_yet" in out["env_fps"]["zz-missing"]["error"]
    for env_id, fps in out["env_fps"].items():
        if env_id != "zz-missing":
            assert set(fps) == {"fast", "faithful"}
            assert all(math.isfinite(v) and v > 0 for v in fps.values()), (env_id, fps)
    assert set(out["compositing_overhead"]) == set(DMC_TASKS)
    assert all(-1 < v < 5 for v in out["compositing_overhead"].values())
    assert out["replay_bytes_per_frame_uint8"] == 64 * 64 * 3
