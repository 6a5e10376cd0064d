"""The four-block objective's corrections, each against the fault it closes:

- the action in every controllable block's prior head: no posterior can copy a_{t-1}, so the
  controllability term must be met from the observation (on pure noise it stays at 0);
- the adversaries' local scope: the reward and action adversaries train only the blocks they push,
  never the reward-relevant blocks through a GRU that reads them, nor the shared encoder;
- the KL price: `kl_image_coef` multiplies the KL term in every mode;
- the ifactor agent's defaults carry every correction.
"""

import pytest
import torch

from encoders.info_terms import InfoTermsConfig
from encoders.world_model import WorldModel, WorldModelConfig
from latent_ecl.agents.registry import resolve

A, O = 2, 12
SMALL = dict(deter=32, stoch=8, classes=4, hidden=32, mlp_units=32, mlp_layers=1, reward_bins=31,
             vector_units=32, vector_layers=1)


def _wm(info=None, obs=(O,), **kw):
    torch.manual_seed(0)
    return WorldModel(WorldModelConfig(**{**SMALL, **kw}, info=info or InfoTermsConfig(units=16)), obs, A)


def _batch(B=3, T=6, seed=1, obs=(O,)):
    g = torch.Generator().manual_seed(seed)
    first = torch.zeros(B, T, dtype=torch.bool)
    first[:, 0] = True
    x = torch.randn(B, T, *obs, generator=g) if len(obs) == 1 else \
        torch.randint(0, 256, (B, T, *obs), dtype=torch.uint8, generator=g)
    return {"obs": x, "action": torch.rand(B, T, A, generator=g) * 2 - 1,
            "reward": torch.rand(B, T, generator=g), "is_first": first,
            "is_terminal": torch.zeros(B, T, dtype=torch.bool)}


# -- local_step is the filter, with its gradient kept in the block ----------------------------------
@pytest.mark.parametrize("latent", ["discrete", "gaussian"])
def test_local_step_equals_the_filter(latent):
    wm = _wm(latent=latent)
    batch = _batch()
    batch["is_first"][1, 3] = True  # an episode start inside a sequence
    embed = wm.encoder(batch["obs"])
    torch.manual_seed(3)
    post = wm.rssm.observe(embed, batch["action"], batch["is_first"])
    local = wm.rssm.local_step(post, embed, batch["action"], batch["is_first"])
    for key in ("deter", "stoch"):
        assert torch.allclose(local[key], post[key], atol=1e-5), key


def _head_grads(wm, batch):
    """Gradient norms on each block's posterior head and on the encoder from the info terms alone."""
    _, _, _ = wm.loss(batch)  # builds the optimiser-free graph once (running stats, if any)
    wm.zero_grad()
    embed = wm.encoder(batch["obs"])
    post = wm.rssm.observe(embed, batch["action"], batch["is_first"])
    loss, _ = wm.info(post, batch["action"], batch["reward"], batch["is_first"], embed)
    loss.backward()
    w = wm.rssm.post_out.weight.grad
    heads = {n: float(w[:, wm.rssm.param_idx[k]].norm()) for k, n in enumerate(wm.rssm.names)}
    encoder = sum(float(p.grad.norm()) for p in wm.encoder.parameters() if p.grad is not None)
    return heads, encoder


@pytest.mark.parametrize("term", ["reward_min", "action_min"])
def test_adversaries_train_only_the_blocks_they_push(term):
    """Under the ifactor layout an and nn read every block: with the filter's own states the reward
    adversary's reversed gradient reaches ar's and nr's posterior heads; with the local scope it
    reaches only the pushed blocks' (an, nn for the reward; nr, nn for the action), and not the
    encoder."""
    pushed = {"reward_min": ("an", "nn"), "action_min": ("nr", "nn")}[term]
    batch = _batch()
    for scope in ("global", "local"):
        info = InfoTermsConfig(units=16, action_max=False, action_min=term == "action_min",
                               reward_min=term == "reward_min", irrelevant_recon=False, adversary_scope=scope)
        heads, encoder = _head_grads(_wm(info, layout="ifactor"), batch)
        for name in pushed:
            assert heads[name] > 1e-4, (scope, name)
        others = [heads[n] for n in heads if n not in pushed]
        if scope == "global":  # the fault the local scope closes (so this test can fail)
            assert max(others) > 1e-4 and encoder > 1e-4
        else:
            assert max(others) == 0.0 and encoder == 0.0


