"""Every agent off the CPU, proven on a CPU-only machine.

PyTorch's `meta` device applies CUDA's device-mixing rules (a CPU tensor other than a 0-d scalar
in an op on it is an error) and holds no values, so a host sync there raises: an agent built on
it that encodes, steps and restores a checkpoint would do the same on a GPU. `HostSyncCounter`
counts, on the CPU, the calls that would make the host wait for a GPU, against a budget per
update, learn and act.
"""

import io

import gymnasium as gym
import numpy as np
import pytest
import torch

import envs
from latent_ecl.agents.registry import REGISTRY
from latent_ecl.bench.pixels import preset_batch
from latent_ecl.runtime.device import HostSyncCounter, Precision, configure_device, exact_fp32, to_device
from latent_ecl.runtime.loop import Collector
from latent_ecl.runtime.replay import Replay
from latent_ecl.runtime.sweep import gpu_share, use_gpu_share

META = torch.device("meta")
CPU = torch.device("cpu")
STATE_AGENTS = sorted(name for name, family in REGISTRY if family == "state")
PIXEL_AGENTS = sorted(name for name, family in REGISTRY if family == "pixels")
# host syncs one update / learn / act may make on a GPU: a pixel ECL update finds where its batch's
# within-episode windows are (a data-dependent count); an update after the mask changed reads its
# sparse plan (once per mask); an act reads the actions back. Everything else stays on the device.
SYNC_BUDGET = 2
# small sizes: what is counted does not depend on them
STATE_OVERRIDES = ["dynamics.batch_size=16", "mask.batch=16", "reward.batch_size=16", "planner.candidates=8",
                   "planner.top=4", "planner.iterations=2", "pipeline.num_envs=2"]
PIXEL_OVERRIDES = ["train.batch_size=2", "train.batch_length=8", "actor_critic.horizon=3",
                   "actor_critic.starts=8", "dynamics.batch_size=8", "mask.batch=8", "reward.batch_size=8"]


class _PixelEnv:
    """What a pixel builder reads of an env: its spaces."""

    observation_space = gym.spaces.Box(0, 255, (32, 32, 3), np.uint8)
    action_space = gym.spaces.Box(-1, 1, (1,), np.float32)

    def close(self):
        pass


def _build(name: str, family: str, device: torch.device, overrides=()):
    spec = REGISTRY[(name, family)]
    if family == "state":
        cfg = spec.config("chemical-chain", "tiny", [*STATE_OVERRIDES, *overrides], seed=0)
        env = envs.factory("chemical-chain")(seed=0, **cfg.env)
    else:
        over = [o for o in PIXEL_OVERRIDES if o.split(".")[0] in spec.sections]
        cfg = spec.config("cartpole-distractor", "tiny", [*over, *overrides], seed=0)
        env = _PixelEnv()
    try:
        return spec.build(cfg, env, device), cfg
    finally:
        env.close()


def _random_states(variables, shape, rng) -> np.ndarray:
    """Raw state vectors (*shape, R) with valid class indices."""
    out = np.zeros((*shape, variables.raw_dim), np.float32)
    for i in range(len(variables)):
        lo, width = variables.offsets[i], variables.dims[i]
        if variables.is_categorical[i]:
            out[..., lo] = rng.integers(0, variables.classes[i], shape)
        else:
            out[..., lo:lo + width] = rng.standard_normal((*shape, width))
    return out


def _random_actions(action, shape, rng) -> np.ndarray:
    if action.categorical:
        return rng.integers(0, action.classes, shape)
    return rng.uniform(-1, 1, (*shape, action.dim)).astype(np.float32)


def _random_goal(agent, n: int, rng) -> np.ndarray:
    """Chemical's goal: a class per categorical variable, (n, G)."""
    classes = agent.variables.classes[agent.variables.categorical_indices]
    return rng.integers(0, classes, (n, len(classes))).astype(np.float32)


def _on(device: torch.device, tensors) -> bool:
    return all(t.device.type == device.type for t in tensors)


