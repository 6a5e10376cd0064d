"""Run comparison (latent_ecl.eval.compare, scripts/compare.py) on synthetic run dirs with known numbers."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from scipy.stats import trim_mean

from latent_ecl.errors import UserError
from latent_ecl.eval.compare import (
    PAPER_REFERENCE,
    _fmt_stats,
    _stats,
    bootstrap_ci,
    compare,
    glob_root,
    load_runs,
    normalise,
    rliable_aggregates,
    time_to_graph_f1,
)

REPO = Path(__file__).resolve().parents[1]
REPS = 200


def make_run(root, name, env, agent, seed, family="state", steps=300, preset="cpu", ret=None, random=None,
             curve=(), env_steps=None, **eval_extra):
    """A run dir: config.yaml, metrics.jsonl (eval rows from `curve`), eval.json unless `ret` is None."""
    path = Path(root) / name
    path.mkdir(parents=True)
    cfg = {"env_id": env, "agent": agent, "family": family, "preset": preset, "seed": seed, "steps": steps}
    (path / "config.yaml").write_text(yaml.safe_dump(cfg))
    rows = [{"step": 50, "wall_s": 1.0, "train/loss": 0.5}]
    rows += [{"step": step, "wall_s": 2.0, "eval/return_mean": value, "eval/return_std": 0.0}
             for step, value in curve]
    (path / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    if ret is not None:
        ev = {"env": env, "agent": agent, "seed": seed, "episodes": 2, "return_mean": ret, "return_std": 0.0,
              "env_steps": steps if env_steps is None else env_steps, "returns": [ret, ret],
              "eval_policy": "plan", "random_return_mean": random, "random_return_std": 0.0, **eval_extra}
        (path / "eval.json").write_text(json.dumps(ev))
    return path


# known final returns: ecl-con beats cdl on every run of both referenced envs
STATE_RETURNS = {"chemical-chain": {"ecl-con": [30, 32, 34, 36], "cdl": [20, 21, 22, 23]},
                 "chemical-full": {"ecl-con": [35, 36, 37, 38], "cdl": [15, 16, 17, 18]},
                 "chemical-collider": {"ecl-con": [40, 41, 42, 43], "cdl": [30, 31, 32, 33]}}
STATE_RANDOM = {"chemical-chain": [10, 11, 12, 13], "chemical-full": [5, 6, 7, 8],
                "chemical-collider": [1, 2, 3, 4]}
# pixel curves {agent: {seed: [(step, return)]}} and final eval.json returns at env step 300
PIXEL_CURVES = {"ecl": {0: [(100, 10.0), (200, 30.0), (300, 61.0)], 1: [(100, 20.0), (200, 50.0)]},
                "dreamer": {0: [(100, 5.0), (200, 7.0)], 1: [(100, 9.0)]}}
PIXEL_FINAL = {"ecl": {0: 60.0, 1: 80.0}, "dreamer": {0: 11.0, 1: 13.0}}
PIXEL_RANDOM = {0: 2.0, 1: 4.0}


def build_runs(root):
    for env, per_agent in STATE_RETURNS.items():
        for agent, returns in per_agent.items():
            for seed, ret in enumerate(returns):
                graph = {"f1": 0.5 + 0.1 * seed, "roc_auc": None if seed == 0 else 0.9, "precision": 1.0,
                         "recall": 0.5}
                make_run(root, f"{env}/{agent}-s{seed}", env, agent, seed, ret=ret,
                         random=STATE_RANDOM[env][seed], graph=graph, prediction={"id": 0.9, "ood": 0.8})
    make_run(root, "chemical-chain/ecl-con-s4", "chemical-chain", "ecl-con", 4)  # killed before evaluation
    for agent, per_seed in PIXEL_CURVES.items():
        for seed, curve in per_seed.items():
            make_run(root, f"cartpole/{agent}-s{seed}", "cartpole-distractor", agent, seed, family="pixels",
                     ret=PIXEL_FINAL[agent][seed], random=PIXEL_RANDOM[seed], curve=curve,
                     graph_blocks={"f1": 0.25 * (seed + 1)})
    sweep = {"status": "done", "commit": "abc1234"}
    for seed in (0, 1):
        (Path(root) / f"cartpole/ecl-s{seed}/sweep.json").write_text(json.dumps(sweep))
    (Path(root) / "cartpole/dreamer-s0/sweep.json").write_text(json.dumps({**sweep, "commit": "fed9876"}))
    # seed 0's checkpoint evaluated again by later code; seed 1's evaluation is the training run's own
    for seed, commit in ((0, "def5678"), (1, "abc1234")):
        ev_file = Path(root) / f"cartpole/ecl-s{seed}/eval.json"
        ev_file.write_text(json.dumps({**json.loads(ev_file.read_text()), "commit": commit}))


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    root = tmp_path_factory.mktemp("runs")
    build_runs(root)
    out = root.parent / "report"
    summary = compare(f"{root}/**", out, reps=REPS, command="python scripts/compare.py --runs X")
    return root, out, summary


def test_bootstrap_ci_matches_a_numpy_reimplementation():
    assert bootstrap_ci([3.0] * 5, reps=100, seed=0) == pytest.approx((3.0, 3.0))
    # the mean of two resamples of {0, 1} is 0, 0.5 or 1: the 2.5 / 97.5 percentiles are the extremes
    assert bootstrap_ci([0.0, 1.0], reps=2000, seed=1) == (0.0, 1.0)
    values = np.array([1.0, 2.0, 4.0, 8.0])
    rng = np.random.default_rng(7)
    means = values[rng.integers(0, 4, size=(500, 4))].mean(axis=1)
    assert bootstrap_ci(values, reps=500, seed=7) == pytest.approx(tuple(np.percentile(means, [2.5, 97.5])))
    assert bootstrap_ci(values, reps=500, seed=7) == bootstrap_ci(values, reps=500, seed=7)


def test_equal_values_have_a_std_of_zero_not_rounding_noise():
    assert _stats([2 / 11] * 3) == {"mean": pytest.approx(2 / 11), "std": 0.0, "n": 3}
    assert _fmt_stats(_stats([2 / 11] * 3), 3) == "0.182 ± 0"
    assert _stats([1.0, 2.0, 3.0])["std"] == pytest.approx(1.0)
    assert _stats([4.0])["std"] is None


def test_normalisation():
    assert PAPER_REFERENCE["chemical-chain"] == 38.0
    assert normalise("chemical-chain", 30.0, 10.0) == pytest.approx((30 - 10) / (38 - 10))
    assert normalise("chemical-chain", 10.0, 10.0) == 0.0 and normalise("chemical-chain", 38.0, 10.0) == 1.0
    assert normalise("dmc-cheetah_run", 500.0, 3.0) == 0.5
    assert normalise("cartpole-distractor", 250.0, None) == 0.25
    assert normalise("chemical-collider", 30.0, 10.0) is None  # no reference return
    assert normalise("chemical-chain", 30.0, None) is None


def test_rliable_aggregates_point_estimates():
    better = np.array([[0.1, 0.5], [0.2, 0.6], [0.3, 0.9], [0.4, 1.2]])  # 4 seeds x 2 envs
    worse = better - 1.0
    agg = rliable_aggregates({"ecl": better, "cdl": worse}, reps=REPS)
    assert agg["iqm"]["ecl"]["estimate"] == pytest.approx(np.mean([0.3, 0.4, 0.5, 0.6]))  # middle 4 of 8
    assert agg["iqm"]["ecl"]["estimate"] == pytest.approx(trim_mean(better.ravel(), 0.25))
    assert agg["mean"]["cdl"]["estimate"] == pytest.approx(worse.mean())
    lo, hi = agg["mean"]["ecl"]["ci"]
    assert lo <= better.mean() <= hi
    assert agg["probability_of_improvement"]["ecl > cdl"]["estimate"] == 1.0
    assert agg["probability_of_improvement"]["ecl > cdl"]["ci"] == [1.0, 1.0]
    assert set(agg["probability_of_improvement"]) == {"ecl > cdl"}  # cdl is a baseline, ecl is not
    # the CIs depend on `seed` alone, not on numpy's global RNG, which is left as it was
    np.random.seed(123)
    before = np.random.get_state()[1].copy()
    assert rliable_aggregates({"ecl": better, "cdl": worse}, reps=REPS) == agg
    assert (np.random.get_state()[1] == before).all()
    assert rliable_aggregates({"ecl": better, "cdl": worse}, reps=REPS, seed=1) != agg


def test_compare_aggregates_match_hand_computed(report):
    _, out, summary = report
    state = json.loads((out / "aggregates.json").read_text())["families"]["state"]
    assert state["envs"] == ["chemical-chain", "chemical-full"] and state["seeds"] == [0, 1, 2, 3]
    assert "no reference return" in state["excluded_envs"]["chemical-collider"]
    expected = []
    for env in state["envs"]:
        r = np.mean(STATE_RANDOM[env])
        expected += [(s - r) / (PAPER_REFERENCE[env] - r) for s in STATE_RETURNS[env]["ecl-con"]]
    assert state["iqm"]["ecl-con"]["estimate"] == pytest.approx(trim_mean(expected, 0.25))
    assert state["mean"]["ecl-con"]["estimate"] == pytest.approx(np.mean(expected))
    assert state["mean"]["random"]["estimate"] == pytest.approx(0.0)
    assert state["probability_of_improvement"]["ecl-con > cdl"]["estimate"] == 1.0
    assert state["probability_of_improvement"]["ecl-con > random"]["estimate"] == 1.0
    pixels = summary["aggregates"]["pixels"]
    assert pixels["envs"] == ["cartpole-distractor"] and pixels["agents"] == ["ecl", "dreamer", "random"]
    assert pixels["mean"]["ecl"]["estimate"] == pytest.approx(70.0 / 1000)
    assert pixels["probability_of_improvement"]["ecl > dreamer"]["estimate"] == 1.0
    assert summary["random"]["cartpole-distractor"] == {"0": 2.0, "1": 4.0}


def test_compare_writes_files_curves_and_tables(report):
    _, out, summary = report
    for name in ("report.md", "aggregates.json", "tables.json", "curves.json",
                 "figures/curves_cartpole-distractor.png", "figures/curves_cartpole-distractor.svg",
                 "figures/aggregates_state.png", "figures/aggregates_pixels.png"):
        assert (out / name).is_file(), name
        assert str(out / name) in summary["written"]
    assert not (out / "figures/curves_chemical-chain.png").exists()  # no eval rows during training
    curves = json.loads((out / "curves.json").read_text())["cartpole-distractor"]
    # metrics.jsonl's step 300 (61) wins over eval.json's 60; seed 1 adds its final eval at 300
    assert [(p["step"], p["mean"], p["n"]) for p in curves["ecl"]] == [(100, 15.0, 2), (200, 40.0, 2),
                                                                       (300, 70.5, 2)]
    assert [(p["step"], p["mean"], p["n"]) for p in curves["dreamer"]] == [(100, 7.0, 2), (200, 7.0, 1),
                                                                           (300, 12.0, 2)]
    assert curves["dreamer"][1]["lo"] == curves["dreamer"][1]["hi"] == 7.0
    tables = json.loads((out / "tables.json").read_text())
    chain = next(r for r in tables["state"] if r["env"] == "chemical-chain" and r["agent"] == "ecl-con")
    assert chain["seeds"] == [0, 1, 2, 3]
    assert chain["graph f1"]["mean"] == pytest.approx(0.65)
    assert chain["graph f1"]["std"] == pytest.approx(np.std([0.5, 0.6, 0.7, 0.8], ddof=1))
    assert chain["graph roc_auc"]["n"] == 3  # roc_auc null on seed 0
    assert chain["return"]["mean"] == pytest.approx(33.0) and chain["random"]["mean"] == pytest.approx(11.5)
    ecl = next(r for r in tables["pixels"] if r["agent"] == "ecl")
    assert ecl["per_seed_return"] == {"0": 60.0, "1": 80.0}
    assert ecl["graph_blocks f1"]["mean"] == pytest.approx(0.375)
    assert summary["groups"]["chemical-chain/ecl-con"] == [0, 1, 2, 3, 4]


def test_the_same_runs_give_byte_identical_figures_and_report(report, tmp_path):
    """No date or random element id in the files: regenerating a report in the repo diffs only
    where its numbers changed."""
    root, out, _ = report
    compare(f"{root}/**", tmp_path / "again", reps=REPS, command="python scripts/compare.py --runs X")
    figures = sorted(p.name for p in (out / "figures").iterdir())
    assert any(name.endswith(".svg") for name in figures)
    for name in figures:
        again = (tmp_path / "again" / "figures" / name).read_bytes()
        assert again == (out / "figures" / name).read_bytes(), name
    assert (tmp_path / "again" / "report.md").read_text() == (out / "report.md").read_text()


def test_report_names_partial_runs_budgets_and_commits(report):
    root, out, summary = report
    text = (out / "report.md").read_text()
    assert "python scripts/compare.py --runs X" in text
    partial = root / "chemical-chain/ecl-con-s4"
    assert f"`{partial}`" in text and "no eval.json" in text
    assert summary["missing"] == [{"path": str(partial), "reason": "partial: not evaluated (no eval.json)"}]
    assert "| chemical-chain | ecl-con | 0, 1, 2, 3, 4 | cpu preset, 300 steps | plan |" in text
    assert "Mixed evaluation policies" not in text
    assert "`abc1234` (2 runs)" in text and "`fed9876` (1 run)," in text and "unknown (" in text
    assert (f"Evaluated at another commit than they trained at (eval.json's `commit`; the other evaluation "
            f"files may keep the first evaluation): `{root / 'cartpole/ecl-s0'}` (eval.json at `def5678`)\n"
            in text)
    assert "chemical-collider: left out (no reference return)" in text
    assert "![cartpole-distractor](figures/curves_cartpole-distractor.png)" in text
    assert "(figures/aggregates_state.png)" in text
    assert "| chemical-chain | ecl-con | 4 | 0.65 ± 0.13 |" in text


def test_no_match_and_mixed_budgets(tmp_path):
    with pytest.raises(UserError, match=r"no run dir \(config.yaml\) matched .*nothing"):
        compare(str(tmp_path / "nothing" / "**"), tmp_path / "out")
    root = tmp_path / "runs"
    make_run(root, "a", "chemical-chain", "ecl-con", 0, ret=30.0, random=10.0)
    make_run(root, "b", "chemical-chain", "cdl", 0, ret=20.0, random=10.0, steps=600)
    assert {r.agent for r in load_runs(str(root))} == {"ecl-con", "cdl"}  # a dir holding run dirs
    budgets = r"chemical-chain: cdl \(cpu preset, 600 steps\), ecl-con \(cpu preset, 300 steps\)"
    with pytest.raises(UserError, match=budgets + "; pass --allow-mixed-budgets to compare them anyway"):
        compare(str(root), tmp_path / "out", reps=REPS)
    summary = compare(str(root), tmp_path / "out", allow_mixed_budgets=True, reps=REPS)
    assert "Mixed budgets" in Path(summary["report"]).read_text()


def test_the_report_names_each_groups_evaluation_policy_and_flags_a_mix(tmp_path):
    root = tmp_path / "runs"
    for seed, policy in enumerate(("sample", "sample")):
        make_run(root, f"ifactor-s{seed}", "cartpole-distractor", "ifactor", seed, family="pixels", ret=100.0,
                 random=50.0, eval_policy=policy)
    make_run(root, "dreamer-s0", "cartpole-distractor", "dreamer", 0, family="pixels", ret=120.0, random=50.0,
             eval_policy="mode")
    text = Path(compare(str(root), tmp_path / "out", reps=REPS)["report"]).read_text()
    assert "| cartpole-distractor | ifactor | 0, 1 | cpu preset, 300 steps | sample |" in text
    assert "| cartpole-distractor | dreamer | 0 | cpu preset, 300 steps | mode |" in text
    assert "**Mixed evaluation policies** in: cartpole-distractor" in text
    (root / "dreamer-s0" / "eval.json").unlink()
    (root / "dreamer-s0" / "metrics.jsonl").unlink()
    make_run(root, "dreamer-s1", "cartpole-distractor", "dreamer", 1, family="pixels", ret=120.0, random=50.0,
             eval_policy="sample")
    text = Path(compare(str(root), tmp_path / "out2", reps=REPS)["report"]).read_text()
    assert "Mixed evaluation policies" not in text  # an unevaluated run has no policy to mix
    assert "| cartpole-distractor | dreamer | 0, 1 | cpu preset, 300 steps | sample |" in text


def test_missing_rliable_is_a_user_error(monkeypatch):
    monkeypatch.setitem(sys.modules, "rliable", None)
    with pytest.raises(UserError, match=r"rliable is not installed: pip install -e '\.\[compare\]'"):
        rliable_aggregates({"ecl": np.ones((2, 1))}, reps=10)


def test_script_cli(tmp_path):
    root = tmp_path / "runs"
    make_run(root, "ecl-s0", "chemical-chain", "ecl-con", 0, ret=30.0, random=10.0)
    make_run(root, "cdl-s0", "chemical-chain", "cdl", 0, ret=20.0, random=10.0)
    argv = ["--runs", f"{root}/**", "--out", str(tmp_path / "out"), "--reps", str(REPS)]
    done = subprocess.run([sys.executable, str(REPO / "scripts" / "compare.py"), *argv],
                          capture_output=True, text=True, cwd=REPO, timeout=120)
    assert done.returncode == 0, done.stderr
    assert "wrote" in done.stdout and "2 groups, 0 missing or partial runs" in done.stdout
    text = (tmp_path / "out" / "report.md").read_text()
    assert "python scripts/compare.py --runs" in text and "--reps 200" in text
    assert "| ecl-con > cdl | 1.000 [1.000, 1.000] |" in text


def test_graph_learning_curves_and_time_to_target(tmp_path):
    """graph_f1 rows of metrics.jsonl -> per-step means and the first step / wall time at F1 >= 0.97."""
    rows = {0: [(1000, 10.0, 0.5), (2000, 20.0, 0.98), (3000, 30.0, 1.0)],
            1: [(1000, 12.0, 0.7), (2000, 24.0, 0.9), (3000, 36.0, 0.97)],
            2: [(1000, 11.0, 0.6), (2000, 22.0, 0.8), (3000, 33.0, 0.9)]}  # never reaches the target
    for seed, curve in rows.items():
        path = make_run(tmp_path / "runs", f"ecl-s{seed}", "chemical-collider", "ecl-con", seed, steps=3000,
                        ret=40.0, random=2.0, graph={"f1": curve[-1][2]})
        with open(path / "metrics.jsonl", "a") as f:
            for step, wall, f1 in curve:
                f.write(json.dumps({"step": step, "wall_s": wall, "graph_f1": f1}) + "\n")
    out = compare(str(tmp_path / "runs" / "*"), tmp_path / "report", reps=REPS)
    learning = json.loads((tmp_path / "report" / "graph_learning.json").read_text())["chemical-collider"]
    entry = learning["ecl-con"]
    assert [p["step"] for p in entry["curve"]] == [1000, 2000, 3000]
    means = [0.6, (0.98 + 0.9 + 0.8) / 3, (1 + 0.97 + 0.9) / 3]
    assert [p["mean"] for p in entry["curve"]] == pytest.approx(means)
    t = entry["time_to_target"]
    assert (t["reached"], t["held"], t["runs"]) == (2, 2, 3)
    assert t["env_steps"]["mean"] == pytest.approx(2500.0) and t["wall_s"]["mean"] == pytest.approx(28.0)
    assert (tmp_path / "report" / "figures" / "graph_f1_chemical-collider.png").exists()
    report = Path(out["report"]).read_text()
    assert "## Graph learning" in report and "| chemical-collider | ecl-con | 2 of 3 | 2 of 3 |" in report


def test_a_mask_that_starts_at_the_complete_true_graph_reaches_the_target_but_does_not_hold_it(tmp_path):
    """Physical's true graph is complete, so the all-ones initial mask scores F1 1 at the first log and
    falls as training prunes edges: reached, not held."""
    path = make_run(tmp_path / "runs", "ecl-s0", "physical", "ecl-con", 0, steps=3000, ret=700.0,
                    random=590.0)
    with open(path / "metrics.jsonl", "a") as f:
        for step, f1 in ((1000, 1.0), (2000, 0.5), (3000, 0.33)):
            f.write(json.dumps({"step": step, "wall_s": step / 100, "graph_f1": f1}) + "\n")
    t = time_to_graph_f1(load_runs(str(path)))
    assert (t["reached"], t["held"], t["runs"]) == (1, 0, 1) and t["env_steps"]["mean"] == 1000.0


def test_kept_records_regenerate_the_report_and_mark_sweep_trials_done(tmp_path):
    """--keep-records copies the record files of complete runs only (no checkpoints, no partial run), at
    ENV/AGENT/sSEED below the sweep's root; a report from the copies has the same aggregates, and a sweep
    whose --out holds the copies sees their trials as done and the rest as new."""
    from latent_ecl.runtime.sweep import plan, status

    sweep = tmp_path / "sweep"
    for agent, ret in (("ecl-con", 30.0), ("cdl", 20.0)):
        for seed in (0, 1):
            path = make_run(sweep, f"chemical-chain/{agent}/s{seed}", "chemical-chain", agent, seed,
                            ret=ret + seed, random=10.0, graph={"f1": 0.9})
            (path / "sweep.json").write_text(json.dumps({"status": "done", "commit": "abc1234"}))
            (path / "ckpt").mkdir()
            (path / "ckpt" / "latest.pt").write_bytes(b"0" * 1000)
    make_run(sweep, "chemical-chain/reg/s0", "chemical-chain", "reg", 0)  # partial: no eval.json
    first = compare(f"{sweep}/**", tmp_path / "report", reps=REPS, keep_records=True)
    assert [m["path"] for m in first["missing"]] == [str(sweep / "chemical-chain/reg/s0")]
    kept = tmp_path / "report" / "records"
    assert sorted(p.relative_to(kept).as_posix() for p in kept.rglob("*") if p.is_file()) == sorted(
        f"chemical-chain/{agent}/s{seed}/{name}" for agent in ("ecl-con", "cdl") for seed in (0, 1)
        for name in ("config.yaml", "metrics.jsonl", "eval.json", "sweep.json"))
    def state_rows():
        rows = json.loads((tmp_path / "report" / "tables.json").read_text())["state"]
        return [row for row in rows if row["agent"] != "reg"]

    tables = state_rows()
    assert len(tables) == 2
    again = compare(f"{kept}/**", tmp_path / "report", reps=REPS, keep_records=True)
    assert state_rows() == tables
    assert again["aggregates"] == first["aggregates"] and again["missing"] == []
    assert again["groups"] == {k: v for k, v in first["groups"].items() if k != "chemical-chain/reg"}
    trials = plan(["chemical-chain"], ["ecl-con", "cdl", "reg"], [0, 1], kept)
    assert [status(t) for t in trials] == ["done"] * 4 + ["new"] * 2


def test_glob_root_is_the_fixed_part_of_the_pattern():
    assert glob_root("runs/sweep/**") == Path("runs/sweep")
    assert glob_root("runs/cp9/*-s*") == Path("runs/cp9")
    assert glob_root("/abs/sweep/chemical-*/ecl-con/s0") == Path("/abs/sweep")
    assert glob_root("runs/one-run") == Path("runs")
    assert glob_root("**") == Path(".")


def test_records_of_run_dirs_linked_into_the_root_are_kept_at_the_links_place(tmp_path):
    """A view dir of symlinks to runs kept elsewhere (two probes side by side): the records land at the
    link's path below the root, not at an error because the real dirs lie outside it."""
    elsewhere = tmp_path / "elsewhere"
    for agent in ("ecl-con", "cdl"):
        make_run(elsewhere, f"{agent}-probe/chemical-chain/{agent}/s0", "chemical-chain", agent, 0, ret=20.0,
                 random=10.0, graph={"f1": 0.9})
    view = tmp_path / "view"
    view.mkdir()
    for agent in ("ecl-con", "cdl"):
        (view / agent).symlink_to(elsewhere / f"{agent}-probe/chemical-chain/{agent}/s0")
    compare(f"{view}/**", tmp_path / "report", reps=REPS, keep_records=True)
    kept = tmp_path / "report" / "records"
    assert sorted(p.relative_to(kept).as_posix() for p in kept.rglob("eval.json")) == [
        "cdl/eval.json", "ecl-con/eval.json"]


