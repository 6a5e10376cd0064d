"""The separation criterion beyond R²: the gain over the action history and the intervention shares."""

import numpy as np
import pytest
import torch

import envs
from latent_ecl.eval.identifiability import (
    action_gain,
    group_weights,
    identifiability,
    joined_r2,
    share_weights,
)
from latent_ecl.eval.intervention import block_responses, response_shares
from latent_ecl.eval.pixel_checks import collect_factors, intervention_check

HISTORY = 8


def _history(actions: np.ndarray, episode_starts: np.ndarray) -> np.ndarray:
    """(N,) actions a_t -> (N, K) the K actions before each step, newest first, zeros before a start."""
    out, past = [], np.zeros(HISTORY)
    for a, first in zip(actions, episode_starts):
        if first:
            past = np.zeros(HISTORY)
        out.append(past.copy())
        past = np.concatenate([[a], past[:-1]])
    return np.stack(out)


def _light_like_process(seed=0, episodes=6, steps=200):
    """Random actions; `light` b <- 0.81 b + 0.19 a (a filter of the actions, as the env's light per
    agent step); `free` an AR(1) process that no action touches. Blocks: `holds_light` a nonlinear
    code of b, `holds_actions` a nonlinear code of the action history alone, `holds_free` one of the
    free factor; each with noise dims."""
    rng = np.random.default_rng(seed)
    n = episodes * steps
    groups = np.repeat(np.arange(episodes), steps)
    starts = np.r_[True, groups[1:] != groups[:-1]]
    a = rng.uniform(-1, 1, n)
    light, free = np.zeros(n), np.zeros(n)
    b, f = 0.0, 0.0
    for t in range(n):
        if starts[t]:
            b, f = 0.0, rng.normal()
        light[t], free[t] = b, f  # the state seen at step t, before a_t acts
        b = 0.81 * b + 0.19 * a[t]
        f = 0.9 * f + np.sqrt(1 - 0.81) * rng.normal()
    hist = _history(a, starts)

    def code(x, dims):
        return np.tanh(x.reshape(n, -1) @ rng.normal(size=(x.reshape(n, -1).shape[1], dims)))

    blocks = {"holds_light": np.concatenate([code(light * 3, 6), 0.1 * rng.normal(size=(n, 4))], 1),
              "holds_actions": np.concatenate([code(hist, 12), 0.1 * rng.normal(size=(n, 4))], 1),
              "holds_free": np.concatenate([code(free, 6), 0.1 * rng.normal(size=(n, 4))], 1)}
    return blocks, {"light": light[:, None], "free": free[:, None]}, hist, groups


@pytest.fixture(scope="module")
def gain_result():
    blocks, factors, hist, groups = _light_like_process()
    return action_gain(blocks, factors, hist, groups)


def test_the_action_history_alone_predicts_the_light_but_not_the_free_factor(gain_result):
    assert gain_result["r2_actions"]["light"] > 0.8
    assert gain_result["r2_actions"]["free"] < 0.1


def test_gain_is_what_a_block_knows_beyond_the_action_history(gain_result):
    gain, joint = gain_result["gain"], gain_result["r2_with_actions"]
    assert gain["holds_free"]["free"] > 0.5  # the free factor is in this block and not in the actions
    # A block holding nothing but the action history predicts the light as well as the actions do
    # (a raw R² would credit it with the light), and gains nothing over them.
    assert joint["holds_actions"]["light"] > 0.8
    assert gain["holds_actions"]["light"] <= 0.1
    assert gain["holds_actions"]["free"] <= 0.1
    # The light's own block adds little: the actions already pin the light down.
    assert gain["holds_light"]["light"] <= 0.1
    assert gain["holds_light"]["free"] <= 0.1 and gain["holds_free"]["light"] <= 0.1


def test_gain_is_not_hidden_by_a_wide_block():
    """A block of many standardised dims that vary with other things drowns the few action dims in an
    unweighted kernel distance: the joint fit falls below the actions alone (about −0.06 here), and
    a block's gain would be hidden. The block's weight chosen on validation prevents that."""
    blocks, factors, hist, groups = _light_like_process(seed=1)
    rng = np.random.default_rng(1)
    walks = np.cumsum(0.3 * rng.normal(size=(len(groups), 4)), 0)  # unrelated slow processes
    wide = {"wide_free": np.concatenate([blocks["holds_free"], np.tanh((walks - walks.mean(0)) @ rng.normal(
        size=(4, 120)))], 1)}
    res = action_gain(wide, factors, hist, groups)
    assert res["gain"]["wide_free"]["free"] > 0.5
    assert res["r2_with_actions"]["wide_free"]["light"] >= res["r2_actions"]["light"] - 0.02


