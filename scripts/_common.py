"""Shared CLI plumbing for the thin scripts: repo on sys.path, agent families, env factories."""

from __future__ import annotations

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

STATE_AGENTS = ("ecl", "ecl-con", "ecl-sco", "ecl-cit", "cdl", "reg", "mlp", "gnn")
PIXEL_AGENTS = ("ifactor", "dreamer")
AGENTS = STATE_AGENTS + PIXEL_AGENTS


def check_agent(agent: str) -> str:
    if agent not in AGENTS:
        import difflib
        close = difflib.get_close_matches(agent, AGENTS, n=1)
        hint = f" Did you mean {close[0]!r}?" if close else ""
        raise SystemExit(f"error: unknown agent {agent!r}.{hint} Valid agents: {', '.join(AGENTS)}")
    return agent


def env_factory(env_id: str):
    """make_env(seed, **kwargs) for env `env_id`; validates the id now."""
    import envs
    try:
        envs.spec(env_id)
    except KeyError as e:
        raise SystemExit(f"error: {e.args[0]}") from None

    def make_env(seed=None, **kwargs):
        return envs.make(env_id, seed=seed, **kwargs)

    make_env.env_id = env_id
    make_env.kind = envs.spec(env_id).kind
    return make_env
