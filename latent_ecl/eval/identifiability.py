"""Block-wise identifiability: how well each latent block predicts each true factor.

R²[k, j] = held-out R² of a nonlinear regression from block k's features to factor j: every
factor dimension is standardised, its R² floored at 0 (a prediction worse than the mean carries
no information), and the dimensions are averaged. Train and test sets are different episodes, so
a regression that memorises an episode gains nothing.

Estimators: `kernel_ridge` (default): RBF kernel ridge on standardised inputs, one multi-output fit
per input block for all factors, with the kernel width and ridge chosen on a validation episode
held out of the training episodes (one eigendecomposition per width makes the ridge search free).
`mlp`: a small sklearn MLP per (block, factor) with early stopping (slower).
`joined_r2[j]`: the same from every block joined, each factor choosing between equal block shares of
the kernel distance and each block alone.
`factor_cross_r2[i, j]`: the same regression from TRUE factor i to true factor j, i.e. how much the
factors themselves predict each other under the data's policy (the baseline for off-block R²).

`action_gain[k][j]` = R²(block k's features + the last K actions) − R²(the last K actions alone): what
a block knows about a factor beyond the action history. Every controllable block may carry the
action history (the reward's control cost alone asks for a_{t-1}), and a factor such as a filter of
the actions is then predictable from any of them; the gain discounts that common cause. With the
kernel ridge, the weight of the block against the action history in the kernel distance is chosen
on the validation episodes per factor (block only, equal, actions only): a block of a few hundred
standardised dims would otherwise drown the few action dims, and the joint fit could fall below
the actions-only fit, which would hide a block's gain.

Every kernel-ridge function takes `progress`, called after each kernel eigendecomposition (the
bulk of the cost; `kernel_fits` counts them beforehand, for a progress bar's total).

Shape legend: N samples (steps), F block features, d factor dims, K·A action-history dims.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from typing import Literal

import numpy as np

Estimator = Literal["kernel_ridge", "mlp"]
GAMMA_SCALES = (0.25, 1.0, 4.0)  # kernel width: gamma = scale / F on standardised inputs
RIDGES = (1e-3, 1e-2, 1e-1, 1.0)
# Candidate shares of the block in the kernel distance of [block, action history] (the rest is the
# actions'): 1 and 0 reproduce the block-only and the actions-only fits exactly.
BLOCK_SHARES = (1.0, 0.5, 0.0)
Progress = Callable[[], None] | None


def kernel_fits(blocks: int, factors: int) -> dict[str, int]:
    """How many times each function below calls `progress` (kernel ridge) for `blocks` input blocks
    and `factors` factors: one eigendecomposition per kernel width and input candidate."""
    scales = len(GAMMA_SCALES)
    return {"identifiability": (blocks + factors) * scales,  # a row per block, a cross row per factor
            "joined_r2": (blocks + 1 if blocks > 1 else 1) * scales,  # equal shares, then each block alone
            "action_gain": (1 + blocks * len(BLOCK_SHARES)) * scales}  # the actions alone, then per block


def _split(groups: np.ndarray, test_fraction: float) -> tuple[np.ndarray, np.ndarray]:
    """Boolean train/test masks: whole episodes (groups) go to one side."""
    ids = np.unique(groups)
    if len(ids) >= 2:
        n_test = max(1, int(round(len(ids) * test_fraction)))
        test = np.isin(groups, ids[-n_test:])
    else:  # one episode: the last part of it is held out
        test = np.arange(len(groups)) >= int(len(groups) * (1 - test_fraction))
    return ~test, test


def _standardise(train: np.ndarray, *others: np.ndarray) -> list[np.ndarray]:
    mean, std = train.mean(0), train.std(0)
    std = np.where(std > 1e-8, std, 1.0)
    return [(a - mean) / std for a in (train, *others)]


def _r2_per_dim(y: np.ndarray, pred: np.ndarray) -> np.ndarray:
    """(N, d) -> (d,) R² floored at 0 (y already standardised on the training set)."""
    ss_res = ((y - pred) ** 2).sum(0)
    ss_tot = ((y - y.mean(0)) ** 2).sum(0)
    return np.clip(1.0 - ss_res / np.maximum(ss_tot, 1e-12), 0.0, 1.0)


def _rbf(a: np.ndarray, b: np.ndarray, gamma: float) -> np.ndarray:
    sq = (a * a).sum(1)[:, None] + (b * b).sum(1)[None, :] - 2.0 * a @ b.T
    return np.exp(-gamma * np.maximum(sq, 0.0))


def kernel_ridge_r2(x: np.ndarray, y: np.ndarray, train: np.ndarray, test: np.ndarray,
                    groups: np.ndarray, column_weights: list[np.ndarray] | None = None,
                    output_groups: list[slice] | None = None, progress: Progress = None) -> np.ndarray:
    """Per-dimension held-out R² (d,) of RBF kernel ridge from x (N, F) to y (N, d).

    The kernel width and the ridge are chosen on validation episodes; so is one of `column_weights`
    (candidates (F,) multiplying the standardised inputs, their squares summing to F; default: all
    ones). `output_groups` (slices of y's dims, default one for all) choose their settings apart."""
    x = np.asarray(x, np.float64).reshape(len(x), -1)
    y = np.asarray(y, np.float64).reshape(len(y), -1)
    width = x.shape[1]  # weights whose squares sum to the width keep gamma = scale / width valid
    slices = [slice(0, y.shape[1])] if output_groups is None else [s for s in output_groups
                                                                   if s.stop > s.start]
    fit, val = _split(groups[train], 0.25)  # validation episode(s) inside the training set
    x_tr, x_te = _standardise(x[train], x[test])
    y_tr, y_te = _standardise(y[train], y[test])
    inputs = [(x_tr, x_te)] if column_weights is None else [(x_tr * w, x_te * w) for w in column_weights]
    best = [(0, 1.0, RIDGES[1])] * len(slices)  # (input candidate, gamma scale, ridge) per output group
    best_score = [-np.inf] * len(slices)
    for c, (x_c, _) in enumerate(inputs):
        for scale in GAMMA_SCALES:
            gamma = scale / width
            evals, evecs = np.linalg.eigh(_rbf(x_c[fit], x_c[fit], gamma))
            if progress:
                progress()
            proj = evecs.T @ y_tr[fit]
            k_val = _rbf(x_c[val], x_c[fit], gamma)
            for ridge in RIDGES:
                coef = evecs @ (proj / (np.maximum(evals, 0.0) + ridge)[:, None])
                per_dim = _r2_per_dim(y_tr[val], k_val @ coef)
                for g, cols in enumerate(slices):
                    score = per_dim[cols].mean()
                    if score > best_score[g]:
                        best[g], best_score[g] = (c, scale, ridge), score
    out = np.zeros(y.shape[1])
    for setting in set(best):  # one final fit per distinct setting
        c, scale, ridge = setting
        cols = np.concatenate([np.arange(s.start, s.stop) for s, b in zip(slices, best) if b == setting])
        cols = slice(None) if len(cols) == y.shape[1] else cols
        (x_c, x_c_te), gamma = inputs[c], scale / width
        coef = np.linalg.solve(_rbf(x_c, x_c, gamma) + ridge * np.eye(len(x_c)), y_tr[:, cols])
        out[cols] = _r2_per_dim(y_te[:, cols], _rbf(x_c_te, x_c, gamma) @ coef)
    return out


def group_weights(dims: list[int], shares: list[float]) -> np.ndarray:
    """Column weights (Σ dims,) giving the i-th group of `dims[i]` standardised columns `shares[i]` of
    the kernel distance (shares sum to 1; the weights' squares sum to the width, as the kernel
    width assumes)."""
    width = sum(dims)
    return np.concatenate([np.full(d, np.sqrt(share * width / d) if d else 0.0)
                           for d, share in zip(dims, shares)])


def share_weights(block_dims: int, other_dims: int, share: float) -> np.ndarray:
    """Column weights (block_dims + other_dims,) giving the first block `share` of the kernel distance."""
    return group_weights([block_dims, other_dims], [share, 1.0 - share])


def heldout_r2(x: np.ndarray, y: np.ndarray, train: np.ndarray, test: np.ndarray,
               estimator: Estimator = "kernel_ridge", seed: int = 0,
               groups: np.ndarray | None = None) -> float:
    """Held-out R² of predicting y (N, d) from x (N, F), averaged over standardised dims, >= 0."""
    y = np.asarray(y, np.float64).reshape(len(y), -1)
    keep = y[train].std(0) > 1e-8  # constant dims carry nothing to predict
    if not keep.any():
        return 0.0
    y = y[:, keep]
    if estimator == "kernel_ridge":
        groups = np.arange(len(y)) if groups is None else np.asarray(groups)
        return float(kernel_ridge_r2(x, y, train, test, groups).mean())
    if estimator != "mlp":
        raise ValueError(f"unknown estimator {estimator!r}; valid: mlp, kernel_ridge")
    from sklearn.exceptions import ConvergenceWarning  # scikit-learn takes seconds to import
    from sklearn.neural_network import MLPRegressor

    x = np.asarray(x, np.float64).reshape(len(x), -1)
    xt_tr, xt_te = _standardise(x[train], x[test])
    yt_tr, yt_te = _standardise(y[train], y[test])
    model = MLPRegressor(hidden_layer_sizes=(128, 128), alpha=1e-3, learning_rate_init=1e-3,
                         max_iter=300, early_stopping=True, validation_fraction=0.15, n_iter_no_change=15,
                         random_state=seed)
    with warnings.catch_warnings():  # the iteration cap is deliberate: it bounds the evaluation cost
        warnings.simplefilter("ignore", ConvergenceWarning)
        model.fit(xt_tr, yt_tr if yt_tr.shape[1] > 1 else yt_tr[:, 0])
    pred = np.asarray(model.predict(xt_te)).reshape(len(xt_te), -1)
    return float(_r2_per_dim(yt_te, pred).mean())


def _factor_targets(factors: dict[str, np.ndarray], names: list[str], train: np.ndarray
                    ) -> tuple[np.ndarray, list[slice]]:
    """All factors' non-constant dims side by side (N, d) and each factor's slice of them."""
    ys, slices, offset = [], [], 0
    for f in names:
        y = np.asarray(factors[f], np.float64).reshape(len(train), -1)
        y = y[:, y[train].std(0) > 1e-8]
        slices.append(slice(offset, offset + y.shape[1]))
        offset += y.shape[1]
        ys.append(y)
    return np.concatenate(ys, 1), slices


def _block_row(x: np.ndarray, factors: dict[str, np.ndarray], names: list[str], train, test, groups,
               estimator: Estimator, seed: int, progress: Progress = None) -> list[float]:
    """R² of every factor from one input, as one multi-output fit where the estimator allows."""
    if estimator == "mlp":
        return [heldout_r2(x, factors[f], train, test, "mlp", seed) for f in names]
    y, slices = _factor_targets(factors, names, train)
    per_dim = kernel_ridge_r2(x, y, train, test, groups, progress=progress)
    return [float(per_dim[s].mean()) if s.stop > s.start else 0.0 for s in slices]


def _train_test(groups: np.ndarray, test_fraction: float, max_train: int) -> tuple[np.ndarray, np.ndarray]:
    """Whole-episode train/test masks, the train side thinned evenly to at most `max_train` steps
    (bounds the regression cost)."""
    train, test = _split(groups, test_fraction)
    if train.sum() > max_train:
        idx = np.flatnonzero(train)
        train = np.zeros_like(train)
        train[idx[np.linspace(0, len(idx) - 1, max_train).round().astype(int)]] = True
    return train, test


def identifiability(block_features: dict[str, np.ndarray], factors: dict[str, np.ndarray],
                    groups: np.ndarray, estimator: Estimator = "kernel_ridge", test_fraction: float = 0.25,
                    max_train: int = 2000, seed: int = 0, progress: Progress = None) -> dict:
    """R² matrix blocks × factors and the factor cross-prediction matrix (JSON-ready lists)."""
    if estimator not in ("kernel_ridge", "mlp"):
        raise ValueError(f"unknown estimator {estimator!r}; valid: mlp, kernel_ridge")
    groups = np.asarray(groups)
    train, test = _train_test(groups, test_fraction, max_train)
    blocks, names = list(block_features), list(factors)
    r2 = [_block_row(block_features[b], factors, names, train, test, groups, estimator, seed, progress)
          for b in blocks]
    cross = []
    for i in names:
        others = [j for j in names if j != i]
        row = dict(zip(others, _block_row(factors[i], factors, others, train, test, groups, estimator, seed,
                                          progress)))
        cross.append([1.0 if j == i else row[j] for j in names])
    return {"blocks": blocks, "factors": names, "r2": r2, "factor_cross_r2": cross,
            "estimator": estimator, "n_train": int(train.sum()), "n_test": int(test.sum())}


def action_gain(block_features: dict[str, np.ndarray], factors: dict[str, np.ndarray], actions: np.ndarray,
                groups: np.ndarray, estimator: Estimator = "kernel_ridge", test_fraction: float = 0.25,
                max_train: int = 2000, seed: int = 0, progress: Progress = None) -> dict:
    """Per block and factor, R²(block + action history) − R²(action history), on the split and with
    the regressor of `identifiability`. actions: (N, K·A) the last K actions before each step.

    Returns {"gain": {block: {factor: gain}}, "r2_actions": {factor: R²}, "r2_with_actions":
    {block: {factor: R²}}}. A gain can fall a little below 0: two held-out estimates differ by noise."""
    if estimator not in ("kernel_ridge", "mlp"):
        raise ValueError(f"unknown estimator {estimator!r}; valid: mlp, kernel_ridge")
    groups = np.asarray(groups)
    actions = np.asarray(actions, np.float64).reshape(len(groups), -1)
    train, test = _train_test(groups, test_fraction, max_train)
    names = list(factors)
    base = dict(zip(names, _block_row(actions, factors, names, train, test, groups, estimator, seed,
                                      progress)))
    joint = {}
    for block, feats in block_features.items():
        x = np.concatenate([np.asarray(feats, np.float64).reshape(len(groups), -1), actions], 1)
        if estimator == "mlp":
            row = _block_row(x, factors, names, train, test, groups, estimator, seed)
        else:
            y, slices = _factor_targets(factors, names, train)
            block_dims = x.shape[1] - actions.shape[1]
            weights = [share_weights(block_dims, actions.shape[1], share) for share in BLOCK_SHARES]
            per_dim = kernel_ridge_r2(x, y, train, test, groups, weights, slices, progress)
            row = [float(per_dim[s].mean()) if s.stop > s.start else 0.0 for s in slices]
        joint[block] = dict(zip(names, row))
    return {"gain": {b: {f: joint[b][f] - base[f] for f in names} for b in joint},
            "r2_actions": base, "r2_with_actions": joint}


def joined_r2(block_features: dict[str, np.ndarray], factors: dict[str, np.ndarray], groups: np.ndarray,
              test_fraction: float = 0.25, max_train: int = 2000,
              progress: Progress = None) -> dict[str, float]:
    """{factor: R²} from every block joined: what the model as a whole holds, on the split of
    `identifiability` (kernel ridge). Each factor chooses on the validation episodes between all
    blocks with equal shares of the kernel distance and each block alone, so a large block of
    irrelevant dims cannot drown a small one, and the joined R² is not below the best single block's
    but for validation noise. Beside a single-block model's R², it tells a factor spread over the
    blocks from one the model does not hold."""
    groups = np.asarray(groups)
    train, test = _train_test(groups, test_fraction, max_train)
    names = list(factors)
    feats = [np.asarray(f, np.float64).reshape(len(groups), -1) for f in block_features.values()]
    dims = [f.shape[1] for f in feats]
    k = len(dims)
    candidates = [[1.0 / k] * k] + ([list(np.eye(k)[i]) for i in range(k)] if k > 1 else [])
    y, slices = _factor_targets(factors, names, train)
    per_dim = kernel_ridge_r2(np.concatenate(feats, 1), y, train, test, groups,
                              [group_weights(dims, c) for c in candidates], slices, progress)
    return {f: float(per_dim[s].mean()) if s.stop > s.start else 0.0 for f, s in zip(names, slices)}


def single_block_r2(ident: dict) -> dict[str, float]:
    """{factor: R²} of a one-block `identifiability`: its only row, which is also every block joined."""
    return dict(zip(ident["factors"], np.asarray(ident["r2"], float)[0].tolist()))


# The separation criterion: a factor's own block holds it (R² ≥ OWN_R2, or ≥ CEILING_SHARE × a
# single-block model's R² where that ceiling is given), no other block knows more about it than the
# action history already says (gain ≤ OFF_BLOCK_GAIN), and where the env can change the factor on its
# own, most of the posterior's response lands in its own block (share ≥ RESPONSE_SHARE).
OWN_R2, CEILING_SHARE, OFF_BLOCK_GAIN, RESPONSE_SHARE = 0.8, 0.9, 0.1, 0.8


def separation_targets(ident: dict, categories: dict[str, str], ceilings: dict[str, float] | None = None,
                       own_r2: float = OWN_R2, ceiling_share: float = CEILING_SHARE,
                       off_block_gain: float = OFF_BLOCK_GAIN,
                       response_share: float = RESPONSE_SHARE) -> dict:
    """Per factor whose category names one of `ident`'s blocks: the separation criterion above.

    `ident` is eval.json's `identifiability` (`blocks`, `factors`, `r2`, `gain`, optionally
    `intervention`); `ceilings` {factor: R²} replaces the fixed own-block floor for those factors.
    Each entry: `block`, `own_r2`, `own_r2_limit`, `ceiling` (or None), `max_off_block_gain` with
    its `off_block` (None with one block), `response_share` (None where the factor was not
    intervened on), `onset_share` (the own block's share at the change's own step; None where not
    recorded), `intervention_size` (None where eval.json predates its record), and `pass` (every
    measured part holds; the onset share is a diagnostic, not a part)."""
    blocks, names = ident["blocks"], ident["factors"]
    r2, gain = np.asarray(ident["r2"]), ident["gain"]
    interventions = ident.get("intervention") or {}
    sizes, onsets = ident.get("intervention_size") or {}, ident.get("intervention_onset") or {}
    ceilings = ceilings or {}
    out = {}
    for j, name in enumerate(names):
        block = categories.get(name)
        if block not in blocks:
            continue
        ceiling = ceilings.get(name)
        limit = own_r2 if ceiling is None else ceiling_share * float(ceiling)
        off = {b: float(gain[b][name]) for b in blocks if b != block}
        off_block = max(off, key=off.get) if off else None
        share = interventions[name][block] if name in interventions else None
        entry = {"block": block, "own_r2": float(r2[blocks.index(block), j]), "own_r2_limit": float(limit),
                 "ceiling": None if ceiling is None else float(ceiling),
                 "max_off_block_gain": off[off_block] if off_block else 0.0, "off_block": off_block,
                 "response_share": None if share is None else float(share),
                 "onset_share": float(onsets[name][block]) if name in onsets else None,
                 "intervention_size": sizes.get(name)}
        entry["pass"] = bool(entry["own_r2"] >= limit and entry["max_off_block_gain"] <= off_block_gain
                             and (share is None or share >= response_share))
        out[name] = entry
    return out


def single_block_ceilings(ceiling_idents: list[dict], categories: dict[str, str],
                          controllable_block: str | None = "ar") -> dict[str, float]:
    """{factor: mean R²} of single-block models' `identifiability` (e.g. a Dreamer-style world model's
    one block, seeds averaged) for the factors of `controllable_block`: what any block can hold
    about the agent's own body at that budget, the ceiling of its own-block R². With
    `controllable_block=None`, for every factor of `categories`."""
    out = {}
    for name in (f for f, block in categories.items() if controllable_block in (None, block)):
        values = [float(np.asarray(i["r2"])[0, i["factors"].index(name)]) for i in ceiling_idents
                  if len(i["blocks"]) == 1 and name in i["factors"]]
        if values:
            out[name] = float(np.mean(values))
    return out
