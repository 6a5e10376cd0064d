"""Sweeps: a grid of env x agent x seed, each trial an ordinary run dir `OUT/ENV/AGENT/sSEED`.

    trials = plan(["chemical-chain"], ["ecl", "cdl"], [0, 1, 2], "runs/sweep", preset="cpu")
    summary = run_sweep(trials, partial(train_and_evaluate, env_factory=envs.factory))

A trial that finished (train, then evaluate) leaves `sweep.json` with `"status": "done"` in its run
dir and is skipped on a rerun; any other trial runs again, and training resumes from its last
checkpoint, so a killed worker loses at most `ckpt_every` env steps and nothing is trained twice.
A failed trial is reported with its cause (in the summary's error column and at the end of its
`trial.log`) and does not stop the others; the sweep then exits non-zero.
A trial may also be evaluated by further policies (pixel agents: the policy's mode and its samples),
each into `eval_POLICY.json` beside `eval.json`; a done trial that lacks one runs again for it alone
(training a finished run is a no-op, and an evaluation already on file for the final checkpoint is kept).

Trials run as Ray tasks (`executor="ray"`, the default; a local Ray with the machine's cores, or
an existing cluster by `address`), one fresh worker process per trial, or one after another in
this process (`executor="inline"`, no Ray needed). On a cluster the sweep's root must be on a
filesystem every node sees: run dirs are absolute paths fixed on the driver, which writes a
`sweep.planned` token into each before submitting it, and a trial whose node does not find that
token there fails at once (RunDirNotSharedError, naming the path and the node) instead of training
into a directory of its own.
"""

from __future__ import annotations

import contextlib
import functools
import json
import math
import os
import socket
import time
import traceback
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

from latent_ecl.errors import Interrupted, RunDirNotSharedError, UserError
from latent_ecl.formatting import format_number
from latent_ecl.runtime.lock import RunDirBusy, run_lock
from latent_ecl.runtime.provenance import code_version

DONE_FILE = "sweep.json"
LOG_FILE = "trial.log"
PLANNED_FILE = "sweep.planned"  # the driver's token: the trial's node sees the run dir it planned
EXECUTORS = ("ray", "inline")
ERROR_WIDTH = 90  # the summary's error column (the whole cause: the FAILED line and the trial's log)


@dataclass(frozen=True)
class Trial:
    env: str
    agent: str
    seed: int
    run_dir: str
    preset: str = "cpu"
    steps: int | None = None
    overrides: tuple[str, ...] = field(default_factory=tuple)
    eval_episodes: int = 10
    eval_policy: str = "mode"  # pixel agents: act with the policy's mode or sample from it
    other_policies: tuple[str, ...] = ()  # further evaluations, each into RUN/eval_POLICY.json

    def __post_init__(self):
        # absolute where the trial is made (the driver): a worker elsewhere, in another working
        # directory, writes where the driver planned (unpickling on the worker does not run this)
        object.__setattr__(self, "run_dir", os.path.abspath(self.run_dir))

    @property
    def name(self) -> str:
        return f"{self.env} {self.agent} s{self.seed}"

    @property
    def log(self) -> Path:
        return Path(self.run_dir) / LOG_FILE

    def evaluations(self) -> dict[str, Path]:
        """{policy: the file its evaluation goes to}: eval.json for `eval_policy`, then the others."""
        run = Path(self.run_dir)
        return {self.eval_policy: run / "eval.json",
                **{policy: run / f"eval_{policy}.json" for policy in self.other_policies}}

    def command(self) -> str:
        """The `latent-ecl train` command this trial amounts to (recorded in sweep.json and the report)."""
        steps = [] if self.steps is None else ["--steps", str(self.steps)]
        return " ".join(["latent-ecl train", "--env", self.env, "--agent", self.agent,
                         "--preset", self.preset, *steps, "--seed", str(self.seed),
                         "--logdir", self.run_dir, *self.overrides])


