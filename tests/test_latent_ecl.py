"""ECL on world-model latents: the latent encoder, the mask on a planted latent process, the
objectives adapter, the windows ECL trains on, the block graph, bad input, and the agent end to end."""

import json

import numpy as np
import pytest
import torch
from test_trainer import FAST

import envs
from encoders.latents import RSSMLatents
from encoders.variables import Variable, Variables
from encoders.world_model import WorldModel, WorldModelConfig
from latent_ecl import api
from latent_ecl.agents.latent import transition_windows
from latent_ecl.ecl.config import DynamicsConfig, MaskConfig, RewardConfig
from latent_ecl.ecl.core import ECLCore
from latent_ecl.ecl.factored_model import FactoredDynamics
from latent_ecl.ecl.objectives import make_objective
from latent_ecl.errors import ConfigError
from latent_ecl.eval.graph_metrics import group_graph
from latent_ecl.policies.rewards import ObjectiveReward


def small_world_model(**kw):
    cfg = WorldModelConfig(layout="ifactor", deter=32, stoch=8, classes=4, hidden=32, cnn_depth=4,
                           mlp_units=16, mlp_layers=1, reward_bins=31, **kw)
    cfg.info.units, cfg.info.layers = 16, 1
    return WorldModel(cfg, 16, 1)


@pytest.mark.parametrize("h_chunk", [0, 4])
def test_rssm_latents_are_valid_encodings_of_the_posterior(h_chunk):
    torch.manual_seed(0)
    wm = small_world_model()
    latents = RSSMLatents(wm, "slot", h_chunk)
    v = latents.variables
    # 2 slots x 4 classes per block, then its GRU state (8 values) as 1 or 2 variables
    per_block = 2 + (1 if h_chunk == 0 else 2)
    assert len(v) == 4 * per_block and v.groups[:per_block] == ["ar"] * per_block
    assert v.names[:3] == ["ar.z0", "ar.z1", "ar.h" if h_chunk == 0 else "ar.h0"]
    B, T = 3, 5
    batch = {"obs": torch.randint(0, 255, (B, T, 16, 16, 3), dtype=torch.uint8),
             "action": torch.rand(B, T, 1) * 2 - 1, "is_first": torch.zeros(B, T, dtype=torch.bool)}
    batch["is_first"][:, 0] = True
    post = wm.observe(batch)
    x = latents.encode(post)
    assert x.shape == (B, T, len(v), v.width) and not x.requires_grad
    cat = torch.as_tensor(v.is_categorical)
    sums = x[..., cat, :].sum(-1)
    assert torch.allclose(sums, torch.ones_like(sums))  # every slot is a one-hot
    slots = x[..., cat, :]
    assert torch.allclose(slots, slots.round(), atol=1e-6)  # 0 or 1 (straight-through samples)
    # the GRU states are copied value for value, block by block
    ar_h = [i for i, n in enumerate(v.names) if n.startswith("ar.h")]
    got = torch.cat([x[..., i, :v.dims[i]] for i in ar_h], -1)
    assert torch.equal(got, post["deter"][..., wm.rssm.deter_idx[0]])
    # a state of the reward-relevant blocks only: the other blocks' variables are zero
    rel = wm.rssm.select(post, ("ar", "nr"))
    part = latents.encode_state(rel["deter"], rel["stoch"], ("ar", "nr"))
    keep = latents.indices(("ar", "nr"))
    assert torch.equal(part[..., keep, :], x[..., keep, :])
    others = torch.ones(len(v), dtype=torch.bool)
    others[keep] = False
    assert (part[..., others, :] == 0).all()


def test_block_granularity_has_one_variable_per_block_and_bad_granularity_is_an_error():
    wm = small_world_model()
    v = RSSMLatents(wm, "block").variables
    assert v.names == ["ar", "an", "nr", "nn"] and all(k == "continuous" for k in v.kinds)
    assert v.dims.tolist() == [8 + 2 * 4] * 4
    with pytest.raises(ValueError, match="valid: slot, block"):
        wm.rssm.variables("pixel")


