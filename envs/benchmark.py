"""Env throughput section of scripts/bench.py: `bench_envs(quick) -> dict`.

- env_fps: {id: {"fast": fps, "faithful": fps}} for every pixel env: agent steps per second
  (each = `action_repeat` env steps + one render), 64x64, this process, seeded random actions,
  construction excluded; the best of a few timed blocks (the machine is shared: the fastest block
  is the one least disturbed). An env whose module is not importable reports {"error": ...}.
- compositing_overhead: {dmc task: video_time / noiseless_time - 1}, fast profile; the two envs
  step in alternating blocks in the same run and the ratio is the median over adjacent block
  pairs, so machine load hits both alike.
- replay_bytes_per_frame_uint8: bytes of one 64x64 observation as an env returns it (uint8 RGB).

quick: a few steps, one id per family (cartpole-distractor, one dmc id, robodesk).
"""

from __future__ import annotations

import time

import numpy as np

import envs
from envs.registry import DMC_TASKS

IMAGE_SIZE = 64
PROFILES = ("fast", "faithful")
# agent steps timed per (id, profile): faithful is the slow dm_control-default render
STEPS = {"fast": 400, "faithful": 40}
QUICK_STEPS = {"fast": 30, "faithful": 6}
TIMED_BLOCKS = 4
WARMUP_STEPS = 5
OVERHEAD_BLOCKS, OVERHEAD_BLOCK_STEPS = 10, 50
QUICK_OVERHEAD_BLOCKS, QUICK_OVERHEAD_BLOCK_STEPS = 3, 10


def _family(env_id: str) -> str:
    return "dmc" if env_id.startswith("dmc-") else env_id.split("-")[0]


def bench_ids(quick: bool) -> list[str]:
    """Pixel env ids to time; in quick mode the first id of each family (a `video` one for dmc)."""
    ids = envs.list_envs("pixels")
    if not quick:
        return ids
    chosen: dict[str, str] = {}
    for env_id in sorted(ids, key=lambda i: (not i.endswith("-video"), i)):
        chosen.setdefault(_family(env_id), env_id)
    return sorted(chosen.values())


def _run_steps(env, actions: np.ndarray) -> float:
    """Seconds to take `actions` (resetting at episode ends)."""
    t0 = time.perf_counter()
    for action in actions:
        _, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            env.reset()
    return time.perf_counter() - t0


def _random_actions(env, n: int, seed: int = 0) -> np.ndarray:
    space = env.action_space
    rng = np.random.default_rng(seed)
    return rng.uniform(space.low, space.high, (n,) + space.shape).astype(space.dtype)


def agent_steps_per_s(env_id: str, profile: str, steps: int) -> float:
    """Best-block agent steps/s over `steps` steps split into TIMED_BLOCKS blocks."""
    env = envs.make(env_id, seed=0, image_size=IMAGE_SIZE, render_profile=profile)
    try:
        env.reset()
        _run_steps(env, _random_actions(env, WARMUP_STEPS, seed=1))
        blocks = np.array_split(_random_actions(env, steps), TIMED_BLOCKS)
        return max(len(block) / _run_steps(env, block) for block in blocks)
    finally:
        env.close()


def env_fps(quick: bool) -> dict:
    steps = QUICK_STEPS if quick else STEPS
    out: dict[str, dict] = {}
    for env_id in bench_ids(quick):
        try:
            out[env_id] = {p: round(agent_steps_per_s(env_id, p, steps[p]), 1) for p in PROFILES}
        except ImportError as exc:  # an env module not written yet
            out[env_id] = {"error": f"{type(exc).__name__}: {exc}"}
    return out


def compositing_overhead(task: str, blocks: int, block_steps: int) -> float:
    """video / noiseless time - 1 for one dmc task, fast profile, interleaved blocks."""
    pair = [envs.make(f"dmc-{task}-{variant}", seed=0, image_size=IMAGE_SIZE, render_profile="fast")
            for variant in ("noiseless", "video")]
    try:
        for env in pair:
            env.reset()
            _run_steps(env, _random_actions(env, WARMUP_STEPS, seed=1))
        actions = _random_actions(pair[0], blocks * block_steps)
        times = np.zeros((2, blocks))
        for b in range(blocks):
            chunk = actions[b * block_steps:(b + 1) * block_steps]
            order = (0, 1) if b % 2 == 0 else (1, 0)  # alternate which goes first
            for i in order:
                times[i, b] = _run_steps(pair[i], chunk)
        return float(np.median(times[1] / times[0]) - 1.0)
    finally:
        for env in pair:
            env.close()


def replay_bytes_per_frame_uint8() -> int:
    env = envs.make(f"dmc-{DMC_TASKS[0]}-video", seed=0, image_size=IMAGE_SIZE)
    try:
        obs, _ = env.reset()
        return int(np.ascontiguousarray(obs, dtype=np.uint8).nbytes)
    finally:
        env.close()


def bench_envs(quick: bool) -> dict:
    blocks, block_steps = ((QUICK_OVERHEAD_BLOCKS, QUICK_OVERHEAD_BLOCK_STEPS) if quick
                           else (OVERHEAD_BLOCKS, OVERHEAD_BLOCK_STEPS))
    return {
        "env_fps": env_fps(quick),
        "compositing_overhead": {task: round(compositing_overhead(task, blocks, block_steps), 4)
                                 for task in DMC_TASKS},
        "replay_bytes_per_frame_uint8": replay_bytes_per_frame_uint8(),
    }
