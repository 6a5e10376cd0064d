"""Sweep planning, skip/resume and failure handling, with fake trial functions (no Ray needed,
except the last test, which runs when Ray is installed)."""

import json
import subprocess
import sys
from functools import partial
from pathlib import Path

import pytest

from latent_ecl.errors import UserError
from latent_ecl.runtime.sweep import DONE_FILE, plan, run_sweep, status


def _fake_trial(calls, fail=()):
    """Writes a config.yaml (as a started run would), then fails for the names in `fail`."""
    def trial_fn(trial):
        calls.append(trial.name)
        Path(trial.run_dir, "config.yaml").write_text(f"seed: {trial.seed}\n")
        print("training", trial.name)
        if trial.name in fail:
            raise RuntimeError(f"diverged at step 7 ({trial.name})")
        return {"env_steps": 100, "return_mean": 10.0 + trial.seed, "graph_f1": 1.0}
    return trial_fn


def test_plan_is_the_grid_with_one_run_dir_each(tmp_path):
    trials = plan(["chemical-chain", "physical"], ["ecl", "cdl"], [0, 1, 2], tmp_path, preset="tiny",
                  steps=500, overrides=["mask.threshold=0.01"])
    assert len(trials) == 12 and len({t.run_dir for t in trials}) == 12
    assert trials[0].run_dir == str(tmp_path / "chemical-chain" / "ecl" / "s0")
    assert trials[-1].name == "physical cdl s2"
    cmd = trials[0].command()
    assert cmd.startswith("latent-ecl train ")
    assert "--preset tiny" in cmd and "--steps 500" in cmd and cmd.endswith("mask.threshold=0.01")
    assert {t.eval_policy for t in trials} == {"mode"}
    assert {t.eval_policy for t in plan(["cartpole-distractor"], ["ifactor"], [0], tmp_path,
                                        eval_policy="sample")} == {"sample"}
    with pytest.raises(UserError, match="twice"):
        plan(["physical"], ["ecl", "ecl"], [0], tmp_path)
    with pytest.raises(UserError, match="--seeds"):
        plan(["physical"], ["ecl"], [], tmp_path)


def test_rerun_skips_finished_trials_and_reruns_only_the_failed_one(tmp_path):
    trials = plan(["chemical-chain"], ["ecl", "cdl"], [0, 1], tmp_path)
    calls, lines = [], []
    summary = run_sweep(trials, _fake_trial(calls, fail={"chemical-chain cdl s0"}), executor="inline",
                        echo=lines.append)
    # the failure did not stop the trials after it
    assert calls == [t.name for t in trials]
    assert summary["failed"] == 1 and summary["ran"] == 4
    failed = [r for r in summary["trials"] if r["status"] == "failed"]
    assert failed[0]["trial"] == "chemical-chain cdl s0" and "diverged at step 7" in failed[0]["error"]
    log = Path(failed[0]["log"])
    assert log.exists() and "diverged at step 7" in log.read_text() and "training chemical-chain cdl s0" \
        in log.read_text()
    assert any("FAILED (RuntimeError: diverged at step 7" in line and str(log) in line for line in lines)
    # the cause at the end of the trial's log and in the summary's error column; the count at the end
    tail = log.read_text().splitlines()[-2:]
    assert "FAILED, as the sweep's driver saw it: RuntimeError" in tail[0]
    assert tail[1] == "diverged at step 7 (chemical-chain cdl s0)"
    table = lines[-2].splitlines()
    assert "error" in table[1].split()
    assert "RuntimeError: diverged at step 7" in [row for row in table if "cdl s0" in row][0]
    assert lines[-1].startswith("[sweep] 1 of 4 trials failed")
    assert [status(t) for t in trials] == ["done", "done", "partial", "done"]
    marker = json.loads((Path(trials[1].run_dir) / DONE_FILE).read_text())
    assert marker["status"] == "done" and marker["return_mean"] == 11.0 and "--seed 1" in marker["command"]
    assert "commit" in marker
    # rerun: only the failed (partial) trial runs; the summary still lists all four
    calls.clear()
    summary = run_sweep(trials, _fake_trial(calls), executor="inline", echo=lines.append)
    assert calls == ["chemical-chain cdl s0"]
    assert summary["ran"] == 1 and summary["skipped"] == 3 and summary["failed"] == 0
    assert [r["status"] for r in summary["trials"]] == ["skipped (done)"] * 2 + ["done", "skipped (done)"]
    assert summary["trials"][0]["return_mean"] == 10.0  # read back from the marker
    assert "[sweep] summary" in lines[-1] and "chemical-chain cdl s0" in lines[-1]
    # it had no checkpoint (started, then failed): it restarts, and the plan says so
    assert "[sweep] 4 trials: 1 to run (0 resumed, 1 restarted: no checkpoint yet), 3 done before" in lines
    # a third run has nothing to do
    calls.clear()
    assert run_sweep(trials, _fake_trial(calls), executor="inline", echo=lines.append)["ran"] == 0
    assert calls == []


