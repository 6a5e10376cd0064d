"""Compare runs: group run dirs by env and agent; write learning curves, rliable aggregates (IQM, mean,
probability of improvement), per-env tables and a report.md.

    compare("runs/SWEEP/**", "report/")
    compare("runs/SWEEP/**", "report/", keep_records=True)  # also copy each run's record to report/records/

Every run dir found is either used or named in the report with the reason why not (no eval.json,
evaluated before the end of its budget, ...). Runs of one env must share a budget (preset, steps)
unless `allow_mixed_budgets`. The random baseline is a pseudo-agent "random" per env, made from the
`random_return_mean` that each eval.json records for its seed.

Runs of one env and agent whose configs differ (an ablation: `train.py ... model.layout=diagonal`) are
reported apart, as variants labelled by the keys where they differ: `ifactor [layout=diagonal]` beside
`ifactor [layout=ifactor]`. Seeds, budgets and bookkeeping keys (`VARIANT_IGNORED`) do not make a variant.

A run dir may also hold evaluations by another policy beside eval.json (`evaluate.py --policy mode
--out RUN/eval_mode.json`): the report gives each agent's return under every policy it was evaluated
with, and each run's training wall time (metrics.jsonl `wall_s`, which continues across resumes).

Normalisation for the aggregates (everything else is reported in raw returns):
  * envs with a paper reference (`PAPER_REFERENCE`, the ECL paper's episodic reward):
    (score - random) / (reference - random), random = the env's mean random return over seeds;
  * DMC-style pixel envs ("dmc-*", "cartpole-distractor"): score / 1000, the most a 1000-step
    episode with per-step reward <= 1 can return;
  * other envs have no reference return: they are left out of the aggregates and named.
"""

from __future__ import annotations

import glob
import itertools
import json
import math
import shutil
import warnings
from collections import Counter, defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from latent_ecl.errors import UserError
from latent_ecl.eval.identifiability import (
    CEILING_SHARE,
    OFF_BLOCK_GAIN,
    OWN_R2,
    RESPONSE_SHARE,
    separation_targets,
    single_block_ceilings,
    single_block_r2,
)
from latent_ecl.formatting import format_number
from latent_ecl.runtime.rundir import read_metrics
from latent_ecl.runtime.typed_config import read_yaml

__all__ = ["AGENT_COLOURS", "BASELINES", "PAPER_REFERENCE", "RECORD_FILES", "Run", "bootstrap_ci",
           "check_budgets", "compare", "copy_records", "curve_stats", "glob_root", "group_runs", "load_runs",
           "normalise", "random_baseline", "rliable_aggregates"]

PAPER_REFERENCE = {"chemical-chain": 38.0, "chemical-full": 40.0, "physical": 546.0}
DMC_MAX_RETURN = 1000.0
BASELINES = ("random", "ifactor", "dreamer", "cdl")
FAMILY_NAMES = {"pixels": "pixel", "state": "state"}
RANDOM = "random"
AGENT_COLOURS = {
    "ecl": "#1f77b4", "ecl-con": "#2ca02c", "ecl-sco": "#9467bd", "ecl-cit": "#8c564b",
    "cdl": "#ff7f0e", "reg": "#e377c2", "mlp": "#bcbd22", "gnn": "#17becf",
    "dreamer": "#d62728", "ifactor": "#7b4173", "random": "#000000",
}
UNKNOWN_COLOURS = ("#7f7f7f", "#4d4d4d", "#b3b3b3", "#999999")
# what a comparison reads from a run dir, plus the sweep's done marker: kilobytes a run, where the
# checkpoints and replay are megabytes. A copy of these regenerates the report, and under a sweep's
# --out it marks the trial done.
RECORD_FILES = ("config.yaml", "metrics.jsonl", "eval.json", "causal_mask.npz", "sweep.json")
# config keys that differ between runs of one configuration: they do not make a variant (budgets are
# checked apart, by check_budgets; train.compile learns the same as eager, tests/test_compile.py)
VARIANT_IGNORED = ("seed", "steps", "preset", "threads", "device", "log_every", "ckpt_every", "train.compile")
OTHER_EVALS = "eval_*.json"  # further evaluations of the same checkpoint (another policy), also records
MISSING_RLIABLE = "rliable is not installed: pip install -e '.[compare]'"

# (column, key path in eval.json)
STATE_METRICS = (("graph f1", ("graph", "f1")), ("graph roc_auc", ("graph", "roc_auc")),
                 ("graph precision", ("graph", "precision")), ("graph recall", ("graph", "recall")),
                 ("prediction id", ("prediction", "id")), ("prediction ood", ("prediction", "ood")),
                 ("return", ("return_mean",)), ("detectable f1", ("graph_detectable", "f1")))
PIXEL_METRICS = (("return", ("return_mean",)), ("graph_blocks f1", ("graph_blocks", "f1")),
                 ("graph_blocks f1 vs true graph", ("graph_blocks", "vs_true_graph", "f1")))
TRAIN_HOURS = "train wall time (h)"


@dataclass
class Run:
    """One run dir as the comparison sees it."""
    path: Path
    env: str
    agent: str
    family: str
    seed: int
    preset: str
    steps: int
    eval: dict[str, Any] | None
    curve: list[tuple[int, float]]
    commit: str | None
    has_mask: bool
    problems: list[str] = field(default_factory=list)  # why the run is partial / missing something
    logged_evals: int = 0  # eval rows in metrics.jsonl (the curve may also hold the final evaluation)
    # (env step, wall_s, graph_f1) rows that causal agents on state envs log while they train
    graph_curve: list[tuple[int, float, float]] = field(default_factory=list)
    # {eval_policy: return_mean} of every evaluation at the end of the budget (eval.json and OTHER_EVALS)
    policy_returns: dict[str, float] = field(default_factory=dict)
    train_wall_s: float | None = None  # the last metrics.jsonl row's wall_s
    config: dict[str, Any] = field(default_factory=dict)  # config.yaml, flattened to dotted keys
    variant: str = ""  # the keys where this run's config differs from its agent's other runs in the env
    eval_commit: str | None = None  # the commit eval.json records (one that evaluated the checkpoint later)

    @property
    def label(self) -> str:
        """The agent, with its variant where the env's runs of the agent differ in config."""
        return f"{self.agent} [{self.variant}]" if self.variant else self.agent

    @property
    def budget(self) -> tuple[str, int]:
        return (self.preset, self.steps)

    @property
    def complete(self) -> bool:
        """Evaluated at the end of its budget: only these runs give final scores."""
        if self.eval is None or not _is_number(self.eval.get("return_mean")):
            return False
        env_steps = self.eval.get("env_steps")
        return env_steps is None or int(env_steps) >= self.steps

    @property
    def final_score(self) -> float | None:
        return float(self.eval["return_mean"]) if self.complete else None

    @property
    def random_score(self) -> float | None:
        value = self.eval.get("random_return_mean") if self.complete else None
        return float(value) if _is_number(value) else None


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _get(d: dict[str, Any] | None, path: tuple[str, ...]) -> float | None:
    for key in path:
        if not isinstance(d, dict):
            return None
        d = d.get(key)
    return float(d) if _is_number(d) else None


