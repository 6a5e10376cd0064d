"""Benchmarks of the pixel agents for scripts/bench.py.

- `bench_update`: seconds per full agent update (world model + actor-critic) of `dreamer`,
  `ifactor` and the pixel `ecl` agent at EQUAL total latent size (the same deter/stoch/hidden
  totals, split over four blocks for ifactor and ecl) and the same batch; `world_model_only` times
  the world-model step alone; `ratio_ecl_ifactor` is the ECL update (world model, ECL's model,
  mask statistics and reward model, the task actor-critic with the curiosity bonus) over the
  IFactor update. The agents alternate and the best of the repeats is reported (other processes
  only add time), so shared-machine noise hits all alike.
- `bench_ecl_scaling`: the ECL update against the number of latent variables.
- `bench_update_profile`: where one update's time goes: a torch.profiler table of the top ops by
  self-CPU time per pixel agent, FLOPs per update, achieved GFLOP/s and its share of the matmul
  peak measured in the same run (fp32 1024^2, and 128x512x768, the model's layer size).
- `bench_replay`: bytes per stored 64x64 RGB step of the real `Replay`, on disk (chunk files,
  every key included) and in memory.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from latent_ecl.agents.latent import LatentECLAgent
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


def preset_batch(cfg, device, batch_size: int | None = None, batch_length: int | None = None
                 ) -> dict[str, torch.Tensor]:
    """A random batch of the config's frame size, (B, T) = the config's training shape by default."""
    size = int(cfg.env.get("image_size", 64))
    return batch_to_torch(_random_batch(np.random.default_rng(0), batch_size or cfg.train.batch_size,
                                        batch_length or cfg.train.batch_length, size, 1), device)


def _best_interleaved(fns: dict, reps: int, warmup: int, device) -> dict[str, float]:
    """Best time of each callable over `reps` interleaved repeats (other processes on a shared
    CPU only ever add time, so the minimum is the cleanest estimate; interleaving lets load hit
    every entry alike)."""
    times = {key: [] for key in fns}
    for i in range(warmup + reps):
        for key, fn in fns.items():
            if device.type == "cuda":
                torch.cuda.synchronize()
            t0 = time.perf_counter()
            fn()
            if device.type == "cuda":
                torch.cuda.synchronize()
            if i >= warmup:
                times[key].append(time.perf_counter() - t0)
    return {key: float(np.min(v)) for key, v in times.items()}


def gflop(fn) -> float:
    """GFLOPs of one call of `fn` (matmuls and convolutions, forward and backward, as counted by
    torch.utils.flop_counter). Deterministic, so tests can compare workloads where timings on a
    shared CPU cannot."""
    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False) as counter:
        fn()
    return counter.get_total_flops() / 1e9


def _agent(name: str, preset: str, device, overrides=()):
    cfg = resolve(name, "pixels").config("cartpole-distractor", preset, ["device=" + device.type, *overrides])
    size = int(cfg.env.get("image_size", 64))
    torch.manual_seed(0)
    if name != "ecl":
        return PixelAgent(cfg, size, 1, device), cfg
    agent = LatentECLAgent(cfg, size, 1, device)
    _learned_like_mask(agent)
    return agent, cfg


def _learned_like_mask(agent, density: float = 0.05) -> None:
    """A sparse mask as after learning (the masks learned on cartpole-distractor keep ~4% of the
    off-diagonal edges; a fresh CMI mask starts fully connected), so the timing reflects the
    causal mode's cost in a run rather than at its start."""
    masks = agent.core.masks
    if not hasattr(masks, "cmi"):
        return
    gen = torch.Generator().manual_seed(0)
    keep = torch.rand(masks.cmi.shape, generator=gen) < density
    masks.cmi = torch.where(keep | masks.eye.cpu(), 1.0, 0.0).to(masks.cmi.device)


