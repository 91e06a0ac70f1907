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

`tls` adds total least squares for regressors measured with noise (errors in variables); `regress`
chooses between the two.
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
# How a lifted linear model is regressed: plain least squares, or total least squares (errors in the
# regressors too: the states, hence their lifts, are measured with noise), see `tls`.
REGRESSIONS = ("lstsq", "tls", "fb")
FB_FLIP_TOLERANCE = 1e-6  # forward_backward: left-half-plane eigenvalues below this x rho(A_f) are rounding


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


@dataclass(frozen=True)
class QRFactor:
    """A QR factorisation of the column-scaled feature matrix, reusable for several targets.

    ``Fs = features / scale`` (plus ``sqrt(ridge) diag(1/scale)`` rows when ridge > 0) equals ``Q R``
    with ``Q = basis @ inv(basis_r)`` on the data rows (``basis (M, p)``; ``basis_r`` is the identity
    for Householder QR and Cholesky-QR2's second factor otherwise) and ``r (p, p)`` upper triangular.
    Because the leading ``k`` columns of ``Q`` and the leading ``k x k`` block of ``r`` factor the
    leading ``k`` columns of ``Fs``, ``solve(targets, n_leading=k)`` fits on those columns alone at
    no extra factorisation cost.
    """

    basis: np.ndarray
    basis_r: np.ndarray
    r: np.ndarray
    scale: np.ndarray
    ridge: float
    rank: int
    condition: float
    method: str

    @property
    def n_features(self) -> int:
        return self.r.shape[0]

    def project(self, targets: np.ndarray) -> np.ndarray:
        """``basis' @ targets``, ``(p, q)`` for targets ``(M, q)``: the data-dependent half of ``Q'Y``
        (finish with `solve_projected`). Callers with structured targets may form it themselves."""
        Y = np.asarray(targets, dtype=float)
        M = self.basis.shape[0]
        if Y.ndim != 2 or Y.shape[0] != M:
            raise DimensionError(f"targets must be (M, q) with M = {M}, got {np.shape(targets)}")
        return self.basis.T @ Y

    def solve(self, targets: np.ndarray, n_leading: int | None = None) -> LstsqResult:
        """Least-squares coefficients ``(k, q)`` for ``targets (M, q)`` (or ``(M,)``) on the first
        ``k = n_leading`` (default: all) feature columns."""
        Y = np.asarray(targets, dtype=float)
        squeeze = Y.ndim == 1
        res = self.solve_projected(self.project(Y[:, None] if squeeze else Y), n_leading)
        return LstsqResult(res.coef[:, 0], res.condition, res.rank, res.ridge, res.method) if squeeze else res

    def solve_projected(self, projected: np.ndarray, n_leading: int | None = None) -> LstsqResult:
        """Coefficients from ``projected = basis' @ targets`` (see `project`); as `solve`."""
        QtY = np.asarray(projected, dtype=float)
        M, p = self.basis.shape
        if QtY.ndim != 2 or QtY.shape[0] != p:
            raise DimensionError(f"projected targets must be ({p}, q), got {QtY.shape}")
        k = p if n_leading is None else int(n_leading)
        if not 1 <= k <= p:
            raise DimensionError(f"n_leading must be in 1..{p}, got {n_leading}")
        # the ridge rows have zero targets, so Q'Y only involves the data rows
        if not np.all(np.isfinite(QtY)):
            raise DataError("least-squares targets contain NaN or Inf; remove or repair those samples")
        if self.method == "cholqr2":
            QtY = scipy.linalg.solve_triangular(self.basis_r, QtY, trans="T", lower=False,
                                                check_finite=False)
        Rk = self.r[:k, :k]
        if k == p:
            rank, cond = self.rank, self.condition
        else:
            sv = np.linalg.svd(Rk, compute_uv=False)
            rank = int(np.sum(sv > sv[0] * max(M, p) * np.finfo(float).eps))
            cond = float(sv[0] / sv[-1]) if sv[-1] > 0 else float("inf")
        if rank == k:
            coef_s = scipy.linalg.solve_triangular(Rk, QtY[:k], check_finite=False)
        else:  # rank-deficient: minimum-norm solution through the small triangular factor,
            # truncated at the same relative tolerance that defined `rank` (numpy's default rcond,
            # eps * k, would keep directions below it and return a solution of higher rank)
            coef_s = np.linalg.lstsq(Rk, QtY[:k], rcond=max(M, p) * np.finfo(float).eps)[0]
        return LstsqResult(coef_s / self.scale[:k, None], cond, rank, self.ridge, self.method)