def _round_trip(agent, into) -> None:
    """agent's checkpoint through torch.save / torch.load(map_location="meta") into `into`."""
    buffer = io.BytesIO()
    torch.save(agent.checkpoint(), buffer)
    buffer.seek(0)
    into.restore(torch.load(buffer, map_location="meta", weights_only=True))


def _state_step(agent, rng):
    """Encode, one dynamics update, a reward update and (unless the tests run on the host: cit) a
    mask update; -> the metrics."""
    T = agent.cfg.dynamics.pred_steps
    raw = _random_states(agent.variables, (8, T + 1), rng)
    x = agent.encode(raw)
    a = agent.encode_action(_random_actions(agent.action, (8, T), rng))
    logs = dict(agent.core.update_model(x, a))
    rewards = to_device(rng.random(8, np.float32), agent.device)
    goal = agent.core.encode_goal(_random_goal(agent, 8, rng)) if agent.goal.mode != "none" else None
    logs.update(agent.core.update_reward(x[:, 1], a[:, 0], rewards, goal))
    if agent.core.masks is not None and agent.core.masks.kind != "cit":
        logs.update(agent.core.update_mask(x[:, 0], a[:, 0], x[:, 1]))
    return x, logs


@pytest.mark.filterwarnings("ignore:.*to a meta parameter")  # a CPU checkpoint into meta: no values to copy
@pytest.mark.parametrize("name", STATE_AGENTS)
def test_a_state_agent_on_the_meta_device_encodes_steps_and_round_trips_a_checkpoint(name):
    agent, _ = _build(name, "state", META)
    rng = np.random.default_rng(0)
    x, logs = _state_step(agent, rng)
    assert x.device == META and x.shape[-2:] == (len(agent.variables), agent.variables.width)
    assert logs and _on(META, logs.values())
    assert _on(META, agent.core.model.parameters())
    _round_trip(agent, _build(name, "state", META)[0])
    # a resume on a GPU: the checkpoint of a CPU run, loaded to the CPU, restored onto the device
    cpu_agent, _ = _build(name, "state", CPU)
    _state_step(cpu_agent, rng)
    buffer = io.BytesIO()
    torch.save(cpu_agent.checkpoint(), buffer)
    buffer.seek(0)
    resumed, _ = _build(name, "state", META)
    resumed.restore(torch.load(buffer, map_location="cpu", weights_only=True))
    assert _on(META, resumed.core.model.parameters()) and resumed.core.model_updates == 1
    _state_step(resumed, rng)  # and it learns on


@pytest.mark.filterwarnings("ignore:.*to a meta parameter")
@pytest.mark.parametrize("name", PIXEL_AGENTS)
def test_a_pixel_agent_on_the_meta_device_encodes_steps_and_round_trips_a_checkpoint(name):
    agent, cfg = _build(name, "pixels", META)
    batch = preset_batch(cfg, META)
    embed = agent.world_model.encoder(batch["obs"])
    assert embed.device == META
    metrics, post = agent.world_model_step(batch)
    starts = agent.starts(post)
    if hasattr(agent, "core"):  # ECL on the latents: its model, mask and reward updates, the bonus
        x = agent.latents.encode(post)
        assert x.device == META
        T = agent.cfg.dynamics.pred_steps
        xs, acts = x[:, :T + 1], batch["action"][:, 1:T + 1]
        metrics.update(agent.core.update_model(xs, acts))
        metrics.update(agent.core.update_mask(x[:, 0], batch["action"][:, 1], x[:, 1]))
        metrics.update(agent.core.update_reward(x[:, 1], batch["action"][:, 1], batch["reward"][:, 1]))
        agent.shaped.shaping = True
        metrics.update(agent.explorer.update(starts))
    metrics.update(agent.actor_critic.update(starts))
    assert _on(META, metrics.values())
    _round_trip(agent, _build(name, "pixels", META)[0])
    resumed, _ = _build(name, "pixels", META)
    buffer = io.BytesIO()
    torch.save(_build(name, "pixels", CPU)[0].checkpoint(), buffer)
    buffer.seek(0)
    resumed.restore(torch.load(buffer, map_location="cpu", weights_only=True))
    assert _on(META, resumed.parameters())
    resumed.world_model_step(batch)


