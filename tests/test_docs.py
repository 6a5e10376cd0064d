"""The documentation works as written.

- Every command of the `bash` blocks of README.md and docs/usage.md runs, in document order, each in
  a fresh `bash` with only the venv activated (its bin/ first on PATH, VIRTUAL_ENV set; one torch
  thread, for the shared CI cores), all in one scratch directory, so an `evaluate --run runs/x`
  finds the `runs/x` its documented `train` made. Every `python` block runs too.
- The budget is cut, by rewriting the command line here (the commands know nothing of tests):
  `train` to 300 env steps and 64-step episodes, `evaluate` to 1 episode and 2 identifiability
  episodes, `export` to 1 short episode, `compare` to 50 bootstrap resamples, `gallery` to 3
  steps, `cmi-pools` to small pools. A `sweep` runs with `--dry-run` as written (its whole grid
  checked), then inline, its first trial only (first env, agent and seed) at the train budget,
  so the commands after it find run dirs. `demo` and `bench` (minutes long), `tensorboard` and
  `ray` (servers) run with `--help`.
- Not run: `make ...` lines (they build the venv this test runs in, or run the test suite or the
  demo, which CI runs itself), the `git clone` / `cd` of the set-up. `source .venv/bin/activate`
  is checked to put `latent-ecl` on the PATH. `ray` lines need the sweep extra (`make sweep-venv`).
- README.md is at most 150 lines; every relative link of README.md and docs/**/*.md resolves, to a
  file and, for a `#anchor` into a Markdown file, to one of its headings.
"""

from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
VENV_BIN = Path(sys.executable).parent  # the venv the tests run in (make creates .venv/)
COMMAND_DOCS = [ROOT / "README.md", ROOT / "docs" / "usage.md"]
MAX_README_LINES = 150

TRAIN_BUDGET = {"--steps": "300"}
# every env takes it (in env steps: 32 agent steps of cartpole-distractor, which repeats each action
# twice; the intervention test needs 30), and evaluate reads it from the run's config
EPISODE_LENGTH = "env.episode_length=64"
BUDGET = {  # latent-ecl command -> options set to a tiny value (replaced where given, else added)
    "train": TRAIN_BUDGET,
    "evaluate": {"--episodes": "1", "--ident-episodes": "2"},
    "export": {"--episodes": "1", "--max-steps": "20"},
    "compare": {"--reps": "50"},
    "gallery": {"--steps": "3"},
    "cmi-pools": {"--fresh": "300", "--sizes": "100,200"},
    "sweep": {"--steps": "300", "--eval-episodes": "1"},
}
HELP_ONLY = {"demo", "bench"}  # minutes long at any budget: their --help
SERVERS = {"tensorboard", "ray"}  # long-running: their --help
SETUP = {"git", "cd"}  # the clone itself


def code_blocks(path: Path, languages: tuple[str, ...]) -> list[str]:
    return [m.group(2) for m in re.finditer(r"^```(\w*)\n(.*?)^```", path.read_text(), re.M | re.S)
            if m.group(1) in languages]


def shell_commands(block: str) -> list[str]:
    """The block's commands: continuation lines joined, comment lines dropped."""
    joined = re.sub(r"\\\n\s*", " ", block)
    return [line.strip() for line in joined.splitlines() if line.strip() and not line.strip().startswith("#")]


def _assignments(words: list[str]) -> int:
    """How many leading words are VAR=value assignments."""
    n = 0
    while n < len(words) and re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*=.*", words[n]):
        n += 1
    return n


def _split(command: str) -> tuple[list[str], list[str]]:
    """(leading VAR=value assignments, argv); comments dropped."""
    words = shlex.split(command, comments=True)
    n = _assignments(words)
    return words[:n], words[n:]


def _set_options(argv: list[str], options: dict[str, str]) -> list[str]:
    """argv with each option's value replaced, or the option added after the subcommand."""
    out = list(argv)
    for option, value in options.items():
        if option in out:
            out[out.index(option) + 1] = value
        else:
            out[2:2] = [option, value]
    return out


