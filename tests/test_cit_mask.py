"""The `cit` mask: its conditional-independence search against direct causal-learn tests on known graphs."""

import numpy as np
import pytest
import torch
from causallearn.utils.cit import CIT

from encoders.identity import IdentityEncoder
from encoders.variables import Variable, Variables
from latent_ecl.ecl.masks.cit import CitMask, _columns, _discretise

# three ternary variables and a ternary action; mask columns: s0, s1, s2, action
TERNARY = Variables([Variable(f"s{i}", "categorical", classes=3) for i in range(3)])
TERNARY_ACTION = Variable("action", "categorical", classes=3)
# x: one value, v: two values, a one-value continuous action; mask columns: x, v, action
CONT = Variables([Variable("x", "continuous", dim=1), Variable("v", "continuous", dim=2)])
BOX = Variable("action", "continuous", dim=1)


def _noisy(v, keep, rng):
    return np.where(rng.random(len(v)) < keep, v, rng.integers(0, 3, len(v)))


def _ternary(n=2000, seed=0):
    """s0' <- a, s1' <- s1, s2' <- s0, and s1 a noisy copy of s0 at t (so s1 predicts s2' unless s0
    is given). Returns the batch and the raw columns [s0, s1, s2, a, s0', s1', s2'] (N, 7)."""
    rng = np.random.default_rng(seed)
    s0 = rng.integers(0, 3, n)
    s1, s2, a = _noisy(s0, 0.8, rng), rng.integers(0, 3, n), rng.integers(0, 3, n)
    nxt = [_noisy(a, 0.9, rng), _noisy(s1, 0.9, rng), _noisy(s0, 0.9, rng)]
    enc = IdentityEncoder(TERNARY, TERNARY_ACTION)

    def encode(*cols):
        return enc.encode(torch.tensor(np.stack(cols, 1), dtype=torch.float32))

    batch = {"x": encode(s0, s1, s2), "x_next": encode(*nxt), "action": enc.encode_action(torch.tensor(a))}
    return batch, np.stack([s0, s1, s2, a, *nxt], 1).astype(np.float64)


def _continuous(n=1000, seed=0):
    """x' <- x; v'[0] <- v[0]; v'[1] <- v[1], a. Raw columns [x, v0, v1, a, x', v0', v1'] (N, 7)."""
    rng = np.random.default_rng(seed)
    x, v, a = rng.normal(size=n), rng.normal(size=(n, 2)), rng.normal(size=n)
    nxt = np.stack([0.8 * x, v[:, 0], v[:, 1] + a], 1) + 0.5 * rng.normal(size=(n, 3))
    now = np.concatenate([x[:, None], v], 1)

    def encode(raw):
        return IdentityEncoder(CONT, BOX).encode(torch.tensor(raw, dtype=torch.float32))

    batch = {"x": encode(now), "x_next": encode(nxt), "action": torch.tensor(a[:, None], dtype=torch.float32)}
    return batch, np.concatenate([now, a[:, None], nxt], 1).astype(np.float32).astype(np.float64)


def test_columns_turn_one_hots_into_classes_and_keep_continuous_values():
    variables = Variables([Variable("c", "categorical", classes=3), Variable("v", "continuous", dim=2),
                           Variable("x", "continuous", dim=1)])
    enc = np.zeros((2, 3, 3))  # (N, d, P)
    enc[0, 0, 2] = enc[1, 0, 1] = 1
    enc[:, 1, :2] = [[0.5, -1.0], [2.0, 3.0]]
    enc[:, 2, 0] = [7.0, -7.0]
    cols, owner = _columns(enc, variables)
    assert cols.dtype == np.float64 and owner == [[0], [1, 2], [3]]
    assert cols.tolist() == [[2.0, 0.5, -1.0, 7.0], [1.0, 2.0, 3.0, -7.0]]


def test_discretise_cuts_into_equal_quantile_bins():
    col = np.array([9.0, 0, 1, 2, 3, 4, 5, 6, 7, 8])
    assert _discretise(col, 5).tolist() == [4, 0, 0, 1, 1, 2, 2, 3, 3, 4]
    assert _discretise(col, 2).tolist() == [1, 0, 0, 0, 0, 0, 1, 1, 1, 1]


