"""Resume equivalence: N env steps straight through equal N/2, a crash, and a resume.

The crash comes after the checkpoint at N/2 and after more steps (so the replay on disk holds steps
the checkpoint never saw); the rerun of the same command must truncate the replay to the
checkpoint and continue exactly as the straight run did: the same metrics, RNG states, replay
contents and weights. Checkpoints fall on episode boundaries (an episode in progress restarts on
resume), so the two runs see the same episodes."""

import numpy as np
import pytest
import torch
from test_ecl_pipeline import TINY, TinyChainEnv, factory
from test_trainer import FAST

import envs
from latent_ecl import api
from latent_ecl.errors import CheckpointError
from latent_ecl.runtime.replay import Replay
from latent_ecl.runtime.rundir import read_metrics


class Crash(RuntimeError):
    pass


def crashing(make_env, after_steps: int):
    """make_env whose envs raise Crash once `after_steps` env.step calls were made in total."""
    count = {"steps": 0}

    def make(seed=None, **kwargs):
        env = make_env(seed=seed, **kwargs)
        step = env.step

        def counted(action):
            count["steps"] += 1
            if count["steps"] > after_steps:
                raise Crash("simulated kill")
            return step(action)
        env.step = counted
        return env
    make.env_id, make.kind = make_env.env_id, make_env.kind
    return make


def _rows(run):
    drop = {"wall_s", "env_steps_per_s"}
    return [{k: v for k, v in row.items() if k not in drop} for row in read_metrics(run)]


def _same_state(a, b, path=""):
    if isinstance(a, dict):
        assert set(a) == set(b), path
        for k in a:
            _same_state(a[k], b[k], f"{path}.{k}")
    elif isinstance(a, torch.Tensor):
        assert torch.equal(a, b), path
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b)):
            _same_state(x, y, f"{path}[{i}]")
    else:
        assert a == b, path


def _check_equivalent(straight, resumed, splits, chunk=1024):
    assert _rows(resumed) == _rows(straight)
    ca = torch.load(straight / "ckpt" / "latest.pt", weights_only=True)
    cb = torch.load(resumed / "ckpt" / "latest.pt", weights_only=True)
    assert cb["counters"]["resumes"] == 1
    for key in ("env_steps", "agent_steps", "grad_steps", "episodes", "episodes_started"):
        assert ca["counters"][key] == cb["counters"][key], key
    _same_state(ca["agent"], cb["agent"], "agent")
    _same_state(ca["rng"], cb["rng"], "rng")
    assert ca["loop_rng"] == cb["loop_rng"] and ca["replay_steps"] == cb["replay_steps"]
    for split in splits:
        ra = Replay(10**6, straight / "replay" / split, chunk)
        rb = Replay(10**6, resumed / "replay" / split, chunk)
        assert ra.total_steps == rb.total_steps
        if ra.total_steps:
            n = ra.total_steps
            for key in ra.keys():
                assert np.array_equal(ra._data[key][:n], rb._data[key][:n]), (split, key)


def test_state_agent_resumes_exactly_after_a_crash(tmp_path):
    make = factory(TinyChainEnv)
    over = list(TINY) + ["ckpt_every=800"]  # 4 envs x 20-step episodes: a boundary every 80 env steps
    api.train(make, "ecl", tmp_path / "straight", steps=1600, overrides=over, quiet=True)
    with pytest.raises(Crash):
        api.train(crashing(make, 1100), "ecl", tmp_path / "resumed", steps=1600, overrides=over, quiet=True)
    crashed = torch.load(tmp_path / "resumed" / "ckpt" / "latest.pt", weights_only=True)
    assert crashed["counters"]["env_steps"] == 800
    counters = api.train(make, "ecl", tmp_path / "resumed", steps=1600, overrides=over, quiet=True)
    _check_equivalent(tmp_path / "straight", tmp_path / "resumed", ("train", "heldout", "step2"))
    # the returned clock is the run's, over both calls (the sweep records it as train_wall_s)
    final = torch.load(tmp_path / "resumed" / "ckpt" / "latest.pt", weights_only=True)["counters"]
    assert counters["env_steps"] == 1600
    assert counters["wall_s"] == final["wall_s"] > crashed["counters"]["wall_s"] > 0


@pytest.mark.parametrize("agent", ["ifactor", "ecl"])
def test_pixel_agent_resumes_exactly_after_a_crash(tmp_path, agent):
    make = envs.factory("cartpole-distractor")
    # 200-env-step episodes (100 agent steps at action repeat 2): a boundary every 200 env steps
    over = [o for o in FAST if not o.startswith("ckpt_every")] + ["ckpt_every=600"]
    if agent == "ecl":
        over += ["pipeline.step1_steps=500", "pipeline.step2_steps=400", "mask.every=2"]
    api.train(make, agent, tmp_path / "straight", "tiny", seed=3, steps=1200, overrides=over, quiet=True)
    with pytest.raises(Crash):
        api.train(crashing(make, 400), agent, tmp_path / "resumed", "tiny", seed=3, steps=1200,
                  overrides=over, quiet=True)
    api.train(make, agent, tmp_path / "resumed", "tiny", seed=3, steps=1200, overrides=over, quiet=True)
    _check_equivalent(tmp_path / "straight", tmp_path / "resumed", ("train",), chunk=64)


def test_an_unreadable_latest_checkpoint_falls_back_to_the_previous_one(tmp_path):
    make = factory(TinyChainEnv)
    over = list(TINY) + ["ckpt_every=400"]
    run = tmp_path / "run"
    api.train(make, "ecl", run, steps=800, overrides=over, quiet=True)
    previous = torch.load(run / "ckpt" / "previous.pt", weights_only=True)["counters"]["env_steps"]
    assert previous == 400
    (run / "ckpt" / "latest.pt").write_bytes(b"not a checkpoint")  # e.g. a disk that filled up
    with pytest.warns(UserWarning, match="resuming from .*previous.pt"):
        api.train(make, "ecl", run, steps=1200, overrides=over, quiet=True)
    final = torch.load(run / "ckpt" / "latest.pt", weights_only=True)
    assert final["counters"]["env_steps"] == 1200 and final["counters"]["resumes"] == 1
    # the replays were cut back to what the 400-step checkpoint saw, then grew again
    assert final["replay_steps"]["train"] == Replay(10**6, run / "replay" / "train").total_steps
    for name in ("latest.pt", "previous.pt"):
        (run / "ckpt" / name).write_bytes(b"broken")
    with pytest.raises(CheckpointError, match="no readable checkpoint"):
        api.train(make, "ecl", run, steps=1600, overrides=over, quiet=True)


def test_a_start_that_fails_on_the_env_writes_nothing(tmp_path):
    make = envs.factory("cartpole-distractor")
    with pytest.raises(envs.EnvArgumentError, match="image_sise"):
        api.train(make, "ifactor", tmp_path / "a", "tiny", overrides=["env.image_sise=32"], quiet=True)
    with pytest.raises(envs.EnvError, match="no_such_clip.mp4"):
        api.train(envs.factory("dmc-cheetah_run-video"), "ifactor", tmp_path / "b", "tiny",
                  overrides=["env.video_source=no_such_clip.mp4"], quiet=True)
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()
    # the corrected command then starts (it is not refused as "a different config")
    api.train(make, "ifactor", tmp_path / "a", "tiny", steps=200, overrides=list(FAST), quiet=True)
