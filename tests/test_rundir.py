"""Run directories: config checks, checkpoints, RNG state, metrics and resume marks."""

import json
import random

import numpy as np
import pytest
import torch
import yaml

from latent_ecl.errors import CheckpointError
from latent_ecl.runtime.device import resolve_device
from latent_ecl.runtime.rundir import (
    ConfigMismatchError,
    MetricsLogger,
    RunDir,
    load_checkpoint_file,
    pack_rng,
    read_metrics,
    rng_state,
    seed_everything,
    set_rng_state,
    unpack_rng,
)

CFG = {"seed": 0, "model": {"lr": 0.1, "width": 8}, "alpha": 2}


def _draws():
    return random.random(), np.random.rand(3).tolist(), np.random.randn(3).tolist(), torch.rand(3).tolist()


def test_seed_everything_repeats_every_generator_and_folds_big_seeds_for_numpy():
    seed_everything(7)
    a = _draws()
    seed_everything(7)
    assert _draws() == a
    seed_everything(8)
    assert _draws() != a
    seed_everything(2**32 + 5)  # numpy only takes 32-bit seeds
    big = np.random.rand(3).tolist()
    np.random.seed(5)
    assert big == np.random.rand(3).tolist()


def test_rng_state_survives_a_weights_only_checkpoint(tmp_path):
    seed_everything(3)
    random.gauss(0, 1)
    np.random.randn(1)  # leaves a cached gaussian in numpy's state
    state = rng_state()
    expected = _draws()
    torch.save({"rng": pack_rng(state)}, tmp_path / "rng.pt")
    seed_everything(99)
    restored = unpack_rng(torch.load(tmp_path / "rng.pt", weights_only=True)["rng"])
    assert set(restored) == set(state)
    set_rng_state(restored)
    assert _draws() == expected


def _fake_gpus(monkeypatch) -> list:
    """Fake GPUs whose generator states are [index], the current one 0; restores go to the list."""
    restored = []
    cuda = torch.cuda
    monkeypatch.setattr(cuda, "current_device", lambda: 0)
    monkeypatch.setattr(cuda, "get_rng_state", lambda i: torch.tensor([i], dtype=torch.uint8))
    monkeypatch.setattr(cuda, "set_rng_state", lambda state, i: restored.append((i, state.tolist())))
    monkeypatch.setattr(cuda, "get_rng_state_all", lambda: pytest.fail("only the run's GPU is saved"))
    monkeypatch.setattr(cuda, "set_rng_state_all", lambda s: pytest.fail("only the run's GPU is restored"))
    return restored


def test_a_gpu_run_saves_its_own_gpus_generator_and_restores_it_on_the_gpu_it_resumes_on(monkeypatch):
    restored = _fake_gpus(monkeypatch)
    state = unpack_rng(pack_rng(rng_state("cuda:1")))
    assert [t.tolist() for t in state["cuda"]] == [[1]]  # cuda:1's alone, not every visible GPU's
    assert state["torch"].device.type == "cpu"
    set_rng_state(state, "cuda:0")  # resumed on another GPU (e.g. fewer visible): it gets the run's state
    assert restored == [(0, [1])]
    set_rng_state(unpack_rng(pack_rng(rng_state("cuda"))), "cuda")  # no index: the current device
    assert restored[-1] == (0, [0])


def test_an_older_checkpoint_with_every_gpus_generator_restores_the_run_devices(monkeypatch):
    restored = _fake_gpus(monkeypatch)
    state = {**rng_state(), "cuda": [torch.tensor([k], dtype=torch.uint8) for k in (7, 8)]}
    set_rng_state(state, "cuda:1")
    set_rng_state(state, "cuda:3")  # fewer GPUs were visible when it was saved: the last one
    assert restored == [(1, [8]), (3, [8])]


def test_a_cpu_run_saves_and_restores_no_cuda_generator(monkeypatch):
    monkeypatch.setattr(torch.cuda, "get_rng_state", lambda i: pytest.fail("a CPU run draws from no GPU"))
    monkeypatch.setattr(torch.cuda, "set_rng_state", lambda s, i: pytest.fail("no GPU to restore"))
    state = rng_state("cpu")
    assert state["cuda"] == []
    set_rng_state({**state, "cuda": [torch.tensor([1], dtype=torch.uint8)]}, "cpu")  # a GPU run's, on a CPU