def test_maximising_terms_still_train_the_encoder_under_the_local_scope():
    info = InfoTermsConfig(units=16, action_max=True, action_min=False, reward_min=False,
                           irrelevant_recon=False, adversary_scope="local", action_max_mode="joint")
    heads, encoder = _head_grads(_wm(info), _batch())
    assert heads["ar"] > 1e-4 and heads["an"] > 1e-4 and encoder > 1e-4


# -- the action in the prior heads: no posterior copies it ------------------------------------------
@pytest.mark.parametrize("latent", ["discrete", "gaussian"])
def test_with_the_action_in_the_prior_heads_no_posterior_reads_it(latent):
    for action_input, copies in (("gru", True), ("prior_head", False)):
        wm = _wm(latent=latent, action_input=action_input)
        assert all(b.action_in_head == (not copies) for b in wm.rssm.blocks if b.sees_action)
        batch = _batch()
        action = batch["action"].requires_grad_(True)
        post = wm.rssm.observe(wm.encoder(batch["obs"]), action, batch["is_first"], sample=False)
        for k, name in enumerate(wm.rssm.names):
            grad, = torch.autograd.grad(post["post"][..., wm.rssm.param_idx[k]].sum(), action,
                                        retain_graph=True, allow_unused=True)
            moved = 0.0 if grad is None else grad.abs().max().item()
            if copies and name in ("ar", "an"):
                assert moved > 0, (action_input, name)
            elif not copies:
                assert moved == 0.0, (action_input, name)
        prior_grad, = torch.autograd.grad(post["prior"].sum(), action)
        assert prior_grad.abs().max() > 0  # the priors still read it


def _copy_only_mi(action_input: str, updates: int = 300) -> dict[str, float]:
    """Train the world model on the action-maximising term alone, on observations of pure noise."""
    info = InfoTermsConfig(units=32, layers=1, action_min=False, reward_min=False, irrelevant_recon=False,
                           action_max_mode="joint")
    wm = _wm(info, action_input=action_input)
    opt = torch.optim.Adam(wm.parameters(), 3e-3)
    g = torch.Generator().manual_seed(0)
    for _ in range(updates):
        batch = _batch(B=8, T=16, seed=int(torch.randint(0, 10**6, (1,), generator=g)))
        embed = wm.encoder(batch["obs"])
        post = wm.rssm.observe(embed, batch["action"], batch["is_first"])
        loss, metrics = wm.info(post, batch["action"], batch["reward"], batch["is_first"], embed)
        opt.zero_grad()
        loss.backward()
        opt.step()
    return {k.split("_")[-1]: float(v) for k, v in metrics.items() if k.startswith("info/action_mi_")}


@pytest.mark.learning
def test_on_pure_noise_the_controllability_term_cannot_be_met_by_copying_the_action():
    """The frames carry no action information: the only way to an MI estimate above 0 is a copy of
    a_{t-1}, which the GRU input allows and the prior head does not."""
    copied = _copy_only_mi("gru")
    assert copied["joint"] > 0.3
    honest = _copy_only_mi("prior_head")
    assert honest["joint"] < 0.05 and honest["ar"] < 0.05 and honest["an"] < 0.05


# -- the KL price ----------------------------------------------------------------------------------
def test_kl_image_coef_is_the_price_of_a_nat_in_every_mode():
    off = dict(image_scale=0.0, reward_scale=0.0, cont_scale=0.0,
               info=InfoTermsConfig(units=16, action_max=False, action_min=False, reward_min=False,
                                    irrelevant_recon=False))
    batch = _batch()
    torch.manual_seed(2)
    base, _, _ = _wm(**off).loss(batch)
    torch.manual_seed(2)
    priced, metrics, _ = _wm(**off, kl_image_coef=20.0).loss(batch)
    assert priced.item() == pytest.approx(20.0 * base.item(), rel=1e-6)
    torch.manual_seed(2)
    per_value, metrics, _ = _wm(**off, kl_image_norm="pixels", kl_image_coef=0.5).loss(batch)
    assert float(metrics["wm/kl_weight"]) == pytest.approx(0.5 * O)  # values of a vector observation
    assert per_value.item() == pytest.approx(0.5 * O * base.item(), rel=1e-6)


