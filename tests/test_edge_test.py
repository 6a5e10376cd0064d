"""The calibrated edge test (`mask.decision=test`): its level on a process with no edges, its power on
an edge of known small CMI, the corrections, and every mask learner deciding by it."""

import math

import numpy as np
import pytest
import torch
from scipy.stats import kstest

from encoders.identity import IdentityEncoder
from encoders.variables import Variable, Variables
from latent_ecl.ecl import distributions as D
from latent_ecl.ecl.config import DynamicsConfig, MaskConfig, RewardConfig
from latent_ecl.ecl.core import ECLCore
from latent_ecl.ecl.factored_model import FactoredDynamics
from latent_ecl.ecl.masks import CitMask, ConMask, ScoMask
from latent_ecl.ecl.masks.edge_test import (
    EdgeTestSettings,
    edge_test,
    permutation_sums,
    reject,
)

NOISE_VARS = Variables([Variable(f"c{i}", "categorical", classes=3) for i in range(3)]
                       + [Variable(f"x{i}", "continuous", dim=1) for i in range(3)])
ACTION = Variable("action", "categorical", classes=4)


def _noise(n: int, g: torch.Generator):
    """A process with no edges: every variable and the action drawn anew, independently, each step."""
    enc = IdentityEncoder(NOISE_VARS, ACTION)

    def state():
        return enc.encode(torch.cat([torch.randint(0, 3, (n, 3), generator=g).float(),
                                     torch.randn(n, 3, generator=g)], 1))
    return state(), enc.encode_action(torch.randint(0, 4, (n,), generator=g)), state()


def _fit(model, sample, steps: int, lr: float):
    opt = torch.optim.Adam(model.parameters(), lr)
    for _ in range(steps):
        x, a, x_next = sample()
        loss = D.nll(model.predict(x, a), x_next, model.layout).sum(-1).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()


def test_on_a_process_with_no_edges_the_false_positive_rate_is_the_level():
    """A model fitted to 512 transitions of pure noise leans on every input; on fresh pools its
    p-values are uniform: 5% of 720 edge tests (20 pools x 36 edges) fall under 0.05, within the
    binomial sampling error, and the corrected family admits no false edge in 20 pools."""
    torch.manual_seed(0)
    g = torch.Generator().manual_seed(1)
    model = FactoredDynamics(NOISE_VARS, ACTION, feature_dims=(16,), head_dims=(16,))
    train = _noise(512, g)
    _fit(model, lambda: train, 200, 3e-3)
    off = ~torch.eye(6, 7, dtype=torch.bool)
    ps, false_families = [], 0
    for _ in range(20):
        res = edge_test(model, *_noise(400, g), EdgeTestSettings(alpha=0.05, correction="holm", draws=4))
        ps.append(res.pvalue[off])
        false_families += int((res.edges & off).any())
    p = torch.cat(ps).numpy()
    n, level = len(p), 0.05
    sd = math.sqrt(level * (1 - level) / n)
    assert abs((p < level).mean() - level) < 3 * sd, (p < level).mean()
    assert abs((p < 0.2).mean() - 0.2) < 3 * math.sqrt(0.2 * 0.8 / n)
    assert kstest(p, "uniform").pvalue > 0.01
    assert false_families <= 3  # at most 1 expected (20 x 0.05); 3 or more has probability < 0.08


def _channel_process(q: float):
    """dst' = src through a binary symmetric channel with flip probability q (CMI ln 2 - H(q)
    nats); dst itself, a noise position and the action matter to nothing."""
    variables = Variables([Variable("src", "categorical", classes=2),
                           Variable("dst", "categorical", classes=2), Variable("pos", "continuous", dim=1)])
    action = Variable("action", "categorical", classes=2)
    enc = IdentityEncoder(variables, action)

    def sample(n, g):
        src, dst = torch.randint(0, 2, (2, n), generator=g)
        flip = torch.rand(n, generator=g) < q
        now = torch.stack([src.float(), dst.float(), torch.randn(n, generator=g)], 1)
        nxt = torch.stack([torch.randint(0, 2, (n,), generator=g).float(),
                           torch.where(flip, 1 - src, src).float(), torch.randn(n, generator=g)], 1)
        return enc.encode(now), enc.encode_action(torch.randint(0, 2, (n,), generator=g)), enc.encode(nxt)
    return variables, action, sample


