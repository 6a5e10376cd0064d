import warnings

import numpy as np
import pytest

from latent_ecl.runtime.replay import Replay


def _step(i, shape=(8, 8, 3)):
    rng = np.random.default_rng(i)
    return {"obs": rng.integers(0, 256, shape, dtype=np.uint8), "reward": np.float32(i),
            "is_first": np.bool_(i % 5 == 0)}


def _chunks(directory):
    return sorted(int(p.name[6:14]) for p in directory.glob("chunk_*.npz"))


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


def test_ring_holds_the_newest_steps_and_only_their_chunks(tmp_path):
    r = Replay(20, tmp_path, chunk_size=10)
    for i in range(57):
        r.add(_step(i, (1,)))
    assert r.keys() == ["obs", "reward", "is_first"]
    np.testing.assert_array_equal(r.held()["reward"], np.arange(37, 57))
    assert list(r.held(["reward"])) == ["reward"]
    assert [r.steps_since(s) for s in (0, 37, 50, 57, 100)] == [20, 20, 7, 0, 0]
    # whole chunks of exactly chunk_size steps; the ones that fell out of the ring are deleted
    assert _chunks(tmp_path) == [3, 4]
    with np.load(tmp_path / "chunk_00000004.npz") as f:
        np.testing.assert_array_equal(f["reward"], np.arange(40, 50))


def test_upto_loads_the_steps_an_older_checkpoint_saw_and_drops_the_rest(tmp_path):
    r = Replay(100, tmp_path, chunk_size=10)
    for i in range(37):
        r.add(_step(i, (1,)))
    r.save()
    with pytest.raises(RuntimeError, match="fewer than the 38 its checkpoint expects"):
        Replay(100, tmp_path, chunk_size=10, upto=38)
    assert Replay(100, tmp_path, chunk_size=10, upto=37).total_steps == 37
    cut = Replay(100, tmp_path, chunk_size=10, upto=23)
    assert cut.total_steps == len(cut) == 23
    np.testing.assert_array_equal(cut.held()["reward"], np.arange(23))
    assert _chunks(tmp_path) == [0, 1]
    again = Replay(100, tmp_path, chunk_size=10)  # the cut is persisted
    np.testing.assert_array_equal(again.held()["reward"], np.arange(23))
    assert len(Replay(100, tmp_path, chunk_size=10, upto=0)) == 0
    empty = Replay(100, tmp_path, chunk_size=10)  # a checkpoint from before the first step
    assert empty.total_steps == 0 and _chunks(tmp_path) == []


def test_upto_on_a_wrapped_ring_holds_no_step_after_the_cut(tmp_path):
    """Steps after `upto` loaded from disk may have overwritten ring slots of steps before it."""
    r = Replay(20, tmp_path, chunk_size=10)
    for i in range(57):
        r.add(_step(i, (1,)))
    r.save()
    cut = Replay(20, tmp_path, chunk_size=10, upto=45)
    held = cut.held()["reward"]
    assert cut.total_steps == 45 and 0 < len(held) <= 20
    np.testing.assert_array_equal(held, np.arange(45 - len(held), 45))
    assert cut.sample(200, 1, np.random.default_rng(0))["reward"].max() <= 44
    again = Replay(20, tmp_path, chunk_size=10)
    np.testing.assert_array_equal(again.held()["reward"], np.arange(45 - len(again), 45))


def test_bad_sizes_are_errors_and_capacity_rounds_up_to_whole_chunks(tmp_path):
    for capacity, chunk_size in ((0, 4), (4, 0)):
        with pytest.raises(ValueError, match="must be positive"):
            Replay(capacity, chunk_size=chunk_size)
    assert Replay(1, chunk_size=1).capacity == 1 and Replay(10, chunk_size=4).capacity == 12
    Replay(4, tmp_path / "new" / "replay", chunk_size=2).save()  # makes its parents; nothing to save yet
    r = Replay(10)
    r.add(_step(0, (1,)))
    r.save()  # in memory: nothing to persist
    with pytest.raises(KeyError, match="differ"):
        r.add({"obs": np.zeros(1)})