# ---------------------------------------------------------------------------------------- loading

def _read_json(path: Path, problems: list[str]) -> dict[str, Any] | None:
    if not path.exists():
        return None
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        problems.append(f"unreadable {path.name} ({e})")
        return None
    if not isinstance(data, dict):
        problems.append(f"{path.name} is not a JSON object")
        return None
    return data


def _read_run(path: Path) -> Run:
    cfg = read_yaml(path / "config.yaml")
    lacking = [k for k in ("env_id", "agent") if k not in cfg]
    if lacking:
        raise UserError(f"{path / 'config.yaml'} is not a run config (no {', '.join(lacking)}); "
                        "narrow the --runs pattern to run dirs")
    problems: list[str] = []
    steps = int(cfg.get("steps") or 0)
    ev = _read_json(path / "eval.json", problems)
    if not (path / "eval.json").exists():
        problems.append("partial: not evaluated (no eval.json)")
    elif ev is not None:
        if not _is_number(ev.get("return_mean")):
            problems.append("eval.json has no return_mean")
        elif ev.get("env_steps") is not None and int(ev["env_steps"]) < steps:
            problems.append(f"partial: evaluated at {ev['env_steps']} of {steps} env steps")
    if not (path / "metrics.jsonl").exists():
        problems.append("no metrics.jsonl")
    sweep = _read_json(path / "sweep.json", problems)
    if sweep is not None and sweep.get("status") not in (None, "done"):
        problems.append(f"sweep status {sweep.get('status')!r}")

    # eval rows of metrics.jsonl, then the final evaluation if the curve does not end there
    rows = read_metrics(path)
    points = {int(row["step"]): float(row["eval/return_mean"]) for row in rows
              if _is_number(row.get("eval/return_mean")) and "step" in row}
    logged_evals = len(points)
    if ev is not None and _is_number(ev.get("return_mean")) and ev.get("env_steps") is not None:
        points.setdefault(int(ev["env_steps"]), float(ev["return_mean"]))
    graph_curve = [(int(row["step"]), float(row.get("wall_s", math.nan)), float(row["graph_f1"]))
                   for row in rows if _is_number(row.get("graph_f1")) and "step" in row]
    commit = sweep.get("commit") if sweep else None
    # eval.json's policy first (its problems are named above): another file of that policy does not replace it
    policy_returns: dict[str, float] = {}
    if ev is not None and _is_number(ev.get("return_mean")):
        policy_returns[str(ev.get("eval_policy", "unrecorded"))] = float(ev["return_mean"])
    for file in sorted(path.glob(OTHER_EVALS)):
        other = _read_json(file, problems)
        if other is None or not _is_number(other.get("return_mean")):
            continue
        if other.get("env_steps") is not None and int(other["env_steps"]) < steps:
            problems.append(f"{file.name}: evaluated at {other['env_steps']} of {steps} env steps")
            continue
        policy_returns.setdefault(str(other.get("eval_policy", "unrecorded")), float(other["return_mean"]))
    walls = [float(row["wall_s"]) for row in rows if _is_number(row.get("wall_s"))]
    return Run(path=path, env=str(cfg["env_id"]), agent=str(cfg["agent"]), family=str(cfg.get("family", "?")),
               seed=int(cfg.get("seed") or 0), preset=str(cfg.get("preset", "?")), steps=steps, eval=ev,
               curve=sorted(points.items()), commit=str(commit) if commit else None,
               has_mask=(path / "causal_mask.npz").exists(), problems=problems, logged_evals=logged_evals,
               graph_curve=graph_curve, policy_returns=policy_returns,
               train_wall_s=walls[-1] if walls else None, config=_flatten(cfg),
               eval_commit=str(ev["commit"]) if ev and ev.get("commit") else None)


