"""Numerically sound least squares (QR of the data matrix, never the Gram matrix alone).

Two QR factorisations of the column-scaled data matrix are available:

- ``"householder"``: LAPACK's Householder QR (backward stable for any condition number).
- ``"cholqr2"``: Cholesky-QR2 (Fukaya, Nakatsukasa, Yamamoto et al.): ``R1 = chol(F'F)``,
  ``Q1 = F R1^-1``, ``R2 = chol(Q1'Q1)``, ``Q = Q1 R2^-1``, ``R = R2 R1``. The second pass restores the
  orthogonality lost in the first, which makes it as accurate as Householder QR while the condition
  number stays below about ``eps^-1/2`` (it runs at BLAS-3 speed, several times faster for tall data).
  It is used only when the Cholesky factorisations succeed, the condition number of the first factor is
  at most ``CHOLQR2_MAX_COND`` and ``Q1`` is far enough from singular (``||Q1'Q1 - I||_2 <= 0.5``);
  otherwise ``lstsq`` falls back to Householder QR. ``"auto"`` (default) picks this way.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg
from scipy.linalg.blas import dtrsm

from koopman_uq.exceptions import ConfigError, DataError, DimensionError

# cond(F) above which Cholesky-QR2 is not trusted: 1e7 keeps cond^2 * eps (the orthogonality lost in
# the first pass) near 1e-2, well inside the regime where the second pass restores O(eps).
CHOLQR2_MAX_COND = 1e7
LSTSQ_METHODS = ("auto", "householder", "cholqr2")


@dataclass(frozen=True)
class LstsqResult:
    """Solution ``coef`` of ``min ||features @ coef - targets||_F^2 + ridge ||coef||_F^2``.

    ``coef`` has shape ``(n_features, n_targets)``; ``condition`` is the 2-norm condition number of
    the (column-scaled) feature matrix, ``rank`` its numerical rank, ``method`` the QR that was used
    ("householder" or "cholqr2").
    """

    coef: np.ndarray
    condition: float
    rank: int
    ridge: float
    method: str = "householder"


def lstsq(features: np.ndarray, targets: np.ndarray, *, ridge: float = 0.0,
          method: str = "auto") -> LstsqResult:
    """Solve ``features @ coef ~= targets`` by a QR factorisation of the column-scaled data matrix.

    Parameters
    ----------
    features : array (M, p)
        Data matrix (one sample per row).
    targets : array (M, q) or (M,)
    ridge : float
        Tikhonov weight (>= 0), applied by augmenting the data matrix, not by normal equations.
    method : {"auto", "householder", "cholqr2"}
        The QR factorisation (see the module docstring). "cholqr2" still falls back to Householder
        when its accuracy conditions fail, so every method is sound.
    """
    if method not in LSTSQ_METHODS:
        raise ConfigError(f"unknown lstsq method {method!r}; choose one of {LSTSQ_METHODS}")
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
    if ridge < 0:
        raise DataError(f"ridge must be >= 0, got {ridge}")
    solved = _cholqr2_solve(F, Y, float(ridge)) if method != "householder" else None
    if solved is not None:
        coef, sv = solved
        used = "cholqr2"
        rank = p  # cond <= CHOLQR2_MAX_COND is far from numerical rank deficiency
    else:
        coef, sv, rank = _householder_solve(F, Y, float(ridge))
        used = "householder"
    cond = float(sv[0] / sv[-1]) if sv[-1] > 0 else float("inf")
    return LstsqResult(coef[:, 0] if squeeze else coef, cond, rank, float(ridge), used)


def _check_finite(F: np.ndarray, Y: np.ndarray) -> None:
    if not (np.all(np.isfinite(F)) and np.all(np.isfinite(Y))):
        raise DataError("least-squares data contain NaN or Inf; remove or repair those samples")


def _householder_solve(F: np.ndarray, Y: np.ndarray, ridge: float) -> tuple[np.ndarray, np.ndarray, int]:
    """``(coef, singular values of R, rank)`` by Householder QR of the column-scaled matrix."""
    _check_finite(F, Y)
    M, p = F.shape
    scale = np.linalg.norm(F, axis=0)
    scale[scale == 0] = 1.0
    Fs = F / scale
    if ridge > 0:
        Fs = np.vstack([Fs, np.sqrt(ridge) * np.diag(1.0 / scale)])
        Y = np.vstack([Y, np.zeros((p, Y.shape[1]))])
    Q, R = scipy.linalg.qr(Fs, mode="economic", overwrite_a=True, check_finite=False)
    sv = np.linalg.svd(R, compute_uv=False)
    tol = sv[0] * max(Fs.shape) * np.finfo(float).eps
    rank = int(np.sum(sv > tol))
    QtY = Q.T @ Y
    if rank == p:
        coef_s = scipy.linalg.solve_triangular(R, QtY, check_finite=False)
    else:  # rank-deficient: minimum-norm solution through the small triangular factor
        coef_s = np.linalg.lstsq(R, QtY, rcond=None)[0]
    return coef_s / scale[:, None], sv, rank


def _cholqr2_solve(F: np.ndarray, Y: np.ndarray, ridge: float) -> tuple[np.ndarray, np.ndarray] | None:
    """``(coef, singular values of R)`` by Cholesky-QR2 of the column-scaled matrix
    ``Fs = F diag(1/s)`` (augmented by ``sqrt(ridge) diag(1/s)`` rows when ridge > 0), or None where
    it is not trusted. ``F`` is not modified and never copied."""
    M, p = F.shape
    G = F.T @ F  # BLAS syrk
    d = np.diag(G).copy()
    if not np.all(np.isfinite(d)):  # a NaN/Inf anywhere in a column makes its squared norm non-finite
        _check_finite(F, Y)
        return None  # overflow of huge finite values: let Householder handle them
    s = np.sqrt(d)
    s[s == 0] = 1.0
    Gs = G / np.outer(s, s)
    if ridge > 0:
        Gs[np.diag_indices(p)] += ridge / (s * s)
    try:
        R1 = scipy.linalg.cholesky(Gs, lower=False, check_finite=False)
    except np.linalg.LinAlgError:
        return None
    sv1 = np.linalg.svd(R1, compute_uv=False)
    if not (np.all(np.isfinite(sv1)) and sv1[-1] > 0 and sv1[0] <= CHOLQR2_MAX_COND * sv1[-1]):
        return None
    # Q1 = Fs R1^-1 = F (R1 diag(s))^-1, by a triangular solve on F's transposed view:
    # Q1' = (R1 diag(s))^-T F' (BLAS-3 trsm, backward stable row by row; F itself is not copied)
    R1s = R1 * s[None, :]
    Q1 = dtrsm(1.0, R1s, F.T, side=0, lower=0, trans_a=1, diag=0, overwrite_b=0).T  # (M, p)
    G2 = Q1.T @ Q1
    QtY = Q1.T @ Y
    if not np.all(np.isfinite(QtY)):
        _check_finite(F, Y)
        return None
    if ridge > 0:  # the ridge rows of Q1 and their (zero) targets
        Q1_ridge = scipy.linalg.solve_triangular(R1, np.sqrt(ridge) * np.diag(1.0 / s), trans="T",
                                                 lower=False, check_finite=False).T
        G2 += Q1_ridge.T @ Q1_ridge
    if not np.linalg.norm(G2 - np.eye(p), 2) <= 0.5:
        return None
    try:
        R2 = scipy.linalg.cholesky(G2, lower=False, check_finite=False)
    except np.linalg.LinAlgError:
        return None
    QtY = scipy.linalg.solve_triangular(R2, QtY, trans="T", lower=False, check_finite=False)
    R = R2 @ R1
    coef_s = scipy.linalg.solve_triangular(R, QtY, lower=False, check_finite=False)
    return coef_s / s[:, None], np.linalg.svd(R, compute_uv=False)
