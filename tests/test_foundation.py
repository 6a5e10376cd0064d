"""Registry, rendering backend selection, typed config and run-dir behaviour."""

import os
import subprocess
import sys
from dataclasses import dataclass, field

import numpy as np
import pytest
import torch
import yaml

import envs
from envs import rendering
from latent_ecl.agents.registry import resolve
from latent_ecl.runtime import config as config_module
from latent_ecl.runtime.config import presets
from latent_ecl.runtime.rundir import ConfigMismatchError, MetricsLogger, RunDir, read_metrics
from latent_ecl.runtime.typed_config import ConfigError, load, to_dict


def test_list_envs_has_every_family():
    ids = envs.list_envs()
    assert "cartpole-distractor" in ids and "robodesk-tv_green_hue" in ids and "physical" in ids
    for task in ("cheetah_run", "walker_walk", "reacher_easy"):
        for variant in ("noiseless", "video", "video_noisy_sensor", "video_camera_jitter"):
            assert f"dmc-{task}-{variant}" in ids
    for g in ("chain", "collider", "full", "random"):
        assert f"chemical-{g}" in ids
    for t in ("reach", "pick", "stack"):
        assert f"manipulation-{t}" in ids
    assert envs.list_envs("vector") == ["blocks-synthetic"]
    kinds = ("pixels", "vector", "state")
    assert set().union(*(envs.list_envs(k) for k in kinds)) == set(ids)


def test_unknown_id_lists_valid_choices():
    with pytest.raises(KeyError) as e:
        envs.make("chemical-chian")
    assert "chemical-chain" in str(e.value) and "Valid ids" in str(e.value)


def test_unknown_kwarg_names_valid_ones():
    with pytest.raises(TypeError) as e:
        envs.make("physical", not_a_kwarg=3)
    assert "not_a_kwarg" in str(e.value) and "Valid" in str(e.value)


def test_backend_is_reported_and_invalid_backend_is_an_error():
    assert rendering.backend() in rendering.BACKENDS
    code = "import envs.rendering"
    out = subprocess.run([sys.executable, "-c", code], env=dict(os.environ, MUJOCO_GL="nonsense"),
                         capture_output=True, text=True, cwd=os.path.dirname(os.path.dirname(__file__)))
    assert out.returncode != 0 and "valid choices" in out.stderr


def test_no_working_backend_gives_fix(monkeypatch):
    monkeypatch.delenv("MUJOCO_GL")
    monkeypatch.setattr(rendering, "_probe", lambda b: (False, "cannot open display"))
    with pytest.raises(rendering.RendererUnavailableError, match="libosmesa6"):
        rendering.select_backend()
    monkeypatch.setenv("MUJOCO_GL", "egl")


def test_render_profile_is_validated():
    assert rendering.check_profile("fast") == "fast"
    with pytest.raises(ValueError, match="faithful"):
        rendering.check_profile("quick")


@dataclass
class _Model:
    deter: int = 8
    kinds: tuple[str, ...] = ("a",)


@dataclass
class _Cfg:
    model: _Model = field(default_factory=_Model)
    env: dict = field(default_factory=dict)
    lr: float = 1e-3
    steps: int = 10


def test_config_layers_and_overrides():
    cfg = load(_Cfg, [{"model": {"deter": 16}}], ["model.deter=32", "env.num_objects=10", "lr=3e-4"])
    assert cfg.model.deter == 32 and cfg.env == {"num_objects": 10} and cfg.lr == pytest.approx(3e-4)


@pytest.mark.parametrize("bad, hint", [(["model.detr=3"], "model.deter"), (["lrr=1"], "'lr'"),
                                       (["model.deter=abc"], "integer"), (["nokey"], "key=value")])
def test_config_errors_suggest(bad, hint):
    with pytest.raises(ConfigError, match=hint):
        load(_Cfg, [], bad)