def spectral_radius(A: np.ndarray) -> float:
    """Largest eigenvalue modulus of the square matrix ``A``."""
    return float(np.max(np.abs(np.linalg.eigvals(A))))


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
    F = np.asarray(features, dtype=float)
    Y = np.asarray(targets, dtype=float)
    if Y.ndim not in (1, 2) or (F.ndim >= 1 and Y.shape[0] != F.shape[0]):
        raise DimensionError(f"targets must be (M, q) with M = {F.shape[0] if F.ndim else '?'}, "
                             f"got {Y.shape}")
    if not np.all(np.isfinite(Y)):
        raise DataError("least-squares data contain NaN or Inf; remove or repair those samples")
    factor = qr_factor(F, ridge=ridge, method=method, fallback=False)
    if factor is not None:
        return factor.solve(Y)
    # one block of targets: the Householder reflectors applied to it, Q never formed (LAPACK dgeqrf +
    # dormqr on a Fortran copy: 1.3-1.9x faster than forming Q for 140 000 x 61..101, measured)
    res = _householder_solve(F, Y[:, None] if Y.ndim == 1 else Y, float(ridge))
    return LstsqResult(res.coef[:, 0], res.condition, res.rank, res.ridge, res.method) if Y.ndim == 1 else res


def qr_factor(features: np.ndarray, *, ridge: float = 0.0, method: str = "auto",
              fallback: bool = True) -> QRFactor | None:
    """Factor the column-scaled ``features (M, p)`` once (see `QRFactor`; options as in `lstsq`).
    ``fallback=False``: None where Householder QR would be used (Cholesky-QR2 not asked for or not
    trusted), after the checks of the input."""
    if method not in LSTSQ_METHODS:
        raise ConfigError(f"unknown lstsq method {method!r}; choose one of {LSTSQ_METHODS}")
    F = np.asarray(features, dtype=float)
    if F.ndim != 2:
        raise DimensionError(f"features must be 2-D (M, p), got shape {F.shape}")
    M, p = F.shape
    if M < p:
        raise DataError(f"{M} samples are fewer than the {p} features to fit; "
                        "provide more data or use fewer lifting functions")
    if not np.isfinite(ridge) or ridge < 0:
        raise DataError(f"ridge must be a finite number >= 0, got {ridge}")
    factor = _cholqr2(F, float(ridge)) if method != "householder" else None
    if factor is None and not fallback:
        return None
    return factor if factor is not None else _householder(F, float(ridge))


def _check_finite(F: np.ndarray) -> None:
    if not np.all(np.isfinite(F)):
        raise DataError("least-squares data contain NaN or Inf; remove or repair those samples")


def _scaled(F: np.ndarray, ridge: float, order: str = "C") -> tuple[np.ndarray, np.ndarray]:
    """``(Fs, scale)``: the unit-norm columns of ``F`` (plus the ridge rows), a new array."""
    squares = np.einsum("ij,ij->j", F, F)  # one pass; finite squared norms mean finite entries
    if np.all(np.isfinite(squares)):
        scale = np.sqrt(squares)
    else:
        _check_finite(F)
        scale = np.linalg.norm(F, axis=0)
    scale[scale == 0] = 1.0
    Fs = np.empty((F.shape[0] + (F.shape[1] if ridge > 0 else 0), F.shape[1]), order=order)
    np.divide(F, scale, out=Fs[:F.shape[0]])
    if ridge > 0:
        Fs[F.shape[0]:] = np.sqrt(ridge) * np.diag(1.0 / scale)
    return Fs, scale


def _rank_cond(R: np.ndarray, n_rows: int) -> tuple[int, float]:
    sv = np.linalg.svd(R, compute_uv=False)
    rank = int(np.sum(sv > sv[0] * max(n_rows, R.shape[0]) * np.finfo(float).eps))
    return rank, (float(sv[0] / sv[-1]) if sv[-1] > 0 else float("inf"))


def _householder(F: np.ndarray, ridge: float) -> QRFactor:
    M, p = F.shape
    Fs, scale = _scaled(F, ridge)
    Q, R = scipy.linalg.qr(Fs, mode="economic", overwrite_a=True, check_finite=False)
    rank, cond = _rank_cond(R, Fs.shape[0])
    return QRFactor(Q[:M], np.eye(p), R, scale, ridge, rank, cond, "householder")


