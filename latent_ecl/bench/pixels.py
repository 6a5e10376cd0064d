"""Benchmarks of the pixel agents for scripts/bench.py.

- `bench_update`: seconds per full agent update (world model + actor-critic) of `dreamer` and
  `ifactor` at EQUAL total latent size (the same deter/stoch/hidden totals, split over four blocks
  for ifactor) and the same batch; `world_model_only` times the world-model step alone. The agents
  alternate and the best of the repeats is reported (other processes only add time), so
  shared-machine noise hits both alike.
- `bench_replay`: bytes per stored 64x64 RGB step of the real `Replay`, on disk (chunk files,
  every key included) and in memory.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from latent_ecl.agents.pixel import PixelAgent, batch_to_torch
from latent_ecl.agents.registry import resolve
from latent_ecl.runtime.replay import Replay


def _random_batch(rng, B, T, S, A) -> dict[str, np.ndarray]:
    first = np.zeros((B, T), bool)
    first[:, 0] = True
    return {"obs": rng.integers(0, 256, (B, T, S, S, 3), dtype=np.uint8),
            "action": rng.uniform(-1, 1, (B, T, A)).astype(np.float32),
            "reward": rng.random((B, T)).astype(np.float32), "is_first": first,
            "is_terminal": np.zeros((B, T), bool)}


def bench_update(quick: bool = False) -> dict:
    preset = "tiny" if quick else "cpu"
    reps, warmup = (5, 1) if quick else (7, 2)
    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    agents, batch = {}, None
    for name in ("dreamer", "ifactor"):
        cfg = resolve(name, "pixels").config("cartpole-distractor", preset, ["device=" + device.type])
        size = int(cfg.env.get("image_size", 64))
        torch.manual_seed(0)
        agents[name] = PixelAgent(cfg, size, 1, device)
        if batch is None:
            batch = batch_to_torch(_random_batch(np.random.default_rng(0), cfg.train.batch_size,
                                                 cfg.train.batch_length, size, 1), device)
            shape = {"batch": [cfg.train.batch_size, cfg.train.batch_length], "image_size": size}
    m = agents["dreamer"].world_model.cfg
    times = {(name, policy): [] for name in agents for policy in (True, False)}
    for i in range(warmup + reps):
        for (name, policy), bucket in times.items():
            if device.type == "cuda":
                torch.cuda.synchronize()
            t0 = time.perf_counter()
            agents[name].update(batch, train_policy=policy)
            if device.type == "cuda":
                torch.cuda.synchronize()
            if i >= warmup:
                bucket.append(time.perf_counter() - t0)
    # best of the interleaved repeats: other processes on a shared CPU only ever add time
    best = {key: float(np.min(v)) for key, v in times.items()}
    wm = {"dreamer": best["dreamer", False], "ifactor": best["ifactor", False]}
    return {"update_s": {"dreamer": best["dreamer", True], "ifactor": best["ifactor", True],
                         "ratio_ifactor_dreamer": best["ifactor", True] / best["dreamer", True],
                         "world_model_only": {**wm, "ratio_ifactor_dreamer": wm["ifactor"] / wm["dreamer"]},
                         "preset": preset, "device": device.type, "threads": torch.get_num_threads(),
                         "total_latent": {"deter": m.deter, "stoch": m.stoch, "classes": m.classes},
                         **shape}}


def bench_replay(quick: bool = False) -> dict:
    steps, chunk, size = (600, 256, 64) if quick else (5000, 1024, 64)
    rng = np.random.default_rng(0)
    with tempfile.TemporaryDirectory() as tmp:
        replay = Replay(steps, Path(tmp), chunk_size=chunk)
        for i in range(steps):
            replay.add({"obs": rng.integers(0, 256, (size, size, 3), dtype=np.uint8),
                        "action": rng.uniform(-1, 1, 1).astype(np.float32),
                        "reward": np.float32(rng.random()), "is_first": np.bool_(i % 500 == 0),
                        "is_terminal": np.bool_(False)})
        replay.save()
        disk = sum(p.stat().st_size for p in Path(tmp).glob("*.npz"))
        memory = sum(replay.nbytes_per_step(k) for k in replay.keys())
        frame = replay.nbytes_per_step("obs")
        reloaded = Replay(steps, Path(tmp), chunk_size=chunk)
        assert reloaded.total_steps == steps
    return {"replay_bytes_per_frame": disk / steps,
            "replay_detail": {"disk_bytes_per_step": disk / steps, "memory_bytes_per_step": memory,
                              "frame_bytes": frame, "image_size": size, "steps": steps,
                              "limit": size * size * 3 + 64}}