def plan(envs: list[str], agents: list[str], seeds: list[int], out: str | Path, preset: str = "cpu",
         steps: int | None = None, overrides: list[str] = (), eval_episodes: int = 10,
         eval_policy: str = "mode", other_policies: list[str] = ()) -> list[Trial]:
    """Every env x agent x seed trial, in that order, each with its run dir under `out`."""
    for label, values in (("envs", envs), ("agents", agents), ("seeds", seeds)):
        if not values:
            raise UserError(f"a sweep needs at least one of --{label}")
        if len(set(values)) != len(values):
            raise UserError(f"--{label} lists a value twice: {', '.join(map(str, values))}")
    if eval_policy in other_policies or len(set(other_policies)) != len(other_policies):
        raise UserError(f"--policy lists a policy twice: {', '.join([eval_policy, *other_policies])}")
    if any(int(seed) < 0 for seed in seeds):
        raise UserError(f"--seeds must be integers >= 0; got {', '.join(map(str, seeds))}")
    if eval_episodes < 1:
        raise UserError(f"--eval-episodes must be >= 1; got {eval_episodes}")
    return [Trial(env, agent, int(seed), str(Path(out) / env / agent / f"s{seed}"), preset, steps,
                  tuple(overrides), eval_episodes, eval_policy, tuple(other_policies))
            for env in envs for agent in agents for seed in seeds]


def status(trial: Trial) -> str:
    """`done` (finished, with the evaluation of each further policy on file: skipped on a rerun),
    `partial` (started: resumes from its checkpoint, or restarts where it has none yet) or `new`."""
    further = [path for policy, path in trial.evaluations().items() if policy != trial.eval_policy]
    if _done_marker(trial) is not None and all(path.exists() for path in further):
        return "done"
    return "partial" if (Path(trial.run_dir) / "config.yaml").exists() else "new"


def has_checkpoint(trial: Trial) -> bool:
    """Whether the trial's training resumes from a checkpoint (else it starts at env step 0)."""
    from latent_ecl.runtime.rundir import RunDir  # torch: not for the sweep's planning alone

    return RunDir(trial.run_dir).resumed


def check_trials(trials: list[Trial], env_factory: Callable) -> None:
    """Resolve every (env, agent) config of the trials, overrides included, and check the evaluation
    policy: a bad env, agent, override or policy fails here, before any trial runs."""
    from latent_ecl import api  # the entry points sit above runtime/
    from latent_ecl.agents.registry import resolve
    from latent_ecl.eval.evaluate import check_policy
    from latent_ecl.runtime.config import agent_family

    for env_id in dict.fromkeys(t.env for t in trials):
        make_env = env_factory(env_id)
        for t in {t.agent: t for t in trials if t.env == env_id}.values():
            api.config(make_env, t.agent, t.preset, 0, t.steps, list(t.overrides))
            for policy in t.evaluations():
                check_policy(resolve(t.agent, agent_family(make_env.kind)), policy)


def train_and_evaluate(trial: Trial, env_factory: Callable) -> dict:
    """The real trial: train (or resume) into the trial's run dir, then evaluate it by each of its
    policies, but for an evaluation already on file for this checkpoint (same env steps, policy and
    episodes: a trial rerun for a further policy)."""
    from latent_ecl import api  # the entry points sit above runtime/

    make_env = env_factory(trial.env)
    counters = api.train(make_env, trial.agent, trial.run_dir, trial.preset, trial.seed, trial.steps,
                         list(trial.overrides), quiet=True)
    results = {}
    for policy, path in trial.evaluations().items():
        results[policy] = _evaluation_on_file(path, int(counters["env_steps"]), policy, trial.eval_episodes)
        if results[policy] is None:
            results[policy] = api.evaluate(trial.run_dir, make_env, trial.eval_episodes, policy, quiet=True,
                                           out=path)
    result = results[trial.eval_policy]
    # train_wall_s: the run's training clock, summed over its resumes (wall_s is this call's alone)
    out = {"env_steps": int(counters["env_steps"]), "train_wall_s": round(float(counters["wall_s"]), 1),
           "return_mean": result["return_mean"],
           **{f"return_{p}": results[p]["return_mean"] for p in trial.other_policies}}
    for key in ("graph", "graph_blocks"):
        if isinstance(result.get(key), dict) and "f1" in result[key]:
            out[f"{key}_f1"] = result[key]["f1"]
    return out