def test_an_env_whose_random_return_beats_the_paper_reference_is_left_out_of_the_aggregates(tmp_path):
    """Physical's dense reward: random actions here score above the paper's 546, so (score - random) /
    (reference - random) has no scale; the env is named as left out, and the other envs aggregate."""
    root = tmp_path / "runs"
    for seed in (0, 1):
        for agent, ret in (("ecl-con", 720.0), ("cdl", 700.0)):
            make_run(root, f"physical/{agent}-s{seed}", "physical", agent, seed, ret=ret + seed, random=590.0)
            make_run(root, f"chain/{agent}-s{seed}", "chemical-chain", agent, seed, ret=ret / 20, random=10.0)
    agg = compare(f"{root}/**", tmp_path / "report", reps=REPS)["aggregates"]["state"]
    assert agg["envs"] == ["chemical-chain"]
    assert "random return 590 is not below the paper's reference 546" in agg["excluded_envs"]["physical"]
    report = (tmp_path / "report" / "report.md").read_text()
    assert "- physical: left out (the random return 590 is not below the paper's reference 546" in report


def _ident(blocks, r2, gain=None, intervention=None, intervention_size=None, onset=None, joined=None):
    factors = ["cart", "light"]
    out = {"blocks": blocks, "factors": factors, "r2": r2, "categories": {"cart": "ar", "light": "an"},
           "gain": gain or {b: {f: 0.0 for f in factors} for b in blocks}}
    if intervention:
        out["intervention"] = intervention
    if intervention_size:
        out["intervention_size"] = intervention_size
    if onset:
        out["intervention_onset"] = onset
    if joined:
        out["r2_joined"] = joined
    return out