def bench_update(quick: bool = False) -> dict:
    """Full updates of dreamer, ifactor and ecl (Step 3: world model, ECL model + mask statistics +
    reward model, task actor-critic with the curiosity bonus; Step 2: pi_e instead of the bonus) on
    the same batch, at equal total latent size."""
    preset = "tiny" if quick else "cpu"
    reps, warmup = (5, 1) if quick else (7, 2)
    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    agents = {}
    for name in ("dreamer", "ifactor", "ecl"):
        agents[name], cfg = _agent(name, preset, device)
    batch = preset_batch(cfg, device)
    shape = {"batch": [cfg.train.batch_size, cfg.train.batch_length], "image_size": batch["obs"].shape[2]}
    ecl = agents["ecl"]
    fns = {(name, policy): (lambda a=agent, p=policy: a.update(batch, train_policy=p))
           for name, agent in agents.items() if name != "ecl" for policy in (True, False)}
    # ECL updates its own pieces every 1 / latent.ecl_ratio world-model updates: time that many
    # updates together (the best single one would be one without the ECL step)
    per = max(1, round(1 / cfg.latent.ecl_ratio))
    fns["ecl", True] = lambda: [ecl.update(batch, stage="step3") for _ in range(per)]
    fns["ecl_step2", True] = lambda: [ecl.update(batch, stage="step2") for _ in range(per)]
    best = _best_interleaved(fns, reps, warmup, device)
    flops = {key[0]: gflop(fn) for key, fn in fns.items() if key[1]}
    for key in (("ecl", True), ("ecl_step2", True)):
        best[key] /= per
        flops[key[0]] /= per
    m = agents["dreamer"].world_model.cfg
    wm = {"dreamer": best["dreamer", False], "ifactor": best["ifactor", False]}
    return {"update_s": {"dreamer": best["dreamer", True], "ifactor": best["ifactor", True],
                         "ecl": best["ecl", True], "ecl_step2": best["ecl_step2", True],
                         "ratio_ifactor_dreamer": best["ifactor", True] / best["dreamer", True],
                         "ratio_ecl_ifactor": best["ecl", True] / best["ifactor", True],
                         "ratio_ecl_step2_ifactor": best["ecl_step2", True] / best["ifactor", True],
                         "world_model_only": {**wm, "ratio_ifactor_dreamer": wm["ifactor"] / wm["dreamer"]},
                         "ecl_variables": len(ecl.latents.variables),
                         "gflop_per_update": flops,
                         "preset": preset, "device": device.type, "threads": torch.get_num_threads(),
                         "total_latent": {"deter": m.deter, "stoch": m.stoch, "classes": m.classes},
                         **shape}}


def bench_update_compiled(quick: bool = False) -> dict:
    """Full updates of dreamer and ifactor with `train.compile=true` against eager, same batch,
    interleaved. `compile_s`: the first three updates of each compiled agent (the first runs
    eagerly, the second compiles; a warm inductor cache makes this much shorter than a cold one)."""
    preset = "tiny" if quick else "cpu"
    reps, warmup = (3, 1) if quick else (5, 1)
    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    fns, compile_s = {}, {}
    for name in ("dreamer", "ifactor"):
        for mode in ("eager", "compiled"):
            agent, cfg = _agent(name, preset, device, ["train.compile=true"] if mode == "compiled" else [])
            batch = preset_batch(cfg, device)
            fns[name, mode] = lambda a=agent, b=batch: a.update(b)
            if mode == "compiled":
                t0 = time.perf_counter()
                for _ in range(3):
                    fns[name, mode]()
                compile_s[name] = time.perf_counter() - t0
    best = _best_interleaved(fns, reps, warmup, device)
    out = {f"{name}_{mode}": best[name, mode] for name, mode in fns}
    for name in ("dreamer", "ifactor"):
        out[f"speedup_{name}"] = best[name, "eager"] / best[name, "compiled"]
    out.update(ratio_ifactor_dreamer=best["ifactor", "compiled"] / best["dreamer", "compiled"],
               compile_s=compile_s, preset=preset, device=device.type, threads=torch.get_num_threads())
    return {"update_s_compiled": out}