def runnable(command: str) -> list[tuple[str, list[str]]]:
    """What the test runs for a documented command: [(why, argv)], empty for a line it does not run."""
    assignments, argv = _split(command)
    if not argv or argv[0] in SETUP or argv[0] == "make":
        return []
    if argv[0] == "source":
        return [("activate", argv)]
    if argv[0] in SERVERS:
        return [("help", assignments + argv[:2 if argv[0] == "ray" else 1] + ["--help"])]
    if argv[0] != "latent-ecl" or len(argv) < 2:
        return [("verbatim", assignments + argv)]
    command_name = argv[1]
    if command_name in HELP_ONLY:
        return [("help", argv[:2] + ["--help"])]
    cut = _set_options(argv, BUDGET.get(command_name, {}))
    if command_name == "train":
        return [("budget", assignments + cut + [EPISODE_LENGTH])]
    if command_name == "sweep":
        dry = argv if "--dry-run" in argv else argv + ["--dry-run"]
        first = {option: argv[argv.index(option) + 1].split(",")[0]
                 for option in ("--envs", "--agents", "--seeds") if option in argv}
        inline = _set_options(cut, first)
        inline = [w for w in inline if w != "--dry-run"] + (["--inline"] if "--inline" not in inline else [])
        return [("dry-run", assignments + dry), ("budget", assignments + inline + [EPISODE_LENGTH])]
    return [("budget", assignments + cut)]


def _environment(home: Path) -> dict[str, str]:
    """A fresh environment with only the venv activated."""
    return {"PATH": f"{VENV_BIN}{os.pathsep}/usr/local/bin{os.pathsep}/usr/bin{os.pathsep}/bin",
            "VIRTUAL_ENV": str(VENV_BIN.parent), "HOME": os.environ.get("HOME", str(home)),
            "LANG": "C.UTF-8", "TMPDIR": os.environ.get("TMPDIR", "/tmp"), "OMP_NUM_THREADS": "1"}


def test_readme_is_short():
    lines = (ROOT / "README.md").read_text().splitlines()
    assert len(lines) <= MAX_README_LINES, f"README.md has {len(lines)} lines; at most {MAX_README_LINES}"


def _slug(heading: str) -> str:
    """GitHub's anchor of a heading."""
    text = re.sub(r"[`*_]|\[([^]]*)\]\([^)]*\)", r"\1", heading.strip().lower())
    return re.sub(r"[^\w\- ]", "", text).replace(" ", "-")


def _anchors(path: Path) -> set[str]:
    text = re.sub(r"^```.*?^```", "", path.read_text(), flags=re.M | re.S)
    return {_slug(m.group(1)) for m in re.finditer(r"^#+\s+(.*)$", text, re.M)}


def test_every_relative_link_resolves():
    docs = [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]
    broken, checked = [], 0
    for doc in docs:
        text = re.sub(r"^```.*?^```", "", doc.read_text(), flags=re.M | re.S)  # not links in code
        for target in re.findall(r"!?\[[^\]]*\]\(([^)\s]+)(?:\s+\"[^\"]*\")?\)", text):
            if re.match(r"[a-z]+:", target):  # http(s), mailto: not checked here
                continue
            checked += 1
            path_part, _, anchor = target.partition("#")
            path = (doc.parent / path_part).resolve() if path_part else doc
            if not path.exists():
                broken.append(f"{doc.relative_to(ROOT)}: {target} (no {path_part})")
            elif anchor and path.suffix == ".md" and anchor not in _anchors(path):
                broken.append(f"{doc.relative_to(ROOT)}: {target} (no heading #{anchor} in {path.name})")
    assert checked > 20
    assert not broken, "broken links:\n" + "\n".join(broken)