def test_an_edge_of_known_small_cmi_is_found_with_enough_data_and_not_with_too_little():
    """An edge of 0.0098 nats (flip probability 0.43) that the model has learned: its permuted
    estimate ~0.02-0.025 nats has a null sd of ~0.2 / sqrt(N), so at Holm's level over 9 edges it
    needs N of about 1,000. Found in every one of 10 pools of 3,000; in few of 10 pools of 100."""
    q = 0.43
    assert math.log(2) + q * math.log(q) + (1 - q) * math.log(1 - q) == pytest.approx(0.0098, abs=1e-4)
    variables, action, sample = _channel_process(q)
    torch.manual_seed(0)
    g = torch.Generator().manual_seed(1)
    model = FactoredDynamics(variables, action, feature_dims=(8,), head_dims=(8,))
    _fit(model, lambda: sample(256, g), 300, 1e-2)
    others = ~torch.eye(3, 4, dtype=torch.bool)
    others[1, 0] = False
    found = {}
    for n in (100, 3000):
        hits, false = 0, 0
        for _ in range(10):
            res = edge_test(model, *sample(n, g), EdgeTestSettings(draws=4))
            hits += int(res.edges[1, 0])
            false += int((res.edges & others).sum())
        found[n] = hits
        assert false == 0
    assert found[3000] == 10 and found[100] <= 3, found


def test_holm_and_benjamini_hochberg_reject_what_their_definitions_say():
    p = torch.tensor([[0.001, 0.02, float("nan")], [0.03, 0.5, 0.0125]])  # m = 5 tested
    # holm: sorted 0.001 <= 0.05/5, 0.0125 <= 0.05/4, 0.02 > 0.05/3: stop
    assert reject(p, 0.05, "holm").tolist() == [[True, False, False], [False, False, True]]
    # bh: k * 0.05 / 5 = 0.01, 0.02, 0.03, 0.04, 0.05: the largest k with p_(k) <= that is 4 (0.03)
    assert reject(p, 0.05, "bh").tolist() == [[True, True, False], [True, False, True]]
    assert not reject(torch.full((2, 3), float("nan")), 0.05, "holm").any()
    with pytest.raises(ValueError, match="valid: holm, bh"):
        reject(p, 0.05, "bonferroni")


def test_an_input_that_never_varies_has_no_spread_and_p_value_one_and_sums_merge_as_an_ema():
    torch.manual_seed(0)
    g = torch.Generator().manual_seed(2)
    model = FactoredDynamics(NOISE_VARS, ACTION, feature_dims=(8,), head_dims=(8,))
    x, a, x_next = _noise(64, g)
    x[:, 3] = x[0, 3]  # x0 is the same in every sample: shuffling it changes nothing
    one = permutation_sums(model.view(), x, a, x_next, draws=2, chunk=20)  # 4 chunks, 2 draws each
    off = ~torch.eye(6, 7, dtype=torch.bool)
    assert torch.isnan(one.estimate().diagonal()).all() and torch.isfinite(one.estimate()[off]).all()
    rows = torch.tensor([0, 1, 2, 4, 5])
    assert one.gain[rows, 3].abs().max() < 1e-5 and one.spread[rows, 3].max() < 1e-10  # float rounding
    assert (one.spread[off & (torch.arange(7) != 3)] > 0).all()  # the other inputs do move predictions
    res = edge_test(model, x, a, x_next, EdgeTestSettings(draws=2))
    assert torch.equal(res.pvalue[rows, 3], torch.ones(5)) and not res.edges[rows, 3].any()
    two = permutation_sums(model.view(), x, a, x_next, draws=2)
    fresh = one.merged(two, keep=0.0)
    assert torch.equal(fresh.gain[off], two.gain[off]) and fresh.weight == 64
    both = one.merged(two, keep=1.0)  # equal weights: the pool twice
    assert torch.allclose(both.estimate()[off], (one.estimate() + two.estimate())[off] / 2)
    assert torch.allclose(both.null_var()[off], (one.null_var() + two.null_var())[off] / 4)
    ema = one.merged(two, keep=0.5)
    assert float(ema.weight) == 96 and float(ema.spread_weight) == 64 + 0.25 * 64


def _two_edge_data(n, g):
    """c1' = c0 (exactly), x' noise; for mask learners wired to a test."""
    enc = IdentityEncoder(NOISE_VARS, ACTION)
    raw = torch.cat([torch.randint(0, 3, (n, 3), generator=g).float(), torch.randn(n, 3, generator=g)], 1)
    nxt = torch.cat([torch.randint(0, 3, (n, 3), generator=g).float(), torch.randn(n, 3, generator=g)], 1)
    nxt[:, 1] = raw[:, 0]
    return {"x": enc.encode(raw), "action": enc.encode_action(torch.randint(0, 4, (n,), generator=g)),
            "x_next": enc.encode(nxt)}