# -- vector observations ----------------------------------------------------------------------------
def test_vector_observations_take_mlps_and_a_symlog_target():
    wm = _wm()
    assert wm.obs_space.kind == "vector" and wm.obs_space.numel == O
    batch = _batch()
    loss, metrics, post = wm.loss(batch)
    assert torch.isfinite(loss) and post["deter"].shape[:2] == (3, 6)
    assert wm.decode(wm.rssm.features(post)).shape == (3, 6, O)
    image = _wm(obs=16, cnn_depth=4)
    assert image.obs_space.shape == (16, 16, 3) and image.obs_space.kind == "image"
    with pytest.raises(ValueError, match=r"square RGB frames \(S, S, 3\) or vectors \(O,\)"):
        _wm(obs=(4, 5))


# -- the agent's defaults ---------------------------------------------------------------------------
def test_the_ifactor_agents_default_to_the_corrected_objective():
    for agent in ("ifactor", "ecl"):
        cfg = resolve(agent, "pixels").config("blocks-synthetic", "tiny").model
        assert cfg.action_input == "prior_head"
        assert cfg.info.adversary_scope == "local"
        assert cfg.info.action_max_mode == "joint"
        assert not cfg.info.irrelevant_recon
        price = {b: cfg.kl_image_coef * cfg.kl_rep * cfg.block_kl_scale.get(b, 1.0) for b in ("ar", "nn")}
        assert price["ar"] == pytest.approx(0.1) and price["nn"] < price["ar"]  # SSE units per nat


# -- the multi-step relevance target ----------------------------------------------------------------
def test_window_return_sums_discounted_rewards_inside_one_episode():
    from encoders.losses import window_return
    reward = torch.arange(1.0, 9.0).reshape(1, 8)
    first = torch.zeros(1, 8, dtype=torch.bool)
    first[0, 5] = True
    returns, valid = window_return(reward, first, 3, 0.5)
    assert valid.tolist() == [[True, True, True, False, False, True, False, False]]
    assert returns[0, 0].item() == 1 + 0.5 * 2 + 0.25 * 3  # hand-computed
    assert returns[0, 5].item() == 6 + 0.5 * 7 + 0.25 * 8  # an episode may start at t itself
    same, every = window_return(reward, first, 1, 0.5)
    assert torch.equal(same, reward) and every.all()


def _relevance_nll(cues: bool, steps: int = 150) -> float:
    """r_t = x_{t-2}, x iid: R_t (H = 3, no discount) = x_{t-2} + x_{t-1} + x_t. ar's three variables
    hold x_t, x_{t-1}, x_{t-2} (`cues`) or zeros; the relevance head's NLL of R_t after training."""
    from encoders.info_terms import InfoTerms
    from encoders.layouts import make_layout
    from encoders.rssm import BlockRSSM
    torch.manual_seed(0)
    rssm = BlockRSSM(make_layout("ifactor", 16, 12, 16), A, 8, discrete=False)
    info = InfoTerms(InfoTermsConfig(units=32, action_max=False, action_min=False, reward_min=False,
                                     irrelevant_recon=False, relevance_horizon=3, relevance_discount=1.0),
                     rssm, A)
    opt = torch.optim.Adam(info.parameters(), 1e-2)
    B, T = 64, 12
    ar = torch.as_tensor(rssm.var_idx[rssm.names.index("ar")])
    first = torch.zeros(B, T, dtype=torch.bool)
    first[:, 0] = True
    for _ in range(steps):
        x = torch.randn(B, T + 2)
        reward = x[:, :T]  # reward[t] = x_{t-2}, with x shifted by 2
        stoch = torch.zeros(B, T, rssm.stoch_dim)
        if cues:
            for lag in range(3):
                stoch[..., ar[lag]] = x[:, 2 - lag:T + 2 - lag]  # x_t, x_{t-1}, x_{t-2}
        post = {"deter": torch.zeros(B, T, rssm.deter_dim), "stoch": stoch}
        loss, metrics = info(post, torch.zeros(B, T, A), reward, first)
        opt.zero_grad()
        loss.backward()
        opt.step()
    return metrics["info/relevance_nll"].item()