def _flatten(tree: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    flat: dict[str, Any] = {}
    for key, value in tree.items():
        if isinstance(value, dict) and value:
            flat.update(_flatten(value, f"{prefix}{key}."))
        else:
            flat[f"{prefix}{key}"] = value
    return flat


def _fmt_value(value: Any) -> str:
    return value if isinstance(value, str) else json.dumps(value)


def assign_variants(runs: list[Run]) -> None:
    """Set each run's `variant`: among the runs of one (env, agent, preset), the config keys whose values
    differ where they are set (less VARIANT_IGNORED), as `key=value` with the shortest dotted suffix that
    tells the keys apart; "" where they all agree."""
    sets: dict[tuple[str, str, str], list[Run]] = defaultdict(list)
    for run in runs:
        sets[(run.env, run.agent, run.preset)].append(run)
    for members in sets.values():
        keys = sorted({k for r in members for k in r.config} - set(VARIANT_IGNORED))
        # a key some runs lack is one their code did not have yet: it does not make a variant alone
        differing = [k for k in keys if len({_fmt_value(r.config[k]) for r in members if k in r.config}) > 1]
        short = {}
        for key in differing:
            parts = key.split(".")
            for n in range(1, len(parts) + 1):
                suffix = ".".join(parts[-n:])
                if sum(".".join(k.split(".")[-n:]) == suffix for k in differing) == 1:
                    break
            short[key] = suffix
        for run in members:
            run.variant = ", ".join(f"{short[k]}={_fmt_value(run.config.get(k, 'unset'))}" for k in differing)


def load_runs(pattern: str) -> list[Run]:
    """The run dirs (dirs with a config.yaml) that `pattern` matches, or that lie below a match."""
    matches = sorted((Path(m) for m in glob.glob(pattern, recursive=True)), key=lambda p: len(p.parts))
    found: dict[Path, Path] = {}
    walked: list[Path] = []
    for match in matches:
        if match.is_file() and match.name == "config.yaml":
            found.setdefault(match.parent.resolve(), match.parent)
            continue
        if not match.is_dir():
            continue
        real = match.resolve()
        # `**` matches every dir below a root already searched: searching them again finds nothing new
        if any(real.is_relative_to(w) for w in walked):
            continue
        walked.append(real)
        for cfg_file in sorted(match.rglob("config.yaml")):
            found.setdefault(cfg_file.parent.resolve(), cfg_file.parent)
    if not found:
        raise UserError(f"no run dir (config.yaml) matched {pattern!r}; quote the pattern so the shell "
                        "leaves it alone, e.g. --runs 'runs/SWEEP/**'")
    runs = [_read_run(found[key]) for key in sorted(found, key=lambda k: str(found[k]))]
    assign_variants(runs)
    return runs


def check_budgets(runs: list[Run], allow_mixed: bool = False) -> dict[str, dict[str, list[tuple[str, int]]]]:
    """{env: {agent: budgets}}; UserError when the runs of one env differ in (preset, steps), unless
    `allow_mixed`: scores after different budgets are not comparable."""
    budgets: dict[str, dict[str, set]] = defaultdict(lambda: defaultdict(set))
    for run in runs:
        budgets[run.env][run.label].add(run.budget)
    result = {env: {agent: sorted(b) for agent, b in sorted(per_agent.items())}
              for env, per_agent in sorted(budgets.items())}
    mixed = {env: per_agent for env, per_agent in result.items()
             if len({b for bs in per_agent.values() for b in bs}) > 1}
    if mixed and not allow_mixed:
        described = "; ".join(
            f"{env}: " + ", ".join(f"{agent} ({_fmt_budgets(bs)})" for agent, bs in per.items())
            for env, per in mixed.items())
        raise UserError(f"runs of one env differ in budget (preset, steps): {described}; "
                        "pass --allow-mixed-budgets to compare them anyway")
    return result


def _fmt_budgets(budgets: list[tuple[str, int]]) -> str:
    return " and ".join(f"{preset} preset, {steps} steps" for preset, steps in budgets)


def group_runs(runs: list[Run]) -> dict[tuple[str, str], list[Run]]:
    """{(env, agent label): runs sorted by seed}; a label is the agent, or the agent and its variant."""
    groups: dict[tuple[str, str], list[Run]] = defaultdict(list)
    for run in runs:
        groups[(run.env, run.label)].append(run)
    return {key: sorted(groups[key], key=lambda r: (r.seed, str(r.path))) for key in sorted(groups)}


def random_baseline(runs: list[Run]) -> dict[str, dict[int, float]]:
    """{env: {seed: random return}}. The random policy is seeded by the run seed, so every agent of one
    seed records the same value: one value per seed (the mean over that seed's runs)."""
    values: dict[str, dict[int, list[float]]] = defaultdict(lambda: defaultdict(list))
    for run in runs:
        if run.random_score is not None:
            values[run.env][run.seed].append(run.random_score)
    return {env: {seed: float(np.mean(v)) for seed, v in sorted(per_seed.items())}
            for env, per_seed in sorted(values.items())}


def agent_order(agents) -> list[str]:
    """Known agents in the colour table's order, then unknown ones sorted, random last; an agent's
    variants ("ifactor [layout=diagonal]") follow it."""
    known = [a for a in AGENT_COLOURS if a != RANDOM]

    def key(label: str):
        base = label.split(" [", 1)[0]
        return (known.index(base) if base in known else len(known), base, label != base, label)
    return sorted({a for a in agents if a != RANDOM}, key=key) + ([RANDOM] if RANDOM in agents else [])


def agent_colours(agents) -> dict[str, str]:
    unknown = sorted(set(agents) - set(AGENT_COLOURS))
    return {a: AGENT_COLOURS.get(a) or UNKNOWN_COLOURS[unknown.index(a) % len(UNKNOWN_COLOURS)]
            for a in agents}


# ---------------------------------------------------------------------------------------- statistics

def bootstrap_ci(values, reps: int = 2000, seed: int = 0, size: float = 0.95) -> tuple[float, float]:
    """Percentile bootstrap interval of the mean of `values`, resampled with replacement
    (numpy default_rng(seed); `reps` resamples)."""
    values = np.asarray(values, dtype=float).ravel()
    if values.size == 0:
        return (math.nan, math.nan)
    rng = np.random.default_rng(seed)
    means = values[rng.integers(0, values.size, size=(reps, values.size))].mean(axis=1)
    tail = 100 * (1 - size) / 2
    lo, hi = np.percentile(means, [tail, 100 - tail])
    return (float(lo), float(hi))


def curve_stats(runs: list[Run], reps: int = 2000, seed: int = 0, points=None) -> list[dict[str, float]]:
    """Per step of the runs' curves (`points(run)` -> [(step, value)], default the evaluation return):
    mean over the runs that have the step, its bootstrap CI, and how many."""
    points = points or (lambda run: run.curve)
    by_step: dict[int, list[float]] = defaultdict(list)
    for run in runs:
        for step, value in points(run):
            by_step[step].append(value)
    stats = []
    for step in sorted(by_step):
        lo, hi = bootstrap_ci(by_step[step], reps, seed)
        stats.append({"step": step, "mean": float(np.mean(by_step[step])), "lo": lo, "hi": hi,
                      "n": len(by_step[step])})
    return stats


def normalise(env: str, score: float, random_mean: float | None) -> float | None:
    """The score on a scale shared by the envs of one family; None when the env has no reference."""
    if env in PAPER_REFERENCE:
        reference = PAPER_REFERENCE[env]
        if random_mean is None or reference <= random_mean:
            return None
        return (score - random_mean) / (reference - random_mean)
    if env.startswith("dmc-") or env == "cartpole-distractor":
        return score / DMC_MAX_RETURN
    return None


def _normalisation_rule(env: str, random_mean: float | None) -> tuple[str | None, str | None]:
    """(the rule that `normalise` applies to the env, None) or (None, why the env has none)."""
    if env in PAPER_REFERENCE:
        reference = PAPER_REFERENCE[env]
        if random_mean is None:
            return None, "no random return to normalise with"
        if reference <= random_mean:  # Physical's dense reward: random actions out-score the paper's return
            return None, (f"the random return {random_mean:.4g} is not below the paper's reference "
                          f"{reference:g}, so the two give no scale")
        return f"(score - {random_mean:.4g}) / ({reference:g} - {random_mean:.4g})", None
    if normalise(env, 0.0, random_mean) is not None:
        return f"score / {DMC_MAX_RETURN:g}", None
    return None, "no reference return"


def _import_rliable():
    try:
        from rliable import library as rly
        from rliable import metrics
    except ImportError:
        raise UserError(MISSING_RLIABLE) from None
    return rly, metrics


def rliable_aggregates(score_dict: dict[str, np.ndarray], reps: int = 2000, seed: int = 0,
                       baselines: tuple[str, ...] = BASELINES) -> dict[str, Any]:
    """IQM and mean with stratified-bootstrap 95% CIs per agent, and the probability of improvement of
    every agent over every baseline present. score_dict: {agent: (num_runs, num_tasks) scores}."""
    rly, metrics = _import_rliable()
    # rliable's StratifiedBootstrap (1.2.0) draws its resamples from numpy's global RNG, not from the
    # `random_state` it is given: seed that too, or the same runs give other CIs on every call
    global_state = np.random.get_state()
    np.random.seed(seed)
    try:
        with warnings.catch_warnings():
            # rliable seeds arch's bootstrap with the `random_state` arch deprecates: not the user's to fix
            warnings.filterwarnings("ignore", message="random_state is deprecated", category=FutureWarning)
            return _rliable_aggregates(rly, metrics, score_dict, reps, seed, baselines)
    finally:
        np.random.set_state(global_state)


def _rliable_aggregates(rly, metrics, score_dict, reps, seed, baselines) -> dict[str, Any]:
    def iqm_and_mean(scores):
        return np.array([metrics.aggregate_iqm(scores), metrics.aggregate_mean(scores)])

    point, interval = rly.get_interval_estimates(score_dict, iqm_and_mean, reps=reps,
                                                 random_state=np.random.RandomState(seed))
    result: dict[str, Any] = {"iqm": {}, "mean": {}, "probability_of_improvement": {}}
    for agent in score_dict:
        for i, name in enumerate(("iqm", "mean")):
            result[name][agent] = {"estimate": float(point[agent][i]),
                                   "ci": [float(interval[agent][0][i]), float(interval[agent][1][i])]}
    pairs = {f"{x} > {y}": (score_dict[x], score_dict[y]) for x in agent_order(score_dict) if x != RANDOM
             for y in baselines if y in score_dict and y != x}
    if pairs:
        point, interval = rly.get_interval_estimates(pairs, metrics.probability_of_improvement, reps=reps,
                                                     random_state=np.random.RandomState(seed))
        for pair in pairs:
            result["probability_of_improvement"][pair] = {
                "estimate": float(point[pair]), "ci": [float(interval[pair][0]), float(interval[pair][1])]}
    return result


def _stats(values: list[float]) -> dict[str, Any]:
    """mean and sample std (ddof 1; None for one value) over seeds. Equal values have a std of exactly 0,
    not the rounding error of their mean (np.std of three 2/11 is 3.4e-17)."""
    if not values:
        return {"mean": None, "std": None, "n": 0}
    std = None
    if len(values) > 1:
        std = 0.0 if min(values) == max(values) else float(np.std(values, ddof=1))
    return {"mean": float(np.mean(values)), "std": std, "n": len(values)}


def _per_seed(runs: list[Run], value_of) -> dict[int, float]:
    """{seed: value} over the complete runs; two run dirs of one seed give their mean."""
    values: dict[int, list[float]] = defaultdict(list)
    for run in runs:
        value = value_of(run) if run.complete else None
        if value is not None:
            values[run.seed].append(value)
    return {seed: float(np.mean(v)) for seed, v in sorted(values.items())}


# ---------------------------------------------------------------------------------------- aggregates

def _family_aggregate(envs: list[str], groups: dict[tuple[str, str], list[Run]],
                      randoms: dict[str, dict[int, float]], reps: int) -> dict[str, Any]:
    """rliable aggregates of one family's envs, with every env or agent left out named and why."""
    excluded: dict[str, str] = {}
    normalisation: dict[str, str] = {}
    normalised: dict[str, dict[str, dict[int, float]]] = {}
    for env in envs:
        per_seed_random = randoms.get(env, {})
        random_mean = float(np.mean(list(per_seed_random.values()))) if per_seed_random else None
        rule, why_not = _normalisation_rule(env, random_mean)
        if rule is None:
            excluded[env] = why_not
            continue
        normalisation[env] = rule
        raw = {agent: _per_seed(runs, lambda r: r.final_score)
               for (e, agent), runs in groups.items() if e == env}
        raw[RANDOM] = per_seed_random
        scored = {agent: {seed: normalise(env, s, random_mean) for seed, s in scores.items()}
                  for agent, scores in raw.items() if scores}
        if scored:
            normalised[env] = scored
        else:
            excluded[env] = "no evaluated run"
    result: dict[str, Any] = {"envs": [], "agents": [], "seeds": [], "normalisation": normalisation,
                              "excluded_envs": excluded, "excluded_agents": {}}
    if not normalised:
        return result
    # rliable needs every agent on every env: agents missing from some env are left out
    all_agents = set().union(*(set(a) for a in normalised.values()))
    agents = [a for a in agent_order(all_agents) if all(a in per for per in normalised.values())]
    for agent in sorted(all_agents - set(agents)):
        result["excluded_agents"][agent] = "no final score on " + ", ".join(
            env for env, per in normalised.items() if agent not in per)
    # paired seeds within an env, and one (num_runs, num_tasks) matrix per agent across envs
    seed_sets: dict[str, tuple[int, ...]] = {}
    for env, per in normalised.items():
        seeds = {agent: tuple(sorted(per[agent])) for agent in agents}
        if len(set(seeds.values())) > 1:
            excluded[env] = "agents differ in seeds: " + "; ".join(f"{a} {list(s)}" for a, s in seeds.items())
        elif agents:
            seed_sets[env] = next(iter(seeds.values()))
    if not seed_sets:
        return result
    common = max(Counter(seed_sets.values()).items(), key=lambda kv: (kv[1], len(kv[0]), kv[0]))[0]
    for env, seeds in seed_sets.items():
        if seeds != common:
            excluded[env] = f"seeds {list(seeds)} differ from the aggregate's {list(common)}"
    used = [env for env, seeds in seed_sets.items() if seeds == common]
    score_dict = {agent: np.array([[normalised[env][agent][seed] for env in used] for seed in common])
                  for agent in agents}
    result.update(envs=used, agents=agents, seeds=list(common),
                  scores={agent: m.tolist() for agent, m in score_dict.items()},
                  **rliable_aggregates(score_dict, reps))
    return result


GRAPH_F1_TARGET = 0.97


def time_to_graph_f1(runs: list[Run], target: float = GRAPH_F1_TARGET) -> dict[str, Any]:
    """The first logged (env step, wall time) at which each run's graph F1 reaches `target`: mean and
    sample std over the runs that reach it, and how many of how many do; and `held`, how many runs are
    still at or above `target` at their last log. The two differ where F1 passes through the
    target on the way down: a mask starts with every edge on, so on an env whose true graph is complete
    (Physical) it starts at F1 1 and falls as edges are pruned."""
    curves = [run.graph_curve for run in runs if run.graph_curve]
    firsts = [next(((step, wall) for step, wall, f1 in curve if f1 >= target), None) for curve in curves]
    reached = [f for f in firsts if f is not None]
    held = sum(curve[-1][2] >= target for curve in curves)
    return {"target": target, "reached": len(reached), "runs": len(firsts), "held": held,
            "env_steps": _stats([float(step) for step, _ in reached]),
            "wall_s": _stats([wall for _, wall in reached])}


# ---------------------------------------------------------------------------------------- tables

def _table_rows(groups: dict[tuple[str, str], list[Run]], family: str, columns) -> list[dict[str, Any]]:
    rows = []
    for (env, agent), runs in groups.items():
        if runs[0].family != family:
            continue
        complete = [r for r in runs if r.complete]
        row: dict[str, Any] = {"env": env, "agent": agent, "seeds": sorted({r.seed for r in complete}),
                               "runs": len(complete)}
        for name, path in columns:
            row[name] = _stats(list(_per_seed(runs, lambda r, path=path: _get(r.eval, path)).values()))
        row[TRAIN_HOURS] = _stats([s / 3600 for s in _per_seed(runs, lambda r: r.train_wall_s).values()])
        row["random"] = _stats(list(_per_seed(runs, lambda r: r.random_score).values()))
        row["per_seed_return"] = {str(s): v for s, v in _per_seed(runs, lambda r: r.final_score).items()}
        rows.append(row)
    return rows


def policy_rows(groups: dict[tuple[str, str], list[Run]]) -> list[dict[str, Any]]:
    """Per (env, agent) and evaluation policy: the return over the complete runs evaluated with it (mean
    ± std, per seed). Only for groups evaluated with more than one policy: those whose runs hold an
    OTHER_EVALS file beside eval.json."""
    rows = []
    for (env, agent), runs in groups.items():
        policies = sorted({p for r in runs if r.complete for p in r.policy_returns})
        if len(policies) < 2:
            continue
        for policy in policies:
            per_seed = _per_seed(runs, lambda r, policy=policy: r.policy_returns.get(policy))
            rows.append({"env": env, "agent": agent, "policy": policy,
                         "return": _stats(list(per_seed.values())),
                         "per_seed_return": {str(s): v for s, v in per_seed.items()}})
    return rows


def separation_rows(groups: dict[tuple[str, str], list[Run]]) -> dict[str, dict[str, Any]]:
    """{env: {"ceilings", "ceiling_agents", "rows", "mean_gain"}} for envs whose runs' eval.json hold an
    `identifiability` with factor categories: the separation criterion per agent and factor, over the
    complete runs, with the own-block ceiling of the agent's body from the env's single-block agents
    (e.g. `dreamer`), and each agent's mean gain matrix (block -> factor)."""
    out: dict[str, dict[str, Any]] = {}
    for env in sorted({e for e, _ in groups}):
        idents = {agent: [r.eval["identifiability"] for r in group
                          if r.complete and isinstance(r.eval.get("identifiability"), dict)]
                  for (e, agent), group in groups.items() if e == env}
        idents = {agent: v for agent, v in idents.items() if v}
        categories = next((i["categories"] for v in idents.values() for i in v if i.get("categories")), None)
        if not categories:
            continue
        single = [agent for agent, v in idents.items() if all(len(i["blocks"]) == 1 for i in v)]
        ceiling_idents = [i for agent in single for i in idents[agent]]
        ceilings = single_block_ceilings(ceiling_idents, categories)
        single_r2 = single_block_ceilings(ceiling_idents, categories, controllable_block=None)
        rows, gains = [], {}
        joined = {agent: {f: _stats([v[f] for v in per_run if f in v]) for f in categories}
                  for agent in agent_order(idents)
                  if (per_run := [j for j in map(_joined_r2, idents[agent]) if j is not None])}
        for agent in agent_order(idents):
            if agent in single:
                continue
            per_seed = [separation_targets(i, categories, ceilings) for i in idents[agent]]
            for factor in categories:
                entries = [t[factor] for t in per_seed if factor in t]
                if not entries:
                    continue
                shares = [e["response_share"] for e in entries if e["response_share"] is not None]
                onsets = [e["onset_share"] for e in entries if e["onset_share"] is not None]
                rows.append({"agent": agent, "factor": factor, "block": entries[0]["block"],
                             "seeds": len(entries), "own_r2": _stats([e["own_r2"] for e in entries]),
                             "own_r2_limit": entries[0]["own_r2_limit"],
                             "max_off_block_gain": _stats([e["max_off_block_gain"] for e in entries]),
                             "off_blocks": sorted({e["off_block"] for e in entries if e["off_block"]}),
                             "response_share": _stats(shares), "onset_share": _stats(onsets),
                             "passing": sum(e["pass"] for e in entries),
                             "intervention_sizes": [e["intervention_size"] for e in entries
                                                    if e["response_share"] is not None]})
            blocks, factors = idents[agent][0]["blocks"], idents[agent][0]["factors"]
            gains[agent] = {b: {f: float(np.mean([i["gain"][b][f] for i in idents[agent]])) for f in factors}
                            for b in blocks}
        out[env] = {"ceilings": ceilings, "single_block_r2": single_r2, "ceiling_agents": single,
                    "rows": rows, "mean_gain": gains, "joined_r2": joined}
    return out


def _joined_r2(ident: dict) -> dict[str, float] | None:
    """{factor: R²} of every block joined: eval.json's `r2_joined`, or a single block's own R²
    (the same thing); None for a multi-block eval.json from before `r2_joined` was recorded."""
    if "r2_joined" in ident:
        return ident["r2_joined"]
    return single_block_r2(ident) if len(ident["blocks"]) == 1 else None


def _separation_section(by_env: dict[str, dict[str, Any]]) -> list[str]:
    lines = ["## Identifiability: does each factor's own block hold it, and only it?", "",
             "On held-out random-action episodes (eval.json `identifiability`), per factor of the env and "
             f"its own block: the block's R² (limit {OWN_R2:g}; for the agent's own body "
             f"{CEILING_SHARE:g} × a single-block model's R² where one was run: the ceiling), the "
             "largest gain of any other block over the action history (R² with the last actions minus R² of "
             f"the actions alone; limit {OFF_BLOCK_GAIN:g}), and the share of the posterior's "
             "response to an intervention on the factor that lands in its own block (limit "
             f"{RESPONSE_SHARE:g}). 'At the change's step': that share at the intervened step alone, "
             "where the blocks respond only through what their posteriors read from the new frame, before "
             "any prior passes the change from block to block (a diagnostic, not a part of the criterion). "
             "Means ± std over seeds; 'passing': seeds that meet every measured part.",
             ""]
    for env, sep in by_env.items():
        ceiling = ", ".join(f"{f} {v:.3f}" for f, v in sep["ceilings"].items())
        lines += [f"### {env}", "", (f"Ceiling from {', '.join(sep['ceiling_agents'])}: {ceiling}."
                                     if sep["ceilings"] else "No single-block agent: the fixed limit applies "
                                     "to every factor."), ""]
        # a fixed limit above what a whole single-block model holds at the same budget: say so
        above = {f: v for f, v in sep["single_block_r2"].items() if f not in sep["ceilings"] and v < OWN_R2}
        if above:
            lines += [f"The single-block model's own R² is below the fixed limit {OWN_R2:g} for "
                      + ", ".join(f"{f} ({v:.3f})" for f, v in above.items())
                      + ": at this budget a model holding the whole frame in one block falls short of it.",
                      ""]
        lines += ["| agent | factor (block) | seeds | own R² (limit) | max off-block gain (blocks) "
                  "| response in own block | at the change's step | passing |", "|---" * 8 + "|"]
        for row in sep["rows"]:
            n, off_blocks = row["seeds"], ", ".join(row["off_blocks"]) or "—"
            lines.append(f"| {row['agent']} | {row['factor']} ({row['block']}) | {n} "
                         f"| {_fmt_stats(row['own_r2'], n)} ({row['own_r2_limit']:.2f}) "
                         f"| {_fmt_stats(row['max_off_block_gain'], n)} ({off_blocks}) "
                         f"| {_fmt_stats(row['response_share'], n)} | {_fmt_stats(row['onset_share'], n)} "
                         f"| {row['passing']} of {n} |")
        for row in sep["rows"]:
            seed_sizes = row["intervention_sizes"]
            if _tests_differ(seed_sizes):
                sizes = ", ".join("unrecorded" if v is None else f"{v:.3g}" for v in seed_sizes)
                # an unrecorded size may still match the others
                claim, effect = ("may have run", "may mix") if None in seed_sizes else ("ran", "mixes")
                lines += ["", f"{row['agent']}'s seeds {claim} different interventions on {row['factor']} "
                          f"(sizes of the change: {sizes}; unrecorded: an eval.json from before the size was "
                          f"recorded): its response share {effect} them."]
        if sep.get("joined_r2"):
            factors = list(next(iter(sep["joined_r2"].values())))
            lines += ["", "What each model holds with every block joined (`r2_joined`: kernel ridge choosing "
                      "between equal block shares and each block alone; for one block its own R²). Below a "
                      "single-block model's, a factor is missing from the model, not only spread over its "
                      "blocks.", "", "| agent | seeds | " + " | ".join(factors) + " |",
                      "|---|---|" + "---|" * len(factors)]
            for agent, row in sep["joined_r2"].items():
                n = max(v["n"] for v in row.values())
                cells = [_fmt_stats(row[f], n) for f in factors]
                lines.append(f"| {agent} | {n} | " + " | ".join(cells) + " |")
        for agent, gain in sep["mean_gain"].items():
            factors = list(next(iter(gain.values())))
            lines += ["", f"{agent}: mean gain over the action history (rows: blocks)", "",
                      "| block | " + " | ".join(factors) + " |", "|---|" + "---|" * len(factors)]
            lines += [f"| {b} | " + " | ".join(f"{row[f]:.2f}" for f in factors) + " |"
                      for b, row in gain.items()]
        lines.append("")
    return lines


def _tests_differ(sizes: list[float | None], rtol: float = 0.1) -> bool:
    """Whether the intervention sizes of one factor's runs differ (one unrecorded among recorded ones,
    or recorded ones more than `rtol` apart): their response shares come from different tests."""
    recorded = [v for v in sizes if v is not None]
    if not recorded:
        return False
    return len(recorded) < len(sizes) or max(recorded) - min(recorded) > rtol * max(recorded)


def _fmt_stats(stats: dict[str, Any], seeds: int) -> str:
    if not stats or stats["n"] == 0:
        return "—"
    text = format_number(stats["mean"], 3)
    if stats["std"] is not None:
        text += f" ± {format_number(stats['std'], 2)}"
    return text + (f" (n={stats['n']})" if stats["n"] != seeds else "")


def _markdown_table(rows: list[dict[str, Any]], columns: list[str], per_seed: bool = False) -> str:
    columns = [c for c in columns if any(row[c]["n"] for row in rows)] + ["random"]
    head = ["env", "agent", "seeds"] + columns + (["per-seed return"] if per_seed else [])
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for row in rows:
        cells = [row["env"], row["agent"], str(len(row["seeds"]))]
        cells += [_fmt_stats(row[c], len(row["seeds"])) for c in columns]
        if per_seed:
            cells.append(", ".join(f"s{s}: {v:.4g}" for s, v in row["per_seed_return"].items()) or "—")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------- figures

def _pyplot():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def _save_figure(fig, path: Path) -> None:
    """The same data gives the same bytes: no date in the file and fixed SVG element ids, so a
    regenerated report's diff shows only the figures whose numbers changed."""
    import matplotlib
    with matplotlib.rc_context({"svg.hashsalt": "latent-ecl"}):
        fig.savefig(path, dpi=150, metadata={"Date": None})


def _plot_curves(env: str, curves: dict[str, list[dict[str, float]]], random_mean: float | None,
                 stem: Path, ylabel: str = "evaluation return") -> list[Path]:
    plt = _pyplot()
    from matplotlib.ticker import EngFormatter

    colours = agent_colours(list(curves) + [RANDOM])
    fig, ax = plt.subplots(figsize=(5, 3.5))
    for agent, stats in curves.items():
        steps = [s["step"] for s in stats]
        ax.plot(steps, [s["mean"] for s in stats], marker="o", markersize=3, color=colours[agent],
                label=agent)
        ax.fill_between(steps, [s["lo"] for s in stats], [s["hi"] for s in stats], color=colours[agent],
                        alpha=0.2, linewidth=0)
    if random_mean is not None:
        ax.axhline(random_mean, color=colours[RANDOM], linestyle="--", linewidth=1, label=RANDOM)
    ax.set_title(env)
    ax.set_xlabel("env steps")
    ax.xaxis.set_major_formatter(EngFormatter(sep=""))  # 50k, not 50000: the ticks stay apart
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    paths = [stem.with_suffix(".png"), stem.with_suffix(".svg")]
    for path in paths:
        _save_figure(fig, path)
    plt.close(fig)
    return paths


def _plot_aggregates(family: str, agg: dict[str, Any], path: Path) -> Path:
    plt = _pyplot()
    agents = agg["agents"]
    colours = agent_colours(agents)
    fig, axes = plt.subplots(1, 2, figsize=(8, 1.2 + 0.45 * len(agents)), sharey=True)
    y = np.arange(len(agents))
    for ax, name in zip(axes, ("iqm", "mean")):
        est = np.array([agg[name][a]["estimate"] for a in agents])
        lo = np.array([agg[name][a]["ci"][0] for a in agents])
        hi = np.array([agg[name][a]["ci"][1] for a in agents])
        # a percentile CI need not contain the point estimate: clip the error bars at zero
        ax.barh(y, est, xerr=[np.clip(est - lo, 0, None), np.clip(hi - est, 0, None)],
                color=[colours[a] for a in agents], alpha=0.75, error_kw={"capsize": 3, "elinewidth": 1})
        ax.set_title({"iqm": "IQM", "mean": "mean"}[name])
        ax.set_xlabel("normalised score")
        ax.grid(axis="x", alpha=0.3)
    axes[0].set_yticks(y)
    axes[0].set_yticklabels(agents)
    axes[0].invert_yaxis()
    fig.suptitle(f"{FAMILY_NAMES.get(family, family)} envs: {', '.join(agg['envs'])} "
                 "(95% stratified bootstrap CIs)", fontsize=9)
    fig.tight_layout()
    _save_figure(fig, path)
    plt.close(fig)
    return path


# ---------------------------------------------------------------------------------------- report

def _json_safe(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_safe(v) for v in obj]
    if isinstance(obj, (float, np.floating)):
        return float(obj) if math.isfinite(obj) else None
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, Path):
        return str(obj)
    return obj


