"""Faults a user runs into, run as the user would: the scripts in subprocesses, on real run dirs.

Each case asserts the one-line error (no traceback), the exit status, and that nothing on disk was
lost or mislabelled: two trainers on one run dir, two sweeps on one --out, `--force` with another
seed / agent / structure, missing and damaged replay chunks, a missing metrics.jsonl, both
checkpoints unreadable (then `--restart-from-replay`), SIGINT / SIGTERM mid-run then a resume, a
--logdir that is a file, not writable or a sweep's root, every range check, `evaluate --episodes 0`,
the gallery's state envs and unknown formats, a text file as a video.

Runs are on chemical-chain at `--preset tiny`, mostly in its random stage (cheap steps), so the file
takes about a minute; independent commands run in parallel.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
import typing
import warnings
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
SCRIPTS = ROOT / "scripts"
CHAIN = ["--env", "chemical-chain", "--agent", "ecl", "--preset", "tiny", "--quiet"]
LOUD = CHAIN[:-1]  # with the progress bar and the resume banner
RANDOM = ["pipeline.init_random_steps=1000000"]  # every step random: no learning, fast steps
BASE_STEPS = 2800  # the base run: its train replay holds two full chunks (1024 steps each) and an open one
BASE = ["pipeline.init_random_steps=2700"]  # ... and it learns for its last 100 steps
RESUMED_STEPS = 3000  # a resume of the base run: its episodes (200 env steps) end at 3000


def _env() -> dict:
    return {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONWARNINGS": "default"}


def start(script: str, *argv: str, prefix: tuple[str, ...] = ()) -> subprocess.Popen:
    return subprocess.Popen([*prefix, sys.executable, str(SCRIPTS / script), *map(str, argv)], cwd=ROOT,
                            env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def finish(proc: subprocess.Popen, timeout: float = 240) -> tuple[int, str, str]:
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
        raise AssertionError(f"{proc.args} still ran after {timeout} s:\n{out}\n{err}") from None
    return proc.returncode, out, err


def run(script: str, *argv: str, timeout: float = 240, prefix: tuple[str, ...] = ()) -> tuple[int, str, str]:
    return finish(start(script, *argv, prefix=prefix), timeout)


def all_of(*procs: subprocess.Popen, timeout: float = 240) -> list[tuple[int, str, str]]:
    return [finish(p, timeout) for p in procs]


def one_error_line(err: str) -> str:
    """The stderr of a refused command: exactly one line, `error: ...`, no traceback."""
    lines = [line for line in err.splitlines() if line.strip()]
    assert "Traceback" not in err and len(lines) == 1 and lines[0].startswith("error: "), err
    return lines[0]


def counters(run_dir: Path) -> dict:
    return torch.load(run_dir / "ckpt" / "latest.pt", weights_only=True)["counters"]


def steps_logged(run_dir: Path) -> list[int]:
    from latent_ecl.runtime.rundir import read_metrics
    return [row["step"] for row in read_metrics(run_dir)]


def wait_for(condition, timeout: float = 120, what: str = "") -> None:
    deadline = time.time() + timeout
    while not condition():
        assert time.time() < deadline, f"timed out waiting for {what}"
        time.sleep(0.2)


def logged_past(run_dir: Path, step: int):
    def check() -> bool:
        path = run_dir / "metrics.jsonl"
        if not path.exists():
            return False
        rows = [json.loads(line) for line in path.read_text().splitlines()[:-1]]  # the last may be partial
        return any(row["step"] >= step for row in rows)
    return check


@pytest.fixture(scope="module")
def base_run(tmp_path_factory) -> Path:
    """A seed-0 `ecl` run of 2800 env steps (checkpoints at 2000 and 2800), with a good eval.json."""
    run_dir = tmp_path_factory.mktemp("base") / "run"
    rc, _, err = run("train.py", *CHAIN, "--steps", BASE_STEPS, "--logdir", run_dir, *BASE)
    assert rc == 0, err
    (run_dir / "eval.json").write_text(json.dumps({"agent": "ecl", "seed": 0, "env_steps": BASE_STEPS,
                                                   "episodes": 2, "returns": [1.0, 2.0], "return_mean": 1.5}))
    return run_dir


def copy_of(base_run: Path, tmp_path: Path, name: str) -> Path:
    dest = tmp_path / name
    shutil.copytree(base_run, dest, ignore=shutil.ignore_patterns(".lock"))
    return dest


# -- one writer per run dir ------------------------------------------------------------------------------

def _stopped(proc: subprocess.Popen, run_dir: Path, signum: int) -> tuple[int, str]:
    """Signal a training run; check it saved a checkpoint, said so and exited 128 + signum. The
    checkpoint's env step and the run's stdout."""
    proc.send_signal(signum)
    rc, out, err = finish(proc, timeout=60)
    assert rc == 128 + signum and "Traceback" not in err, err
    saved = counters(run_dir)["env_steps"]
    assert f"interrupted: {signal.Signals(signum).name} at env step {saved}: checkpoint saved to " \
           f"{run_dir / 'ckpt' / 'latest.pt'}; rerun the same command to resume" in err
    return saved, out


def test_a_second_process_on_a_running_run_dir_is_refused_and_a_signal_saves_a_checkpoint(tmp_path):
    """Two trainers (and an evaluation) on one --logdir: the second is refused, naming the first's
    pid. SIGINT saves a checkpoint, says where to resume and exits 130; the rerun resumes from that
    checkpoint; SIGTERM does the same (143); the metrics never go backwards."""
    run_dir = tmp_path / "run"
    options = [*RANDOM, "ckpt_every=0", "log_every=200", "--logdir", run_dir]  # no periodic checkpoint
    first = start("train.py", *CHAIN, *options, "--steps", 10**7)
    try:
        wait_for(logged_past(run_dir, 400), what="the first trainer's progress")
        (rc2, _, err2), (rc_eval, _, err_eval) = all_of(
            start("train.py", *CHAIN, *options, "--steps", 10**7),
            start("evaluate.py", "--run", run_dir, "--episodes", 1), timeout=150)
        assert rc2 == 2 and f"{run_dir} is in use by pid {first.pid} (train" in one_error_line(err2)
        assert rc_eval == 2 and f"{run_dir} is in use by pid {first.pid}" in one_error_line(err_eval)
        interrupted_at, _ = _stopped(first, run_dir, signal.SIGINT)
    finally:
        first.kill()
    assert interrupted_at >= 400  # saved on the way out: no periodic checkpoint ran
    resumed = start("train.py", *LOUD, *options, "--steps", 10**7)
    try:
        wait_for(logged_past(run_dir, interrupted_at + 400), what="the resumed run's progress")
        terminated_at, out = _stopped(resumed, run_dir, signal.SIGTERM)
    finally:
        resumed.kill()
    assert f"resuming {run_dir} at env step {interrupted_at} " in out
    final = counters(run_dir)
    assert terminated_at > interrupted_at and final["resumes"] == 1
    steps = steps_logged(run_dir)
    assert steps == sorted(steps) and steps[-1] <= terminated_at


def test_two_sweeps_on_one_out_run_each_trial_once(tmp_path):
    out = tmp_path / "sweep"
    argv = ["--envs", "chemical-chain", "--agents", "ecl", "--seeds", "0,1", "--preset", "tiny", "--inline",
            "--steps", 400, "--eval-episodes", 1, "--out", out, "eval.prediction_transitions=200"]
    (rc1, out1, err1), (rc2, out2, err2) = all_of(start("sweep.py", *argv), start("sweep.py", *argv))
    assert rc1 == 0 and rc2 == 0, err1 + err2
    for seed in (0, 1):
        trial = out / "chemical-chain" / "ecl" / f"s{seed}"
        starts = [line for line in (trial / "trial.log").read_text().splitlines()
                  if line.startswith("== ") and "latent-ecl train " in line]
        assert len(starts) == 1, (trial / "trial.log").read_text()  # trained by one sweep, once
        assert json.loads((trial / "sweep.json").read_text())["status"] == "done"
        assert counters(trial)["resumes"] == 0 and counters(trial)["env_steps"] == 400
        steps = steps_logged(trial)
        assert steps == sorted(steps)
    assert "running elsewhere" in out1 + out2  # the sweeps met on a trial, and one left it to the other


# -- --force starts over ---------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def forced(base_run, tmp_path_factory):
    """The base run forced with another seed, another agent and another structure, in parallel."""
    tmp = tmp_path_factory.mktemp("forced")
    changes = {"seed": ["--seed", "1"], "agent": ["--agent", "cdl"],
               "structure": ["dynamics.feature_dims=[8]"]}
    dirs = {name: copy_of(base_run, tmp, name) for name in changes}
    # later flags win: `--agent cdl` after CHAIN's `--agent ecl`
    procs = {name: start("train.py", *CHAIN, "--steps", 300, "--logdir", dirs[name], "--force", *change,
                         *BASE) for name, change in changes.items()}
    return {name: (dirs[name], *finish(proc)) for name, proc in procs.items()}


@pytest.mark.parametrize("change", ["seed", "agent", "structure"])
def test_force_moves_the_old_run_aside_and_starts_over(forced, base_run, change):
    run_dir, rc, out, err = forced[change]
    assert rc == 0, err
    said = f"[train] --force: moved the old contents of {run_dir} to "
    line = next((line for line in err.splitlines() if line.startswith(said)), "")
    assert line.endswith("; the run starts over"), err
    aside = Path(line[len(said):-len("; the run starts over")])
    assert aside.parent == run_dir.parent and aside.name.startswith(f"{run_dir.name}.replaced-")
    # the old run, whole, under its own config
    assert (aside / "config.yaml").read_text() == (base_run / "config.yaml").read_text()
    assert counters(aside)["env_steps"] == BASE_STEPS and (aside / "eval.json").exists()
    assert (aside / "metrics.jsonl").read_text() == (base_run / "metrics.jsonl").read_text()
    # the new run: a fresh start under the new config, nothing of the old one
    import yaml
    cfg = yaml.safe_load((run_dir / "config.yaml").read_text())
    expected = {"seed": ("seed", 1), "agent": ("agent", "cdl")}.get(change)
    if expected:
        assert cfg[expected[0]] == expected[1]
    else:
        assert cfg["dynamics"]["feature_dims"] == [8]
    assert counters(run_dir)["env_steps"] == 300 and counters(run_dir)["resumes"] == 0
    assert not (run_dir / "eval.json").exists() and max(steps_logged(run_dir)) <= 300


# -- resume checks the replay and the metrics ------------------------------------------------------------

def _replay_record(run_dir: Path) -> dict:
    return torch.load(run_dir / "ckpt" / "latest.pt", weights_only=True)["replay_steps"]


def test_missing_and_damaged_replay_chunks_and_missing_metrics_are_warned_about(base_run, tmp_path):
    run_dir = copy_of(base_run, tmp_path, "run")
    replay = run_dir / "replay" / "train"
    (replay / "chunk_00000001.npz").unlink()
    data = bytearray((replay / "chunk_00000000.npz").read_bytes())
    data[5000:5100] = bytes(100)  # inside the first array: the zip's CRC check fails
    (replay / "chunk_00000000.npz").write_bytes(data)
    (run_dir / "metrics.jsonl").unlink()
    rc, out, err = run("train.py", *LOUD, "--steps", RESUMED_STEPS, "--logdir", run_dir, *BASE)
    assert rc == 0 and "Traceback" not in err, err
    assert f"warning: {replay}/chunk_00000000.npz is unreadable (BadZipFile: Bad CRC-32" in err
    assert "replay steps 0-1023 (1024 steps) lost; the run goes on with the rest" in err
    assert f"warning: {replay}/chunk_00000001.npz is missing: replay steps 1024-2047 (1024 steps) lost" in err
    assert f"warning: {run_dir}/metrics.jsonl is missing: the learning curve up to env step {BASE_STEPS} " \
           "is lost" in err
    held = sum(_replay_record(base_run).values()) - 2048
    assert f"resuming {run_dir} at env step {BASE_STEPS} (" in out
    assert f"replay {held} steps loaded, 2 replay files lost)" in out
    assert counters(run_dir)["env_steps"] == RESUMED_STEPS and min(steps_logged(run_dir)) >= BASE_STEPS
    # the replay was repaired: it loads whole now, the damaged file kept beside it
    from latent_ecl.runtime.replay import Replay
    assert (replay / "chunk_00000000.npz.damaged").exists()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert Replay(10**6, replay).total_steps == _replay_record(run_dir)["train"]


# -- bad input: every range, evaluate, gallery, video -----------------------------------------------------

# (script, argv, the words the one error line must hold); the logdir LOGDIR must not come to exist
PIXEL = ["--env", "cartpole-distractor", "--agent", "ifactor"]
SWEEP = ["--envs", "chemical-chain", "--agents", "ecl", "--inline", "--preset", "tiny", "--steps", "40",
         "--out", "LOGDIR"]
GALLERY = ["--out", "LOGDIR", "--steps", "2", "--ids"]
REFUSED = {
    "steps 0": ("train.py", ["--steps", "0"], "steps must be >= 1"),
    "steps -5": ("train.py", ["--steps", "-5"], "steps must be >= 1"),
    "seed -1": ("train.py", ["--seed", "-1"], "seed must be >= 0"),
    "threads -2": ("train.py", ["threads=-2"], "threads must be >= 0 (torch CPU threads; 0: torch's default"),
    "batch size 0": ("train.py", ["dynamics.batch_size=0"], "dynamics.batch_size must be >= 1"),
    "lr -1": ("train.py", ["dynamics.lr=-1"], "dynamics.lr must be > 0 (a learning rate)"),
    "reward lr 0": ("train.py", ["reward.lr=0"], "reward.lr must be > 0"),
    "a width 0": ("train.py", ["dynamics.feature_dims=[16,0]"], "dynamics.feature_dims[1] must be >= 1"),
    "envs 0": ("train.py", ["pipeline.num_envs=0"], "pipeline.num_envs must be >= 1"),
    "eval episodes 0": ("train.py", ["eval.episodes=0"], "eval.episodes must be >= 1"),
    "ema 1.5": ("train.py", ["mask.ema=1.5"], "mask.ema must be in [0, 1)"),
    "log_every -1": ("train.py", ["log_every=-1"], "log_every must be >= 0"),
    "top > candidates": ("train.py", ["planner.top=100"], "planner.top (100) must not exceed planner.cand"),
    "pixel batch 0": ("train.py", [*PIXEL, "train.batch_size=0"], "train.batch_size must be >= 1"),
    "pixel actor lr": ("train.py", [*PIXEL, "actor_critic.actor_lr=-1"], "actor_critic.actor_lr must be > 0"),
    "sweep seeds -1": ("sweep.py", [*SWEEP, "--seeds", "0,-1"], "--seeds must be integers >= 0"),
    "sweep eval 0": ("sweep.py", [*SWEEP, "--seeds", "0", "--eval-episodes", "0"], "--eval-episodes must be"),
    "gallery state env": ("env_gallery.py", [*GALLERY, "chemical-chain"], "'chemical-chain' has no frames"),
    "gallery format": ("env_gallery.py", [*GALLERY, "cartpole-distractor", "--format", "webm"],
                       "--format: unknown 'webm'; valid: mp4, gif, png"),
    "video text file": ("train.py", ["--env", "dmc-cheetah_run-video", "--agent", "ifactor",
                                     "env.video_source=VIDEO"], "is a text file, not a video"),
}
TRAIN_DEFAULTS = ["--env", "chemical-chain", "--agent", "ecl", "--preset", "tiny", "--quiet", "--steps", "40",
                  "--logdir", "LOGDIR"]

# One interpreter runs every case through the script itself (runpy: the script's own __main__), so
# the imports are paid once; each case's stderr and exit status are its own.
DRIVER = textwrap.dedent('''
    import contextlib, io, json, runpy, sys, traceback
    sys.path.insert(0, sys.argv[2])  # as `python scripts/X.py` has it: the scripts' folder first
    results = {}
    for name, (script, argv) in json.loads(sys.argv[1]).items():
        err = io.StringIO()
        sys.argv = [script, *argv]
        code = 0
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            try:
                runpy.run_path(script, run_name="__main__")
            except SystemExit as e:
                code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
                if isinstance(e.code, str):
                    print(e.code, file=sys.stderr)
            except BaseException:
                traceback.print_exc()
                code = 1
        results[name] = {"code": code, "stderr": err.getvalue()}
    print(json.dumps(results))
''')


def _read_only(ro: Path) -> tuple[str, ...] | None:
    """Make `ro` a directory the refusals' subprocess cannot write: chmod 555, or for root (whom
    permissions do not stop) a read-only bind mount in a mount namespace of the subprocess's own;
    the command prefix that does it (None: no way for root here)."""
    ro.mkdir()
    if os.geteuid() != 0:
        ro.chmod(0o555)
        return ()
    if not shutil.which("unshare") or subprocess.run(["unshare", "-m", "true"]).returncode:
        return None
    script = f'mount --bind "{ro}" "{ro}" && mount -o remount,ro,bind "{ro}" "{ro}" && exec "$0" "$@"'
    return "unshare", "-m", "sh", "-c", script


@pytest.fixture(scope="module")
def refused(base_run, tmp_path_factory) -> dict:
    """Every refused command, each through its script in one interpreter (DRIVER):
    {case: ({"code", "stderr"}, its run dir or logdir)}."""
    tmp = tmp_path_factory.mktemp("refused")
    video = tmp / "clip.mp4"
    video.write_text("these are my notes, not a video\n")
    cases, logdirs = {}, {}
    for name, (script, argv, _) in REFUSED.items():
        logdirs[name] = tmp / name.replace(" ", "_") / "run"
        full = argv if script != "train.py" else TRAIN_DEFAULTS + argv  # later flags win
        full = [str(logdirs[name]) if a == "LOGDIR" else a.replace("VIDEO", str(video)) for a in full]
        cases[name] = (script, full)
    # evaluate --episodes 0 / -3 on a run with a good eval.json
    for episodes in ("0", "-3"):
        logdirs[f"evaluate {episodes}"] = run_dir = copy_of(base_run, tmp, f"evaluated{episodes}")
        cases[f"evaluate {episodes}"] = ("evaluate.py", ["--run", str(run_dir), "--episodes", episodes,
                                                         "--quiet"])
    # logdirs that cannot be run dirs: a file, a read-only directory, a sweep's root
    train = [*CHAIN, "--steps", "200", *RANDOM, "--logdir"]
    logdirs["logdir file"] = tmp / "notes.txt"
    logdirs["logdir file"].write_text("not a run dir\n")
    prefix = _read_only(tmp / "read-only")
    logdirs["logdir read-only"] = tmp / "read-only" / "run"
    logdirs["logdir sweep root"] = sweep_root = tmp / "sweep"
    shutil.copytree(base_run, sweep_root / "chemical-chain" / "ecl" / "s0")
    (sweep_root / "chemical-chain" / "ecl" / "s0" / "sweep.json").write_text('{"status": "done"}')
    for name in ("logdir file", "logdir sweep root") + ("logdir read-only",) * (prefix is not None):
        cases[name] = ("train.py", [*train, str(logdirs[name])])
    # both checkpoints unreadable: garbage (torch's error advises weights_only=False) and a cut-off file
    logdirs["checkpoints"] = run_dir = copy_of(base_run, tmp, "checkpoints")
    (run_dir / "ckpt" / "latest.pt").write_bytes(b"not a checkpoint")
    (run_dir / "ckpt" / "previous.pt").write_bytes((base_run / "ckpt" / "previous.pt").read_bytes()[:3000])
    cases["checkpoints"] = ("train.py", [*CHAIN, "--steps", str(RESUMED_STEPS), *BASE, "--logdir",
                                         str(run_dir)])
    # a config.yaml edited by hand: the checkpoint no longer fits the agent it builds
    logdirs["edited config"] = run_dir = copy_of(base_run, tmp, "edited")
    config = run_dir / "config.yaml"
    config.write_text(config.read_text().replace("feature_dims:\n  - 16", "feature_dims:\n  - 8"))
    cases["edited config"] = ("train.py", [*CHAIN, "--steps", str(RESUMED_STEPS), "--logdir", str(run_dir),
                                           *BASE, "dynamics.feature_dims=[8]"])
    cases = {name: (str(SCRIPTS / script), argv) for name, (script, argv) in cases.items()}
    sweep_root_before = _tree(sweep_root)
    proc = subprocess.run([*(prefix or ()), sys.executable, "-c", DRIVER, json.dumps(cases), str(SCRIPTS)],
                          cwd=ROOT, env=_env(), capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    results = json.loads(proc.stdout.strip().splitlines()[-1])
    return {name: (results[name], logdirs[name]) for name in cases} | {"sweep root before": sweep_root_before}


def _tree(root: Path) -> list[Path]:
    """Every path below `root` (but the lock files a refused command may take)."""
    return sorted(p.relative_to(root) for p in root.rglob("*") if p.name != ".lock")


@pytest.mark.parametrize("case", list(REFUSED))
def test_bad_input_is_one_line_naming_it_and_creates_no_run_dir(refused, case):
    result, logdir = refused[case]
    line = one_error_line(result["stderr"])
    assert result["code"] == 2 and REFUSED[case][2] in line, result
    assert "moov atom" not in line and "lost power" not in line  # the decoder's words, not ours
    assert not logdir.exists() and not logdir.parent.exists()


@pytest.mark.parametrize("episodes", ["0", "-3"])
def test_evaluate_refuses_episodes_below_one_and_keeps_eval_json(refused, base_run, episodes):
    result, run_dir = refused[f"evaluate {episodes}"]
    line = one_error_line(result["stderr"])
    assert result["code"] == 2 and f"--episodes must be an integer >= 1; got {episodes}" in line
    assert (run_dir / "eval.json").read_text() == (base_run / "eval.json").read_text()


@pytest.mark.parametrize("case, words", [
    ("logdir file", "error: --logdir {} is a file, not a directory"),
    ("logdir read-only", "error: --logdir {} is not writable"),
    ("logdir sweep root", "error: --logdir {0} holds other runs ({0}/chemical-chain/ecl/s0)")])
def test_a_logdir_that_is_a_file_not_writable_or_a_sweep_root_is_refused_in_one_line(refused, case, words):
    if case not in refused:
        pytest.skip("running as root without mount namespaces: no way to make a directory read-only")
    result, logdir = refused[case]
    assert result["code"] == 2 and one_error_line(result["stderr"]).startswith(words.format(logdir)), result
    if case == "logdir file":
        assert logdir.read_text() == "not a run dir\n"
    elif case == "logdir read-only":
        assert not logdir.exists()
    else:  # nothing written into the sweep's root
        assert _tree(logdir) == refused["sweep root before"]


def test_both_checkpoints_unreadable_is_one_line_and_the_run_restarts_from_its_replay(refused, base_run):
    result, run_dir = refused["checkpoints"]
    line = one_error_line(result["stderr"])
    assert result["code"] == 2 and line.startswith(f"error: no readable checkpoint in {run_dir / 'ckpt'} "
                                                   "(latest.pt: ")
    assert "weights_only" not in line and "--restart-from-replay" in line
    rows_before = (run_dir / "metrics.jsonl").read_text()
    rc, out, err = run("train.py", *CHAIN, "--steps", RESUMED_STEPS, *BASE, "--logdir", run_dir,
                       "--restart-from-replay")
    assert rc == 0 and "Traceback" not in err, err
    assert f"restarting {run_dir} from its replay at env step {BASE_STEPS}" in err
    final = counters(run_dir)
    assert final["env_steps"] == RESUMED_STEPS and final["replay_restarts"] == [BASE_STEPS]
    # the new agent made the updates the lost one had (its count at the checkpoint), then trained on
    old = json.loads((base_run / "ckpt" / "latest.json").read_text())["counters"]
    assert final["grad_steps"] > old["grad_steps"] and f"caught up: {old['grad_steps']} gradient steps" in err
    assert _replay_record(run_dir)["train"] > _replay_record(base_run)["train"]  # the replay kept, grown
    assert (run_dir / "metrics.jsonl").read_text().startswith(rows_before)  # the curve kept
    assert sorted(p.name for p in (run_dir / "ckpt").glob("*.damaged")) == ["latest.pt.damaged",
                                                                           "previous.pt.damaged"]


def test_a_checkpoint_that_does_not_fit_its_config_is_one_line(refused):
    result, run_dir = refused["edited config"]
    line = one_error_line(result["stderr"])
    assert result["code"] == 2 and line.startswith(f"error: {run_dir / 'ckpt'} does not fit the agent its "
                                                   "config.yaml builds (RuntimeError: ")
    assert counters(run_dir)["env_steps"] == BASE_STEPS  # nothing was overwritten


def test_every_numeric_config_key_has_a_range_or_is_declared_unbounded():
    from latent_ecl.runtime.config import Config
    from latent_ecl.runtime.ranges import RANGES, UNBOUNDED

    def numeric(cls, prefix=""):
        hints = typing.get_type_hints(cls)
        for f in dataclasses.fields(cls):
            tp, key = hints[f.name], prefix + f.name
            if dataclasses.is_dataclass(tp):
                yield from numeric(tp, key + ".")
            elif tp in (int, float, dict) or typing.get_origin(tp) is list:
                yield key

    keys = set(numeric(Config)) - {"env"}  # env keywords: each env checks its own
    assert keys - set(RANGES) - set(UNBOUNDED) == set()
    assert set(RANGES) - keys == set() and set(UNBOUNDED) <= keys