def test_a_corrupt_marker_reruns_the_trial(tmp_path):
    (trial,) = plan(["physical"], ["ecl"], [0], tmp_path)
    Path(trial.run_dir).mkdir(parents=True)
    (Path(trial.run_dir) / DONE_FILE).write_text("{not json")
    assert status(trial) == "new"


def test_unknown_executor_is_a_clear_error(tmp_path):
    with pytest.raises(UserError, match="valid: ray, inline"):
        run_sweep(plan(["physical"], ["ecl"], [0], tmp_path), _fake_trial([]), executor="slurm")


def test_on_local_ray_a_crashed_worker_is_reported_and_the_others_finish(tmp_path):
    pytest.importorskip("ray")

    def trial_fn(trial):
        import os
        Path(trial.run_dir, "config.yaml").write_text("x: 1\n")
        if trial.seed == 1:
            os._exit(1)  # the worker process dies, as under SIGKILL or the OOM killer
        return {"return_mean": float(trial.seed)}

    trials = plan(["physical"], ["ecl"], [0, 1, 2], tmp_path)
    summary = run_sweep(trials, trial_fn, executor="ray", cpus_per_trial=1, echo=lambda s: None)
    assert [r["status"] for r in summary["trials"]] == ["done", "failed", "done"]
    assert [status(t) for t in trials] == ["done", "partial", "done"]


def _sweep_cli(*argv):
    root = Path(__file__).resolve().parents[1]
    return subprocess.run([sys.executable, str(root / "scripts" / "sweep.py"), *argv, "--dry-run"],
                          capture_output=True, text=True, cwd=root, timeout=120)


def test_sweep_refuses_a_sampling_policy_for_state_agents_before_any_trial(tmp_path):
    refused = _sweep_cli("--envs", "chemical-chain", "--agents", "ecl", "--seeds", "0", "--policy", "sample",
                         "--out", str(tmp_path))
    assert refused.returncode != 0 and "state agents act by CEM planning" in refused.stderr
    listed = _sweep_cli("--envs", "cartpole-distractor", "--agents", "ifactor", "--seeds", "0",
                        "--policy", "sample", "--out", str(tmp_path))
    assert listed.returncode == 0, listed.stderr
    assert "cartpole-distractor ifactor s0" in listed.stdout
    assert not any(tmp_path.iterdir())  # a dry run starts nothing


def test_a_trial_is_evaluated_by_each_policy_and_rerun_only_for_a_missing_one(tmp_path, monkeypatch):
    """--policy sample,mode: eval.json by samples, eval_mode.json by the mode; a done trial without
    eval_mode.json is partial, and its rerun trains nothing new and evaluates only the missing policy."""
    from latent_ecl import api
    from latent_ecl.runtime.sweep import train_and_evaluate

    evaluated = []

    def fake_train(make_env, agent, logdir, *args, **kwargs):
        Path(logdir, "config.yaml").write_text("seed: 0\n")
        return {"env_steps": 300, "wall_s": 1234.56}  # the run's clock over its resumes

    def fake_evaluate(run_dir, make_env, episodes, policy, quiet=False, out=None):
        evaluated.append(policy)
        result = {"env_steps": 300, "episodes": episodes, "eval_policy": policy,
                  "return_mean": {"sample": 10.0, "mode": 20.0}[policy]}
        Path(out).write_text(json.dumps(result))
        return result

    monkeypatch.setattr(api, "train", fake_train)
    monkeypatch.setattr(api, "evaluate", fake_evaluate)
    (trial,) = plan(["cartpole-distractor"], ["ifactor"], [0], tmp_path, eval_episodes=3,
                    eval_policy="sample", other_policies=["mode"])
    assert trial.evaluations() == {"sample": Path(trial.run_dir, "eval.json"),
                                   "mode": Path(trial.run_dir, "eval_mode.json")}
    trial_fn = partial(train_and_evaluate, env_factory=lambda env_id: None)
    lines = []
    summary = run_sweep([trial], trial_fn, executor="inline", echo=lines.append)
    assert evaluated == ["sample", "mode"]
    assert summary["trials"][0]["return_mean"] == 10.0 and summary["trials"][0]["return_mode"] == 20.0
    assert summary["trials"][0]["train_wall_s"] == 1234.6 and "train_wall_s" in lines[-1]
    assert "1,235" in lines[-1] and "e+0" not in lines[-1]  # grouped, not 1.23e+03
    assert "return_mode" in lines[-1] and status(trial) == "done"
    Path(trial.run_dir, "eval_mode.json").unlink()
    assert status(trial) == "partial"
    marker = Path(trial.run_dir, DONE_FILE)
    trained = {**json.loads(marker.read_text()), "commit": "abc1234", "wall_s": 3600.0}
    marker.write_text(json.dumps(trained))
    run_sweep([trial], trial_fn, executor="inline", echo=lines.append)
    assert evaluated == ["sample", "mode", "mode"] and status(trial) == "done"
    rerun = json.loads(marker.read_text())  # the training's commit and time stay; the rerun's are added
    assert (rerun["commit"], rerun["wall_s"], rerun["return_mode"]) == ("abc1234", 3600.0, 20.0)
    assert set(rerun["further_evaluation"]) == {"commit", "wall_s"}
    # an evaluation of other episodes is not the one asked for: it runs again
    (again,) = plan(["cartpole-distractor"], ["ifactor"], [0], tmp_path, eval_episodes=5,
                    eval_policy="sample")
    Path(again.run_dir, DONE_FILE).unlink()
    run_sweep([again], trial_fn, executor="inline", echo=lines.append)
    assert evaluated[3:] == ["sample"]
    with pytest.raises(UserError, match="twice"):
        plan(["physical"], ["ifactor"], [0], tmp_path, eval_policy="mode", other_policies=["mode"])


