import numpy as np
import pytest

from latent_ecl.runtime.replay import Replay


def _step(i, shape=(8, 8, 3)):
    rng = np.random.default_rng(i)
    return {"obs": rng.integers(0, 256, shape, dtype=np.uint8), "reward": np.float32(i),
            "is_first": np.bool_(i % 5 == 0)}


def test_uint8_roundtrip_exact_across_restart(tmp_path):
    r = Replay(100, tmp_path, chunk_size=16)
    frames = [_step(i) for i in range(37)]
    for s in frames:
        r.add(s)
    r.save()
    again = Replay(100, tmp_path, chunk_size=16)
    assert len(again) == 37 and again.total_steps == 37
    assert again.nbytes_per_step("obs") == 8 * 8 * 3
    batch = again.sample(64, 1, np.random.default_rng(0))
    assert batch["obs"].dtype == np.uint8
    for obs, reward in zip(batch["obs"][:, 0], batch["reward"][:, 0]):
        np.testing.assert_array_equal(obs, frames[int(reward)]["obs"])


def test_capacity_bounds_memory_and_disk(tmp_path):
    r = Replay(40, tmp_path, chunk_size=10)
    for i in range(135):
        r.add(_step(i, (2,)))
    assert len(r) == 40
    rewards = r.sample(500, 1, np.random.default_rng(1))["reward"]
    assert rewards.min() >= 135 - 40 and rewards.max() <= 134
    assert len(list(tmp_path.glob("chunk_*.npz"))) <= 40 // 10 + 1
    r.save()
    reloaded = Replay(40, tmp_path, chunk_size=10)
    assert len(reloaded) == 40
    rewards = reloaded.sample(500, 1, np.random.default_rng(2))["reward"]
    assert rewards.min() >= 95 and rewards.max() <= 134


def test_windows_are_contiguous_and_respect_episodes():
    r = Replay(1000)
    for i in range(200):
        r.add(_step(i, (1,)))
    batch = r.sample(256, 4, np.random.default_rng(0), within_episode=True)
    assert np.all(np.diff(batch["reward"], axis=1) == 1)
    assert not batch["is_first"][:, 1:].any()
    crossing = r.sample(2048, 4, np.random.default_rng(0))
    assert crossing["is_first"][:, 1:].any()  # plain windows may cross episodes


def test_errors():
    r = Replay(10)
    r.add(_step(0, (1,)))
    with pytest.raises(ValueError, match="fewer than"):
        r.sample(1, 5, np.random.default_rng(0))
    with pytest.raises(KeyError):
        r.add({"obs": np.zeros(1)})


def test_sampling_without_replacement_gives_distinct_windows_capped_at_what_exists():
    r = Replay(1000)
    for i in range(200):
        r.add(_step(i, (1,)))
    for within in (False, True):
        few = r.sample(50, 2, np.random.default_rng(0), within_episode=within, replace=False)["reward"]
        assert len(np.unique(few[:, 0])) == 50
        every = r.sample(10_000, 2, np.random.default_rng(0), within_episode=within, replace=False)["reward"]
        starts = np.unique(every[:, 0])
        assert len(starts) == len(every) <= 199  # each window once, never more than there are
        if within:
            assert not r.sample(10_000, 2, np.random.default_rng(0), True, False)["is_first"][:, 1:].any()
