"""Sound bounds of EDMD's thin-plate RBF lifting over an input box.

Each feature ``pi_i(x) = psi(||x - c_i||^2)`` is a function of the squared distance to its centre,
so over a box its exact range follows from the exact range ``[r2_min, r2_max]`` of that distance
(nearest and farthest point of the box, per coordinate) and the one minimum of psi
(``r2 = 1/e`` for ``r^2 log r``, ``r = 1/e`` for ``r log r``): the ``interval`` method.

The ``mean-value`` method keeps the dependence on x: with the box centre m,
``pi(x) = pi(m) + g(m) (x - m) + (g(xi) - g(m)) (x - m)`` for some xi in the box (mean-value
theorem), where ``g = kappa(r2) (x - c)`` is the gradient (``kappa = log r2 + 1`` for ``r^2 log r``,
``(log r + 1) / r`` for ``r log r``); the remainder is bounded by the interval of the gradient over
the box (exact ranges of kappa and of ``x_j - c_j``, interval products). Its box hull is wider
than the exact range, but after a linear map (Phi^k, the decoder) it is far tighter, since it keeps
how each feature moves with x (`bounds.lifting` intersects both). A feature whose centre lies in the
box (where the gradient's interval is unbounded or the kernel not differentiable) keeps its exact
range. The state part ``x`` of the lifting is exact.
"""

from __future__ import annotations

import numpy as np

from koopman_uq.bounds._affine import AffineBound
from koopman_uq.exceptions import ConfigError, DimensionError
from koopman_uq.lifting.rbf import RBFLift, thin_plate

RBF_METHODS = ("interval", "mean-value")
_REL = 1e-12  # outward rounding, relative to the magnitudes involved (log/sqrt are within a few ulps)


def _distance_range(centers: np.ndarray, lo: np.ndarray, hi: np.ndarray):
    """Exact ``[min, max]`` of ``||x - c_i||^2`` over the box ``[lo, hi]``, ``(K,)`` each."""
    near = np.maximum(np.maximum(lo - centers, centers - hi), 0.0)
    far = np.maximum(np.abs(lo - centers), np.abs(hi - centers))
    return (near**2).sum(axis=1), (far**2).sum(axis=1)


def _psi_range(r2lo: np.ndarray, r2hi: np.ndarray, kernel: str):
    crit = np.exp(-1.0) if kernel == "r2logr" else np.exp(-2.0)
    f_lo, f_hi = thin_plate(r2lo, kernel), thin_plate(r2hi, kernel)
    f_crit = thin_plate(np.array(crit), kernel)
    lo = np.where((r2lo <= crit) & (crit <= r2hi), f_crit, np.minimum(f_lo, f_hi))
    hi = np.maximum(f_lo, f_hi)
    slack = _REL * (1.0 + np.abs(lo) + np.abs(hi))
    return lo - slack, hi + slack


def _kappa(r2: np.ndarray, kernel: str) -> np.ndarray:
    with np.errstate(divide="ignore"):
        if kernel == "r2logr":
            return np.log(r2) + 1.0
        r = np.sqrt(r2)
        return (np.log(r) + 1.0) / r


def _kappa_range(r2lo, r2hi, kernel):
    k_lo, k_hi = _kappa(r2lo, kernel), _kappa(r2hi, kernel)
    if kernel == "r2logr":  # increasing in r2
        lo, hi = k_lo, k_hi
    else:  # (log r + 1) / r rises to 1 at r = 1, then falls
        lo = np.minimum(k_lo, k_hi)
        hi = np.where((r2lo <= 1.0) & (1.0 <= r2hi), 1.0, np.maximum(k_lo, k_hi))
    slack = _REL * (1.0 + np.abs(lo) + np.abs(hi))
    return lo - slack, hi + slack


def _interval_product(a_lo, a_hi, b_lo, b_hi):
    p = np.stack([a_lo * b_lo, a_lo * b_hi, a_hi * b_lo, a_hi * b_hi])
    return p.min(axis=0), p.max(axis=0)


def rbf_bound(lift: RBFLift, center: np.ndarray, half_widths: np.ndarray,
              method: str = "mean-value") -> AffineBound:
    """`AffineBound` of ``lift.transform(x)`` over the box ``center +- half_widths`` (see the module)."""
    if method not in RBF_METHODS:
        raise ConfigError(f"unknown RBF bound method {method!r}; choose one of {RBF_METHODS}")
    m = np.asarray(center, dtype=float)
    h = np.asarray(half_widths, dtype=float)
    C = np.asarray(lift.centers_, dtype=float)
    n = lift.n_features_in_
    if m.shape != (n,) or h.shape != (n,):
        raise DimensionError(f"the box has {m.size} states but the lifting takes {n}")
    lo, hi = m - h, m + h
    r2lo, r2hi = _distance_range(C, lo, hi)
    f_lo, f_hi = _psi_range(r2lo, r2hi, lift.kernel)
    K = C.shape[0]
    cen = (f_lo + f_hi) / 2
    G_in = np.zeros((K, n))
    rad = (f_hi - f_lo) / 2
    if method == "mean-value":
        f_m = thin_plate(((m - C) ** 2).sum(axis=1), lift.kernel)
        smooth = r2lo > 0
        with np.errstate(invalid="ignore", divide="ignore"):
            k_m = _kappa(((m - C) ** 2).sum(axis=1), lift.kernel)
            g_m = k_m[:, None] * (m - C)  # (K, n) gradient at the box centre
            k_lo, k_hi = _kappa_range(r2lo, r2hi, lift.kernel)
            d_lo, d_hi = lo - C, hi - C  # exact ranges of x_j - c_j
            g_lo, g_hi = _interval_product(k_lo[:, None], k_hi[:, None], d_lo, d_hi)
            dev = np.maximum(np.abs(g_lo - g_m), np.abs(g_hi - g_m))  # |g(xi) - g(m)| per coordinate
            rem = dev @ h
            rem = rem + _REL * (1.0 + np.abs(f_m) + np.abs(g_m) @ (np.abs(m) + h) + rem)
        mv_width = np.abs(g_m) @ h + rem
        use = smooth & np.isfinite(mv_width)
        cen = np.where(use, f_m, cen)
        G_in = np.where(use[:, None], np.nan_to_num(g_m) * h[None, :], G_in)
        rad = np.where(use, np.nan_to_num(rem), rad)
    G_new = np.diag(rad)
    if lift.include_state:  # x itself: exact, no relaxation error
        cen = np.concatenate([m, cen])
        G_in = np.vstack([np.diag(h), G_in])
        G_new = np.vstack([np.zeros((n, K)), G_new])
    return AffineBound(cen, G_in, G_new)