def test_sweep_refuses_an_unknown_policy_in_the_list(tmp_path):
    refused = _sweep_cli("--envs", "cartpole-distractor", "--agents", "ifactor", "--seeds", "0",
                         "--policy", "sample,greedy", "--out", str(tmp_path))
    assert refused.returncode != 0 and "unknown greedy; valid: mode, sample" in refused.stderr
    listed = _sweep_cli("--envs", "cartpole-distractor", "--agents", "ifactor", "--seeds", "0",
                        "--policy", "sample,mode", "--out", str(tmp_path))
    assert listed.returncode == 0, listed.stderr


def test_run_dirs_are_absolute_on_the_driver_and_a_trial_refuses_one_the_driver_did_not_plan(
        tmp_path, monkeypatch):
    """A relative --out is resolved where the sweep is planned, not in each worker's working directory;
    a trial whose node does not see the driver's token in its run dir (no shared filesystem) fails
    before writing anything, naming the path."""
    from latent_ecl.errors import RunDirNotSharedError
    from latent_ecl.runtime.sweep import PLANNED_FILE, plan_run_dirs, run_marked

    monkeypatch.chdir(tmp_path)
    (trial,) = plan(["physical"], ["ecl"], [0], "runs/rel")
    assert trial.run_dir == str(tmp_path / "runs" / "rel" / "physical" / "ecl" / "s0")
    elsewhere = tmp_path / "worker"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)  # a worker in another directory writes where the driver planned
    calls = []
    token = plan_run_dirs([trial])
    assert json.loads(Path(trial.run_dir, PLANNED_FILE).read_text())["token"] == token
    run_marked(trial, _fake_trial(calls), token)
    assert calls == [trial.name] and Path(trial.run_dir, DONE_FILE).exists() and not any(elsewhere.iterdir())
    (unseen,) = plan(["physical"], ["ecl"], [1], tmp_path / "not-shared")
    with pytest.raises(RunDirNotSharedError, match=f"{unseen.run_dir} on node .* not the run dir the sweep's "
                                                   "driver planned .*--out on a filesystem every node sees"):
        run_marked(unseen, _fake_trial(calls), token)
    assert not (tmp_path / "not-shared").exists() and calls == [trial.name]
    with pytest.raises(RunDirNotSharedError, match="another sweep's token"):
        run_marked(trial, _fake_trial(calls), "another")


def test_a_failed_trial_makes_the_sweep_exit_non_zero_with_its_cause(tmp_path):
    """A real trial that fails as it starts (its run dir holds another config): exit status 1 with the
    count, the cause in the error column and in the trial's log; the other trial is not affected."""
    out = tmp_path / "sweep"
    stale = out / "chemical-chain" / "ecl" / "s1"
    stale.mkdir(parents=True)
    (stale / "config.yaml").write_text("env_id: chemical-chain\nagent: ecl\nseed: 1\nsteps: 7\n"
                                       "dynamics: {lr: 0.5}\n")
    root = Path(__file__).resolve().parents[1]
    run = subprocess.run([sys.executable, str(root / "scripts" / "sweep.py"), "--envs", "chemical-chain",
                          "--agents", "ecl", "--seeds", "1", "--preset", "tiny", "--steps", "100",
                          "--out", str(out), "--inline"], capture_output=True, text=True, cwd=root,
                         timeout=300)
    assert run.returncode == 1, run.stdout + run.stderr
    assert "error: 1 of 1 trials failed" in run.stderr
    assert "1 to run (0 resumed, 1 restarted: no checkpoint yet)" in run.stdout
    summary = run.stdout[run.stdout.index("[sweep] summary"):].splitlines()
    assert "error" in summary[1].split() and "ConfigMismatchError: " in summary[3], run.stdout
    assert "FAILED, as the sweep's driver saw it: ConfigMismatchError" in (stale / "trial.log").read_text()