def _evaluation_on_file(path: Path, env_steps: int, policy: str, episodes: int) -> dict | None:
    with contextlib.suppress(ValueError, OSError):
        result = json.loads(path.read_text())
        if (result.get("env_steps"), result.get("episodes")) == (env_steps, episodes) and \
                result.get("eval_policy") in (policy, "plan"):  # state agents record "plan"
            return result
    return None


def plan_run_dirs(trials: list[Trial]) -> str:
    """On the driver: create each trial's run dir with a token of this sweep in `sweep.planned`;
    the token, for `run_marked` to check where the trial runs."""
    token = os.urandom(8).hex()
    for trial in trials:
        Path(trial.run_dir).mkdir(parents=True, exist_ok=True)
        path = Path(trial.run_dir) / PLANNED_FILE
        # a second sweep on the same --out adds its token: the first one's trials still find theirs
        earlier = []
        with contextlib.suppress(ValueError, OSError, AttributeError):
            old = json.loads(path.read_text())
            earlier = [t for t in [old.get("token"), *old.get("tokens", [])] if isinstance(t, str)]
        tmp = path.with_name(f"{PLANNED_FILE}.{os.getpid()}.tmp")
        tmp.write_text(json.dumps({"token": token, "tokens": list(dict.fromkeys([token, *earlier]))[:8],
                                   "driver": socket.gethostname(), "pid": os.getpid()}))
        os.replace(tmp, path)
    return token


def check_planned(trial: Trial, token: str) -> None:
    """Where the trial runs: RunDirNotSharedError unless its run dir holds the driver's token."""
    planned = None
    with contextlib.suppress(ValueError, OSError):
        planned = json.loads((Path(trial.run_dir) / PLANNED_FILE).read_text())
    if isinstance(planned, dict) and token in [planned.get("token"), *planned.get("tokens", [])]:
        return
    found = "another sweep's token" if isinstance(planned, dict) else "no sweep.planned"
    raise RunDirNotSharedError(
        f"{trial.run_dir} on node {socket.gethostname()} is not the run dir the sweep's driver planned "
        f"({found} there): put the sweep's --out on a filesystem every node sees")


def _one_runner(run_fn):
    """Hold the trial's run-dir lock (runtime/lock.py) while `run_fn` runs it: a trial that another
    process (a second sweep on the same --out) is running is refused with RunDirBusy, and one that
    it finished meanwhile is not run again (its marker is returned)."""
    @functools.wraps(run_fn)
    def wrapper(trial: Trial, trial_fn: Callable[[Trial], dict], planned: str | None = None) -> dict:
        if planned is not None:
            check_planned(trial, planned)
        Path(trial.run_dir).mkdir(parents=True, exist_ok=True)
        with run_lock(trial.run_dir, f"sweep trial {trial.name}"):
            if status(trial) == "done":
                return _done_marker(trial)
            return run_fn(trial, trial_fn, planned)
    return wrapper