def _householder_solve(F: np.ndarray, Y: np.ndarray, ridge: float) -> LstsqResult:
    """`lstsq` by Householder QR for one block of targets ``Y (M, q)``: ``Q'Y`` by applying the
    reflectors to ``Y`` (`scipy.linalg.qr_multiply`), the same solution as `QRFactor.solve`."""
    M, p = F.shape
    Fs, scale = _scaled(F, ridge, order="F")
    Yt = np.zeros((Y.shape[1], Fs.shape[0]))  # the ridge rows' targets are zero
    Yt[:, :M] = Y.T
    YQ, R = scipy.linalg.qr_multiply(Fs, Yt, mode="right", overwrite_a=True, overwrite_c=True)
    rank, cond = _rank_cond(R, Fs.shape[0])
    # Q itself is not needed past this point: a zero-stride stand-in carries its shape (M, p)
    factor = QRFactor(np.broadcast_to(0.0, (M, p)), np.eye(p), R, scale, ridge, rank, cond, "householder")
    return factor.solve_projected(YQ.T)


def _cholqr2(F: np.ndarray, ridge: float) -> QRFactor | None:
    """Cholesky-QR2 of ``Fs = F diag(1/s)`` (plus ridge rows), or None where it is not trusted.
    ``F`` is not modified and never copied."""
    M, p = F.shape
    G = F.T @ F  # BLAS syrk
    d = np.diag(G).copy()
    if not np.all(np.isfinite(d)):  # a NaN/Inf anywhere in a column makes its squared norm non-finite
        _check_finite(F)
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
    # Q1 = Fs R1^-1 = F (R1 diag(s))^-1 by a BLAS-3 triangular solve (backward stable row by row),
    # right-sided on a Fortran-ordered F (the faster kernel), else left-sided on the transposed view
    # Q1' = (R1 diag(s))^-T F'; F itself is never modified
    R1s = R1 * s[None, :]
    if F.flags.f_contiguous:
        Q1 = dtrsm(1.0, R1s, F, side=1, lower=0, trans_a=0, diag=0, overwrite_b=0)
    else:
        Q1 = dtrsm(1.0, R1s, F.T, side=0, lower=0, trans_a=1, diag=0, overwrite_b=0).T
    G2 = Q1.T @ Q1
    if ridge > 0:  # the ridge rows of Q1 (their targets are zero, so only G2 needs them)
        Q1_ridge = scipy.linalg.solve_triangular(R1, np.sqrt(ridge) * np.diag(1.0 / s), trans="T",
                                                 lower=False, check_finite=False).T
        G2 += Q1_ridge.T @ Q1_ridge
    if not np.linalg.norm(G2 - np.eye(p), 2) <= 0.5:
        return None
    try:
        R2 = scipy.linalg.cholesky(G2, lower=False, check_finite=False)
    except np.linalg.LinAlgError:
        return None
    R = R2 @ R1
    sv = np.linalg.svd(R, compute_uv=False)
    # cond <= CHOLQR2_MAX_COND is far from numerical rank deficiency
    return QRFactor(Q1, R2, R, s, ridge, p, float(sv[0] / sv[-1]), "cholqr2")