def test_a_run_resumes_on_another_device_from_a_checkpoint_loaded_to_the_cpu(tmp_path):
    from latent_ecl import api
    from latent_ecl.runtime.loop import Loop
    from latent_ecl.runtime.rundir import RunDir

    make_env = envs.factory("chemical-chain")
    run = tmp_path / "run"
    over = [*STATE_OVERRIDES, "pipeline.init_random_steps=100", "ckpt_every=100", "log_every=100"]
    api.train(make_env, "cdl", run, "tiny", seed=0, steps=200, overrides=over, quiet=True)
    spec = REGISTRY[("cdl", "state")]
    cfg = spec.config("chemical-chain", "tiny", over, seed=0, steps=400)
    agent = spec.build(cfg, make_env(seed=0, **cfg.env), META)
    loop = Loop(spec, cfg, agent, make_env, RunDir(run), quiet=True)  # loads, restores the agent and RNGs
    assert loop.resumed and loop.counters["env_steps"] == 200
    assert _on(META, agent.core.model.parameters())


def _state_replays(agent, cfg, rng):
    """Replays of random Step-1 (and Step-2) episodes, as the run loop fills them."""
    make = envs.factory("chemical-chain")
    replays = {s: Replay(100_000, None, 1024) for s in agent.replay_splits}
    for split, code, steps in (("step1", 1, 150), ("step2", 2, 60)):
        collector = Collector(make, cfg.env, 2, 0, 0, replays,
                              lambda r, s=split: agent.episode_split(s, r), agent.info_keys, True)
        for _ in range(steps):
            batch = collector.batch(rng, code)
            collector.step(agent.random.act(batch)[0], code)
        collector.close()
    return replays


def _syncs(fn) -> HostSyncCounter:
    fn()  # the first call fills the caches
    with HostSyncCounter() as counter:
        fn()
    return counter


@pytest.mark.parametrize("name", STATE_AGENTS)
def test_a_state_agents_learn_and_act_stay_within_the_sync_budget(name):
    # every learn makes a model update, a mask estimate (con) or test round (cit), a reward update
    over = ["dynamics.updates_per_step=1", "reward.updates_per_step=1", "mask.every=1", "mask.cit_every=1",
            "mask.cit_samples=100"]
    agent, cfg = _build(name, "state", CPU, over)
    rng = np.random.default_rng(0)
    replays = _state_replays(agent, cfg, rng)
    obs = {"obs": _random_states(agent.variables, (2,), rng), "is_first": np.zeros(2, bool)}
    if agent.goal.mode != "none":
        obs["goal"] = _random_goal(agent, 2, rng)
    for stage in ("step1", "step2", "step3"):
        learned = _syncs(lambda s=stage: agent.learn(s, 1, replays, rng))
        assert learned.total <= SYNC_BUDGET, f"learn in {stage}:\n{learned.report()}"
        acted = _syncs(lambda s=stage: agent.act(obs, None, s))
        assert acted.total <= SYNC_BUDGET, f"act in {stage}:\n{acted.report()}"


@pytest.mark.parametrize("name", PIXEL_AGENTS)
def test_a_pixel_agents_update_and_act_stay_within_the_sync_budget(name):
    agent, cfg = _build(name, "pixels", CPU, ["latent.ecl_ratio=1"] if name.startswith("ecl") else [])
    batch = preset_batch(cfg, CPU)
    stages = ("step1", "step2", "step3") if hasattr(agent, "core") else ("train",)
    state = agent.initial_state(1)
    obs = {"obs": np.zeros((1, 32, 32, 3), np.uint8), "is_first": np.ones(1, bool)}
    for stage in stages:
        kwargs = {"stage": stage} if hasattr(agent, "core") else {}
        updated = _syncs(lambda k=kwargs: agent.update(batch, **k))
        assert updated.total <= SYNC_BUDGET, f"update in {stage}:\n{updated.report()}"
        acted = _syncs(lambda s=stage: agent.act(obs, state, s))
        assert acted.total <= SYNC_BUDGET, f"act in {stage}:\n{acted.report()}"


