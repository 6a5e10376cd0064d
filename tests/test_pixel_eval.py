"""Evaluation of pixel runs: identifiability regression, eval.json, trajectory export."""

import json
from pathlib import Path

import imageio.v2 as imageio
import numpy as np
import pytest
from test_trainer import FAST

import envs
from latent_ecl import api
from latent_ecl.errors import ConfigError
from latent_ecl.eval.evaluate import load_run, summary
from latent_ecl.eval.identifiability import identifiability, separation_targets, single_block_ceilings
from latent_ecl.eval.pixel_checks import identifiability_check
from latent_ecl.runtime.loop import EVAL_SEED_OFFSET, run_episodes
from latent_ecl.runtime.provenance import code_version
from latent_ecl.runtime.rundir import seed_everything


def test_identifiability_finds_which_block_holds_which_factor():
    rng = np.random.default_rng(0)
    n, episodes = 1200, np.repeat(np.arange(6), 200)
    f1, f2 = rng.normal(size=(n, 2)), rng.uniform(-1, 1, size=(n, 1))
    blocks = {"a": np.concatenate([np.tanh(f1 @ rng.normal(size=(2, 6))), rng.normal(size=(n, 2))], 1),
              "b": np.concatenate([np.sin(2 * f2), f2 ** 3, rng.normal(size=(n, 3))], 1),
              "c": rng.normal(size=(n, 4))}
    res = identifiability(blocks, {"x": f1, "y": f2}, episodes, estimator="kernel_ridge")
    r2 = np.asarray(res["r2"])
    assert res["blocks"] == ["a", "b", "c"] and res["factors"] == ["x", "y"]
    assert r2[0, 0] > 0.8 and r2[1, 1] > 0.8
    assert r2[0, 1] < 0.2 and r2[1, 0] < 0.2 and r2[2].max() < 0.2
    assert np.asarray(res["factor_cross_r2"])[0, 1] < 0.2
    mlp = identifiability(blocks, {"x": f1}, episodes, estimator="mlp")
    assert mlp["r2"][0][0] > 0.7 and mlp["r2"][2][0] < 0.2
    with pytest.raises(ValueError, match="valid: mlp, kernel_ridge"):
        identifiability(blocks, {"x": f1}, episodes, estimator="forest")