def test_the_joined_blocks_hold_what_any_block_holds_and_what_is_spread_over_them():
    """A factor split over two blocks (`mix` = light + free) is held by neither alone, but by the
    blocks joined; a wide block of unrelated dims, which drowns the small ones when every block is
    simply concatenated, does not pull the joined R² below the best block's."""
    blocks, factors, _, groups = _light_like_process(seed=2)
    rng = np.random.default_rng(2)
    # 200 dims fixed within an episode, new in each (e.g. an episode's start pose or colours): in the
    # held-out episodes they lie away from every training point
    offsets = rng.normal(size=(groups.max() + 1, 200))[groups]
    blocks = {"holds_light": blocks["holds_light"], "holds_free": blocks["holds_free"],
              "wide": offsets + 0.3 * rng.normal(size=offsets.shape)}
    factors["mix"] = factors["light"] / factors["light"].std() + factors["free"] / factors["free"].std()
    single = identifiability(blocks, factors, groups)
    r2 = dict(zip(single["blocks"], (dict(zip(single["factors"], row)) for row in single["r2"])))
    plain = identifiability({"all": np.concatenate(list(blocks.values()), 1)}, factors, groups)["r2"][0]
    joined = joined_r2(blocks, factors, groups)
    assert r2["holds_light"]["light"] > 0.7 and r2["holds_free"]["free"] > 0.7
    # concatenated, the wide block drowns the others (here 0.87 and 0.85 against 0.99 and 0.98)
    assert plain[0] < r2["holds_light"]["light"] - 0.08 and plain[1] < r2["holds_free"]["free"] - 0.08
    assert joined["light"] >= r2["holds_light"]["light"] - 0.03
    assert joined["free"] >= r2["holds_free"]["free"] - 0.03
    assert joined["mix"] > max(r2[b]["mix"] for b in blocks) + 0.15


def test_share_weights_split_the_kernel_distance():
    w = share_weights(6, 2, 0.5)
    assert w.shape == (8,) and np.isclose((w ** 2).sum(), 8)  # the kernel width assumes F units
    assert np.isclose((w[:6] ** 2).sum(), (w[6:] ** 2).sum())
    assert np.array_equal(share_weights(6, 2, 1.0)[6:], np.zeros(2))
    assert np.array_equal(share_weights(6, 2, 0.0)[:6], np.zeros(6))
    w = group_weights([2, 4, 6], [0.5, 0.5, 0.0])
    assert np.isclose((w[:2] ** 2).sum(), 6) and np.isclose((w[2:6] ** 2).sum(), 6) and not w[6:].any()


# -- intervention -----------------------------------------------------------------------------------

def _synthetic_posterior(calls):
    """obs (T, 2) = (factor u, factor v): block `u_block` reads u with gain 3, `v_block` reads v,
    `action_block` the actions only; `late` responds to u only from step 12 on."""
    def posterior(obs, actions):
        calls.append(actions.copy())
        late = np.where(np.arange(len(obs))[:, None] >= 12, obs[:, :1], 0.0)
        return {"u_block": 3.0 * obs[:, :1], "v_block": obs[:, 1:], "action_block": np.cumsum(actions, 0),
                "late": late}
    return posterior


def test_only_the_block_that_reads_the_changed_factor_responds():
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(12, 2))
    actions = rng.normal(size=(12, 1))
    changed = obs.copy()
    changed[5:, 0] += 1.0  # factor u changed from step 5 on
    calls = []
    responses = block_responses(_synthetic_posterior(calls), obs, changed, actions, start=5, window=4)
    assert len(calls) == 2 and np.array_equal(calls[0], calls[1])  # both runs see the same actions
    # per step of the window: a change 3 in one dim, squared
    np.testing.assert_allclose(responses["u_block"], [9.0] * 4)
    assert not responses["v_block"].any() and not responses["action_block"].any()
    shares = response_shares([responses])
    assert shares["u_block"] == pytest.approx(1.0) and sum(shares.values()) == pytest.approx(1.0)