def test_resolve_device_auto_picks_cuda_only_when_available(monkeypatch):
    assert resolve_device("cpu") == torch.device("cpu")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert resolve_device() == resolve_device("auto") == torch.device("cpu")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    assert resolve_device() == torch.device("cuda")
    assert resolve_device("cpu") == torch.device("cpu")


def test_create_makes_the_layout_and_keeps_the_config_order(tmp_path):
    run = RunDir(tmp_path / "nested" / "dirs" / "run").create(CFG)
    assert all((run.path / sub).is_dir() for sub in ("ckpt", "replay", "videos"))
    text = (run.path / "config.yaml").read_text()
    assert yaml.safe_load(text) == CFG and list(yaml.safe_load(text)) == ["seed", "model", "alpha"]


def test_check_config_refuses_by_default_and_writes_nothing(tmp_path):
    run = RunDir(tmp_path / "run")
    assert run.check_config(CFG) is None and not run.path.exists()
    run.create(CFG)
    assert run.check_config(CFG) == CFG
    with pytest.raises(ConfigMismatchError, match="alpha: 2 -> 3"):
        run.check_config({**CFG, "alpha": 3})
    assert run.check_config({**CFG, "alpha": 3}, force=True) is None
    assert yaml.safe_load((run.path / "config.yaml").read_text()) == CFG


def test_a_value_that_became_a_section_is_a_config_change(tmp_path):
    run = RunDir(tmp_path / "run").create(CFG)
    with pytest.raises(ConfigMismatchError, match="alpha"):
        run.check_config({**CFG, "alpha": {"value": 2}})
    with pytest.raises(ConfigMismatchError, match="model"):
        run.check_config({**CFG, "model": 0.1})


def _ckpt(step):
    return {"counters": {"step": torch.tensor(step)}, "w": torch.full((2,), float(step))}


def test_second_checkpoint_keeps_the_first_as_previous(tmp_path):
    run = RunDir(tmp_path / "run").create(CFG)
    run.save_checkpoint(_ckpt(1))
    run.save_checkpoint(_ckpt(2))
    ckpt = run.path / "ckpt"
    assert sorted(p.name for p in ckpt.iterdir()) == ["latest.json", "latest.pt", "previous.json",
                                                      "previous.pt"]
    assert run.checkpoint_record()[1]["counters"] == {"step": 2.0}  # the record moves with its checkpoint
    assert int(torch.load(ckpt / "previous.pt", weights_only=True)["counters"]["step"]) == 1
    assert int(run.load_checkpoint()["counters"]["step"]) == 2
    (ckpt / "latest.pt").unlink()
    assert RunDir(run.path).resumed  # previous.pt alone still resumes


def test_load_checkpoint_maps_tensors_to_the_requested_device(tmp_path):
    run = RunDir(tmp_path / "run").create(CFG)
    assert run.load_checkpoint() is None and load_checkpoint_file(run.path / "ckpt") is None
    run.save_checkpoint(_ckpt(4))
    assert run.load_checkpoint(map_location="meta")["w"].device.type == "meta"
    assert load_checkpoint_file(run.path / "ckpt")["w"].device.type == "cpu"


@pytest.mark.parametrize("damage", [b"", b"not a zip"], ids=["empty", "garbage"])
def test_unreadable_latest_falls_back_to_previous_with_a_warning(tmp_path, damage):
    run = RunDir(tmp_path / "run").create(CFG)
    run.save_checkpoint(_ckpt(1))
    run.save_checkpoint(_ckpt(2))
    (run.path / "ckpt" / "latest.pt").write_bytes(damage)
    with pytest.warns(UserWarning, match=r"latest.pt: \w+Error.*resuming from .*previous.pt"):
        state = run.load_checkpoint()
    assert int(state["counters"]["step"]) == 1


class _Opaque:
    pass


def test_a_pickle_beyond_weights_only_is_refused(tmp_path):
    ckpt = tmp_path / "ckpt"
    ckpt.mkdir()
    torch.save({"counters": {}, "obj": _Opaque()}, ckpt / "latest.pt")
    (ckpt / "previous.pt").write_bytes(b"")
    with pytest.raises(CheckpointError, match=r"no readable .*latest.pt: .*; previous.pt: EOFError"):
        load_checkpoint_file(ckpt)