def test_the_commands_are_rewritten_to_a_tiny_budget_and_the_long_ones_to_help():
    """The rewriting itself (the documented commands' test below takes minutes)."""
    assert runnable("make venv    # .venv/") == [] and runnable("git clone <this repo> x && cd x") == []
    assert runnable("latent-ecl train --env physical --agent cdl --steps 20000 --logdir runs/p") == [
        ("budget", ["latent-ecl", "train", "--env", "physical", "--agent", "cdl", "--steps", "300",
                    "--logdir", "runs/p", EPISODE_LENGTH])]
    assert runnable("latent-ecl evaluate --run runs/p") == [("budget", [
        "latent-ecl", "evaluate", "--ident-episodes", "2", "--episodes", "1", "--run", "runs/p"])]
    assert runnable("latent-ecl demo --out runs/demo") == [("help", ["latent-ecl", "demo", "--help"])]
    assert runnable("RAY_X=0 ray start --head --port 6379") == [
        ("help", ["RAY_X=0", "ray", "start", "--help"])]
    dry, inline = runnable("latent-ecl sweep --envs a,b --agents ecl --seeds 3,4 --out runs/s")
    assert dry == ("dry-run", ["latent-ecl", "sweep", "--envs", "a,b", "--agents", "ecl", "--seeds",
                               "3,4", "--out", "runs/s", "--dry-run"])
    assert [inline[1][inline[1].index(option) + 1] for option in ("--envs", "--agents", "--seeds")] == [
        "a", "ecl", "3"] and "--inline" in inline[1]


def _documented_commands() -> list[tuple[Path, str]]:
    out = []
    for doc in COMMAND_DOCS:
        for block in code_blocks(doc, ("bash", "sh", "shell")):
            out += [(doc, command) for command in shell_commands(block)]
    return out


@pytest.mark.learning
def test_every_documented_command_runs(tmp_path):
    """Each command of the docs' bash and python blocks, in order, in one scratch directory."""
    env = _environment(tmp_path)
    failures, ran = [], 0
    ray_installed = (VENV_BIN / "ray").exists()
    for doc, command in _documented_commands():
        for why, argv in runnable(command):
            if why == "activate":
                activate = VENV_BIN / "activate"
                assert argv == ["source", ".venv/bin/activate"], f"{doc.name}: {command}"
                check = f"source {shlex.quote(str(activate))} && command -v latent-ecl"
                done = subprocess.run(["bash", "-c", check], capture_output=True, text=True,
                                      env={"PATH": "/usr/bin:/bin"}, timeout=60)
                if done.returncode != 0 or not done.stdout.strip().startswith(str(VENV_BIN)):
                    failures.append(f"{doc.name}: {command}\n  -> {done.stdout}{done.stderr}")
                continue
            n = _assignments(argv)
            if argv[n] == "ray" and not ray_installed:
                continue  # the sweep extra is not installed here (`make sweep-venv`)
            line = " ".join(argv[:n] + [shlex.quote(w) for w in argv[n:]])
            done = subprocess.run(["bash", "-c", line], cwd=tmp_path, env=env, capture_output=True,
                                  text=True, timeout=900)
            ran += 1
            if done.returncode != 0:
                tail = (done.stdout + done.stderr).replace("\r", "\n").strip().splitlines()[-12:]
                failures.append(f"{doc.name}: {command}\n  ran ({why}): {line}\n"
                                f"  exit {done.returncode}:\n    " + "\n    ".join(tail))
    for doc in COMMAND_DOCS:
        for code in code_blocks(doc, ("python",)):
            done = subprocess.run([str(VENV_BIN / "python"), "-c", code], cwd=tmp_path, env=env,
                                  capture_output=True, text=True, timeout=300)
            ran += 1
            if done.returncode != 0:
                failures.append(f"{doc.name}: python block\n{code}\n  -> {done.stderr[-2000:]}")
    assert ran > 20
    assert not failures, "documented commands that do not run:\n\n" + "\n\n".join(failures)