def test_the_report_checks_separation_against_the_single_block_ceiling(tmp_path):
    root = tmp_path / "runs"
    # the ceiling: their mean cart R², 0.8; their light R² 0.7 is below the fixed limit 0.8, and said so
    for seed, (cart, light) in enumerate(((0.9, 0.9), (0.7, 0.5))):
        make_run(root, f"dreamer-s{seed}", "cartpole-distractor", "dreamer", seed, family="pixels", ret=100.0,
                 random=50.0, identifiability=_ident(["all"], [[cart, light]]))
    shares, onset = {"light": {"ar": 0.1, "an": 0.9}}, {"light": {"ar": 0.4, "an": 0.6}}
    # seed 0 passes every part (cart 0.75 >= 0.9 x 0.8); seed 1's an gains 0.3 on the cart
    gains = [{"ar": {"cart": 0.6, "light": 0.0}, "an": {"cart": 0.05, "light": 0.0}},
             {"ar": {"cart": 0.6, "light": 0.0}, "an": {"cart": 0.3, "light": 0.02}}]
    for seed in (0, 1):
        make_run(root, f"ifactor-s{seed}", "cartpole-distractor", "ifactor", seed, family="pixels", ret=100.0,
                 random=50.0, identifiability=_ident(["ar", "an"], [[0.75, 0.1], [0.2, 0.85]], gains[seed],
                                                     shares, None if seed == 0 else {"light": 0.37},
                                                     None if seed == 0 else onset,
                                                     None if seed == 0 else {"cart": 0.78, "light": 0.9}))
    make_run(root, "ifactor-s2", "cartpole-distractor", "ifactor", 2, family="pixels")  # not evaluated
    compare(str(root), tmp_path / "out", reps=REPS)
    sep = json.loads((tmp_path / "out" / "tables.json").read_text())["separation"]["cartpole-distractor"]
    assert sep["ceilings"] == {"cart": pytest.approx(0.8)} and sep["ceiling_agents"] == ["dreamer"]
    cart, light = sep["rows"]
    assert (cart["agent"], cart["factor"], cart["block"], cart["seeds"]) == ("ifactor", "cart", "ar", 2)
    assert cart["own_r2_limit"] == pytest.approx(0.72) and light["own_r2_limit"] == pytest.approx(0.8)
    assert cart["max_off_block_gain"]["mean"] == pytest.approx(0.175) and cart["off_blocks"] == ["an"]
    assert cart["passing"] == 1 and cart["response_share"]["n"] == 0
    assert light["passing"] == 2 and light["response_share"]["mean"] == pytest.approx(0.9)
    assert sep["mean_gain"]["ifactor"]["an"]["cart"] == pytest.approx(0.175)
    assert "dreamer" not in sep["mean_gain"]
    text = (tmp_path / "out" / "report.md").read_text()
    assert "Ceiling from dreamer: cart 0.800." in text
    assert sep["single_block_r2"] == {"cart": pytest.approx(0.8), "light": pytest.approx(0.7)}
    assert "The single-block model's own R² is below the fixed limit 0.8 for light (0.700)" in text
    assert "| ifactor | cart (ar) | 2 | 0.75 ± 0 (0.72) | 0.175 ± 0.18 (an) | — | — | 1 of 2 |" in text
    # the onset share where it was recorded: one of the two seeds
    assert light["onset_share"] == {"mean": pytest.approx(0.6), "std": None, "n": 1}
    assert "| ifactor | light (an) | 2 | 0.85 ± 0 (0.80) | 0 ± 0 (ar) | 0.9 ± 0 | 0.6 (n=1) | 2 of 2 |" \
        in text
    # every block joined: a single block's own R² (seeds 0.9, 0.7 and 0.9, 0.5); ifactor's seed 0
    # predates `r2_joined` and is left out
    assert sep["joined_r2"]["dreamer"]["cart"]["mean"] == pytest.approx(0.8)
    assert sep["joined_r2"]["ifactor"]["cart"] == {"mean": pytest.approx(0.78), "std": None, "n": 1}
    assert "| dreamer | 2 | 0.8 ± 0.14 | 0.7 ± 0.28 |" in text and "| ifactor | 1 | 0.78 | 0.9 |" in text
    # seed 0's eval.json predates the intervention's size: the mixed test is named
    assert light["intervention_sizes"] == [None, 0.37]
    assert ("ifactor's seeds may have run different interventions on light (sizes of the change: "
            "unrecorded, 0.37;" in text) and "its response share may mix them." in text