def test_separation_targets_apply_each_part_of_the_criterion():
    ident = {"blocks": ["ar", "an", "nn"], "factors": ["cart", "light", "distractor"],
             "r2": [[0.85, 0.1, 0.0], [0.3, 0.9, 0.0], [0.0, 0.0, 0.95]],
             "gain": {"ar": {"cart": 0.7, "light": 0.02, "distractor": 0.0},
                      "an": {"cart": 0.15, "light": 0.05, "distractor": 0.01},
                      "nn": {"cart": 0.0, "light": 0.0, "distractor": 0.9}},
             "intervention": {"light": {"ar": 0.1, "an": 0.85, "nn": 0.05},
                              "distractor": {"ar": 0.0, "an": 0.3, "nn": 0.7}}}
    categories = {"cart": "ar", "light": "an", "distractor": "nn", "other": "nr"}
    targets = separation_targets(ident, categories)
    assert set(targets) == {"cart", "light", "distractor"}  # "nr" is none of the blocks
    cart, light, distractor = targets["cart"], targets["light"], targets["distractor"]
    # the cart's own block holds it, but an knows 0.15 more than the actions do
    assert cart["own_r2"] == 0.85 and cart["own_r2_limit"] == 0.8 and cart["ceiling"] is None
    assert cart["off_block"] == "an" and cart["max_off_block_gain"] == 0.15 and not cart["pass"]
    assert cart["response_share"] is None  # not intervened on: that part is not measured
    assert light["pass"] and light["off_block"] == "ar" and light["response_share"] == 0.85
    assert light["onset_share"] is None  # eval.json without the onset shares
    ident["intervention_onset"] = {"light": {"ar": 0.3, "an": 0.6, "nn": 0.1}}
    assert separation_targets(ident, categories)["light"]["onset_share"] == 0.6
    del ident["intervention_onset"]
    # held by its own block, and no other block gains, but 30% of its response lands in an
    assert distractor["max_off_block_gain"] == 0.01 and not distractor["pass"]
    ident["gain"]["an"]["cart"] = 0.1  # the limits are inclusive
    ident["intervention"]["distractor"] = {"ar": 0.0, "an": 0.2, "nn": 0.8}
    assert all(t["pass"] for t in separation_targets(ident, categories).values())
    # a ceiling replaces the fixed floor: 0.9 x 0.99 is above the cart's 0.85
    capped = separation_targets(ident, categories, ceilings={"cart": 0.99})["cart"]
    assert capped["own_r2_limit"] == pytest.approx(0.891) and not capped["pass"]
    assert separation_targets(ident, categories, ceilings={"cart": 0.9})["cart"]["pass"]
    # evaluate's summary prints the verdicts in one line
    ident.update(targets=targets, action_history=8)
    result = {"return_mean": 1.0, "return_std": 0.0, "returns": [1.0], "random_return_mean": 0.5,
              "identifiability": ident}
    line = [t for t in summary(result, Path("eval.json")).splitlines() if "separation" in t][0]
    assert "cart in ar fail (0.85 / 0.80, 0.15 in an, —)" in line
    assert "light in an pass (0.90 / 0.80, 0.02 in ar, 0.85)" in line
    ident.update(r2_joined={"cart": 0.9, "light": 0.95, "distractor": 0.97},
                 intervention_onset={"light": {"ar": 0.2, "an": 0.8, "nn": 0.0}})
    text = summary(result, Path("eval.json"))
    assert "[eval] every block joined: 0.90  0.95  0.97" in text
    assert "[eval] intervention on light, shares of the posterior's response: ar 0.10, an 0.85, nn 0.05; " \
        "at the change's step: ar 0.20, an 0.80, nn 0.00" in text
    # the ceiling: a single-block model's R² for the controllable block's factors, seeds averaged
    single = [{"blocks": ["all"], "factors": ["cart", "light"], "r2": [[0.9, 0.7]]},
              {"blocks": ["all"], "factors": ["cart", "light"], "r2": [[0.8, 0.5]]}]
    assert single_block_ceilings(single + [ident], categories) == {"cart": pytest.approx(0.85)}


def evaluate(run, make_env, **kwargs):
    """api.evaluate with 1 episode, 3 identifiability episodes unless overridden."""
    return api.evaluate(run, make_env, **{"episodes": 1, "ident_episodes": 3, "quiet": True, **kwargs})


