"""The CMI pool study: a trained model's CMI on pools of transitions, what each pool's mask scores,
and how the scores separate the truth."""

import numpy as np
import pytest
import torch
from test_ecl_pipeline import TINY, make_tiny

from latent_ecl import api
from latent_ecl.errors import ConfigError
from latent_ecl.eval.cmi_pools import mask_from_cmi, pool_cmi, pool_study, study_run
from latent_ecl.eval.evaluate import load_run
from latent_ecl.eval.state_checks import collected_transitions, random_policy_transitions


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    run = tmp_path_factory.mktemp("pools") / "ecl-con"
    api.train(make_tiny, "ecl-con", run, steps=800, overrides=list(TINY), quiet=True)
    return run


def test_mask_from_cmi_keeps_edges_at_the_threshold_and_the_diagonal():
    cmi = np.array([[np.nan, 0.02, 0.0199], [0.5, np.nan, -1.0]])
    assert mask_from_cmi(cmi, 0.02).tolist() == [[1, 1, 0], [1, 1, 0]]


def test_pool_cmi_is_the_mean_over_every_transition_whatever_the_chunks(trained):
    _cfg, _spec, agent, _ = load_run(trained, make_tiny)
    env = make_tiny(seed=0)
    data = random_policy_transitions(env, 90, seed=3)
    whole = pool_cmi(agent, data, chunk=1000)
    assert np.allclose(pool_cmi(agent, data, chunk=7), whole, atol=1e-6, equal_nan=True)
    halves = [pool_cmi(agent, {k: v[s] for k, v in data.items()}, chunk=1000)
              for s in (slice(0, 30), slice(30, 90))]
    assert np.allclose((halves[0] * 30 + halves[1] * 60) / 90, whole, atol=1e-6, equal_nan=True)
    assert np.isnan(np.diag(whole)).all() and np.isfinite(whole[~np.eye(4, 5, dtype=bool)]).all()
    with pytest.raises(ValueError, match="no transitions"):
        pool_cmi(agent, {k: v[:0] for k, v in data.items()})


def test_pool_study_scores_each_pool_and_separates_a_truth_its_scores_define(trained):
    _cfg, _spec, agent, _ = load_run(trained, make_tiny)
    data = random_policy_transitions(make_tiny(seed=0), 200, seed=4)
    threshold = 0.02
    truth = mask_from_cmi(pool_cmi(agent, data), threshold)
    out = pool_study(agent, data, truth, threshold, [60, 200])
    assert len(out["pools"][60]) == 3 and len(out["pools"][200]) == 1  # disjoint pools; the rest left out
    assert out["pools"][200][0] == out["all"] and out["all"]["f1"] == 1.0 and out["all"]["fp"] == 0
    sep = out["separation"]
    assert sep["strongest_false"] < threshold <= sep["weakest_true"] and sep["roc_auc"] == 1.0
    with pytest.raises(ValueError, match="pool size"):
        pool_study(agent, data, truth, threshold, [201])


def test_study_run_reports_the_runs_own_masks_and_refuses_runs_without_a_cmi_mask(trained, tmp_path):
    out = study_run(trained, make_tiny, fresh=300, sizes=(100,))
    _cfg, _spec, agent, counters = load_run(trained, make_tiny)
    heldout = collected_transitions(trained, agent, splits=("heldout",))
    assert out["env_steps"] == counters["env_steps"] == 800 and out["truth"] == "true_graph"
    assert out["heldout_pool"]["transitions"] == len(heldout["states"]) > 0
    assert len(out["fresh"]["pools"][100]) == 3 and out["fresh"]["transitions"] == 300
    learned = out["learned_mask"]
    truth = make_tiny(seed=0).true_graph.astype(bool) & ~np.eye(4, 5, dtype=bool)
    mask = agent.mask().cpu().numpy().astype(bool) & ~np.eye(4, 5, dtype=bool)
    assert learned["fp"] == int((mask & ~truth).sum()) and learned["fn"] == int((~mask & truth).sum())
    dense = tmp_path / "mlp"
    api.train(make_tiny, "mlp", dense, steps=200, overrides=list(TINY), quiet=True)
    with pytest.raises(ConfigError, match="CMI mask"):
        study_run(dense, make_tiny, fresh=100, sizes=(50,))


def test_the_permuted_estimate_recovers_the_tiny_chain(tmp_path):
    run = tmp_path / "permute"
    over = list(TINY) + ["mask.estimate=permute"]
    api.train(make_tiny, "ecl-con", run, steps=1600, overrides=over, quiet=True)
    _cfg, _spec, agent, _ = load_run(run, make_tiny)
    assert agent.masks.estimate == "permute"
    scores = agent.graph_scores()
    assert scores["f1"] == 1.0, scores


def test_mask_estimate_is_checked_and_the_permuted_one_runs_on_world_model_latents():
    """The permuted estimate costs what the drop estimate does (one feature pass, the heads 1 + J
    times), so the latent mask may use it too."""
    with pytest.raises(ConfigError, match="estimate"):
        api.config(make_tiny, "ecl-con", "tiny", overrides=["mask.estimate=bogus"])
    from latent_ecl.bench.pixels import _agent

    agent, _cfg = _agent("ecl", "tiny", torch.device("cpu"), ["mask.estimate=permute"])
    assert agent.core.masks.estimate == "permute"