def _fmt_interval(entry: dict[str, Any]) -> str:
    return f"{entry['estimate']:.3f} [{entry['ci'][0]:.3f}, {entry['ci'][1]:.3f}]"


def _report(command: str, runs: list[Run], budgets, groups, figures, tables, aggregates, out: Path,
            reps: int, graph_learning: dict[str, dict[str, Any]] | None = None) -> str:
    lines = ["# Run comparison", ""]
    if command:
        lines += ["Generated by:", "", f"    {command}", ""]
    lines += ["## Runs", "", f"{len(runs)} run dirs in {len(groups)} (env, agent) groups.", ""]
    # eval.json's eval_policy: pixel agents act by the policy's mode or its samples, state agents plan
    policies = {key: sorted({str(r.eval.get("eval_policy", "unrecorded")) for r in group if r.eval})
                for key, group in groups.items()}
    lines += ["| env | agent | seeds | budget (preset, steps) | evaluation policy |", "|---|---|---|---|---|"]
    for (env, agent), group in groups.items():
        lines.append(f"| {env} | {agent} | {', '.join(str(r.seed) for r in group)} | "
                     f"{_fmt_budgets(budgets[env][agent])} | {', '.join(policies[env, agent]) or '—'} |")
    if any(r.variant for r in runs):
        lines += ["", "Agents in brackets are variants: runs of one agent whose configs differ, reported "
                  "apart and labelled by the config keys where they differ."]
    mixed = [env for env, per in budgets.items() if len({b for bs in per.values() for b in bs}) > 1]
    if mixed:
        lines += ["", f"**Mixed budgets** (allowed by --allow-mixed-budgets) in: {', '.join(mixed)}."]
    mixed_policies = [env for env in budgets
                      if len({p for (e, _), ps in policies.items() if e == env for p in ps}) > 1]
    if mixed_policies:
        lines += ["", "**Mixed evaluation policies** in: " + ", ".join(mixed_policies)
                  + "; returns evaluated with different policies are not comparable."]
    commits = Counter(r.commit or "unknown" for r in runs)
    lines += ["", "Commits: " + ", ".join((f"`{c}`" if c != "unknown" else c) + f" ({n} run{'s' * (n != 1)})"
                                         for c, n in sorted(commits.items())), ""]
    reevaluated = [r for r in runs if r.commit and r.eval_commit and r.eval_commit != r.commit]
    if reevaluated:
        lines += ["Evaluated at another commit than they trained at (eval.json's `commit`; the other "
                  "evaluation files may keep the first evaluation): "
                  + ", ".join(f"`{r.path}` (eval.json at `{r.eval_commit}`)" for r in reevaluated), ""]
    masks = sum(r.has_mask for r in runs)
    lines += [f"Runs with a causal_mask.npz: {masks} of {len(runs)}.", ""]
    duplicates = [f"{env}/{agent} seed {seed}" for (env, agent), group in groups.items()
                  for seed, n in Counter(r.seed for r in group).items() if n > 1]
    if duplicates:
        lines += ["Seeds found in more than one run dir (their scores are averaged): "
                  + ", ".join(duplicates), ""]
    problem_runs = [r for r in runs if r.problems]
    lines += ["### Missing or partial runs", ""]
    if problem_runs:
        lines += [f"- `{r.path}` ({r.env}/{r.label}, seed {r.seed}): {'; '.join(r.problems)}"
                  + ("" if r.complete else " — no final score") for r in problem_runs]
    else:
        lines.append("None: every run dir has an eval.json at the end of its budget and a metrics.jsonl.")
    lines.append("")

    lines += ["## Learning curves", ""]
    if figures["curves"]:
        lines += ["Mean evaluation return over seeds at each eval step (the seeds that have it), with a 95% "
                  f"percentile bootstrap band over seeds ({reps} resamples); dashed: the random policy.", ""]
        lines += [f"![{env}]({png.relative_to(out).as_posix()})"
                  for env, (png, _svg) in figures["curves"].items()]
    else:
        lines.append("No run has eval rows in metrics.jsonl.")
    lines.append("")

    if graph_learning:
        lines += ["## Graph learning", "",
                  "Graph F1 against the env's true graph while training (logged every `log_every` env "
                  "steps), "
                  "mean over seeds with a 95% bootstrap band; and when each run first reached F1 ≥ "
                  f"{GRAPH_F1_TARGET} (mean ± sample std over the runs that did). Held: the runs still at "
                  "or above it at their last log (a mask starts with every edge on, so where the true "
                  "graph is complete it starts at F1 1 and is reached at once).", "",
                  "| env | agent | reached | held | env steps | wall time (s) |", "|---|---|---|---|---|---|"]
        for env, per_agent in graph_learning.items():
            for agent, entry in per_agent.items():
                t = entry["time_to_target"]
                steps, wall = _fmt_stats(t["env_steps"], t["reached"]), _fmt_stats(t["wall_s"], t["reached"])
                n = t["runs"]
                lines.append(f"| {env} | {agent} | {t['reached']} of {n} | {t['held']} of {n} "
                             f"| {steps} | {wall} |")
        lines.append("")
        lines += [f"![{env} graph F1]({png.relative_to(out).as_posix()})"
                  for env, (png, _svg) in figures["graph_f1"].items()]
        lines.append("")

    lines += ["## Tables", "", "mean ± sample std over seeds; (n=…) where fewer seeds have the metric.", ""]
    if tables["state"]:
        lines += ["### State envs", "", _markdown_table(tables["state"], [c for c, _ in STATE_METRICS]
                                                        + [TRAIN_HOURS]), ""]
    if tables["pixels"]:
        lines += ["### Pixel envs", "", _markdown_table(tables["pixels"], [c for c, _ in PIXEL_METRICS]
                                                        + [TRAIN_HOURS], per_seed=True), ""]
    if tables["policies"]:
        lines += ["### Return by evaluation policy", "",
                  "The same checkpoints evaluated by each policy (eval.json and the run's eval_*.json "
                  "files): `mode` acts by the policy's mode, `sample` by its samples.", "",
                  "| env | agent | policy | return | per-seed return |", "|---|---|---|---|---|"]
        for row in tables["policies"]:
            per_seed = ", ".join(f"s{s}: {v:.4g}" for s, v in row["per_seed_return"].items())
            lines.append(f"| {row['env']} | {row['agent']} | {row['policy']} "
                         f"| {_fmt_stats(row['return'], row['return']['n'])} | {per_seed} |")
        lines.append("")
    if tables["separation"]:
        lines += _separation_section(tables["separation"])

    references = ", ".join(f"{env} {ref:g}" for env, ref in PAPER_REFERENCE.items())
    lines += ["## Aggregates (rliable)", "",
              "Final score per run: eval.json return_mean. Normalisation: envs with an ECL paper reference "
              "return: (score − random) / (reference − random), random = the env's mean random-policy "
              f"return over seeds (references: {references}); "
              f"DMC-style pixel envs (dmc-*, cartpole-distractor): score / {DMC_MAX_RETURN:g}; other envs "
              "have no reference return and are left out. IQM and mean with 95% stratified bootstrap CIs "
              f"({reps} resamples); probability of improvement P(X > Y) over the baselines "
              f"({', '.join(BASELINES)}) present.", ""]
    for family, agg in aggregates.items():
        lines += [f"### {FAMILY_NAMES.get(family, family)} envs", ""]
        for env, rule in agg["normalisation"].items():
            lines.append(f"- {env}: {rule}")
        for env, why in agg["excluded_envs"].items():
            lines.append(f"- {env}: left out ({why})")
        for agent, why in agg["excluded_agents"].items():
            lines.append(f"- agent {agent}: left out ({why})")
        if not agg["envs"]:
            lines += ["", "No env left to aggregate.", ""]
            continue
        lines += ["", f"Envs: {', '.join(agg['envs'])}; seeds: {', '.join(map(str, agg['seeds']))}.", "",
                  "| agent | IQM [95% CI] | mean [95% CI] |", "|---|---|---|"]
        lines += [f"| {a} | {_fmt_interval(agg['iqm'][a])} | {_fmt_interval(agg['mean'][a])} |"
                  for a in agg["agents"]]
        if agg["probability_of_improvement"]:
            lines += ["", "| P(X > Y) | estimate [95% CI] |", "|---|---|"]
            lines += [f"| {pair} | {_fmt_interval(v)} |"
                      for pair, v in agg["probability_of_improvement"].items()]
        if family in figures["aggregates"]:
            figure = figures["aggregates"][family].relative_to(out).as_posix()
            lines += ["", f"![{family} aggregates]({figure})"]
        lines.append("")
    if not aggregates:
        lines += ["No evaluated runs.", ""]
    return "\n".join(lines)