def test_the_sync_counter_finds_what_waits_for_a_gpu_and_only_that():
    x = torch.randn(6)
    with HostSyncCounter() as counter:
        float(x.sum())
        x[x > 0]
        torch.unique(x)
        torch.nn.functional.one_hot(torch.tensor([0, 2]))  # no num_classes: its max is read
        torch.tensor([1.0], device=CPU)
        x.tolist()
    assert counter.total == 6, counter.report()
    with HostSyncCounter() as counter:
        torch.nn.functional.one_hot(torch.tensor([0, 2]), 3)  # the CPU kernel's range check: not on CUDA
        opt = torch.optim.Adam([torch.nn.Parameter(torch.ones(2))])
        opt.param_groups[0]["params"][0].grad = torch.ones(2)
        opt.step()  # inside torch.optim: not counted
        to_device(np.ones(3), CPU)
        torch.where(x > 0, x, 0.0).sum()
    assert counter.total == 0, counter.report()


def _filter_and_imagination(name: str):
    agent, cfg = _build(name, "pixels", CPU)
    batch = preset_batch(cfg, CPU)
    agent.update(batch, **({"stage": "step2"} if hasattr(agent, "core") else {}))  # fills the index caches
    wm = agent.world_model
    with torch.no_grad():
        embed = wm.encoder(batch["obs"])
        post = wm.rssm.observe(embed, batch["action"], batch["is_first"])
    policies = [agent.actor_critic] + ([agent.explorer] if hasattr(agent, "explorer") else [])
    return wm.rssm.observe, (embed, batch["action"], batch["is_first"]), policies, agent.starts(post)


# ecl's covers the filter and both subset imaginations (its task actor-critic's is ifactor's); the
# other two trace for ~15 s each on 2 cores, so they run with the compile tests (make test-compile)
@pytest.mark.parametrize("name", [pytest.param("dreamer", marks=pytest.mark.compile),
                                  pytest.param("ifactor", marks=pytest.mark.compile), "ecl"])
def test_the_compiled_filter_and_imagination_trace_without_graph_breaks(name):
    import torch._dynamo

    observe, args, policies, starts = _filter_and_imagination(name)
    explained = [torch._dynamo.explain(observe)(*args)]
    explained += [torch._dynamo.explain(p.imagine)(starts) for p in policies]
    for out in explained:
        assert out.graph_break_count == 0, [str(r.reason) for r in out.break_reasons]


def test_configure_device_sets_tf32_autotuning_and_determinism():
    saved = (torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32,
             torch.backends.cudnn.benchmark, torch.backends.cudnn.deterministic)
    try:
        configure_device(torch.device("cuda"))
        assert torch.backends.cuda.matmul.allow_tf32 and torch.backends.cudnn.benchmark
        assert not torch.are_deterministic_algorithms_enabled()
        configure_device(torch.device("cuda"), tf32=False)  # the state agents
        assert not torch.backends.cuda.matmul.allow_tf32
        configure_device(torch.device("cuda"), deterministic=True)
        assert torch.are_deterministic_algorithms_enabled() and torch.backends.cudnn.deterministic
        assert not torch.backends.cuda.matmul.allow_tf32 and not torch.backends.cudnn.benchmark
    finally:
        configure_device(CPU)
        (torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32,
         torch.backends.cudnn.benchmark, torch.backends.cudnn.deterministic) = saved
    assert not torch.are_deterministic_algorithms_enabled()