def test_the_report_gives_the_return_under_each_evaluation_policy_and_the_training_time(tmp_path):
    """eval_*.json beside eval.json: each policy's return per seed (an evaluation before the end of the
    budget is named and left out), each run's training hours from metrics.jsonl, and the files are kept
    as records."""
    root = tmp_path / "runs"
    for seed, (sample, mode, hours) in enumerate(((100.0, 150.0, 1.0), (120.0, 170.0, 2.0))):
        path = make_run(root, f"ifactor/s{seed}", "cartpole-distractor", "ifactor", seed, family="pixels",
                        ret=sample, random=50.0, eval_policy="sample")
        with open(path / "metrics.jsonl", "a") as f:
            f.write(json.dumps({"step": 300, "wall_s": hours * 3600}) + "\n")
        ev = json.loads((path / "eval.json").read_text())
        (path / "eval_mode.json").write_text(json.dumps({**ev, "eval_policy": "mode", "return_mean": mode}))
    ev = json.loads((root / "ifactor/s1/eval.json").read_text())
    late = {**ev, "eval_policy": "late", "env_steps": 100}
    (root / "ifactor/s1/eval_late.json").write_text(json.dumps(late))
    make_run(root, "dreamer/s0", "cartpole-distractor", "dreamer", 0, family="pixels", ret=90.0, random=50.0,
             eval_policy="sample")  # one policy only: no row
    summary = compare(f"{root}/**", tmp_path / "out", reps=REPS, keep_records=True)
    text = Path(summary["report"]).read_text()
    assert "| cartpole-distractor | ifactor | mode | 160 ± 14 | s0: 150, s1: 170 |" in text
    assert "| cartpole-distractor | ifactor | sample | 110 ± 14 | s0: 100, s1: 120 |" in text
    assert "late |" not in text and "dreamer | mode" not in text
    assert any("eval_late.json: evaluated at 100 of 300 env steps" in m["reason"] for m in summary["missing"])
    tables = json.loads((tmp_path / "out" / "tables.json").read_text())
    ifactor = next(row for row in tables["pixels"] if row["agent"] == "ifactor")
    assert ifactor["train wall time (h)"]["mean"] == pytest.approx(1.5)
    assert "| cartpole-distractor | ifactor | 2 | 110 ± 14 | 1.5 ± 0.71 | 50 ± 0 | s0: 100, s1: 120 |" in text
    kept = tmp_path / "out" / "records"
    assert (kept / "ifactor/s0/eval_mode.json").exists() and (kept / "ifactor/s1/eval_late.json").exists()


