"""Block-wise identifiability: how well each latent block predicts each true factor.

R²[k, j] = held-out R² of a nonlinear regression (a small MLP, or RBF kernel ridge) from block
k's features to factor j: each factor dimension is standardised, its R² floored at 0 (a
prediction worse than the mean carries no information), and the dimensions are averaged. Train
and test sets are different episodes, so a regression that memorises an episode gains nothing.
`factor_cross_r2[i, j]`: the same regression from TRUE factor i to true factor j, i.e. how much
the factors themselves predict each other under the data's policy (the baseline for off-block R²).

Shape legend: N samples (steps), F block features, d factor dims.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from sklearn.kernel_ridge import KernelRidge
from sklearn.metrics import r2_score
from sklearn.neural_network import MLPRegressor
from sklearn.preprocessing import StandardScaler

Estimator = Literal["mlp", "kernel_ridge"]


def _split(groups: np.ndarray, test_fraction: float) -> tuple[np.ndarray, np.ndarray]:
    """Boolean train/test masks: whole episodes (groups) go to one side."""
    ids = np.unique(groups)
    if len(ids) >= 2:
        n_test = max(1, int(round(len(ids) * test_fraction)))
        test = np.isin(groups, ids[-n_test:])
    else:  # one episode: the last part of it is held out
        test = np.arange(len(groups)) >= int(len(groups) * (1 - test_fraction))
    return ~test, test


def heldout_r2(x: np.ndarray, y: np.ndarray, train: np.ndarray, test: np.ndarray,
               estimator: Estimator = "mlp", seed: int = 0) -> float:
    """Held-out R² of predicting y (N, d) from x (N, F), averaged over standardised dims, >= 0."""
    x = np.asarray(x, np.float64).reshape(len(x), -1)
    y = np.asarray(y, np.float64).reshape(len(y), -1)
    keep = y[train].std(0) > 1e-8  # constant dims carry nothing to predict
    if not keep.any():
        return 0.0
    y = y[:, keep]
    sx, sy = StandardScaler().fit(x[train]), StandardScaler().fit(y[train])
    xt, yt = sx.transform(x), sy.transform(y)
    if estimator == "mlp":
        model = MLPRegressor(hidden_layer_sizes=(128, 128), alpha=1e-3, learning_rate_init=1e-3, max_iter=300,
                             early_stopping=True, validation_fraction=0.15, n_iter_no_change=15,
                             random_state=seed)
    elif estimator == "kernel_ridge":
        model = KernelRidge(alpha=1e-2, kernel="rbf", gamma=1.0 / max(1, x.shape[1]))
    else:
        raise ValueError(f"unknown estimator {estimator!r}; valid: mlp, kernel_ridge")
    model.fit(xt[train], yt[train] if yt.shape[1] > 1 else yt[train, 0])
    pred = np.asarray(model.predict(xt[test])).reshape(int(test.sum()), -1)
    per_dim = r2_score(yt[test], pred, multioutput="raw_values")
    return float(np.clip(per_dim, 0.0, 1.0).mean())


def identifiability(block_features: dict[str, np.ndarray], factors: dict[str, np.ndarray],
                    groups: np.ndarray, estimator: Estimator = "mlp", test_fraction: float = 0.25,
                    max_train: int = 4000, seed: int = 0) -> dict:
    """R² matrix blocks × factors and the factor cross-prediction matrix (JSON-ready lists)."""
    groups = np.asarray(groups)
    train, test = _split(groups, test_fraction)
    if train.sum() > max_train:  # bound the regression cost; keep a random subset of train steps
        idx = np.flatnonzero(train)
        drop = np.random.default_rng(seed).choice(idx, size=len(idx) - max_train, replace=False)
        train = train.copy()
        train[drop] = False
    blocks, names = list(block_features), list(factors)
    r2 = [[heldout_r2(block_features[b], factors[f], train, test, estimator, seed) for f in names]
          for b in blocks]
    cross = [[1.0 if i == j else heldout_r2(factors[i], factors[j], train, test, estimator, seed)
              for j in names] for i in names]
    return {"blocks": blocks, "factors": names, "r2": r2, "factor_cross_r2": cross,
            "estimator": estimator, "n_train": int(train.sum()), "n_test": int(test.sum())}


def check_targets(result: dict, categories: dict[str, str], own: float = 0.8, off: float = 0.3,
                  margin: float = 0.1) -> dict:
    """Per factor with a known category that is a block name: own-block R², the best off-block R²,
    the off-block limit max(off, max cross-prediction R² from the other factors + margin), pass/fail."""
    blocks, names = result["blocks"], result["factors"]
    r2 = np.asarray(result["r2"])
    cross = np.asarray(result["factor_cross_r2"])
    out = {}
    for j, name in enumerate(names):
        block = categories.get(name)
        if block not in blocks:
            continue
        k = blocks.index(block)
        others = [i for i in range(len(blocks)) if i != k]
        cross_in = [cross[i, j] for i in range(len(names)) if i != j]
        limit = max(off, (max(cross_in) if cross_in else 0.0) + margin)
        best_off = float(r2[others, j].max()) if others else 0.0
        out[name] = {"block": block, "own_r2": float(r2[k, j]), "best_off_block_r2": best_off,
                     "off_block_limit": float(limit),
                     "pass": bool(r2[k, j] >= own and best_off <= limit)}
    return out