def test_published_preset_is_cpu_plus_the_published_chemical_setting():
    spec = resolve("ecl-con", "state")
    cpu, published = spec.config("chemical-full", "cpu"), spec.config("chemical-full", "published")
    changed = {"ckpt_every": 1000, "env": {"mechanisms": "cdl", "instantaneous": True},
               "dynamics": {"updates_per_step": 1, "heldout_fraction": 0.3, "pred_steps": 1, "lr": 2e-3,
                            "lr_final": 2e-4, "lr_decay_updates": 6000},
               "mask": {"estimate": "permute", "decision": "test", "test_every": 1000, "every": 0},
               "pipeline": {"step1_steps": 8000, "step2_steps": 2000}, "preset": "published"}
    a, b = to_dict(cpu), to_dict(published)
    for key, value in changed.items():
        if isinstance(value, dict):
            assert {k: b[key][k] for k in value} == value and {k: a[key].get(k) for k in value} != value
            a[key].update(value)
        else:
            assert b[key] == value != a[key]
            a[key] = value
    assert a == b  # nothing else differs: the env file's `common` (threshold 0.02, CEM) still applies
    assert b["mask"]["threshold"] == 0.02
    # a later override still wins over the preset
    assert spec.config("chemical-full", "published", ["mask.estimate=drop"]).mask.estimate == "drop"
    with pytest.raises(ConfigError, match="made for chemical envs, not 'physical'"):
        spec.config("physical", "published")
    with pytest.raises(ConfigError, match="Valid presets: tiny, cpu, small, paper$"):
        resolve("ifactor", "pixels").config("cartpole-distractor", "published")
    assert presets("state")[:4] == presets("pixels") == ("tiny", "cpu", "small", "paper")


def test_preset_extends_chain_layers_base_first_and_refuses_a_loop(tmp_path, monkeypatch):
    files = {"cpu": {"steps": 7, "log_every": 3}, "mid": {"extends": "cpu", "steps": 8},
             "top": {"extends": "mid", "log_every": 5}, "a": {"extends": "b"}, "b": {"extends": "a"}}
    (tmp_path / "state").mkdir()
    for name, body in files.items():
        (tmp_path / "state" / f"{name}.yaml").write_text(yaml.safe_dump(body))
    (tmp_path / "state" / "env").mkdir()
    env_sections = {"common": {"ckpt_every": 2, "threads": 2}, "cpu": {"ckpt_every": 4},
                    "top": {"threads": 1}}
    (tmp_path / "state" / "env" / "chemical.yaml").write_text(yaml.safe_dump(env_sections))
    monkeypatch.setattr(config_module, "CONFIG_DIR", tmp_path)
    spec = resolve("cdl", "state")
    cfg = spec.config("chemical-full", "top")
    # preset files base first, then the env file's common section and each preset's section in that order
    assert (cfg.steps, cfg.log_every, cfg.ckpt_every, cfg.threads) == (8, 5, 4, 1)
    with pytest.raises(ConfigError, match="loops back to 'a'"):
        spec.config("chemical-full", "a")


def test_rundir_refuses_changed_config_and_checkpoints_atomically(tmp_path):
    run = RunDir(tmp_path / "run").create(to_dict(_Cfg()))
    assert not run.resumed
    run.save_checkpoint({"counters": {"step": torch.tensor(5)}, "w": torch.ones(3)})
    assert run.resumed and not list((tmp_path / "run" / "ckpt").glob("*.tmp"))
    assert int(run.load_checkpoint()["counters"]["step"]) == 5
    RunDir(tmp_path / "run").create(to_dict(_Cfg(steps=99)))  # `steps` may change between invocations
    with pytest.raises(ConfigMismatchError, match="lr"):
        RunDir(tmp_path / "run").create(to_dict(_Cfg(lr=0.5)))
    RunDir(tmp_path / "run").create(to_dict(_Cfg(lr=0.5)), force=True)


def test_rundir_resumes_a_run_whose_config_predates_a_new_key(tmp_path):
    """A key added to the schema later (its default keeps the old behaviour) does not block a resume;
    a removed key or a changed value does."""
    new = {"seed": 0, "model": {"lr": 0.1, "width": 8},
           "pipeline": {"collection": "pred", "scripted_prob": 1.0}}
    old = {"seed": 0, "model": {"lr": 0.1, "width": 8}, "pipeline": {"collection": "pred"}}
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "config.yaml").write_text(yaml.safe_dump(old))
    with pytest.warns(UserWarning, match="predates the config keys pipeline.scripted_prob"):
        RunDir(tmp_path / "run").create(new)
    assert yaml.safe_load((tmp_path / "run" / "config.yaml").read_text()) == new  # stored in full now
    with pytest.raises(ConfigMismatchError, match=r"model.width: 8 -> \(removed\)"):
        RunDir(tmp_path / "run").create({**new, "model": {"lr": 0.1}})
    with pytest.raises(ConfigMismatchError, match="model.lr: 0.1 -> 0.2"):
        RunDir(tmp_path / "run").create({**new, "model": {"lr": 0.2, "width": 8}})


def test_metrics_append_with_step_and_wall(tmp_path):
    log = MetricsLogger(tmp_path, tensorboard=False)
    log.log(10, loss=np.float32(1.5))
    MetricsLogger(tmp_path, wall_offset=100.0, tensorboard=False).log(20, loss=1.0)
    rows = read_metrics(tmp_path)
    assert [r["step"] for r in rows] == [10, 20] and rows[1]["wall_s"] >= 100.0