def test_runs_of_one_agent_whose_configs_differ_are_reported_apart_as_variants(tmp_path):
    """Two configurations of ifactor with seed 0 each are two groups labelled by the differing keys, not
    one group with a doubled seed; a key only some runs have, seeds and bookkeeping keys split nothing."""
    def configure(path, **model):
        cfg = yaml.safe_load((path / "config.yaml").read_text())
        cfg.update(model=model, threads=int(cfg["seed"]) + 1, train={"compile": bool(cfg["seed"])})
        (path / "config.yaml").write_text(yaml.safe_dump(cfg))

    root = tmp_path / "runs"
    for seed, ret in ((0, 100.0), (1, 120.0)):
        added = {"new_key": 1} if seed else {}
        configure(make_run(root, f"ifactor/s{seed}", "cartpole-distractor", "ifactor", seed, family="pixels",
                           ret=ret, random=50.0), layout="ifactor", strict=False, **added)
    configure(make_run(root, "closed/s0", "cartpole-distractor", "ifactor", 0, family="pixels", ret=200.0,
                       random=50.0), layout="diagonal", strict=False, info={"joint": True})
    configure(make_run(root, "dreamer/s0", "cartpole-distractor", "dreamer", 0, family="pixels", ret=90.0,
                      random=50.0), layout="dreamer", strict=False)
    summary = compare(f"{root}/**", tmp_path / "out", reps=REPS)
    assert summary["groups"] == {"cartpole-distractor/dreamer": [0],
                                 "cartpole-distractor/ifactor [layout=diagonal]": [0],
                                 "cartpole-distractor/ifactor [layout=ifactor]": [0, 1]}
    text = Path(summary["report"]).read_text()
    assert "Seeds found in more than one run dir" not in text
    assert "| cartpole-distractor | ifactor [layout=ifactor] | 2 | 110 ± 14 |" in text
    assert "| cartpole-distractor | ifactor [layout=diagonal] | 1 | 200 |" in text
    assert "Agents in brackets are variants" in text
    runs = load_runs(f"{root}/**")
    assert sorted(r.variant for r in runs) == ["", "layout=diagonal", "layout=ifactor", "layout=ifactor"]