def test_an_untested_mask_is_fully_connected_and_unknown_methods_are_refused():
    m = CitMask(TERNARY, TERNARY_ACTION)
    assert (m.kind, m.distinct_samples, m.n_tests) == ("cit", True, 0)
    assert (m.alpha, m.max_depth, m.max_subsets, m.method, m.bins) == (0.01, 2, 8, "auto", 5)
    assert (m.update_every, m.update_batch) == (2000, 5000)
    assert m.mask().all() and m.mask().shape == (3, 4) and torch.equal(m.scores(), torch.ones(3, 4))
    assert m.state_dict()["mask"].shape == (3, 4)
    with pytest.raises(ValueError, match=r"^cit method 'gsq2' is not one of auto, gsq, chisq, fisherz, kci$"):
        CitMask(TERNARY, TERNARY_ACTION, method="gsq2")


def test_discrete_search_drops_a_spurious_parent_once_the_true_one_is_conditioned_on():
    batch, data = _ternary()
    m = CitMask(TERNARY, TERNARY_ACTION)  # G² ("auto" on categorical data), depth 2
    assert m.update(None, batch) == {"cit_tests": 11.0}
    # s0' <- a; s1' <- s1; s2' <- s0 (s1 is dropped at depth 1, given s0); diagonal always on
    assert m.mask().int().tolist() == [[1, 0, 0, 1], [0, 1, 0, 0], [1, 0, 1, 0]]
    # every test the search makes, in causal-learn's own terms: target column 4 + i, own past i
    test = CIT(data, "gsq")
    p = {(i, j): test(j, 4 + i, [i]) for i in range(3) for j in range(4) if j != i}
    p[2, 0] = max(p[2, 0], test(0, 6, [2, 1]))
    p[2, 1] = max(p[2, 1], test(1, 6, [2, 0]))
    ref = np.ones((3, 4))
    for (i, j), pv in p.items():
        ref[i, j] = 1 - pv
    assert np.allclose(m.scores().numpy(), ref, atol=1e-6)
    assert m.scores()[2, 1] < 0.99 < m.scores()[2, 0]  # the spurious edge failed its test at depth 1


def test_without_conditioning_sets_the_spurious_parent_stays():
    batch, _ = _ternary()
    m = CitMask(TERNARY, TERNARY_ACTION, max_depth=0)
    assert m.update(None, batch) == {"cit_tests": 9.0}
    assert m.mask().int().tolist() == [[1, 0, 0, 1], [0, 1, 0, 0], [1, 1, 1, 0]]


def test_alpha_one_keeps_every_parent_and_no_subsets_means_no_tests():
    batch, _ = _ternary()
    m = CitMask(TERNARY, TERNARY_ACTION, alpha=1.0)  # p-values are at most 1: never dropped
    # per target 3 candidates, each tested given no other, then each one of the 2 others, then both
    assert m.update(None, batch) == {"cit_tests": 3 * (3 + 3 * 2 + 3 * 1)}
    assert m.mask().all()
    none = CitMask(TERNARY, TERNARY_ACTION, max_subsets=0)
    assert none.update(None, batch) == {"cit_tests": 0.0}
    assert none.mask().all() and torch.equal(none.scores(), torch.ones(3, 4))