def test_shares_are_normalised_over_blocks_and_pairs():
    rng = np.random.default_rng(1)
    obs = rng.normal(size=(20, 2))
    both = obs.copy()
    both[8:] += 1.0  # u and v both change: u_block responds 3², v_block 1² per step
    responses = block_responses(_synthetic_posterior([]), obs, both, np.zeros((20, 1)), start=8, window=4)
    shares = response_shares([responses])
    # `late` starts at step 12, the window's end: outside it
    assert shares == pytest.approx({"u_block": 0.9, "v_block": 0.1, "action_block": 0.0, "late": 0.0})
    # `late` responds only after the change's own step: a block moved by what it is passed, not by
    # the frame, has no share at the onset
    responses = block_responses(_synthetic_posterior([]), obs, both, np.zeros((20, 1)), start=10, window=6)
    np.testing.assert_allclose(responses["late"], [0, 0, 1, 1, 1, 1])
    assert response_shares([responses])["late"] == pytest.approx(4 / (6 * 10 + 4))
    assert response_shares([responses], slice(0, 1)) == pytest.approx(
        {"u_block": 0.9, "v_block": 0.1, "action_block": 0.0, "late": 0.0})
    # the window is cut where the sequence ends
    assert len(block_responses(_synthetic_posterior([]), obs, both, np.zeros((20, 1)), 18, 4)["u_block"]) == 2
    pooled = response_shares([{"x": 1.0, "y": 0.0}, {"x": 0.0, "y": 3.0}])
    assert pooled == pytest.approx({"x": 0.25, "y": 0.75})
    assert response_shares([{"x": 0.0, "y": 0.0}]) == {"x": 0.0, "y": 0.0}
    with pytest.raises(ValueError, match="outside"):
        block_responses(_synthetic_posterior([]), obs, both, np.zeros((20, 1)), start=20, window=4)


class PixelRegionsAgent:
    """A stand-in agent whose 'posterior' of each block is the mean colour of one image region:
    `top` the rows where only the distractor moves, `bottom` the light's rows, `middle` the rest."""

    device = torch.device("cpu")

    def initial_state(self, envs=1):
        return {"action": torch.zeros(envs, 1)}

    def observe_step(self, obs, state, is_first=False):
        return {"obs": np.asarray(obs, np.float64), "action": state["action"]}

    def block_features(self, state):
        s = len(state["obs"])
        top, bottom = 3 * s // 8, 13 * s // 16
        rows = {"top": slice(0, top), "middle": slice(top, bottom), "bottom": slice(bottom, s)}
        return {k: state["obs"][r].mean((0, 1)) for k, r in rows.items()}

    def posterior_means(self, features):
        return features


def test_intervention_on_the_env_moves_the_region_that_shows_the_factor():
    env = envs.make("cartpole-distractor", seed=0)
    try:
        out = intervention_check(PixelRegionsAgent(), env, seed=5, pairs=2, start=6, window=4)
        data = collect_factors(PixelRegionsAgent(), env, episodes=2, seed=3, max_steps=12)
    finally:
        env.close()
    assert set(out["intervention"]) == {"light", "distractor_cartpole"}
    assert out["intervention"]["light"]["bottom"] > 0.9
    assert out["intervention"]["distractor_cartpole"]["top"] > 0.5
    assert out["intervention_response"]["light"]["top"] == 0.0  # nothing else in the frame moved
    # the stand-in reads each frame alone (no memory), so its onset shares are those of one step
    assert out["intervention_onset"]["light"]["bottom"] > 0.9
    assert set(out["intervention_onset"]["distractor_cartpole"]) == {"top", "middle", "bottom"}
    assert out["intervention_steps"] == {"pairs": 2, "start": 6, "window": 4}
    # the light moves 2 random-action stds past 0 from near 0; the distractor's state is redrawn
    assert 0.3 < out["intervention_size"]["light"] < 0.6
    assert out["intervention_size"]["distractor_cartpole"] > 0.3
    # the action history collected beside the features: newest first, zeros before the episode's start
    hist = data["actions"]
    assert hist.shape == (26, HISTORY) and not hist[0].any() and not hist[13].any()
    np.testing.assert_array_equal(hist[2, 1:], hist[1, :-1])
    assert hist[1, 0] != 0 and not hist[1, 1:].any()