def test_the_relevance_head_predicts_the_window_return_from_the_relevant_blocks():
    """The known answer: with the three cues in ar the window return is determined (its NLL falls
    far below the marginal's); without them the head can only learn the marginal."""
    assert _relevance_nll(cues=True) < _relevance_nll(cues=False) - 1.0


# -- sparsity of the cross-block reads ----------------------------------------------------------------
def test_cross_block_norms_are_the_weights_from_each_parent_block():
    wm = _wm(parent_l1=0.1)
    rssm = wm.rssm
    norms = rssm.cross_block_norms()
    w = rssm.in_layer.masked_weight()
    Z = rssm.stoch_dim
    for j, source in enumerate(rssm.names):
        rows = list(rssm.z_idx[j]) + [Z + i for i in rssm.deter_idx[j]]
        for k, target in enumerate(rssm.names):
            brute = w[rows][:, rssm.hidden_idx[k]].norm().item()
            if source in rssm.block(target).parents and source != target:
                assert norms[j, k].item() == pytest.approx(brute, rel=1e-5)
            else:
                assert norms[j, k].item() == 0.0
    loss, metrics, _ = wm.loss(_batch())
    grad, = torch.autograd.grad(loss, rssm.in_layer.weight)
    assert metrics["wm/cross_block_norm"].item() == pytest.approx(norms.sum().item(), rel=1e-5)
    assert grad.abs().sum() > 0


# -- open-loop reward prediction through the relevant blocks' prior ---------------------------------
def _rollout(wm, batch, steps=2):
    if not wm.reward_head.out.weight.abs().sum():  # the head starts at zero: give it a prediction
        torch.nn.init.normal_(wm.reward_head.out.weight, std=0.3)
    torch.manual_seed(5)
    post = wm.rssm.observe(wm.encoder(batch["obs"]), batch["action"], batch["is_first"])
    torch.manual_seed(6)
    return wm.rollout_reward_nll(post, batch, steps), post


def test_the_reward_rollout_reads_whole_windows_inside_one_episode():
    wm = _wm(info=InfoTermsConfig(units=16, reward_rollout=2), action_input="prior_head")
    batch = _batch(B=2, T=6)
    batch["is_first"][0, 3] = True  # sequence 0: windows starting at t = 1, 2 cross the episode start
    base, _ = _rollout(wm, batch)
    for b, t, counts in ((0, 3, False), (0, 5, True), (1, 2, True), (0, 0, False)):
        moved = {k: v.clone() for k, v in batch.items()}
        moved["reward"][b, t] += 3.0
        loss, _ = _rollout(wm, moved)
        # reward[b, t] is predicted by the windows that start at t-2 and t-1 and stay in one episode;
        # t = 0 is no window's future
        assert (loss.item() != base.item()) == counts, (b, t)


def test_the_reward_rollout_trains_the_relevant_blocks_only():
    wm = _wm(info=InfoTermsConfig(units=16, reward_rollout=2), action_input="prior_head")
    batch = _batch(T=6)
    loss, post = _rollout(wm, batch)
    deter_grad, stoch_grad = torch.autograd.grad(loss, (post["deter"], post["stoch"]))
    rssm = wm.rssm
    for k, name in enumerate(rssm.names):
        moved = deter_grad[..., rssm.deter_idx[k]].abs().sum() + stoch_grad[..., rssm.z_idx[k]].abs().sum()
        assert (moved > 0) == (name in ("ar", "nr")), name


def test_block_parents_replace_the_layouts_parent_sets():
    from encoders.layouts import make_layout
    chosen = {"nn": ["nr", "nn"], "an": ["an"]}
    blocks = {b.name: b for b in make_layout("ifactor", 32, 8, 32, parents=chosen)}
    assert blocks["nn"].parents == ("nr", "nn") and blocks["an"].parents == ("an",)
    assert blocks["ar"].parents == ("ar", "nr")  # the blocks it does not name keep the layout's
    with pytest.raises(ValueError, match="unknown block"):
        make_layout("ifactor", 32, 8, 32, parents={"xx": ["ar"]})
    with pytest.raises(ValueError, match="one block"):
        make_layout("dreamer", 32, 8, 32, parents={"ar": ["ar"]})