def test_transition_windows_stay_inside_episodes():
    B, T, L = 2, 6, 3
    x = torch.arange(B * T, dtype=torch.float32).view(B, T, 1, 1)
    action = torch.arange(B * T, dtype=torch.float32).view(B, T, 1) + 100
    first = torch.zeros(B, T, dtype=torch.bool)
    first[0, 3] = True  # sequence 0: steps 0-2 end an episode, 3-5 start the next
    xs, acts = transition_windows(x, action, first, L)
    starts = xs[:, 0, 0, 0].tolist()
    # sequence 0: only windows inside [0, 2] or [3, 5]; sequence 1: all four
    assert sorted(starts) == [0, 3, 6, 7, 8, 9]
    assert torch.equal(acts[:, :, 0], xs[:, 1:, 0, 0] + 100)  # the action that led to each next step


def test_group_graph_groups_edges_and_the_action_column():
    groups = ["a", "a", "b", "c"]
    mask = np.eye(4, 5, dtype=bool)
    mask[1, 0] = True  # a <- a (between two distinct variables of a)
    mask[2, 1] = True  # b <- a
    mask[3, 4] = True  # c <- action
    scores = np.where(mask, 1.0, 0.0)
    g = group_graph(mask, scores, groups, ["a", "b", "c"])
    assert g["mask"] == [[1, 0, 0, 0], [1, 0, 0, 0], [0, 0, 0, 1]]
    assert g["scores"][1][0] == 1.0 and g["scores"][0][1] == 0.0


class PlantedLatents:
    """A synthetic latent process with a known graph, in the shape of a world model's latents:
    blocks c (controllable) and u (uncontrollable), each with two 4-class slots and one 2-dim
    continuous state. c's slots follow the action; u's slots follow u's own state only; each
    block's continuous state follows its own slots."""

    names = ["c.z0", "c.z1", "c.h", "u.z0", "u.z1", "u.h"]

    def __init__(self, seed=0):
        self.rng = np.random.default_rng(seed)
        self.variables = Variables([Variable(n, "categorical", classes=4, group=n[0]) if ".z" in n
                                    else Variable(n, "continuous", dim=2, group=n[0]) for n in self.names])

    def true_graph(self):
        g = np.eye(6, 7, dtype=np.uint8)
        g[0, 6] = g[1, 6] = 1  # c.z0, c.z1 <- action
        g[1, 0] = 1  # c.z1 <- c.z0
        g[2, 0] = g[2, 1] = 1  # c.h <- c's slots
        g[3, 4] = 1  # u.z0 <- u.z1
        g[4, 3] = 1  # u.z1 <- u.z0
        g[5, 3] = g[5, 4] = 1  # u.h <- u's slots
        return g

    def sample(self, n):
        z = self.rng.integers(0, 4, (n, 4))  # c.z0 c.z1 u.z0 u.z1
        h = self.rng.normal(size=(n, 2, 2))
        a = self.rng.uniform(-1, 1, (n, 1))
        bucket = np.clip(((a[:, 0] + 1) * 2).astype(int), 0, 3)  # the action picks c.z0's next class
        noisy = lambda v: np.where(self.rng.random(n) < 0.1, self.rng.integers(0, 4, n), v)  # noqa: E731
        nz = np.stack([noisy(bucket), noisy((z[:, 0] + bucket) % 4), noisy((z[:, 3] + 1) % 4),
                       noisy((z[:, 2] + 2) % 4)], 1)
        onehot = lambda k: np.eye(4)[k]  # noqa: E731
        readout = np.array([[1.0, -1, 0.5, 2], [0, 1.0, 2, -1], [2.0, 0, -1, 1], [1.0, 1, -2, 0]])
        nh_c = np.stack([onehot(z[:, 0]) @ readout[0], onehot(z[:, 1]) @ readout[1]], 1)
        nh_u = np.stack([onehot(z[:, 2]) @ readout[2], onehot(z[:, 3]) @ readout[3]], 1)
        nh = np.stack([nh_c, nh_u], 1) + 0.05 * self.rng.normal(size=(n, 2, 2))

        def encode(z, h):
            x = np.zeros((n, 6, 4), np.float32)
            for col, var in zip(range(4), (0, 1, 3, 4)):
                x[:, var] = onehot(z[:, col])
            x[:, 2, :2], x[:, 5, :2] = h[:, 0], h[:, 1]
            return x
        action = torch.as_tensor(a, dtype=torch.float32)
        return torch.as_tensor(encode(z, h)), action, torch.as_tensor(encode(nz, nh))