def tls(features: np.ndarray, targets: np.ndarray, *, exact_columns=(), rank: int | None = None,
        method: str = "auto") -> LstsqResult:
    """Total least squares ``features @ coef ~= targets`` with errors in the features and targets.

    Plain least squares on noisy regressors is biased toward zero (errors in variables: a Koopman
    matrix fitted on noisy states is too damped; Dawson, Hemati, Williams & Rowley 2016). TLS finds
    the smallest correction of ``[features, targets]`` that makes the system consistent. Columns in
    ``exact_columns`` (e.g. the inputs u, known exactly) are not corrected: mixed LS-TLS (Golub &
    Van Loan, section 6.3; Van Huffel & Vandewalle 1991), by one QR factorisation of
    ``[exact, noisy, targets]`` (`qr_factor`) and the SVD of the small triangular block of the noisy
    columns and targets. Every column is first scaled to unit 2-norm: TLS is consistent when the
    errors of the scaled noisy columns and targets are i.i.d. with a common variance (e.g. noise of the
    same fraction of each signal's RMS); the lifted EDMD / autoencoder problem meets this only
    approximately. Where the noisy feature block is numerically rank deficient (rank k below its
    width), the truncated TLS solution of rank k is returned (Fierro, Golub, Hansen & O'Leary 1997).

    Parameters
    ----------
    features : (M, p); targets : (M, q) or (M,)
    exact_columns : indices of error-free feature columns.
    method : QR of the stacked matrix, as in `lstsq`.

    Returns an `LstsqResult` (``coef (p, q)``; ``condition`` and ``rank`` of the scaled features).
    """
    F = np.asarray(features, dtype=float)
    Y = np.asarray(targets, dtype=float)
    squeeze = Y.ndim == 1
    Y = Y[:, None] if squeeze else Y
    if F.ndim != 2 or Y.ndim != 2 or Y.shape[0] != F.shape[0]:
        raise DimensionError(f"features must be (M, p) and targets (M, q) with the same M, got "
                             f"{F.shape} and {np.shape(targets)}")
    M, p = F.shape
    q = Y.shape[1]
    ex = np.unique(np.asarray(list(exact_columns), dtype=int))
    if ex.size and (ex[0] < 0 or ex[-1] >= p):
        raise DimensionError(f"exact_columns must be feature indices in 0..{p - 1}, got {ex.tolist()}")
    noisy = np.setdiff1d(np.arange(p), ex)
    e, k_noisy = ex.size, noisy.size
    if M < p + q:
        raise DataError(f"{M} samples are too few for total least squares on {p} features and {q} "
                        "targets; provide more data")
    factor = qr_factor(np.concatenate([F[:, ex], F[:, noisy], Y], axis=1), method=method)
    R = factor.r  # R of the column-scaled stack [exact, noisy, targets]
    s = factor.scale
    sv = np.linalg.svd(R[:p, :p], compute_uv=False)
    tol = sv[0] * max(M, p) * np.finfo(float).eps
    feature_rank = int(np.sum(sv > tol))
    cond = float(sv[0] / sv[-1]) if sv[-1] > 0 else float("inf")
    coef_s = np.zeros((p, q))
    if k_noisy:
        block = R[e:, e:]  # (k_noisy + q) square: the noisy columns and targets, exact part projected out
        sv_noisy = np.linalg.svd(block[:k_noisy, :k_noisy], compute_uv=False)
        k = int(np.sum(sv_noisy > sv_noisy[0] * max(M, p) * np.finfo(float).eps)) if sv_noisy.size else 0
        if rank is not None:
            k = min(k, int(rank))
        _, _, Vt = np.linalg.svd(block)
        V = Vt.T
        V12, V22 = V[:k_noisy, k:], V[k_noisy:, k:]
        sv22 = np.linalg.svd(V22, compute_uv=False)
        if sv22.size == 0 or sv22[0] < 1e-12:
            raise DataError("total least squares has no solution here (the targets are orthogonal to "
                            "the smallest singular directions); use regression='lstsq'")
        coef_s[e:] = -V12 @ np.linalg.pinv(V22, rcond=1e-12)
    if e:
        # the exact columns by least squares given the noisy part: R11 X1 = R13 - R12 X2
        rhs = R[:e, p:] - R[:e, e:p] @ coef_s[e:]
        coef_s[:e] = scipy.linalg.solve_triangular(R[:e, :e], rhs, check_finite=False)
    coef = np.empty((p, q))
    order = np.concatenate([ex, noisy])
    coef[order] = coef_s * s[p:][None, :] / s[:p][:, None]
    if not np.all(np.isfinite(coef)):
        raise DataError("total least squares gave non-finite coefficients; use regression='lstsq'")
    return LstsqResult(coef[:, 0] if squeeze else coef, cond, feature_rank, 0.0, factor.method)