def test_fisher_z_on_vectors_tests_each_component_with_a_bonferroni_correction_capped_at_one():
    batch, data = _continuous(seed=4)  # a draw where both of x's tests on v have p > 1/2
    m = CitMask(CONT, BOX)  # all continuous: "auto" is Fisher-z
    assert m.update(None, batch) == {"cit_tests": 7.0}
    assert m.mask().int().tolist() == [[1, 0, 0], [0, 1, 1]]  # x' <- x; v' <- v, a
    test = CIT(data, "fisherz")
    # columns: x 0, v 1-2, a 3; next x 4, v 5-6
    ref = np.ones((2, 3))
    ref[0, 1] = 1 - min(1.0, 2 * min(test(1, 4, [0]), test(2, 4, [0])))
    ref[0, 2] = 1 - test(3, 4, [0])
    ref[1, 0] = 1 - min(1.0, 2 * min(test(0, 5, [1, 2]), test(0, 6, [1, 2])))
    ref[1, 2] = 1 - min(1.0, 2 * min(test(3, 5, [1, 2]), test(3, 6, [1, 2])))
    assert ref[0, 1] == ref[1, 0] == 0.0  # both corrected p-values are capped at 1
    assert m.scores().dtype == torch.float32 and np.allclose(m.scores().numpy(), ref, atol=1e-6)
    keep_all = CitMask(CONT, BOX, alpha=1.0)  # no p-value exceeds 1, not even a capped one
    keep_all.update(None, batch)
    assert keep_all.mask().all()


def test_mixed_data_is_binned_for_the_discrete_tests():
    variables = Variables([Variable("c", "categorical", classes=2), Variable("x", "continuous", dim=1)])
    rng = np.random.default_rng(1)
    n = 1000
    c, x, a = rng.integers(0, 2, n), rng.normal(size=n), rng.normal(size=n)
    enc = IdentityEncoder(variables, BOX)

    def encode(*cols):
        return enc.encode(torch.tensor(np.stack(cols, 1), dtype=torch.float32))

    # c' <- x (its sign), x' <- x, a
    batch = {"x": encode(c, x), "x_next": encode((x > 0).astype(float), x + a + 0.3 * rng.normal(size=n)),
             "action": torch.tensor(a[:, None], dtype=torch.float32)}
    m = CitMask(variables, BOX, bins=4)
    data, inputs, targets, method = m._data(batch)
    assert method == "gsq" and inputs == [[0], [1], [2]] and targets == [[3], [4]]
    assert data[:, 0].tolist() == c.tolist() and data[:, 3].tolist() == (x > 0).tolist()
    for col in (1, 2, 4):  # continuous columns: 4 quantile bins of n / 4 samples each
        assert np.bincount(data[:, col].astype(int)).tolist() == [250] * 4
    m.update(None, batch)
    assert m.mask().int().tolist() == [[1, 1, 0], [0, 1, 1]]
    raw, *_, method = CitMask(variables, BOX, method="fisherz")._data(batch)
    assert method == "fisherz" and np.allclose(raw[:, [1, 2]], np.stack([x, a], 1), atol=1e-6)
    binned, *_, method = CitMask(variables, BOX, method="chisq", bins=3)._data(batch)
    assert method == "chisq" and set(binned[:, 2].tolist()) == {0.0, 1.0, 2.0}


def test_tests_accumulate_and_the_state_round_trips():
    batch, _ = _ternary(n=600, seed=3)
    m = CitMask(TERNARY, TERNARY_ACTION)
    first = m.update(None, batch)["cit_tests"]
    second = m.update(None, batch)["cit_tests"]
    assert m.n_tests == first + second and first == second > 0
    scores = m.scores()
    scores.zero_()  # a copy: the learner's scores stay
    assert m.scores().max() == 1.0
    state = m.state_dict()
    other = CitMask(TERNARY, TERNARY_ACTION)
    other.load_state_dict(state)
    assert torch.equal(other.mask(), m.mask()) and torch.equal(other.scores(), m.scores())
    assert other.n_tests == m.n_tests and isinstance(other.n_tests, int)


def test_mask_scores_and_loaded_state_live_on_the_learners_device():
    batch, _ = _ternary(n=600, seed=3)
    m = CitMask(TERNARY, TERNARY_ACTION, device="meta")  # a device other than the default one
    assert m.mask().device.type == m.scores().device.type == "meta"
    m.update(None, batch)
    assert m.mask().device.type == m.scores().device.type == "meta"
    m.load_state_dict(CitMask(TERNARY, TERNARY_ACTION).state_dict())
    assert m.mask().device.type == m.scores().device.type == "meta"
