"""Numerically sound least squares (QR on the data matrix, never the Gram matrix)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg

from koopman_uq.exceptions import DataError, DimensionError


@dataclass(frozen=True)
class LstsqResult:
    """Solution ``coef`` of ``min ||features @ coef - targets||_F^2 + ridge ||coef||_F^2``.

    ``coef`` has shape ``(n_features, n_targets)``; ``condition`` is the 2-norm condition number of
    the (column-scaled) feature matrix, ``rank`` its numerical rank.
    """

    coef: np.ndarray
    condition: float
    rank: int
    ridge: float


def lstsq(features: np.ndarray, targets: np.ndarray, *, ridge: float = 0.0) -> LstsqResult:
    """Solve ``features @ coef ~= targets`` by Householder QR of the column-scaled data matrix.

    Parameters
    ----------
    features : array (M, p)
        Data matrix (one sample per row).
    targets : array (M, q) or (M,)
    ridge : float
        Tikhonov weight (>= 0), applied by augmenting the data matrix, not by normal equations.
    """
    F = np.asarray(features, dtype=float)
    Y = np.asarray(targets, dtype=float)
    if F.ndim != 2:
        raise DimensionError(f"features must be 2-D (M, p), got shape {F.shape}")
    squeeze = Y.ndim == 1
    if squeeze:
        Y = Y[:, None]
    if Y.ndim != 2 or Y.shape[0] != F.shape[0]:
        raise DimensionError(f"targets must be (M, q) with M = {F.shape[0]}, got {Y.shape}")
    M, p = F.shape
    if M < p:
        raise DataError(f"{M} samples are fewer than the {p} features to fit; "
                        "provide more data or use fewer lifting functions")
    if not (np.all(np.isfinite(F)) and np.all(np.isfinite(Y))):
        raise DataError("least-squares data contain NaN or Inf")
    if ridge < 0:
        raise DataError(f"ridge must be >= 0, got {ridge}")
    scale = np.linalg.norm(F, axis=0)
    scale[scale == 0] = 1.0
    Fs = F / scale
    if ridge > 0:
        Fs = np.vstack([Fs, np.sqrt(ridge) * np.diag(1.0 / scale)])
        Y = np.vstack([Y, np.zeros((p, Y.shape[1]))])
    Q, R = scipy.linalg.qr(Fs, mode="economic", check_finite=False)
    sv = np.linalg.svd(R, compute_uv=False)
    tol = sv[0] * max(Fs.shape) * np.finfo(float).eps
    rank = int(np.sum(sv > tol))
    QtY = Q.T @ Y
    if rank == p:
        coef_s = scipy.linalg.solve_triangular(R, QtY, check_finite=False)
    else:  # rank-deficient: minimum-norm solution through the small triangular factor
        coef_s = np.linalg.lstsq(R, QtY, rcond=None)[0]
    coef = coef_s / scale[:, None]
    cond = float(sv[0] / sv[-1]) if sv[-1] > 0 else float("inf")
    return LstsqResult(coef[:, 0] if squeeze else coef, cond, rank, float(ridge))
