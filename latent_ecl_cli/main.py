"""`latent-ecl COMMAND [options]`: the one entry point (pyproject's [project.scripts]); each command's
code is its module here, also run by `python scripts/NAME.py`."""

from __future__ import annotations

import difflib
import importlib
import sys
from pathlib import Path

# command -> (module, what it does); the order of `latent-ecl --help`
COMMANDS = {
    "train": ("latent_ecl_cli.train", "train an agent into a run dir (rerun: resume)"),
    "evaluate": ("latent_ecl_cli.evaluate", "evaluate a run: RUN/eval.json"),
    "export": ("latent_ecl_cli.export", "videos and frame strips of a pixel run, its latent mask"),
    "compare": ("latent_ecl_cli.compare", "compare runs: curves, rliable aggregates, report.md"),
    "sweep": ("latent_ecl_cli.sweep", "a grid of env x agent x seed trials, trained and evaluated"),
    "bench": ("latent_ecl_cli.bench", "throughput benchmarks as JSON"),
    "gallery": ("latent_ecl_cli.gallery", "random-action videos of the pixel envs"),
    "demo": ("latent_ecl_cli.demo", "`make demo`: train, evaluate and export pixel ECL (tiny preset)"),
    "cmi-pools": ("latent_ecl_cli.cmi_pools", "a state run's CMI-mask errors: its model or its pool"),
    "envs": ("latent_ecl_cli.envs_list", "list the env ids"),
}
# scripts/NAME.py -> its command
SCRIPTS = {"train": "train", "evaluate": "evaluate", "export_trajectories": "export", "compare": "compare",
           "sweep": "sweep", "bench": "bench", "env_gallery": "gallery", "demo": "demo",
           "cmi_pools": "cmi-pools"}


def usage() -> str:
    width = max(map(len, COMMANDS))
    lines = ["usage: latent-ecl COMMAND [options]   (latent-ecl COMMAND --help: its options)", "",
             "commands:"]
    lines += [f"  {name:<{width}}  {text}" for name, (_, text) in COMMANDS.items()]
    return "\n".join(lines)


def run(command: str, argv: list[str], prog: str):
    module = importlib.import_module(COMMANDS[command][0])
    return module.main(argv, prog)


def main(argv: list[str] | None = None) -> None:
    """The console entry point; returns nothing (a console script exits with what it returns)."""
    argv = sys.argv[1:] if argv is None else list(argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(usage())
        return
    command, rest = argv[0], argv[1:]
    if command not in COMMANDS:
        close = difflib.get_close_matches(command, COMMANDS, n=1)
        hint = f" Did you mean {close[0]!r}?" if close else ""
        print(f"error: unknown command {command!r}.{hint} Valid commands: {', '.join(COMMANDS)}",
              file=sys.stderr)
        raise SystemExit(2)
    run(command, rest, f"latent-ecl {command}")


def run_script(path: str):
    """`python scripts/NAME.py ARGS`: the command of that script, with its arguments."""
    stem = Path(path).stem
    return run(SCRIPTS[stem], sys.argv[1:], f"python scripts/{stem}.py")
