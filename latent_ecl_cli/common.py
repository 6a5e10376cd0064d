"""Shared plumbing of the commands: one-line `error:` messages, help that names every default, the
env ids by family, and the start-up line naming the rendering backend."""

from __future__ import annotations

import argparse
import functools
import sys
import warnings
from pathlib import Path

import envs
import latent_ecl
from envs import EnvError
from latent_ecl.errors import Interrupted, UserError


def cli(main):
    """Run `main`; a UserError / EnvError exits with `error: <message>` (status 2), no traceback. A
    training stopped by SIGINT / SIGTERM (it saved a checkpoint) exits with 128 + the signal; a
    Ctrl-C anywhere else with 130, in one line. The project's own warnings print as `warning: ...`."""
    @functools.wraps(main)
    def wrapper(argv=None, prog=None):
        previous = warnings.showwarning
        warnings.showwarning = _show_warning
        try:
            return main(argv, prog)
        except Interrupted as e:
            print(f"interrupted: {e}", file=sys.stderr)
            raise SystemExit(e.exit_code) from None
        except (UserError, EnvError) as e:
            print(f"error: {e}", file=sys.stderr)
            raise SystemExit(2) from None
        except KeyboardInterrupt:
            print("interrupted: stopped without saving; a training run resumes from its last checkpoint "
                  "when the same command is rerun", file=sys.stderr)
            raise SystemExit(130) from None
        finally:
            warnings.showwarning = previous
    return wrapper


_OWN = tuple(str(Path(module.__file__).resolve().parent) for module in (envs, latent_ecl))


def _show_warning(message, category, filename, lineno, file=None, line=None):
    """One `warning: message` line for the project's own warnings (they name the file and the fix);
    any other library's warning as Python prints it."""
    if issubclass(category, UserWarning) and str(Path(filename).resolve()).startswith(_OWN):
        print(f"warning: {message}", file=sys.stderr if file is None else file)
    else:
        _python_show_warning(message, category, filename, lineno, file, line)


_python_show_warning = warnings.showwarning


class HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """The description as written; an option that takes a value gets its default appended to its
    help (unless the help names it already), a required one `(required)`."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if not action.option_strings or action.nargs == 0 or action.default is argparse.SUPPRESS:
            return text  # positionals and on/off flags
        if action.required:
            return f"{text} (required)"
        if "default" in text:
            return text
        return f"{text} (default: %(default)s)"


def parser(prog: str, doc: str | None) -> argparse.ArgumentParser:
    return argparse.ArgumentParser(prog=prog, description=doc, formatter_class=HelpFormatter)


def env_families() -> str:
    """The registered env ids, grouped by family (the part before the first `-`) and kind:
    `pixels: cartpole-distractor, dmc-* (12 ids), ...; state: chemical-{chain,collider,...}, ...`."""
    by_kind: dict[str, dict[str, list[str]]] = {}
    for env_id in envs.list_envs():
        by_kind.setdefault(envs.spec(env_id).kind, {}).setdefault(env_id.split("-")[0], []).append(env_id)
    order = {kind: i for i, kind in enumerate(("pixels", "vector", "state"))}
    parts = []
    for kind, families in sorted(by_kind.items(), key=lambda item: order.get(item[0], len(order))):
        names = []
        for family, ids in families.items():
            if len(ids) == 1:
                names.append(ids[0])
            elif len(ids) <= 4:
                names.append(f"{family}-{{{','.join(i[len(family) + 1:] for i in ids)}}}")
            else:
                names.append(f"{family}-* ({len(ids)} ids)")
        parts.append(f"{kind}: {', '.join(names)}")
    return "; ".join(parts)


def env_help() -> str:
    return f"env id. {env_families()}. Every id: `latent-ecl envs` (envs.list_envs())"


def announce_rendering(make_env, quiet: bool = False) -> None:
    """Print the off-screen GL backend once at start-up, for envs that render frames."""
    if make_env.kind == "pixels" and not quiet:
        from envs import rendering

        rendering.select_backend(verbose=True)