def test_a_dict_without_counters_is_refused_and_named_in_the_error(tmp_path):
    ckpt = tmp_path / "ckpt"
    ckpt.mkdir()
    torch.save({"w": torch.ones(2)}, ckpt / "latest.pt")
    with pytest.raises(CheckpointError, match=r"latest.pt: ValueError: not a latent-ecl .*\(no counters\)"):
        load_checkpoint_file(ckpt)


def test_causal_mask_file_holds_typed_arrays_and_no_temp_file(tmp_path):
    run = RunDir(tmp_path / "run").create(CFG)
    run.save_causal_mask(np.array([[True, False], [True, True]]), np.array([[0.9, 0.1], [0.8, 0.7]]),
                         ["x", "y"], thresholds=np.array([0.5, 0.5]))
    with np.load(run.path / "causal_mask.npz") as f:
        assert sorted(f.files) == ["mask", "scores", "thresholds", "variables"]
        assert f["mask"].dtype == np.uint8 and f["mask"].tolist() == [[1, 0], [1, 1]]
        assert f["scores"].dtype == np.float32 and np.allclose(f["scores"], [[0.9, 0.1], [0.8, 0.7]])
        assert f["variables"].tolist() == ["x", "y"] and f["thresholds"].tolist() == [0.5, 0.5]
    assert sorted(p.name for p in run.path.glob("causal_mask*")) == ["causal_mask.npz"]


def test_metrics_rows_keep_wall_time_decimals_and_non_numbers(tmp_path):
    log = MetricsLogger(tmp_path, wall_offset=100.5, tensorboard=False)
    row = log.log(3, loss=np.float32(0.25), n=np.int64(4), phase="collect")
    log.close()
    assert abs(MetricsLogger(tmp_path, tensorboard=False).log(4)["wall_s"]) < 0.5
    assert read_metrics(tmp_path)[0] == row
    assert row["step"] == 3 and row["loss"] == 0.25 and row["n"] == 4.0 and row["phase"] == "collect"
    assert abs(row["wall_s"] - 100.5) < 0.3


def test_resumes_drop_the_rows_logged_after_the_checkpoint(tmp_path):
    log = MetricsLogger(tmp_path, tensorboard=False)
    for step in (10, 20, 30):
        log.log(step, v=0)
    log = MetricsLogger(tmp_path, tensorboard=False, resume_step=20)  # killed after 30, ckpt at 20
    assert json.loads((tmp_path / "resumes.json").read_text()) == [{"step": 20, "line": 3}]
    for step in (30, 40, 50):
        log.log(step, v=1)
    log = MetricsLogger(tmp_path, tensorboard=False, resume_step=40)
    for step in (50, 60):
        log.log(step, v=2)
    assert [(r["step"], r["v"]) for r in read_metrics(tmp_path)] == [(10, 0), (20, 0), (30, 1), (40, 1),
                                                                      (50, 2), (60, 2)]
    assert [r["step"] for r in read_metrics(tmp_path, raw=True)] == [10, 20, 30, 30, 40, 50, 50, 60]


def test_resume_before_any_metrics_keeps_the_new_rows(tmp_path):
    log = MetricsLogger(tmp_path, tensorboard=False, resume_step=5)
    log.log(6, v=1)
    assert [r["step"] for r in read_metrics(tmp_path)] == [6]
    assert read_metrics(tmp_path / "nothing") == []


def test_tensorboard_scalars_are_purged_after_the_resumed_step(tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    log = MetricsLogger(tmp_path)
    for step in (20, 21, 22):
        log.log(step, loss=float(step), phase="old")
    log.close()
    log = MetricsLogger(tmp_path, resume_step=20)
    for step in (21, 22):
        log.log(step, loss=step + 0.5)
    log.close()
    assert list(tmp_path.glob("events.out.tfevents.*"))
    acc = EventAccumulator(str(tmp_path)).Reload()
    assert sorted(acc.Tags()["scalars"]) == ["loss", "wall_s"]
    assert [(e.step, e.value) for e in acc.Scalars("loss")] == [(20, 20.0), (21, 21.5), (22, 22.5)]