def test_train_evaluate_export_end_to_end(tmp_path):
    run = tmp_path / "run"
    make_env = envs.factory("cartpole-distractor")
    counts = api.train(make_env, "ifactor", run, "tiny", seed=1, steps=600, overrides=list(FAST), quiet=True)
    assert counts["env_steps"] == 600 and counts["grad_steps"] > 0
    result = evaluate(run, make_env)
    saved = json.loads((run / "eval.json").read_text())
    assert {"return_mean", "return_std", "returns", "env", "agent", "seed", "env_steps",
            "random_return_mean", "random_return_std"} <= set(saved)
    assert saved["return_mean"] == pytest.approx(np.mean(saved["returns"]))
    assert saved["returns"] == result["returns"]
    # the episodes evaluated are the env's own: the same seeds give the same returns by hand
    cfg, _, agent, _ = load_run(run, make_env)
    env = make_env(seed=cfg.seed + EVAL_SEED_OFFSET, **cfg.env)
    seed_everything(cfg.seed + EVAL_SEED_OFFSET)
    assert [e["return"] for e in run_episodes(agent, [env], [EVAL_SEED_OFFSET])] == saved["returns"]
    assert saved["random_return_mean"] > 0  # cartpole's swing-up reward is positive for any policy
    assert saved["eval_policy"] == "mode"
    assert saved["commit"] == code_version() != ""  # the evaluating code, told from the training run's
    again = evaluate(run, make_env)
    assert again["returns"] == saved["returns"]
    assert again["identifiability"]["r2"] == saved["identifiability"]["r2"]
    sampled = [evaluate(run, make_env, policy="sample", out=run / f"eval_sample{i}.json") for i in range(2)]
    assert sampled[0]["eval_policy"] == "sample" and sampled[0]["returns"] == sampled[1]["returns"]
    # a second evaluation written elsewhere leaves eval.json (the report's file) as it was
    assert json.loads((run / "eval.json").read_text())["eval_policy"] == "mode"
    assert json.loads((run / "eval_sample1.json").read_text())["returns"] == sampled[1]["returns"]
    with pytest.raises(ValueError, match="valid: mode, sample"):
        evaluate(run, make_env, policy="greedy")
    assert saved["env"] == "cartpole-distractor" and saved["agent"] == "ifactor" and saved["env_steps"] == 600
    ident = saved["identifiability"]
    assert ident["blocks"] == ["ar", "an", "nr", "nn"]
    assert set(ident["factors"]) == {"target_cartpole", "distractor_cartpole", "light"}
    r2 = np.asarray(ident["r2"])
    assert r2.shape == (4, 3)
    # eval.json's matrix is the regression on this agent's features of these episodes, recomputed
    again_ident = identifiability_check(agent, env, 3, cfg.seed)
    env.close()
    assert again_ident["r2"] == ident["r2"]
    cross = np.asarray(ident["factor_cross_r2"])
    assert np.allclose(np.diag(cross), 1.0)
    assert np.asarray(ident["r2_posterior_only"]).shape == (4, 3)
    # every block joined holds about what the best block does, at least (validation noise aside)
    assert set(ident["r2_joined"]) == set(ident["factors"])
    assert all(ident["r2_joined"][f] >= r2[:, j].max() - 0.1 for j, f in enumerate(ident["factors"]))
    # the gain over the last 8 actions, which alone pin the light down (a filter of the actions)
    assert ident["action_history"] == 8 and ident["r2_actions"]["light"] > 0.8
    assert set(ident["gain"]) == set(ident["blocks"])
    assert all(set(row) == set(ident["factors"]) for row in ident["gain"].values())
    assert set(ident["intervention"]) == {"light", "distractor_cartpole"}
    for shares in ident["intervention"].values():
        assert set(shares) == set(ident["blocks"]) and sum(shares.values()) == pytest.approx(1.0)
    assert again_ident["gain"] == ident["gain"] and again_ident["intervention"] == ident["intervention"]
    assert again_ident["intervention_onset"] == ident["intervention_onset"]
    assert set(ident["targets"]) == {"target_cartpole", "distractor_cartpole", "light"}
    assert ident["episodes"] == 3
    with pytest.raises(ValueError, match="ident-episodes must be >= 2"):
        evaluate(run, make_env, ident_episodes=1)

    written = api.export_trajectories(run, make_env, episodes=1, max_steps=30, formats=("mp4", "gif", "png"))
    names = {p.name for p in written}
    for kind in ("blocks", "openloop"):
        assert {f"episode_0_{kind}.{ext}" for ext in ("mp4", "gif", "png")} <= names
    assert all(p.stat().st_size > 0 for p in written)
    strip = imageio.imread(run / "videos" / "episode_0_blocks.png")
    # rows: header + observation, reconstruction, 4 blocks (16 px frames, scale 2); no an+nn decoder
    # row: ifactor's default has that decoder off
    assert strip.shape[0] == 14 + 6 * (3 + 32)
    gif = imageio.mimread(run / "videos" / "episode_0_openloop.gif")
    assert len(gif) == 30
    with pytest.raises(ConfigError, match="valid: mp4, gif, png"):
        api.export_trajectories(run, make_env, formats=("avi",))


def test_the_intervention_test_refuses_episodes_shorter_than_its_window_in_one_line():
    from latent_ecl.eval.pixel_checks import _episode_frames
    env = envs.make("blocks-synthetic", seed=0, episode_length=5)
    actions = np.zeros((12, 2), np.float32)
    with pytest.raises(ConfigError, match="at least 12 steps .* ended after 5"):
        _episode_frames(env, actions, 0, None)