def test_a_deterministic_run_trains_on_the_cpu(tmp_path):
    from latent_ecl import api

    try:
        api.train(envs.factory("cartpole-distractor"), "ecl", tmp_path / "run", "tiny", seed=0, steps=80,
                  overrides=["deterministic=true", "train.prefill=40", "train.pretrain=4",
                             "train.train_ratio=0.1", *PIXEL_OVERRIDES], quiet=True)
        assert torch.are_deterministic_algorithms_enabled()  # the run's process-wide switch
    finally:
        configure_device(CPU)


@pytest.mark.parametrize("precision", ["bf16", "fp16"])
def test_mixed_precision_updates_learn_in_fp32_weights_and_ecl_stays_fp32(precision):
    agent, cfg = _build("ecl", "pixels", CPU, [f"train.precision={precision}", "latent.ecl_ratio=1"])
    batch = preset_batch(cfg, CPU)
    before = [p.detach().clone() for p in agent.world_model.parameters()]
    metrics = {stage: agent.update(batch, stage=stage) for stage in ("step3", "step2")}
    # fp16: a step whose gradients overflow is skipped and the loss scale (from 2^16) halved, until
    # the scaled gradients fit; their gradient norms are inf
    finite = [torch.isfinite(v).all() for m in metrics.values() for k, v in m.items() if "grad_norm" not in k]
    assert all(finite)
    for _ in range(30):
        if any(not torch.equal(b, p) for b, p in zip(before, agent.world_model.parameters())):
            break
        agent.update(batch, stage="step3")
    assert any(not torch.equal(b, p) for b, p in zip(before, agent.world_model.parameters()))
    assert all(p.dtype == torch.float32 for p in agent.parameters())
    assert metrics["step3"]["ecl/nll_full"].dtype == torch.float32  # ECL's model in fp32 (exact_fp32)
    if precision == "fp16":
        assert 0 < agent.checkpoint()["precision"]["scale"] < 2 ** 16  # lowered, and saved with the agent


def test_exact_fp32_turns_autocast_off_inside():
    with torch.autocast("cpu", dtype=torch.bfloat16):
        assert (torch.ones(2, 2) @ torch.ones(2, 2)).dtype == torch.bfloat16
        with exact_fp32(CPU):
            assert (torch.ones(2, 2) @ torch.ones(2, 2)).dtype == torch.float32


def test_an_unknown_precision_is_a_clear_error():
    with pytest.raises(ValueError, match="valid: fp32, bf16, fp16"):
        Precision("fp64", CPU)
    with pytest.raises(Exception, match="fp32"):
        REGISTRY[("dreamer", "pixels")].config("cartpole-distractor", "tiny", ["train.precision=fp64"])


@pytest.mark.parametrize("resources, cpus, share", [
    ({"CPU": 16, "GPU": 1}, 1, 0.0625),  # 16 trials at a time on one GPU: a 16th each
    ({"CPU": 4, "GPU": 8}, 1, 1.0),  # more GPUs than trials: one each, never more
    ({"CPU": 16, "GPU": 2}, 4, 0.5),
    ({"CPU": 3, "GPU": 1}, 1, 0.3333),  # rounded down to Ray's 1e-4 steps
    ({"CPU": 64}, 1, 0.0),  # a CPU-only cluster
])
def test_the_sweep_sizes_gpu_shares_from_the_clusters_resources(resources, cpus, share):
    assert gpu_share(resources, cpus) == share


def test_a_trial_renders_on_its_own_gpu(monkeypatch):
    # setenv first, so monkeypatch restores the variable's state before the test (absent, here) at its
    # end: use_gpu_share sets it in this process, and a leaked id breaks every later test that renders
    monkeypatch.setenv("MUJOCO_EGL_DEVICE_ID", "0")
    monkeypatch.delenv("MUJOCO_EGL_DEVICE_ID")
    use_gpu_share([], 0.0)  # no GPU given: left alone
    assert "MUJOCO_EGL_DEVICE_ID" not in __import__("os").environ
    use_gpu_share([3], 1.0)
    assert __import__("os").environ["MUJOCO_EGL_DEVICE_ID"] == "3"