@pytest.mark.learning
@pytest.mark.parametrize("decision", ["threshold", "test"])
def test_the_latent_mask_learner_recovers_a_planted_latent_graph(decision):
    """By the CMI threshold, and by the edge test on each mask batch (its statistics an EMA over
    the batches, as the pixel ECL agent runs it)."""
    torch.manual_seed(0)
    proc = PlantedLatents()
    # the pixel ECL agent's settings: action drops in the masked mode, a std floor for the
    # near-deterministic continuous states (without either, c.h and u.h got spurious action edges)
    core = ECLCore(proc.variables, Variable("action", "continuous", dim=1),
                   DynamicsConfig(feature_dims=[32], head_dims=[32], lr=3e-3, pred_steps=1, drop_action=True,
                                  logstd_min=-1.0),
                   MaskConfig(kind="con", threshold=0.02, ema=0.8, every=1, batch=512, decision=decision),
                   RewardConfig())
    for step in range(800):
        x, a, x_next = proc.sample(128)
        core.update_model(torch.stack([x, x_next], 1), a[:, None])
        if step >= 500 and step % 10 == 0:
            batch = proc.sample(512)
            core.update_mask(*batch)
            core.test_mask(*batch, keep=0.8)
    learned = core.mask().numpy().astype(np.uint8)
    true = proc.true_graph()
    off = ~np.eye(6, 7, dtype=bool)
    assert (learned[off] == true[off]).mean() >= 0.97, (learned, true)  # at most one wrong entry of 36
    blocks = group_graph(learned, core.scores().numpy(), proc.variables.groups, ["c", "u"])
    assert blocks["mask"] == [[1, 0, 1], [0, 1, 0]]  # c <- c, action; u <- u; no edge across


