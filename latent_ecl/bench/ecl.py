"""The `ecl` section of scripts/bench.py: costs of ECL's pieces on Chemical.

- `cmi_pass_ms`: one CMI estimate, all d "drop one input" predictions in one batched call, on the
  preset's held-out batch (`mask.batch` transitions).
- `cem_action_ms`: one action of the Step-3 planner for one env (64 candidates x 5 iterations x
  horizon 3 on the causal abstraction and the reward model, with the curiosity bonus).
- `overhead_ratio`: (model update + ECL's extras per update) / model update, where the extras are
  the CMI estimate every `mask.every` updates and the empowerment-gap / curiosity terms of the env
  steps between two updates (1 / `model.updates_per_step` steps, each a batched closed-form KL for
  all actions of the env). The planner itself is the policy, which CDL runs as well.

Sizes: `chemical-chain` shapes (5 objects x 5 colours: 5 categorical + 10 continuous variables,
25 actions) with the `cpu` preset; the env is not stepped, so this module needs no env package.
Timings are medians, with torch limited to `threads` (2 = this machine's cores).
"""

from __future__ import annotations

import statistics
import time

import gymnasium as gym
import numpy as np
import torch

from encoders.variables import Variable, Variables
from latent_ecl.agents.registry import resolve
from latent_ecl.agents.state import EnvInfo, StateAgent
from latent_ecl.ecl.core import GoalSpec


def _chemical_variables(n: int = 5, c: int = 5) -> tuple[Variables, Variable]:
    items = []
    for i in range(n):
        items += [Variable(f"obj{i}_colour", "categorical", classes=c), Variable(f"obj{i}_x", "continuous"),
                  Variable(f"obj{i}_y", "continuous")]
    return Variables(items), Variable("action", "categorical", classes=n * c)


def _median_ms(fn, repeats: int, warmup: int = 2) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t) * 1000)
    return statistics.median(times)


def _random_raw(rng: np.random.Generator, shape: tuple[int, ...], n: int = 5, c: int = 5) -> np.ndarray:
    raw = rng.standard_normal((*shape, 3 * n)).astype(np.float32)
    raw[..., 0::3] = rng.integers(0, c, (*shape, n))
    return raw


def bench_ecl(quick: bool = False, threads: int = 2) -> dict:
    old_threads = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        torch.manual_seed(0)
        rng = np.random.default_rng(0)
        cfg = resolve("ecl", "state").config("chemical-chain", "cpu", seed=0)
        variables, action = _chemical_variables()
        agent = StateAgent(cfg, EnvInfo(variables, action, GoalSpec("aligned", 5), gym.spaces.Discrete(25)))
        # a sparse chain-like mask, as after learning (diagonal, parent, action)
        mask = torch.eye(15, 16, dtype=torch.bool)
        colours = torch.arange(0, 15, 3)
        mask[colours, 15] = True
        mask[colours[1:], colours[:-1]] = True
        agent.masks.cmi = torch.where(mask, 1.0, 0.0)
        repeats = 5 if quick else 20
        B, T = cfg.dynamics.batch_size, cfg.dynamics.pred_steps
        xs = agent.encode(_random_raw(rng, (B, T + 1)))
        acts = agent.encode_action(rng.integers(0, 25, (B, T)))
        update_ms = _median_ms(lambda: agent.core.update_model(xs, acts), repeats)
        Bc = cfg.mask.batch
        x = agent.encode(_random_raw(rng, (Bc,)))
        a = agent.encode_action(rng.integers(0, 25, Bc))
        x_next = agent.encode(_random_raw(rng, (Bc,)))
        ema_state = agent.masks.cmi.clone()
        cmi_ms = _median_ms(lambda: agent.core.update_mask(x, a, x_next), repeats)
        agent.masks.cmi = ema_state
        obs1 = _random_raw(rng, (1,))
        goal1 = rng.integers(0, 5, (1, 5)).astype(np.float32)
        batch1 = {"obs": obs1, "is_first": np.zeros(1, bool), "goal": goal1}
        cem_ms = _median_ms(lambda: agent.act(batch1, None, "step3", explore=False), repeats * 2)
        E = cfg.pipeline.num_envs
        obsE = _random_raw(rng, (E,))
        x0 = agent.encode(obsE)
        view, m = agent.model.view(), agent.mask()
        from latent_ecl.ecl.curiosity import expected_curiosity
        from latent_ecl.ecl.empowerment import empowerment_gap
        actions = torch.eye(25)[None]
        cur_ms = _median_ms(lambda: expected_curiosity(view, x0[:, None], actions, m), repeats)
        emp_ms = _median_ms(lambda: empowerment_gap(view, x0[:, None], actions, m), repeats)
        bonus_per_step = max(cur_ms, emp_ms) / E
        steps_per_update = 1.0 / cfg.dynamics.updates_per_step
        extra = cmi_ms / cfg.mask.every + bonus_per_step * steps_per_update
        return {"ecl": {"cmi_pass_ms": round(cmi_ms, 3), "cem_action_ms": round(cem_ms, 3),
                        "overhead_ratio": round((update_ms + extra) / update_ms, 4),
                        "model_update_ms": round(update_ms, 3), "cmi_every_updates": cfg.mask.every,
                        "cmi_batch": Bc, "bonus_ms_per_env_step": round(bonus_per_step, 4),
                        "env_steps_per_update": steps_per_update, "threads": threads,
                        "cem": {"candidates": cfg.planner.candidates, "iterations": cfg.planner.iterations,
                                "horizon": cfg.planner.horizon}}}
    finally:
        torch.set_num_threads(old_threads)
