"""A sweep on a real two-node Ray cluster on this host, run as a user would: `ray get-auth-token
--generate`, `ray start --head`, `ray start --address` (one CPU each, each node started from its
own directory), then `scripts/sweep.py --address` with a relative `--out` from a third directory.
One node's raylet is killed while its trial runs; a rerun finishes that trial from its checkpoint."""

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
RAY = Path(sys.executable).parent / "ray"
SWEEP = ["--envs", "chemical-chain", "--agents", "ecl", "--seeds", "0,1", "--preset", "tiny",
         "--steps", "1500", "--eval-episodes", "2", "--out", "sweep_rel", "ckpt_every=500"]


def _processes() -> dict[int, tuple[int, str]]:
    """{pid: (parent pid, name)} of every process, from /proc."""
    table = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                stat = Path(f"/proc/{entry}/stat").read_text()
            except OSError:
                continue
            name = stat[stat.index("(") + 1:stat.rindex(")")]
            table[int(entry)] = (int(stat[stat.rindex(")") + 2:].split()[1]), name)
    return table


def _descendants(pid: int) -> list[tuple[int, str]]:
    table, found, front = _processes(), [], [pid]
    while front:
        pid = front.pop()
        children = [p for p, (parent, _) in table.items() if parent == pid]
        found += [(p, table[p][1]) for p in children]
        front += children
    return found


def _open_trial_log(pid: int) -> Path | None:
    """The trial.log a process has open (a sweep trial's worker writes its output there)."""
    try:
        fds = os.listdir(f"/proc/{pid}/fd")
    except OSError:
        return None
    for fd in fds:
        try:
            target = Path(os.readlink(f"/proc/{pid}/fd/{fd}"))
        except OSError:
            continue
        if target.name == "trial.log":
            return target
    return None


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class LocalCluster:
    """Ray nodes on this host, each a `ray start --block` in its own process group, so that stopping
    the cluster ends exactly these nodes (not another Ray on the machine, as `ray stop` would)."""

    def __init__(self, base: Path, env: dict):
        self.base, self.env, self.port, self.nodes = base, env, _free_port(), []

    def start(self, name: str, *args: str) -> subprocess.Popen:
        cwd = self.base / name
        cwd.mkdir()
        log = cwd / "ray_start.log"
        node = subprocess.Popen([str(RAY), "start", "--block", "--num-cpus", "1", "--temp-dir",
                                 str(self.base / "ray"), "--disable-usage-stats", *args],
                                cwd=cwd, env=self.env, stdout=log.open("w"), stderr=subprocess.STDOUT,
                                start_new_session=True)
        self.nodes.append(node)
        deadline = time.time() + 120
        while "block forever" not in log.read_text():
            assert node.poll() is None and time.time() < deadline, log.read_text()
            time.sleep(0.5)
        return node

    def raylet(self, node: subprocess.Popen) -> int:
        (pid,) = [p for p, name in _descendants(node.pid) if name == "raylet"]
        return pid

    def stop(self) -> None:
        """SIGTERM each node (`ray start --block` then stops its processes), then SIGKILL what is left
        of its process group (a worker whose raylet died)."""
        for node in reversed(self.nodes):
            _signal_group(node.pid, signal.SIGTERM)
        for node in reversed(self.nodes):
            try:
                node.wait(60)
            except subprocess.TimeoutExpired:
                pass
            _signal_group(node.pid, signal.SIGKILL)
            node.wait(10)


def _signal_group(pid: int, sig: int) -> None:
    try:
        os.killpg(pid, sig)
    except ProcessLookupError:
        pass


@pytest.mark.cluster
def test_a_sweep_on_a_two_node_cluster_lands_in_one_out_reports_a_dead_node_and_resumes(tmp_path):
    pytest.importorskip("ray")
    # a short root: Ray's unix sockets live under --temp-dir, and their paths must fit in 107 bytes
    base = Path(tempfile.mkdtemp(prefix="rc", dir="/tmp"))
    subprocess.run([str(RAY), "get-auth-token", "--generate"], env={**os.environ, "HOME": str(base)},
                   check=True, capture_output=True, timeout=60)
    env = {**os.environ, "RAY_AUTH_TOKEN_PATH": str(base / ".ray" / "auth_token"),
           "RAY_worker_niceness": "0", "OMP_NUM_THREADS": "1", "RAY_USAGE_STATS_ENABLED": "0",
           # the workers import this checkout, wherever the venv's editable install points
           "PYTHONPATH": os.pathsep.join([str(ROOT), *filter(None, [os.environ.get("PYTHONPATH")])])}
    cluster = LocalCluster(base, env)
    driver = tmp_path / "driver"
    driver.mkdir()
    address = f"127.0.0.1:{cluster.port}"

    def sweep() -> subprocess.Popen:
        return subprocess.Popen([sys.executable, str(ROOT / "scripts" / "sweep.py"), *SWEEP,
                                 "--address", address], cwd=driver, env=env, text=True,
                                stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        cluster.start("head", "--head", "--port", str(cluster.port), "--include-dashboard", "false")
        second = cluster.start("node2", "--address", address)
        first_run = sweep()
        # the trial on the second node: the one its worker holds the log of; kill the node's raylet
        # once that trial has a checkpoint
        deadline, log = time.time() + 300, None
        while log is None or not (log.parent / "ckpt" / "latest.pt").exists():
            assert first_run.poll() is None and time.time() < deadline, first_run.communicate()[0]
            time.sleep(0.5)
            logs = [_open_trial_log(pid) for pid, _ in _descendants(second.pid)]
            log = log or next((path for path in logs if path is not None), None)
        os.kill(cluster.raylet(second), signal.SIGKILL)
        output = first_run.communicate(timeout=300)[0]
        (tmp_path / "first_run.out").write_text(output)
        planned = driver / "sweep_rel" / "chemical-chain" / "ecl"
        lost = log.parent
        # both trials in the one planned --out, none in a node's own directory
        assert lost.parent == planned, (lost, output)
        assert not list((base / "head").glob("sweep_rel")) + list((base / "node2").glob("sweep_rel"))
        finished = planned / ("s1" if lost.name == "s0" else "s0")
        assert json.loads((finished / "sweep.json").read_text())["status"] == "done", output
        # the lost trial: a non-zero exit with the count; its cause in the summary and in its log
        assert first_run.returncode == 1, output
        assert "1 of 2 trials failed" in output
        summary = output[output.index("[sweep] summary"):]
        (row,) = [line for line in summary.splitlines() if f"chemical-chain ecl {lost.name}" in line]
        assert "failed" in row and "Died" in row, summary
        assert "error" in summary.splitlines()[1]
        assert not (lost / "sweep.json").exists()
        assert "Died" in (lost / "trial.log").read_text().split("FAILED", 1)[1]
        # the rerun (the second node is gone): the lost trial resumes from its checkpoint and finishes
        rerun = sweep()
        output = rerun.communicate(timeout=300)[0]
        (tmp_path / "rerun.out").write_text(output)
        assert rerun.returncode == 0, output
        assert "1 to run (1 resumed)" in output and "1 done before" in output
        assert json.loads((lost / "sweep.json").read_text())["env_steps"] == 1500
        resumed_at = json.loads((lost / "resumes.json").read_text())
        assert len(resumed_at) == 1 and resumed_at[0]["step"] >= 500, resumed_at
    finally:
        cluster.stop()
        shutil.rmtree(base, ignore_errors=True)