@pytest.mark.parametrize("granularity,h_chunk", [("slot", 4), ("block", 0)])  # block: no categorical variable
def test_the_objectives_adapter_gives_the_actor_critic_what_cem_scores(granularity, h_chunk):
    torch.manual_seed(1)
    wm = small_world_model()
    latents = RSSMLatents(wm, granularity, h_chunk)
    core = ECLCore(latents.variables, Variable("action", "continuous", dim=1),
                   DynamicsConfig(feature_dims=[8], head_dims=[8]), MaskConfig(kind="con"),
                   RewardConfig(hidden=[8]))
    d = len(latents.variables)
    core.masks.cmi = torch.where(torch.rand(d, d + 1) < 0.3, 1.0, 0.0)  # some sparse mask
    blocks = ("ar", "nr")
    idx = latents.indices(blocks)
    H, N = 4, 5
    rel = wm.rssm.feature_dim(blocks)
    D = sum(wm.rssm.block(b).deter for b in blocks)
    slots = torch.randint(0, 4, (H + 1, N, (rel - D) // 4))
    stoch = torch.nn.functional.one_hot(slots, 4).float().flatten(-2)
    traj = {"deter": torch.randn(H + 1, N, D), "stoch": stoch, "action": torch.rand(H, N, 1) * 2 - 1,
            "blocks": blocks}
    for name in ("cur", "gap", "cau"):
        objective = make_objective(name, core, targets=idx, inputs=torch.cat([idx, idx.new_tensor([d])]))
        adapter = ObjectiveReward(objective, latents, update_scale=False)
        objective.scale.update(torch.tensor([0.7]))
        reward = adapter(traj)  # (H, N), what the actor-critic gets
        x = latents.encode_state(traj["deter"], traj["stoch"], blocks)
        for t in range(H):  # what CEM scores for the step's candidates (states x, actions a)
            cem = objective.score(x[t], traj["action"][t], update_scale=False)
            assert torch.allclose(reward[t], cem, atol=1e-6), name
    assert reward.shape == (H, N) and torch.isfinite(reward).all()


def test_objectives_give_the_same_scores_in_chunks_as_on_the_whole_batch(monkeypatch):
    from latent_ecl.ecl import distributions as D
    from latent_ecl.ecl import objectives

    torch.manual_seed(3)
    wm = small_world_model()
    latents = RSSMLatents(wm, "slot", 4)
    core = ECLCore(latents.variables, Variable("action", "continuous", dim=1),
                   DynamicsConfig(feature_dims=[8], head_dims=[8]), MaskConfig(kind="con"),
                   RewardConfig(hidden=[8]))
    d = len(latents.variables)
    core.masks.cmi = torch.where(torch.rand(d, d + 1) < 0.3, 1.0, 0.0)
    x = torch.zeros(5, 9, d, latents.variables.width)  # (H, N, d, P): 45 states
    P = x.shape[-1]
    for i, v in enumerate(latents.variables):
        x[..., i, :] = torch.nn.functional.one_hot(torch.randint(0, v.classes, (5, 9)), P).float() \
            if v.kind == "categorical" else torch.randn(5, 9, P) * (torch.arange(P) < v.dim)
    a = torch.rand(5, 9, 1) * 2 - 1
    # emp draws s' ~ P_causal: with the mode instead, whole and chunked batches are comparable
    monkeypatch.setattr(D, "sample", lambda params, layout, straight_through=True: D.mode(params, layout))
    for name in ("gap", "cur", "cau", "emp"):
        grid = {"action_sampler": lambda K: torch.linspace(-1, 1, K)[:, None], "samples": 4}
        kw = grid if name == "emp" else {}
        objective = make_objective(name, core, **kw)
        monkeypatch.setattr(objectives, "CHUNK_BYTES", 10 ** 12)
        whole = objective.raw(x, a)
        per_state = 4 * d * (d + 1) * core.model.feature_width * (4 if name == "emp" else 1)
        monkeypatch.setattr(objectives, "CHUNK_BYTES", 7 * per_state)  # 7 states a chunk, the last one short
        assert objective.states_per_chunk(4 if name == "emp" else 1) == 7
        fn = {"gap": "empowerment_gap", "emp": "causal_empowerment"}.get(name, "expected_curiosity")
        real, sizes = getattr(objectives, fn), []

        def counted(view, xc, *rest, real=real, sizes=sizes):
            sizes.append(len(xc))
            return real(view, xc, *rest)
        monkeypatch.setattr(objectives, fn, counted)
        chunked = objective.raw(x, a)
        monkeypatch.setattr(objectives, fn, real)
        assert sizes == [7] * 6 + [3], name  # 45 states
        assert chunked.shape == (5, 9) and torch.allclose(chunked, whole, atol=1e-5), name


def test_sparse_causal_aggregation_equals_the_masked_dense_one():
    torch.manual_seed(2)
    variables = Variables([Variable(f"z{i}", "categorical", classes=4) for i in range(6)]
                          + [Variable("h", "continuous", dim=3)])
    model = FactoredDynamics(variables, Variable("a", "continuous", dim=2), feature_dims=(8,), head_dims=(8,))
    x = torch.zeros(5, 7, 4)
    x[:, :6] = torch.nn.functional.one_hot(torch.randint(0, 4, (5, 6)), 4).float()
    x[:, 6, :3] = torch.randn(5, 3)
    a = torch.randn(5, 2)
    mask = torch.eye(7, 8, dtype=torch.bool)
    mask[1, 0] = mask[3, 6] = mask[2, 7] = True  # sparse: the gather path
    view = model.view()
    got = view.predict(x, a, mask)
    dense = mask | torch.zeros(5, 7, 8, dtype=torch.bool)  # the same mask per sample: the -inf path
    assert torch.allclose(got, view.predict(x, a, dense), atol=1e-6)


def test_bad_input_on_pixels_is_a_clear_error(tmp_path):
    make_env = envs.factory("cartpole-distractor")
    with pytest.raises(ConfigError, match="'ecl-cit' runs on state envs, not on a pixel env"):
        api.train(make_env, "ecl-cit", tmp_path / "x", "tiny", quiet=True)
    with pytest.raises(ConfigError, match="not one of 'slot', 'block'"):
        api.train(make_env, "ecl", tmp_path / "x", "tiny", overrides=["latent.granularity=pixel"], quiet=True)
    with pytest.raises(ConfigError, match="does not run on world-model latents"):
        api.train(make_env, "ecl", tmp_path / "x", "tiny", overrides=[*FAST, "mask.kind=cit"], quiet=True)
    with pytest.raises(ConfigError, match="section 'latent' does not apply to agent 'ifactor'"):
        api.train(make_env, "ifactor", tmp_path / "x", "tiny", overrides=["latent.h_chunk=4"], quiet=True)
    assert not (tmp_path / "x").exists()


ECL_FAST = list(FAST) + ["pipeline.step1_steps=400", "pipeline.step2_steps=300", "mask.every=2"]


def test_pixel_ecl_trains_through_every_stage_resumes_and_evaluates(tmp_path):
    run = tmp_path / "run"
    make_env = envs.factory("cartpole-distractor")
    api.train(make_env, "ecl", run, "tiny", seed=0, steps=600, overrides=ECL_FAST, quiet=True)
    first = torch.load(run / "ckpt" / "latest.pt", weights_only=True)
    api.train(make_env, "ecl", run, "tiny", seed=0, steps=1000, overrides=ECL_FAST, quiet=True)  # resumes
    final = torch.load(run / "ckpt" / "latest.pt", weights_only=True)
    assert final["counters"]["resumes"] == 1 and final["counters"]["env_steps"] == 1000
    assert final["agent"]["core"]["model_updates"] > first["agent"]["core"]["model_updates"]
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    stages = [r["stage"] for r in rows if "stage" in r]
    assert {"step1", "step2", "step3"} <= set(stages)
    assert any("explore/actor_loss" in r for r in rows)  # pi_e learned in Step 2
    assert any("ecl/bonus" in r for r in rows if r.get("stage") == "step3")  # the curiosity bonus in Step 3
    z = np.load(run / "causal_mask.npz")
    d = len(z["variables"])
    assert z["mask"].shape == (d, d + 1) and set(z["groups"]) == {"ar", "an", "nr", "nn"}
    result = api.evaluate(run, make_env, episodes=1, ident_episodes=3, quiet=True)
    gb = result["graph_blocks"]
    assert gb["blocks"] == ["ar", "an", "nr", "nn"] and np.asarray(gb["mask"]).shape == (4, 5)
    assert gb["layout"] == [[1, 0, 1, 0, 1], [1, 1, 1, 1, 1], [1, 0, 1, 0, 0], [1, 1, 1, 1, 0]]
    edges = gb["action_edges"]
    assert edges["total"] == int(z["mask"][:, d].sum())
    assert edges["in_controllable"] == int(z["mask"][np.isin(z["groups"], ["ar", "an"]), d].sum())
    assert "identifiability" in result
    written = api.export_trajectories(run, make_env, episodes=1, max_steps=20, formats=("png",))
    assert any(p.name == "causal_mask.png" for p in written)


def test_a_view_without_any_continuous_input_predicts_as_the_masked_full_view():
    torch.manual_seed(3)
    variables = Variables([Variable("z", "categorical", classes=3), Variable("h", "continuous", dim=2)])
    action = Variable("a", "continuous", dim=2)
    model = FactoredDynamics(variables, action, feature_dims=(8, 8), head_dims=(8,))
    x = torch.zeros(6, 2, 3)
    x[:, 0] = torch.nn.functional.one_hot(torch.randint(0, 3, (6,)), 3).float()
    x[:, 1, :2] = torch.randn(6, 2)
    a = torch.randn(6, 2)
    view = model.view(torch.tensor([0]), torch.tensor([0, 2]))  # target z from z and the action only
    mask = torch.tensor([[True, False, True], [True, True, True]])
    full = model.view().predict(x, a, mask)
    assert torch.allclose(view.predict(x, a), full[:, :1], atol=1e-6)


@pytest.mark.parametrize("switched", [False, True])
def test_pixel_step2_keeps_the_ecl_network_unless_switched(tmp_path, switched):
    """As on state envs: in Step 2 (400-700 env steps here) ECL's dynamics network stays fixed by
    default and learns with `pipeline.step2_train_model` (`step2_mask_data=all` rides along)."""
    run = tmp_path / "run"
    make_env = envs.factory("cartpole-distractor")
    flags = [*ECL_FAST, f"pipeline.step2_train_model={str(switched).lower()}",
             f"pipeline.step2_mask_data={'all' if switched else 'pi_e'}"]
    api.train(make_env, "ecl", run, "tiny", seed=0, steps=400, overrides=flags, quiet=True)
    before = torch.load(run / "ckpt" / "latest.pt", weights_only=True)["agent"]["core"]["model_updates"]
    api.train(make_env, "ecl", run, "tiny", seed=0, steps=700, overrides=flags, quiet=True)
    after = torch.load(run / "ckpt" / "latest.pt", weights_only=True)
    assert after["counters"]["env_steps"] == 700 and before > 0
    grew = after["agent"]["core"]["model_updates"] - before
    assert grew > 0 if switched else grew == 0