def glob_root(pattern: str) -> Path:
    """The fixed part of a glob, the dir its matches lie below: `runs/SWEEP` for `runs/SWEEP/**`; a
    pattern without wildcards (one run dir) gives its parent."""
    parts = Path(pattern).parts
    fixed = list(itertools.takewhile(lambda part: not glob.has_magic(part), parts))
    root = Path(*fixed) if fixed else Path(".")
    return root.parent if len(fixed) == len(parts) else root


def _path_below(path: Path, root: Path) -> Path:
    """`path` relative to `root`: as the glob found it first, so a run dir reached through a symlink keeps
    the link's place below the root; else with both resolved (a root given through a symlink)."""
    try:
        return path.absolute().relative_to(root.absolute())
    except ValueError:
        return path.resolve().relative_to(root.resolve())


def copy_records(runs: list[Run], root: str | Path, dest: str | Path) -> list[Path]:
    """Copy each complete run's `RECORD_FILES` and OTHER_EVALS to `dest`, at its path below `root` (for a
    sweep's root, its ENV/AGENT/sSEED). Partial runs are left out: without their checkpoints they could
    not resume, and a sweep would refuse their copies. A run already at its destination (a report
    regenerated from its copies) stays."""
    root, dest, written = Path(root), Path(dest), []
    for run in (r for r in runs if r.complete):
        path = run.path.resolve()
        target = dest / _path_below(run.path, root)
        if target.resolve() == path:
            continue
        target.mkdir(parents=True, exist_ok=True)
        for source in [path / name for name in RECORD_FILES] + sorted(path.glob(OTHER_EVALS)):
            if source.is_file():
                shutil.copy2(source, target / source.name)
                written.append(target / source.name)
    return written


