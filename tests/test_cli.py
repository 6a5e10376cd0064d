"""The `latent-ecl` command line: the installed entry point, every command's --help, what the
commands print while they run (the rendering backend, progress bars, formatted tables)."""

import argparse
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

import envs
from latent_ecl import api
from latent_ecl.eval.evaluate import graph_text
from latent_ecl.eval.identifiability import action_gain, identifiability, joined_r2, kernel_fits
from latent_ecl_cli.main import COMMANDS, run

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent  # the venv's bin/, where the entry point is installed


def _parser(command: str, monkeypatch) -> argparse.ArgumentParser:
    """The parser `latent-ecl COMMAND` builds (caught at its parse_args)."""
    seen = {}

    def caught(self, args=None, namespace=None):
        seen["parser"] = self
        raise SystemExit(0)

    monkeypatch.setattr(argparse.ArgumentParser, "parse_args", caught)
    with pytest.raises(SystemExit):
        run(command, [], f"latent-ecl {command}")
    return seen["parser"]


@pytest.mark.parametrize("command", list(COMMANDS))
def test_every_option_of_every_command_says_what_it_is_and_its_default(command, monkeypatch):
    parser = _parser(command, monkeypatch)
    formatter = parser._get_formatter()
    for action in parser._actions:
        if isinstance(action, argparse._HelpAction):
            continue
        assert action.help, f"{command} {action.option_strings or action.dest}: no help text"
        text = formatter._get_help_string(action) % {"default": action.default}
        if action.option_strings and action.nargs != 0:  # options that take a value
            assert "(required)" in text or "default" in text, f"{command} {action.option_strings}: {text}"
        if action.choices:
            assert f"{{{','.join(map(str, action.choices))}}}" in parser.format_help()


def test_env_options_name_every_family_and_where_the_ids_are(monkeypatch):
    for command, option in (("train", "--env"), ("sweep", "--envs")):
        (action,) = [a for a in _parser(command, monkeypatch)._actions if option in a.option_strings]
        for family in {i.split("-")[0] for i in envs.list_envs()}:
            assert family in action.help, (command, family)
        assert "latent-ecl envs" in action.help
    (env,) = [a for a in _parser("train", monkeypatch)._actions if "--env" in a.option_strings]
    assert "envs.list_envs()" in env.help


def test_the_entry_point_is_on_the_venvs_path_and_runs_the_scripts_code(tmp_path):
    env = dict(os.environ, PATH=f"{BIN}{os.pathsep}{os.environ['PATH']}")
    top = subprocess.run(["latent-ecl", "--help"], capture_output=True, text=True, env=env, timeout=60,
                         cwd=tmp_path)
    assert top.returncode == 0 and all(name in top.stdout for name in COMMANDS), top.stdout
    helped = subprocess.run(["latent-ecl", "train", "--help"], capture_output=True, text=True, env=env,
                            timeout=120, cwd=tmp_path)
    assert helped.returncode == 0, helped.stderr
    assert "usage: latent-ecl train" in helped.stdout and "(default: cpu)" in helped.stdout
    script = subprocess.run([sys.executable, str(ROOT / "scripts" / "train.py"), "--help"],
                            capture_output=True, text=True, timeout=120)
    same = script.stdout.replace("python scripts/train.py", "latent-ecl train")
    assert same.split() == helped.stdout.split()
    wrong = subprocess.run(["latent-ecl", "trian"], capture_output=True, text=True, env=env, timeout=60)
    assert wrong.returncode == 2 and "Did you mean 'train'?" in wrong.stderr


def test_kernel_fits_counts_the_progress_calls_of_each_fit():
    rng = np.random.default_rng(0)
    n, groups = 96, np.repeat(np.arange(4), 24)
    blocks = {b: rng.normal(size=(n, 3)) for b in ("a", "b", "c")}
    factors = {"x": rng.normal(size=(n, 2)), "y": rng.normal(size=(n, 1))}
    counts = {}

    def counter(name):
        def tick():
            counts[name] = counts.get(name, 0) + 1
        return tick

    identifiability(blocks, factors, groups, progress=counter("identifiability"))
    joined_r2(blocks, factors, groups, progress=counter("joined_r2"))
    action_gain(blocks, factors, rng.normal(size=(n, 4)), groups, progress=counter("action_gain"))
    assert counts == kernel_fits(len(blocks), len(factors))


def test_state_results_print_as_numbers_not_dicts():
    result = {"graph": {"f1": 0.91234, "roc_auc": None}, "graph_detectable": {"f1": 0.5},
              "prediction": {"id": 0.271699994802475, "ood": None}}
    text = graph_text(result)
    assert "{" not in text and "0.2717" not in text
    assert "graph F1 0.912, ROC AUC n/a; against the detectable edges F1 0.500" in text
    assert "one-step prediction accuracy: in distribution 0.272, out of distribution n/a" in text


def test_robosuite_start_up_lines_are_silenced():
    code = "import envs; env = envs.make('manipulation-reach', seed=0); env.reset(); env.close(); print('ok')"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr
    assert "robosuite" not in out.stderr, out.stderr


def test_the_training_bar_has_no_empty_field(tmp_path, capsys):
    api.train(envs.factory("chemical-chain"), "ecl", tmp_path / "run", "tiny", steps=400,
              overrides=["log_every=100"])
    bar = capsys.readouterr().err.replace("\r", "\n")
    assert "stage=random" in bar, bar[-2000:]  # ECL's stages, named
    assert "=," not in bar and "=]" not in bar, bar[-2000:]


def _stream(cmd: list[str], stop_at: str, timeout: float) -> list[tuple[float, str]]:
    """(seconds since start, line) of a command's merged output, a line per \\r or \\n, until a line
    holds `stop_at` (then the command is killed) or it exits."""
    start = time.monotonic()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=dict(os.environ))
    lines: list[tuple[float, str]] = []

    def read():
        buf = b""
        while chunk := os.read(proc.stdout.fileno(), 4096):
            buf += chunk
            *done, buf = buf.replace(b"\r", b"\n").split(b"\n")
            lines.extend((time.monotonic() - start, d.decode(errors="replace")) for d in done if d.strip())
            if any(stop_at in text for _, text in lines):
                break

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    reader.join(timeout)
    proc.kill()
    proc.wait()
    return lines


def test_evaluate_shows_progress_before_the_identifiability_fit(tmp_path):
    """A pixel run's evaluation: the rendering backend and the episodes' bar come out while the
    episodes run, before the identifiability fit starts (not all at once at the end)."""
    from test_trainer import FAST

    run_dir = tmp_path / "run"
    api.train(envs.factory("cartpole-distractor"), "ifactor", run_dir, "tiny", steps=300,
              overrides=list(FAST), quiet=True)
    lines = _stream([str(BIN / "latent-ecl"), "evaluate", "--run", str(run_dir), "--episodes", "2",
                     "--ident-episodes", "2"], stop_at="[eval] identifiability fits", timeout=300)
    text = [t for _, t in lines]
    assert any("rendering off-screen with MuJoCo's" in t for t in text), text
    first = next(t for t, line in lines if line.startswith("[eval] episodes"))
    fit = next(t for t, line in lines if line.startswith("[eval] identifiability fits"))
    returns = next(t for t, line in lines if line.startswith("[eval] return"))
    assert first < returns < fit and fit - first > 0.5, lines
