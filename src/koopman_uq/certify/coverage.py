"""Coverage of an uncertainty set along a trajectory (SPEC §2.7): is the true state inside, at every step?"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from koopman_uq.exceptions import DataError, DimensionError


@dataclass(frozen=True)
class CoverageReport:
    """Per-step coverage of ``||x_k - x_hat_k||_2 <= radius_k``.

    error, radius, inside, ratio : (T+1,) actual error, radius, inclusion, and the tightness ratio
        ``radius / error`` (``inf`` where the error is 0 and the radius positive, 1 where both are 0,
        ``inf`` where the radius is inf).
    coverage : fraction of steps inside; first_violation : first step outside, or None.
    median_ratio, max_ratio, min_ratio : over the steps with a non-zero error (``nan`` if none).
    """

    error: np.ndarray
    radius: np.ndarray
    inside: np.ndarray
    ratio: np.ndarray
    coverage: float
    n_steps: int
    n_inside: int
    first_violation: int | None
    n_zero_error: int
    median_ratio: float
    max_ratio: float
    min_ratio: float

    @property
    def all_inside(self) -> bool:
        return self.first_violation is None

    def summary(self) -> dict:
        """JSON-able scalars (no per-step arrays)."""
        return {"coverage": self.coverage, "n_steps": self.n_steps, "n_inside": self.n_inside,
                "all_inside": self.all_inside, "first_violation": self.first_violation,
                "n_zero_error": self.n_zero_error, "median_ratio": self.median_ratio,
                "max_ratio": self.max_ratio, "min_ratio": self.min_ratio}


def check_coverage(x_true, x_hat, radius, tol: float = 0.0) -> CoverageReport:
    """Coverage of ``x_true (T+1, n)`` by balls of ``radius (T+1,)`` around ``x_hat (T+1, n)``.

    ``tol`` is an absolute slack on the comparison (default 0: the bound must hold as computed).
    A ``nan`` radius counts as outside (no bound); ``inf`` counts as inside (vacuous bound).
    """
    xt = np.asarray(x_true, dtype=float)
    xh = np.asarray(x_hat, dtype=float)
    r = np.asarray(radius, dtype=float)
    if xt.ndim != 2 or xt.shape != xh.shape:
        raise DimensionError(f"x_true and x_hat must both be (T+1, n); got {xt.shape} and {xh.shape}")
    if r.shape != (xt.shape[0],):
        raise DimensionError(f"radius must be ({xt.shape[0]},), one value per step; got {r.shape}")
    if not (np.all(np.isfinite(xt)) and np.all(np.isfinite(xh))):
        raise DataError("x_true and x_hat must be finite (a diverged prediction has no coverage)")
    if np.any(r < 0):
        raise DataError(f"radius must be >= 0, got min {np.nanmin(r):.3g}")
    err = np.linalg.norm(xt - xh, axis=1)
    inside = err <= r + tol  # nan radius -> False
    zero = err == 0
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(zero, np.where(r > 0, np.inf, 1.0), r / np.where(zero, 1.0, err))
    ratio = np.where(np.isnan(r), np.nan, ratio)
    nz = ratio[~zero & ~np.isnan(ratio)]
    bad = np.flatnonzero(~inside)
    return CoverageReport(
        error=err, radius=r, inside=inside, ratio=ratio, coverage=float(inside.mean()),
        n_steps=int(err.size), n_inside=int(inside.sum()),
        first_violation=int(bad[0]) if bad.size else None, n_zero_error=int(zero.sum()),
        median_ratio=float(np.median(nz)) if nz.size else float("nan"),
        max_ratio=float(nz.max()) if nz.size else float("nan"),
        min_ratio=float(nz.min()) if nz.size else float("nan"))
