"""Pixel benchmarks: replay footprint on the real Replay, update-time section shape."""

import torch

from latent_ecl.bench.pixels import (
    _agent,
    _profile_table,
    bench_replay,
    bench_update,
    bench_update_bound,
    bench_update_profile,
    bench_update_shape,
    heavy_calls,
    preset_batch,
)


def test_replay_stores_frames_at_the_uint8_limit():
    out = bench_replay(quick=True)
    assert out["replay_detail"]["frame_bytes"] == 64 * 64 * 3
    assert out["replay_bytes_per_frame"] <= 64 * 64 * 3 + 64


def test_update_section_compares_equal_latent_sizes():
    out = bench_update(quick=True)["update_s"]
    assert all(out[name] > 0 for name in ("dreamer", "ifactor", "ecl", "ecl_step2"))
    # timings on a shared CPU cannot be compared in a test; the FLOP counts are deterministic
    flops = out["gflop_per_update"]
    assert flops["ifactor"] < flops["dreamer"]  # four blocks: block-diagonal GRU, fewer FLOPs
    assert flops["ecl"] > flops["ifactor"]  # ECL's pieces come on top of IFactor's update
    assert flops["ecl_step2"] > flops["ifactor"]
    sizes = {}
    for name in ("dreamer", "ifactor"):  # equal total latent size: the sizes are split over the blocks
        agent, _ = _agent(name, "tiny", torch.device("cpu"))
        rssm = agent.world_model.rssm
        sizes[name] = (rssm.deter_dim, rssm.num_vars, rssm.hidden_dim)
    assert sizes["dreamer"] == sizes["ifactor"]


def test_update_profile_names_the_ops_and_the_share_of_peak():
    out = bench_update_profile(quick=True)["update_profile"]
    assert out["peak_gflops"] > 0
    for name in ("dreamer", "ifactor"):
        row = out[name]
        assert row["gflop_per_update"] > 0 and row["update_s"] > 0
        assert row["achieved_gflops"] == row["gflop_per_update"] / row["update_s"]
        ops = [op["op"] for op in row["top_ops"]]
        assert any("mm" in op or "conv" in op for op in ops), ops  # matmuls / convs show up in the table
        shares = [op["share"] for op in row["top_ops"]]
        assert shares == sorted(shares, reverse=True) and sum(shares) <= 1.0 + 1e-6


def test_update_shape_section_keeps_the_rows_and_halves_the_window():
    out = bench_update_shape(quick=True)["update_s_shape"]
    (B, T), (B2, T2) = out["shapes"]["preset"], out["shapes"]["wide"]
    assert (B2, T2) == (2 * B, T // 2) and T2 >= 2
    assert all(out[f"{name}_{label}"] > 0 for name in ("dreamer", "ifactor") for label in ("preset", "wide"))
    flops = out["gflop_per_update"]
    for name in ("dreamer", "ifactor"):  # the same rows: the convolutions' and the filter's work is equal
        assert abs(flops[f"{name}_wide"] / flops[f"{name}_preset"] - 1) < 0.05, flops


def test_update_bound_replays_every_matmul_the_update_runs():
    out = bench_update_bound(quick=True)["update_bound"]
    for name in ("dreamer", "ifactor"):
        row = out[name]
        assert row["heavy_only_s"] > 0
        assert row["max_speedup_if_rest_free"] == row["update_s"] / row["heavy_only_s"]
        # the recorder sees the same matmul calls as the profiler does in one update
        agent, cfg = _agent(name, "tiny", torch.device("cpu"))
        batch = preset_batch(cfg, torch.device("cpu"))
        def update(a=agent, b=batch):
            a.update(b)
        ops = {op["op"]: op["calls"] for op in _profile_table(update, 200)}
        recorded = {}
        for (func, _, _), n in heavy_calls(update).items():
            recorded[func.__name__.split(".")[0]] = recorded.get(func.__name__.split(".")[0], 0) + n
        assert recorded["mm"] == ops["aten::mm"] and recorded["addmm"] == ops["aten::addmm"]