@_one_runner
def run_marked(trial: Trial, trial_fn: Callable[[Trial], dict], planned: str | None = None) -> dict:
    """Run one trial with its output in `trial.log`; on success write the `sweep.json` marker.
    Runs where the trial runs (a Ray worker or this process); `planned`: the driver's token
    (`plan_run_dirs`), checked before anything is written."""
    if planned is not None:
        check_planned(trial, planned)
    Path(trial.run_dir).mkdir(parents=True, exist_ok=True)
    start = time.time()
    with open(trial.log, "a") as log, contextlib.redirect_stdout(log), contextlib.redirect_stderr(log):
        print(f"== {time.strftime('%Y-%m-%d %H:%M:%S')} on {socket.gethostname()} (pid {os.getpid()}): "
              f"{trial.command()}", flush=True)
        try:
            result = dict(trial_fn(trial) or {})
        except BaseException:
            traceback.print_exc()
            raise
    marker = {"status": "done", **result, "wall_s": round(time.time() - start, 1),
              "commit": code_version(), "command": trial.command(), "trial": asdict(trial)}
    previous = _done_marker(trial)
    if previous is not None:  # done before, rerun for a further policy: the training's record stays
        marker = {**previous, **result, "trial": asdict(trial),
                  "further_evaluation": {"commit": marker["commit"], "wall_s": marker["wall_s"]}}
    (Path(trial.run_dir) / DONE_FILE).write_text(json.dumps(marker, indent=2))
    return marker


def _done_marker(trial: Trial) -> dict | None:
    with contextlib.suppress(ValueError, OSError):
        marker = json.loads((Path(trial.run_dir) / DONE_FILE).read_text())
        if isinstance(marker, dict) and marker.get("status") == "done":
            return marker
    return None


def _progress_of(trial: Trial) -> str:
    """`env step N` from the last row of the trial's metrics.jsonl (cheap: reads the file's tail)."""
    path = Path(trial.run_dir) / "metrics.jsonl"
    if not path.exists():
        return "starting"
    with open(path, "rb") as f:
        f.seek(max(0, path.stat().st_size - 4096))
        lines = f.read().decode(errors="replace").strip().splitlines()
    with contextlib.suppress(ValueError, IndexError, KeyError):
        return f"env step {json.loads(lines[-1])['step']}"
    return "starting"


def run_sweep(trials: list[Trial], trial_fn: Callable[[Trial], dict], executor: str = "ray",
              cpus_per_trial: float = 1, gpus_per_trial: float | None = None, address: str | None = None,
              progress_every: float = 60.0, echo: Callable[[str], None] = print) -> dict:
    """Run every trial that is not done; the summary has one row per trial (also the skipped)."""
    if executor not in EXECUTORS:
        raise UserError(f"unknown executor {executor!r}; valid: {', '.join(EXECUTORS)}")
    states = {t: status(t) for t in trials}
    todo = [t for t in trials if states[t] != "done"]
    rows = {t: {"trial": t.name, "run_dir": t.run_dir, "status": "skipped (done)"} for t in trials
            if states[t] == "done"}
    for t in rows:
        with contextlib.suppress(ValueError, OSError):
            rows[t].update(_result_columns(json.loads((Path(t.run_dir) / DONE_FILE).read_text())))
    resumed = sum(states[t] == "partial" and has_checkpoint(t) for t in todo)
    restarted = sum(states[t] == "partial" for t in todo) - resumed
    starts = [f"{resumed} resumed"] + [f"{restarted} restarted: no checkpoint yet"] * bool(restarted)
    echo(f"[sweep] {len(trials)} trials: {len(todo)} to run ({', '.join(starts)}), {len(rows)} done before")
    planned = plan_run_dirs(todo)
    finished = [0]

    def report(trial: Trial, result: dict | None, error: BaseException | None) -> None:
        finished[0] += 1
        head = f"[sweep] [{finished[0]}/{len(todo)}] {trial.name}"
        if error is None:
            rows[trial] = {"trial": trial.name, "run_dir": trial.run_dir, "status": "done",
                           **_result_columns(result)}
            cols = rows[trial]
            extra = "".join(f", {k} {v:.3g}" for k, v in cols.items() if k.endswith("f1"))
            ret = cols.get("return_mean", float("nan"))
            echo(f"{head}: done in {cols.get('wall_s', 0):.0f} s, return {ret:.1f}{extra}")
        elif isinstance(error, RunDirBusy):  # another sweep runs it: not this sweep's failure
            rows[trial] = {"trial": trial.name, "run_dir": trial.run_dir, "status": "running elsewhere"}
            echo(f"{head}: skipped, {error}")
        else:
            rows[trial] = {"trial": trial.name, "run_dir": trial.run_dir, "status": "failed",
                           "error": _cause(error),
                           "log": str(trial.log)}
            _log_failure(trial, error)
            echo(f"{head}: FAILED ({rows[trial]['error']}); log: {trial.log}")

    if executor == "inline":
        for trial in todo:
            try:
                report(trial, run_marked(trial, trial_fn, planned), None)
            except Interrupted:  # Ctrl-C: the trial saved its checkpoint; the sweep stops
                raise
            except Exception as error:  # one trial's failure does not stop the others
                report(trial, None, error)
    else:
        _run_on_ray(todo, trial_fn, planned, cpus_per_trial, gpus_per_trial, address, progress_every, echo,
                    report)
    table = [rows[t] for t in trials]
    failed = [r for r in table if r["status"] == "failed"]
    echo(format_summary(table))
    if failed:
        echo(f"[sweep] {len(failed)} of {len(trials)} trials failed (the error column; the end of each "
             "one's trial.log); rerunning the same command resumes them")
    return {"trials": table, "failed": len(failed), "ran": len(todo), "skipped": len(trials) - len(todo)}


