"""Pixel benchmarks: replay footprint on the real Replay, update-time section shape."""

from latent_ecl.bench.pixels import bench_replay, bench_update


def test_replay_stores_frames_at_the_uint8_limit():
    out = bench_replay(quick=True)
    assert out["replay_detail"]["frame_bytes"] == 64 * 64 * 3
    assert out["replay_bytes_per_frame"] <= 64 * 64 * 3 + 64


def test_update_section_compares_equal_latent_sizes():
    out = bench_update(quick=True)["update_s"]
    assert out["dreamer"] > 0 and out["ifactor"] > 0
    assert abs(out["ratio_ifactor_dreamer"] - out["ifactor"] / out["dreamer"]) < 1e-9
    # a loose bound only (shared CPUs are noisy); scripts/bench.py reports the measured ratio
    assert out["ratio_ifactor_dreamer"] < 2.0