def test_sampling_draws_every_window_and_exactly_batch_size_by_default():
    r = Replay(100)
    for i in range(4):
        r.add(_step(i, (1,)))
    np.testing.assert_array_equal(r.held()["reward"], np.arange(4))
    batch = r.sample(50, 4, np.random.default_rng(0))["reward"]
    assert batch.shape == (50, 4) and (batch == np.arange(4)).all()  # the only window: all 4 steps
    starts = r.sample(500, 1, np.random.default_rng(0))["reward"]
    assert starts.shape == (500, 1) and set(starts[:, 0]) == {0, 1, 2, 3}
    assert set(r.sample(100, 1, np.random.default_rng(0), since=2)["reward"][:, 0]) == {2, 3}
    with pytest.raises(ValueError, match=r"^replay holds 4 steps, fewer than the window length 5$"):
        r.sample(1, 5, np.random.default_rng(0))
    with pytest.raises(ValueError, match=r"^replay holds 1 steps since step 3, fewer than the window"):
        r.sample(1, 2, np.random.default_rng(0), since=3)


def test_within_episode_with_a_single_valid_window():
    r = Replay(100)
    for i, first in enumerate([True, False, False, False, True]):
        r.add({"reward": np.float32(i), "is_first": np.bool_(first)})
    batch = r.sample(8, 4, np.random.default_rng(0), within_episode=True)["reward"]
    assert batch.shape == (8, 4) and (batch == np.arange(4)).all()
    with pytest.raises(ValueError, match="no episode in the replay is 5 steps long"):
        r.sample(8, 5, np.random.default_rng(0), within_episode=True)


def test_restart_without_open_chunk_or_after_a_chunk_written_past_the_save(tmp_path):
    r = Replay(100, tmp_path / "a", chunk_size=10)
    for i in range(35):
        r.add(_step(i, (1,)))
    # killed before any save(): the full chunks on disk are what is left
    again = Replay(100, tmp_path / "a", chunk_size=10)
    assert again.total_steps == 30
    np.testing.assert_array_equal(again.held()["reward"], np.arange(30))
    # killed after save() and a later full chunk: open.npz says what the checkpoint had
    r.save()
    for i in range(35, 41):
        r.add(_step(i, (1,)))
    again = Replay(100, tmp_path / "a", chunk_size=10)
    assert again.total_steps == 35
    np.testing.assert_array_equal(again.held()["reward"], np.arange(35))
    # a single saved step (no full chunk yet) survives a restart
    one = Replay(100, tmp_path / "b", chunk_size=10)
    one.add(_step(0, (1,)))
    one.save()
    assert Replay(100, tmp_path / "b", chunk_size=10).held()["reward"].tolist() == [0.0]



def test_a_missing_or_unreadable_chunk_loses_its_steps_with_a_warning_and_the_rest_moves_down(tmp_path):
    r = Replay(100, tmp_path, chunk_size=10)
    for i in range(41):
        r.add(_step(i, (1,)))
    (tmp_path / "chunk_00000001.npz").unlink()
    (tmp_path / "chunk_00000002.npz").write_bytes(b"not a zip")
    with pytest.warns(UserWarning) as caught:
        again = Replay(100, tmp_path, chunk_size=10, upto=35)
    messages = [str(w.message) for w in caught]
    assert any("chunk_00000001.npz is missing: replay steps 10-19 (10 steps) lost" in m for m in messages)
    assert any("chunk_00000002.npz is unreadable" in m and "replay steps 20-29" in m for m in messages)
    assert len(again.losses) == 2
    # the steps after the gap close it (the checkpoint's 35 less the 20 lost); the first starts an episode
    held = again.held()
    np.testing.assert_array_equal(held["reward"], [*range(10), 30, 31, 32, 33, 34])
    assert held["is_first"][10] and again.total_steps == 15
    assert (tmp_path / "chunk_00000002.npz.damaged").exists()
    # the repaired replay loads whole, without a warning
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        np.testing.assert_array_equal(Replay(100, tmp_path, chunk_size=10).held()["reward"], held["reward"])


def test_chunk_size_one_and_a_larger_capacity_on_reopen(tmp_path):
    r = Replay(3, tmp_path / "one", chunk_size=1)
    for i in range(5):
        r.add(_step(i, (1,)))
    np.testing.assert_array_equal(Replay(3, tmp_path / "one", chunk_size=1).held()["reward"], [2, 3, 4])
    small = Replay(20, tmp_path / "grow", chunk_size=10)
    for i in range(57):
        small.add(_step(i, (1,)))
    small.save()
    big = Replay(40, tmp_path / "grow", chunk_size=10)  # only chunks 3, 4 and the open one are on disk
    assert len(big) == 27
    np.testing.assert_array_equal(big.held()["reward"], np.arange(30, 57))
    for i in range(57, 80):  # its stale chunks were deleted by the smaller ring already
        big.add(_step(i, (1,)))
    np.testing.assert_array_equal(big.held()["reward"], np.arange(40, 80))