def _cause(error: BaseException) -> str:
    """`Type: first line of the message` (a trial's own exception, or Ray's word on a dead node)."""
    lines = str(error).strip().splitlines()
    return f"{type(error).__name__}: {lines[0] if lines else ''}"


def _log_failure(trial: Trial, error: BaseException) -> None:
    """The cause, from the driver, at the end of the trial's log: a dead node or worker leaves no
    traceback of its own there, and a trial that never reached its run dir leaves nothing."""
    with contextlib.suppress(OSError), open(trial.log, "a") as log:
        log.write(f"== {time.strftime('%Y-%m-%d %H:%M:%S')} FAILED, as the sweep's driver saw it: "
                  f"{type(error).__name__}\n{str(error).strip()}\n")


def _result_columns(marker: dict) -> dict:
    return {k: v for k, v in marker.items() if k in ("wall_s", "train_wall_s", "env_steps")
            or k.startswith("return_") or k.endswith("f1")}


def gpu_share(resources: dict[str, float], cpus_per_trial: float) -> float:
    """The GPU fraction of a trial on a Ray cluster of `resources` (`ray.cluster_resources()`): its
    GPUs shared among the trials its CPUs run at once, at most one GPU a trial (a run uses one
    device); 0 on a cluster without GPUs. Ray takes fractions in steps of 1e-4: rounded down."""
    gpus = float(resources.get("GPU", 0))
    if gpus <= 0:
        return 0.0
    concurrent = max(1, int(float(resources.get("CPU", 1)) // max(cpus_per_trial, 1e-9)))
    return min(1.0, math.floor(gpus / concurrent * 1e4) / 1e4)


def use_gpu_share(gpu_ids: list, share: float) -> None:
    """In a trial's worker, before anything renders or allocates: MuJoCo's EGL renders on the GPU
    Ray gave the trial (`MUJOCO_EGL_DEVICE_ID`, else every trial renders on GPU 0), and a share
    below one GPU caps the trial's CUDA memory at that fraction of it, so trials packed onto one
    GPU fail alone with an out-of-memory instead of starving each other."""
    if not gpu_ids:
        return
    os.environ["MUJOCO_EGL_DEVICE_ID"] = str(gpu_ids[0])
    if 0 < share < 1:
        import torch

        if torch.cuda.is_available():
            torch.cuda.set_per_process_memory_fraction(share, 0)  # device 0: the one Ray made visible


def run_on_worker(trial: Trial, trial_fn: Callable[[Trial], dict], planned: str | None, share: float) -> dict:
    """`run_marked` in a Ray worker, on its share of a GPU (`use_gpu_share`)."""
    import ray

    use_gpu_share(ray.get_gpu_ids(), share)
    return run_marked(trial, trial_fn, planned)


def _run_on_ray(todo, trial_fn, planned, cpus_per_trial, gpus_per_trial, address, progress_every, echo,
                report):
    try:
        import ray
    except ImportError:
        raise UserError("Ray is not installed: pip install -e '.[sweep]' (or run with --inline)") from None
    if not todo:
        return
    if address is None:
        # a local Ray starts its workers at nice 15: beside any other busy process the trials would
        # get a few % of a core (measured here: 2% each beside two training runs)
        os.environ.setdefault("RAY_worker_niceness", "0")
    env_vars = {k: os.environ[k] for k in ("MUJOCO_GL", "PYOPENGL_PLATFORM") if k in os.environ}
    env_vars["OMP_NUM_THREADS"] = str(max(1, int(cpus_per_trial)))
    ray.init(address=address, include_dashboard=False, log_to_driver=False, ignore_reinit_error=True,
             runtime_env={"env_vars": env_vars})
    try:
        if gpus_per_trial is None:  # the cluster's GPUs (not the driver's) shared among its concurrent trials
            gpus_per_trial = gpu_share(ray.cluster_resources(), cpus_per_trial)
        # a fresh worker process per trial (max_calls=1): no torch state leaks between trials; no
        # retries, so a crashed trial is reported (a rerun of the sweep resumes it)
        task = ray.remote(num_cpus=cpus_per_trial, num_gpus=gpus_per_trial, max_calls=1,
                          max_retries=0)(run_on_worker)
        pending = {task.remote(t, trial_fn, planned, gpus_per_trial): t for t in todo}
        echo(f"[sweep] on Ray: {ray.cluster_resources().get('CPU', 0):.0f} CPUs, {cpus_per_trial} per trial"
             + (f", {gpus_per_trial:.2f} GPU per trial" if gpus_per_trial else ""))
        last = time.time()
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1, timeout=progress_every)
            for ref in done:
                trial = pending.pop(ref)
                try:
                    report(trial, ray.get(ref), None)
                except ray.exceptions.RayTaskError as error:  # the trial raised: its own exception
                    report(trial, None, error.cause if isinstance(error.cause, BaseException) else error)
                except Exception as error:  # NodeDiedError, WorkerCrashedError, ...
                    report(trial, None, error)
            if pending and time.time() - last >= progress_every:
                last = time.time()
                echo("[sweep] running: " + "; ".join(f"{t.name} {_progress_of(t)}" for t in pending.values()
                                                     if (Path(t.run_dir) / "config.yaml").exists()))
    finally:
        ray.shutdown()


def format_summary(table: list[dict]) -> str:
    cols = ["trial", "status", "wall_s"] + ["train_wall_s"] * any("train_wall_s" in r for r in table)
    cols += ["env_steps", "return_mean"]
    cols += sorted({k for r in table for k in r if k.startswith("return_") and k != "return_mean"})
    cols += sorted({k for r in table for k in r if k.endswith("f1")})
    cols += ["error", "log"] if any("log" in r for r in table) else []

    def cell(v, col):
        text = format_number(v) if isinstance(v, float) else ("" if v is None else str(v))
        return text if col != "error" or len(text) <= ERROR_WIDTH else text[:ERROR_WIDTH - 3] + "..."
    grid = [cols] + [[cell(r.get(c), c) for c in cols] for r in table]
    widths = [max(len(row[i]) for row in grid) for i in range(len(cols))]
    lines = ["  ".join(v.ljust(w) for v, w in zip(row, widths)).rstrip() for row in grid]
    return "\n".join(["[sweep] summary", lines[0], "  ".join("-" * w for w in widths), *lines[1:]])
