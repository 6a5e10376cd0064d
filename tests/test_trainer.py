"""Pixel training runs: resume after SIGKILL, config refusal, bad input, presets."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

import envs
from latent_ecl import api
from latent_ecl.agents.registry import resolve
from latent_ecl.errors import ConfigError
from latent_ecl.runtime.config import PRESETS
from latent_ecl.runtime.replay import Replay

ROOT = Path(__file__).resolve().parents[1]
# A very small run: 16x16 frames, tiny nets, a checkpoint every 200 env steps.
FAST = ["env.image_size=16", "env.episode_length=200", "model.deter=32", "model.stoch=4",
        "model.classes=4", "model.hidden=32", "model.cnn_depth=4", "model.mlp_units=32", "model.mlp_layers=1",
        "model.reward_bins=31",
        "model.info.units=16", "model.info.layers=1", "actor_critic.units=32", "actor_critic.layers=1",
        "actor_critic.bins=31", "actor_critic.horizon=4", "train.prefill=200", "train.pretrain=2",
        "train.train_ratio=0.02", "train.batch_size=4", "train.batch_length=8", "ckpt_every=200",
        "log_every=100", "eval.every=0", "train.replay_chunk=64", "threads=1"]


def _cmd(logdir, *extra, steps=3000):
    return [sys.executable, str(ROOT / "scripts" / "train.py"), "--env", "cartpole-distractor", "--agent",
            "ifactor", "--preset", "tiny", "--steps", str(steps), "--seed", "3", "--logdir", str(logdir),
            "--quiet", *FAST, *extra]


def _env():
    return dict(os.environ, OMP_NUM_THREADS="1", MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))


def _rows(logdir):
    return [json.loads(line) for line in (Path(logdir) / "metrics.jsonl").read_text().splitlines()]


def test_resume_after_sigkill_continues_and_refuses_changed_config(tmp_path):
    logdir = tmp_path / "run"
    proc = subprocess.Popen(_cmd(logdir), env=_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    ckpt = logdir / "ckpt" / "latest.pt"
    deadline = time.time() + 240
    try:
        while time.time() < deadline and proc.poll() is None:
            if ckpt.exists():
                state = torch.load(ckpt, weights_only=True)
                if state["counters"]["env_steps"] >= 400:  # at least two checkpoints written
                    break
            time.sleep(0.05)
        assert proc.poll() is None, "the run ended before it could be killed:\n" + proc.stdout.read().decode()
        proc.send_signal(signal.SIGKILL)
        proc.wait(30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == -signal.SIGKILL
    saved = torch.load(ckpt, weights_only=True)["counters"]
    killed_at = saved["env_steps"]
    assert 400 <= killed_at < 3000
    rows_before = _rows(logdir)
    # the replay on disk is exactly what the checkpoint saw
    replay = Replay(100_000, logdir / "replay" / "train", chunk_size=64)
    assert replay.total_steps == saved["agent_steps"]
    frames = replay.sample(8, 1, np.random.default_rng(0))["obs"]
    assert frames.dtype == np.uint8 and frames.shape[2:] == (16, 16, 3)

    # rerun the same command: it resumes and finishes
    out = subprocess.run(_cmd(logdir), env=_env(), capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stdout + out.stderr
    final = torch.load(ckpt, weights_only=True)["counters"]
    assert final["env_steps"] == 3000 and final["grad_steps"] > saved["grad_steps"]
    rows = _rows(logdir)
    assert rows[:len(rows_before)] == rows_before  # metrics append, never rewritten
    new = rows[len(rows_before):]
    assert new and all(r["step"] > killed_at for r in new)  # the step counter continues
    assert new[0]["wall_s"] >= saved["wall_s"] - 1e-6  # the wall clock continues too
    assert Replay(100_000, logdir / "replay" / "train", chunk_size=64).total_steps == final["agent_steps"]

    # a changed config on the same logdir is refused, and names the change
    out = subprocess.run(_cmd(logdir, "model.deter=64"), env=_env(), capture_output=True, text=True,
                         timeout=120)
    assert out.returncode != 0
    assert "different config" in out.stderr and "model.deter" in out.stderr


def test_bad_agent_preset_and_override_give_clear_errors(tmp_path):
    make_env = envs.factory("cartpole-distractor")

    def train(agent, preset="cpu", *overrides):
        api.train(make_env, agent, tmp_path / "x", preset, overrides=list(overrides), quiet=True)

    with pytest.raises(ConfigError, match="unknown agent 'ifactr'.*Did you mean 'ifactor'.*Valid agents"):
        train("ifactr")
    with pytest.raises(ConfigError, match="unknown preset 'huge'.*Valid presets: tiny, cpu, small, paper"):
        train("dreamer", "huge")
    with pytest.raises(ConfigError, match="unknown config key 'model.detr'.*Did you mean 'model.deter'"):
        train("ifactor", "tiny", "model.detr=3")
    with pytest.raises(ConfigError, match="unknown config key 'train.bach_size'.*'train.batch_size'"):
        train("ifactor", "tiny", "train.bach_size=3")
    with pytest.raises(ConfigError, match="pixel env"):
        train("ecl-cit")
    assert not (tmp_path / "x").exists()
    # the script turns the library's error into one line and exit status 2
    cmd = [sys.executable, str(ROOT / "scripts" / "train.py"), "--env", "cartpole-distractor",
           "--agent", "ifactr", "--logdir", str(tmp_path / "x")]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert out.returncode == 2 and out.stderr.startswith("error: unknown agent 'ifactr'"), out.stderr
    assert "Traceback" not in out.stderr


@pytest.mark.parametrize("preset", PRESETS)
@pytest.mark.parametrize("agent", ["dreamer", "ifactor"])
def test_presets_load(preset, agent):
    cfg = resolve(agent, "pixels").config("cartpole-distractor", preset)
    assert cfg.device == "auto" and cfg.model.layout == agent and cfg.steps > 0
    if preset == "paper":
        assert cfg.steps == 1_000_000 and cfg.env["image_size"] == 64 and cfg.env["action_repeat"] == 2
        expected = (16, 64) if agent == "dreamer" else (50, 50)
        assert (cfg.train.batch_size, cfg.train.batch_length) == expected
    if agent == "dreamer":
        assert not (cfg.model.info.action_max or cfg.model.info.action_min or cfg.model.info.reward_min)
    with pytest.raises(ConfigError, match="set by the command line"):
        resolve(agent, "pixels").config("cartpole-distractor", preset,
                                        ["agent=dreamer" if agent == "ifactor" else "agent=ifactor"])