def bench_update_shape(quick: bool = False) -> dict:
    """Full updates of dreamer and ifactor at the preset's batch shape (B, T) and at (2B, T/2): the
    same rows per update, half the filter's sequential steps. Not a pure speed-up (shorter windows
    give the model less context), so a shape change also needs a learning comparison."""
    preset = "tiny" if quick else "cpu"
    reps, warmup = (1, 0) if quick else (7, 2)  # quick: the tests check the shapes and FLOPs, not times
    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    fns, shapes = {}, {}
    for name in ("dreamer", "ifactor"):
        base = resolve(name, "pixels").config("cartpole-distractor", preset).train
        for label, (B, T) in {"preset": (base.batch_size, base.batch_length),
                              "wide": (2 * base.batch_size, base.batch_length // 2)}.items():
            agent, cfg = _agent(name, preset, device, [f"train.batch_size={B}", f"train.batch_length={T}"])
            batch = preset_batch(cfg, device, B, T)
            fns[name, label] = lambda a=agent, b=batch: a.update(b)
            shapes[label] = [B, T]
    best = _best_interleaved(fns, reps, warmup, device)
    out = {f"{name}_{label}": best[name, label] for name, label in fns}
    for name in ("dreamer", "ifactor"):
        out[f"speedup_{name}"] = best[name, "preset"] / best[name, "wide"]
    flops = {f"{name}_{label}": gflop(fn) for (name, label), fn in fns.items()}
    out.update(shapes=shapes, gflop_per_update=flops, preset=preset, device=device.type,
               threads=torch.get_num_threads())
    return {"update_s_shape": out}


HEAVY_OPS = ("mm", "addmm", "bmm", "baddbmm", "convolution", "convolution_backward")


def _replayable(arg):
    """A recorded argument: a tensor's (shape, stride, dtype), a list of them, or the value."""
    if isinstance(arg, torch.Tensor):
        return ("tensor", tuple(arg.shape), tuple(arg.stride()), arg.dtype)
    if isinstance(arg, (list, tuple)):  # tensors (a conv's weights and bias) or ints (its strides)
        return ("list", tuple(_replayable(a) for a in arg))
    return ("value", arg)


def _rebuilt(rec, device):
    if rec[0] == "value":
        return rec[1]
    if rec[0] == "list":
        return [_rebuilt(r, device) for r in rec[1]]
    _, shape, stride, dtype = rec
    storage = 1 + sum((n - 1) * st for n, st in zip(shape, stride))
    return torch.randn(max(storage, 1), dtype=dtype, device=device).as_strided(shape, stride)


def heavy_calls(fn) -> dict:
    """{(op, recorded args): calls} of the matmuls and convolutions (`HEAVY_OPS`, forward and
    backward) one call of `fn` dispatches, with each tensor's shape and strides."""
    from torch.utils._python_dispatch import TorchDispatchMode

    calls: dict = {}

    class Record(TorchDispatchMode):
        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            if func.__name__.split(".")[0] in HEAVY_OPS:
                key = (func, tuple(_replayable(a) for a in args),
                       tuple(sorted((k, _replayable(v)) for k, v in (kwargs or {}).items())))
                calls[key] = calls.get(key, 0) + 1
            return func(*args, **(kwargs or {}))

    with Record():
        fn()
    return calls


def bench_update_bound(quick: bool = False) -> dict:
    """How fast a full update could be if only its matmuls and convolutions cost time: each of them,
    with its shapes and strides, replayed alone on random data (best of repeats) and summed
    (`heavy_only_s`), against the update's own best time. `max_speedup_if_rest_free` =
    update_s / heavy_only_s bounds what fusing, compiling or removing every other op can give;
    `share_of_peak_if_rest_free` is the matmul-peak share such an update would reach."""
    preset = "tiny" if quick else "cpu"
    reps, warmup, replays = (2, 1, 2) if quick else (5, 2, 7)
    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    peak = matmul_peak_gflops(quick)
    rows = {}
    for name in ("dreamer", "ifactor"):
        agent, cfg = _agent(name, preset, device)
        batch = preset_batch(cfg, device)
        fn = lambda a=agent, b=batch: a.update(b, train_policy=True)  # noqa: E731
        update_s = _best_interleaved({name: fn}, reps, warmup, device)[name]
        heavy_s, calls = 0.0, heavy_calls(fn)
        for (func, args, kwargs), n in calls.items():
            args = [_rebuilt(a, device) for a in args]
            kwargs = {k: _rebuilt(v, device) for k, v in kwargs}
            heavy_s += n * _best_interleaved({0: lambda f=func, a=args, k=kwargs: f(*a, **k)}, replays, 1,
                                             device)[0]
        flops = gflop(fn)
        rows[name] = {"update_s": update_s, "heavy_only_s": heavy_s, "heavy_calls": sum(calls.values()),
                      "heavy_share_of_update": heavy_s / update_s,
                      "max_speedup_if_rest_free": update_s / heavy_s, "gflop_per_update": flops,
                      "share_of_peak": flops / update_s / peak["1024"],
                      "share_of_peak_if_rest_free": flops / heavy_s / peak["1024"]}
    return {"update_bound": {"preset": preset, "device": device.type, "threads": torch.get_num_threads(),
                             "peak_gflops": peak["1024"], **rows}}


def bench_ecl_scaling(quick: bool = False) -> dict:
    """How the pixel ECL update grows with the number of latent variables: slot vs block
    granularity, and 16 / 32 / 64 stochastic slots (the ifactor update of the same size beside
    each, interleaved)."""
    preset = "tiny" if quick else "cpu"
    reps, warmup = (3, 1) if quick else (5, 1)
    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    rows = {}
    for stoch in (16, 32, 64):
        for granularity in ("slot", "block"):
            if granularity == "block" and stoch != 32:
                continue
            size_args = [f"model.stoch={stoch}"]
            ecl, cfg = _agent("ecl", preset, device, size_args + [f"latent.granularity={granularity}"])
            ifactor, _ = _agent("ifactor", preset, device, size_args)
            batch = preset_batch(cfg, device)
            per = max(1, round(1 / cfg.latent.ecl_ratio))
            fns = {"ecl": lambda e=ecl, b=batch, k=per: [e.update(b, stage="step3") for _ in range(k)],
                   "ifactor": lambda i=ifactor, b=batch, k=per: [i.update(b) for _ in range(k)]}
            best = {key: v / per for key, v in _best_interleaved(fns, reps, warmup, device).items()}
            rows[f"{granularity}_{stoch}"] = {"variables": len(ecl.latents.variables), "ecl_s": best["ecl"],
                                              "ifactor_s": best["ifactor"],
                                              "ecl_extra_s": best["ecl"] - best["ifactor"],
                                              "ratio_ecl_ifactor": best["ecl"] / best["ifactor"]}
    return {"ecl_latent_scaling": {"preset": preset, "threads": torch.get_num_threads(), **rows}}


def matmul_peak_gflops(quick: bool = False) -> dict[str, float]:
    """Best GFLOP/s of fp32 matmuls at this process's thread count: 1024^2 (the machine's peak)
    and 128x512 @ 512x768 (the size of the model's GRU and MLP layers)."""
    out = {}
    for name, (m, k, n) in {"1024": (1024, 1024, 1024), "128x512x768": (128, 512, 768)}.items():
        a, b = torch.randn(m, k), torch.randn(k, n)
        inner = 3 if name == "1024" else 50  # calls per timing: enough to swamp timer overhead
        best = _best_interleaved({name: lambda a=a, b=b, r=inner: [a @ b for _ in range(r)]},
                                 reps=5 if quick else 10, warmup=1, device=torch.device("cpu"))[name]
        out[name] = 2 * m * k * n * inner / best / 1e9
    return out


def _profile_table(fn, top: int) -> list[dict]:
    """The `top` ops by self-CPU time of one call of `fn`."""
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU]) as prof:
        fn()
    events = sorted(prof.key_averages(), key=lambda e: e.self_cpu_time_total, reverse=True)
    total = sum(e.self_cpu_time_total for e in events) or 1
    return [{"op": e.key, "calls": int(e.count), "self_ms": round(e.self_cpu_time_total / 1e3, 2),
             "share": round(e.self_cpu_time_total / total, 4)} for e in events[:top]]


def bench_update_profile(quick: bool = False) -> dict:
    """Per pixel agent: update_s (best of repeats), gflop_per_update, achieved_gflops,
    share_of_peak and the profile's top ops, at the same batch and total latent size."""
    preset = "tiny" if quick else "cpu"
    reps, warmup = (3, 1) if quick else (5, 2)
    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    peak = matmul_peak_gflops(quick)
    rows = {}
    fns = {}
    for name in ("dreamer", "ifactor"):
        agent, cfg = _agent(name, preset, device)
        batch = preset_batch(cfg, device)
        fns[name] = lambda a=agent, b=batch: a.update(b, train_policy=True)
    best = _best_interleaved(fns, reps, warmup, device)
    for name, fn in fns.items():
        flops = gflop(fn)
        achieved = flops / best[name]
        rows[name] = {"update_s": best[name], "gflop_per_update": flops, "achieved_gflops": achieved,
                      "share_of_peak": achieved / peak["1024"],
                      "top_ops": _profile_table(fn, 8 if quick else 25)}
    return {"update_profile": {"preset": preset, "device": device.type, "threads": torch.get_num_threads(),
                               "peak_gflops": peak["1024"], "peak_gflops_128x512x768": peak["128x512x768"],
                               **rows}}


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