def compare(pattern: str, out: str | Path, allow_mixed_budgets: bool = False, reps: int = 2000,
            command: str = "", keep_records: bool = False) -> dict[str, Any]:
    """Read the run dirs `pattern` matches, write report.md, figures/, aggregates.json, tables.json and
    curves.json under `out`; returns the paths written, the groups and the missing / partial runs.
    `keep_records` also copies each complete run's record files to `out`/records/ (`copy_records`)."""
    if reps < 1:
        raise UserError(f"reps must be at least 1, got {reps}")
    runs = load_runs(pattern)
    budgets = check_budgets(runs, allow_mixed_budgets)
    groups = group_runs(runs)
    randoms = random_baseline(runs)
    if any(r.complete for r in runs):
        _import_rliable()  # fail before writing anything
    out = Path(out)
    (out / "figures").mkdir(parents=True, exist_ok=True)
    written: list[Path] = []

    curves: dict[str, dict[str, list[dict[str, float]]]] = {}
    figures: dict[str, Any] = {"curves": {}, "aggregates": {}}
    for env in sorted({r.env for r in runs}):
        # a panel only for envs that log evaluations during training, not just the final point
        if not any(r.logged_evals for r in runs if r.env == env):
            continue
        per_agent = {agent: curve_stats(group, reps) for (e, agent), group in groups.items() if e == env}
        curves[env] = {agent: per_agent[agent] for agent in agent_order(per_agent) if per_agent[agent]}
        random_mean = float(np.mean(list(randoms[env].values()))) if randoms.get(env) else None
        paths = _plot_curves(env, curves[env], random_mean, out / "figures" / f"curves_{env}")
        figures["curves"][env] = paths
        written += paths

    figures["graph_f1"] = {}
    graph_learning: dict[str, dict[str, Any]] = {}
    for env in sorted({r.env for r in runs if r.graph_curve}):
        def f1_points(run):
            return [(step, f1) for step, _, f1 in run.graph_curve]
        per_agent = {agent: curve_stats(group, reps, points=f1_points)
                     for (e, agent), group in groups.items() if e == env}
        per_agent = {agent: per_agent[agent] for agent in agent_order(per_agent) if per_agent[agent]}
        graph_learning[env] = {agent: {"curve": per_agent[agent],
                                       "time_to_target": time_to_graph_f1(groups[(env, agent)])}
                               for agent in per_agent}
        paths = _plot_curves(env, per_agent, None, out / "figures" / f"graph_f1_{env}", ylabel="graph F1")
        figures["graph_f1"][env] = paths
        written += paths

    tables = {"state": _table_rows(groups, "state", STATE_METRICS),
              "pixels": _table_rows(groups, "pixels", PIXEL_METRICS), "separation": separation_rows(groups),
              "policies": policy_rows(groups)}
    aggregates: dict[str, Any] = {}
    for family in sorted({r.family for r in runs if r.complete}):
        envs = sorted({r.env for r in runs if r.family == family})
        aggregates[family] = _family_aggregate(envs, groups, randoms, reps)
        if aggregates[family]["envs"]:
            path = _plot_aggregates(family, aggregates[family], out / "figures" / f"aggregates_{family}.png")
            figures["aggregates"][family] = path
            written.append(path)

    files = {"aggregates.json": {"reps": reps, "families": aggregates}, "tables.json": tables,
             "curves.json": curves, "graph_learning.json": graph_learning}
    for name, data in files.items():
        (out / name).write_text(json.dumps(_json_safe(data), indent=2) + "\n")
        written.append(out / name)
    if keep_records:
        written += copy_records(runs, glob_root(pattern), out / "records")
    report = out / "report.md"
    report.write_text(_report(command, runs, budgets, groups, figures, tables, aggregates, out, reps,
                              graph_learning) + "\n")
    written.append(report)
    return {"report": str(report), "written": [str(p) for p in written],
            "groups": {f"{env}/{agent}": [r.seed for r in group] for (env, agent), group in groups.items()},
            "random": {env: {str(s): v for s, v in per.items()} for env, per in randoms.items()},
            "missing": [{"path": str(r.path), "reason": "; ".join(r.problems)} for r in runs if r.problems],
            "aggregates": _json_safe(aggregates)}
