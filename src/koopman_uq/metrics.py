"""Prediction-error metrics of the paper's Table I."""

from __future__ import annotations

import numpy as np

from koopman_uq.exceptions import DimensionError


def prediction_errors(x_true: np.ndarray, x_hat: np.ndarray, state_names=None) -> dict:
    """Per-state maximum and mean squared error over a predicted trajectory.

    ``x_true`` and ``x_hat`` are ``(T+1, n)`` (steps k = 0..T; k = 0, where ``x_hat`` is the
    reconstruction of ``x0``, is included in both metrics). ``ME_i = max_k |x_ki - x_hat_ki|``,
    ``MSE_i = mean_k (x_ki - x_hat_ki)^2``; the paper's table reports these per state.

    Returns ``{"ME": [n floats], "MSE": [n floats], "state_names": [n str], "n_steps": T}``
    (non-finite predictions give ``inf``/``nan`` entries rather than an error).
    """
    a = np.asarray(x_true, dtype=float)
    b = np.asarray(x_hat, dtype=float)
    if a.ndim != 2 or a.shape != b.shape:
        raise DimensionError(f"x_true and x_hat must both be (T+1, n), got {a.shape} and {b.shape}")
    n = a.shape[1]
    names = [f"x{i + 1}" for i in range(n)] if state_names is None else [str(s) for s in state_names]
    if len(names) != n:
        raise DimensionError(f"{len(names)} state_names for {n} states")
    with np.errstate(over="ignore", invalid="ignore"):
        err = a - b
        me = np.max(np.abs(err), axis=0)
        mse = np.mean(err * err, axis=0)
    return {"ME": me.tolist(), "MSE": mse.tolist(), "state_names": names, "n_steps": a.shape[0] - 1}


def clopper_pearson(k: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Exact (Clopper-Pearson) two-sided interval of a binomial proportion: k successes in n trials."""
    from scipy.stats import beta

    k, n = int(k), int(n)
    if n < 1 or not 0 <= k <= n:
        raise DimensionError(f"need 0 <= k <= n and n >= 1, got k={k}, n={n}")
    a = (1.0 - float(confidence)) / 2.0
    lo = 0.0 if k == 0 else float(beta.ppf(a, k, n - k + 1))
    hi = 1.0 if k == n else float(beta.ppf(1.0 - a, k + 1, n - k))
    return lo, hi