@pytest.mark.parametrize("kind", ["con", "sco"])
def test_a_model_based_mask_decides_by_the_test_once_one_has_run_and_keeps_it_across_a_resume(kind):
    torch.manual_seed(0)
    g = torch.Generator().manual_seed(4)
    cfg = MaskConfig(kind=kind, decision="test", alpha=0.05, test_draws=3, test_every=7)
    dyn = DynamicsConfig(feature_dims=[16], head_dims=[16], lr=1e-2, pred_steps=1)
    core = ECLCore(NOISE_VARS, ACTION, dyn, cfg, RewardConfig())
    assert core.masks.test_every == 7 and core.masks.mask().all()  # before a test: its own rule (all on)
    for _ in range(150):
        b = _two_edge_data(128, g)
        core.update_model(torch.stack([b["x"], b["x_next"]], 1), b["action"][:, None])
    b = _two_edge_data(2000, g)
    logs = core.test_mask(b["x"], b["action"], b["x_next"])
    want = torch.eye(6, 7, dtype=torch.bool)
    want[1, 0] = True
    assert torch.equal(core.mask(), want) and float(logs["mask_test_edges"]) == 1
    assert float(logs["mask_test_samples"]) == 2000
    state = core.masks.state_dict()
    again = ECLCore(NOISE_VARS, ACTION, dyn, cfg, RewardConfig())
    again.masks.load_state_dict(state)
    assert torch.equal(again.mask(), want) and again.masks.n_tests == 1
    assert torch.equal(again.masks.last_test.pvalue, core.masks.last_test.pvalue)


def test_the_threshold_decision_runs_no_test_and_bad_settings_are_clear_errors():
    con = ConMask(3)
    assert con.test_every == 0 and con.last_test is None
    with pytest.raises(ValueError, match="no edge test"):
        con.run_test(None, {})
    for bad, message in [({"decision": "vote"}, "unknown mask decision 'vote'; valid: threshold, test"),
                         ({"decision": "test", "correction": "bonf"}, "valid: holm, bh"),
                         ({"decision": "test", "alpha": 1.5}, r"mask.alpha must be in \(0, 1\)"),
                         ({"decision": "test", "test_draws": 1}, "mask.test_draws must be >= 2")]:
        with pytest.raises(ValueError, match=message):
            ECLCore(NOISE_VARS, ACTION, DynamicsConfig(), MaskConfig(**bad), RewardConfig())
    sco = ECLCore(NOISE_VARS, ACTION, DynamicsConfig(), MaskConfig(kind="sco"), RewardConfig()).masks
    assert isinstance(sco, ScoMask) and sco.test_every == 0


def test_cit_with_the_test_corrects_its_edges_p_values_over_the_family():
    """On 1,000 transitions with one planted edge and 35 null ones, each at its largest test's
    p-value: corrected at 0.05 the family keeps the edge and (here) nothing else; each test at a
    lenient 0.2 alone admits false edges."""
    g = torch.Generator().manual_seed(5)
    b = _two_edge_data(1000, g)
    test = EdgeTestSettings(alpha=0.05, correction="holm")
    corrected = CitMask(NOISE_VARS, ACTION, alpha=0.2, test=test)
    plain = CitMask(NOISE_VARS, ACTION, alpha=0.2)
    corrected.update(None, b)
    plain.update(None, b)
    off = ~torch.eye(6, 7, dtype=torch.bool)
    want = torch.zeros(6, 7, dtype=torch.bool)
    want[1, 0] = True
    assert torch.equal(corrected.mask() & off, want)
    assert int((plain.mask() & off & ~want).sum()) > 0
    assert corrected.test_every == 0  # its tests are its own: no permutation test on a model


def test_the_pixel_ecl_agent_tests_its_latent_mask_on_each_mask_batch_with_an_ema_of_the_statistics():
    import gymnasium as gym

    from latent_ecl.agents.registry import REGISTRY
    from latent_ecl.bench.pixels import preset_batch

    class _PixelEnv:  # what the pixel builder reads of an env: its spaces
        observation_space = gym.spaces.Box(0, 255, (32, 32, 3), np.uint8)
        action_space = gym.spaces.Box(-1, 1, (1,), np.float32)

    spec = REGISTRY[("ecl", "pixels")]
    cfg = spec.config("cartpole-distractor", "tiny", ["train.batch_size=2", "train.batch_length=8",
                                                      "actor_critic.horizon=3", "actor_critic.starts=8",
                                                      "mask.decision=test", "mask.every=1", "mask.batch=12",
                                                      "latent.ecl_ratio=1", "mask.ema=0.5"], seed=0)
    agent = spec.build(cfg, _PixelEnv(), torch.device("cpu"))
    batch = preset_batch(cfg, torch.device("cpu"))
    for _ in range(3):
        metrics = agent.update(batch, stage="step1")
    masks = agent.core.masks
    assert masks.n_tests == 3 and "ecl/mask_test_edges" in metrics
    # 12 pairs a batch, merged at 0.5: weights 12 (1 + 0.5 + 0.25), squared weights 12 (1 + 0.25 + 0.0625)
    assert float(masks._test_sums.weight) == pytest.approx(21.0)
    assert float(metrics["ecl/mask_test_samples"]) == pytest.approx(21.0 ** 2 / 15.75)
    assert torch.equal(masks.mask(), masks.last_test.edges | masks.eye)