def forward_backward(features: np.ndarray, targets: np.ndarray, *, exact_columns=(),
                     method: str = "auto") -> LstsqResult:
    """Forward-backward least squares of a one-step map ``targets ~= noisy @ A^T + exact @ B^T``.

    ``features = [noisy, exact]`` columns in any order, with ``exact_columns`` (the inputs) free of
    error and the noisy columns the same quantities as the targets one step earlier (lifted states:
    as many noisy columns as targets). Least squares forward (``A_f``) and backward (the noisy columns
    from ``[targets, exact]``: ``A_b``, about ``A^-1``) are biased toward damping in opposite ways;
    ``A = (A_f A_b^-1)^(1/2)`` (principal square root) cancels the bias to first order in the noise
    (Dawson, Hemati, Williams & Rowley 2016, fbDMD); ``B`` is then least squares given ``A``.
    DataError where the square root is not real or finite, or where ``A_f`` has eigenvalues with
    negative real part (above ``FB_FLIP_TOLERANCE`` rho(A_f): rounding); the principal root would
    flip them: the method is for maps whose spectrum is in the right half-plane, such as sampled
    continuous dynamics.

    Returns an `LstsqResult` (``coef (p, q)`` in the features' column order; ``condition`` and
    ``rank`` of the forward problem).
    """
    F = np.asarray(features, dtype=float)
    Y = np.asarray(targets, dtype=float)
    if F.ndim != 2 or Y.ndim != 2 or Y.shape[0] != F.shape[0]:
        raise DimensionError(f"features must be (M, p) and targets (M, q) with the same M, got "
                             f"{F.shape} and {Y.shape}")
    p, q = F.shape[1], Y.shape[1]
    ex = np.unique(np.asarray(list(exact_columns), dtype=int))
    if ex.size and (ex[0] < 0 or ex[-1] >= p):
        raise DimensionError(f"exact_columns must be feature indices in 0..{p - 1}, got {ex.tolist()}")
    noisy = np.setdiff1d(np.arange(p), ex)
    if noisy.size != q:
        raise DimensionError(f"forward-backward least squares fits a square one-step map: {noisy.size} "
                             f"noisy feature columns but {q} targets; use regression='lstsq' or 'tls'")
    X, E = F[:, noisy], F[:, ex]
    fwd = lstsq(np.concatenate([X, E], axis=1), Y, method=method)
    bwd = lstsq(np.concatenate([Y, E], axis=1), X, method=method)
    A_f, A_b = fwd.coef[:q].T, bwd.coef[:q].T
    try:
        root = scipy.linalg.sqrtm(A_f @ np.linalg.inv(A_b))
    except np.linalg.LinAlgError as exc:
        raise DataError(f"forward-backward least squares: the backward map is singular ({exc}); use "
                        "regression='lstsq'") from None
    A = np.real(root)
    if not np.all(np.isfinite(root)) or np.max(np.abs(np.imag(root))) > 1e-6 * max(np.max(np.abs(A)), 1.0):
        raise DataError("forward-backward least squares: (A_f A_b^-1) has no real square root here "
                        "(eigenvalues on the negative real axis); use regression='lstsq'")
    # the principal root has its spectrum in the right half-plane: it is A (up to the bias) only
    # where A's eigenvalues are there too, as for sampled continuous dynamics (near 1). Any
    # left-half-plane eigenvalue above rounding is refused: letting a small one through (-0.037 at
    # 0.1 rho, Van der Pol's 100-RBF EDMD at sigma = 0.05) gave a model of spectral radius 2.2
    ev = np.linalg.eigvals(A_f)
    rho = float(np.max(np.abs(ev))) if ev.size else 0.0
    flipped = ev[(ev.real < 0) & (np.abs(ev) > FB_FLIP_TOLERANCE * rho)]
    if flipped.size:
        raise DataError(f"forward-backward least squares: the forward fit has {flipped.size} eigenvalue(s) "
                        f"with negative real part (e.g. {flipped[0]:.3g}), which the square root would "
                        "flip; use regression='lstsq'")
    coef = np.empty((p, q))
    coef[noisy] = A.T
    if ex.size:
        coef[ex] = lstsq(E, Y - X @ A.T, method=method).coef.reshape(ex.size, q)
    return LstsqResult(coef, fwd.condition, fwd.rank, 0.0, fwd.method)


def regress(features: np.ndarray, targets: np.ndarray, *, regression: str = "lstsq", ridge: float = 0.0,
            exact_columns=(), method: str = "auto") -> LstsqResult:
    """``features @ coef ~= targets`` by ``regression`` ("lstsq": `lstsq` with ``ridge``; "tls":
    `tls`, with ``exact_columns`` free of error; "fb": `forward_backward`, the noisy columns the
    targets one step earlier). The one entry point of the models' lifted fits."""
    check_regression(regression, ridge)
    if regression == "tls":
        return tls(features, targets, exact_columns=exact_columns, method=method)
    if regression == "fb":
        return forward_backward(features, targets, exact_columns=exact_columns, method=method)
    return lstsq(features, targets, ridge=ridge, method=method)


def check_regression(regression: str, ridge: float = 0.0) -> str:
    if regression not in REGRESSIONS:
        raise ConfigError(f"regression must be one of {REGRESSIONS}, got {regression!r}")
    if regression != "lstsq" and ridge:
        raise ConfigError(f"ridge={ridge} applies to regression='lstsq' only; regression={regression!r} "
                          "is unregularised: set ridge=0")
    return regression
