"""Thin-plate radial basis functions: EDMD's dictionary ``z = [x; pi_1(x) .. pi_K(x)]``."""

from __future__ import annotations

import numpy as np

from koopman_uq.exceptions import ConfigError, DataError, DimensionError, NotFittedError

KERNELS = ("r2logr", "rlogr")
DOMAINS = ("unit", "data")
_TINY = np.finfo(float).tiny
_BLOCK_ROWS = 4096  # rows lifted per block: keeps the temporaries in cache


def thin_plate(r2: np.ndarray, kernel: str = "r2logr") -> np.ndarray:
    """Thin-plate function of the *squared* distance ``r2 >= 0`` (any shape), with value 0 at r = 0.

    kernel="r2logr": ``r^2 log r = 0.5 r2 log r2`` (the canonical thin plate, Korda & Mezic);
    kernel="rlogr":  ``r log r = 0.5 sqrt(r2) log r2`` (as printed in the paper).
    """
    r2 = np.asarray(r2, dtype=float)
    out = np.log(r2, out=np.zeros_like(r2), where=r2 > 0)  # log only where r > 0: the value at 0 is 0
    if kernel == "r2logr":
        out *= r2
    elif kernel == "rlogr":
        out *= np.sqrt(r2)
    else:
        raise ConfigError(f"unknown thin-plate kernel {kernel!r}; choose one of {KERNELS}")
    out *= 0.5
    return out


class RBFLift:
    """The lifting ``x -> [x; pi_1(x) .. pi_K(x)]`` with thin-plate RBFs ``pi_i(x) = phi(||x - c_i||)``.

    Parameters
    ----------
    n_centers : int
        K, the number of RBFs (the paper: 100, giving N = n + K = 102 for n = 2).
    kernel : {"r2logr", "rlogr"}
        ``r^2 log r`` (default, canonical) or ``r log r`` (the paper's formula).
    domain : {"unit", "data"} or (low, high)
        Where the centers are drawn uniformly: "unit" is ``[-1, 1]^n`` (the paper's choice, default;
        suits data scaled to about that box), "data" the bounding box of the states passed to `fit`
        (for user data in other units), or explicit bounds (arrays of shape (n,)).
    include_state : bool
        Put ``x`` itself first in the lifting (default, as in the paper; then ``C = [I 0]`` decodes it).
    centers : array (K, n), optional
        Use these centers instead of random ones (``n_centers``, ``domain`` are then ignored).
    random_state : int
        Seed of ``numpy.random.default_rng`` for the centers.

    Learned attributes: ``centers_ (K, n)``, ``n_features_in_`` (n), ``n_output_`` (N),
    ``low_``, ``high_`` (the box the centers were drawn from; None for given centers).
    """

    def __init__(self, n_centers: int = 100, kernel: str = "r2logr", domain="unit",
                 include_state: bool = True, centers=None, random_state: int = 0):
        self.n_centers = n_centers
        self.kernel = kernel
        self.domain = domain
        self.include_state = include_state
        self.centers = centers
        self.random_state = random_state

    def fit(self, x: np.ndarray) -> RBFLift:
        """Draw the centers. ``x`` is any array of states ``(..., n)`` (only n and, for
        domain="data", the bounding box are used). Returns self."""
        if self.kernel not in KERNELS:
            raise ConfigError(f"unknown thin-plate kernel {self.kernel!r}; choose one of {KERNELS}")
        x = np.asarray(x, dtype=float)
        if x.ndim < 1 or x.shape[-1] < 1:
            raise DimensionError(f"x must be states of shape (..., n), got shape {x.shape}")
        n = x.shape[-1]
        if self.centers is not None:
            centers = np.array(self.centers, dtype=float)
            if centers.ndim != 2 or centers.shape[1] != n or centers.shape[0] < 1:
                raise DimensionError(f"centers must have shape (K, {n}), got {centers.shape}")
            if not np.all(np.isfinite(centers)):
                raise DataError("centers contain NaN or Inf")
            low = high = None
        else:
            K = self.n_centers
            if isinstance(K, bool) or not isinstance(K, int | np.integer) or K < 1:
                raise ConfigError(f"n_centers must be a positive integer, got {K!r}")
            low, high = self._domain_bounds(x, n)
            rng = np.random.default_rng(self.random_state)
            centers = low + (high - low) * rng.uniform(0.0, 1.0, size=(int(K), n))
        centers.setflags(write=False)
        self.centers_ = centers
        self.low_, self.high_ = low, high
        self.n_features_in_ = n
        self.n_output_ = (n if self.include_state else 0) + centers.shape[0]
        return self

    def _domain_bounds(self, x: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
        if isinstance(self.domain, str):
            if self.domain == "unit":
                return -np.ones(n), np.ones(n)
            if self.domain == "data":
                flat = x.reshape(-1, n)
                if flat.shape[0] == 0 or not np.all(np.isfinite(flat)):
                    raise DataError("domain='data' needs finite states to take their bounding box")
                return flat.min(axis=0), flat.max(axis=0)
            raise ConfigError(f"unknown center domain {self.domain!r}; choose one of {DOMAINS} "
                              "or give (low, high) bounds")
        try:
            low, high = (np.broadcast_to(np.asarray(b, dtype=float), (n,)).copy() for b in self.domain)
        except (TypeError, ValueError):
            raise ConfigError(f"domain must be 'unit', 'data' or (low, high) with arrays of shape ({n},), "
                              f"got {self.domain!r}") from None
        if not (np.all(np.isfinite(low)) and np.all(np.isfinite(high)) and np.all(low <= high)):
            raise ConfigError(f"domain bounds need finite low <= high, got low={low}, high={high}")
        return low, high

    def transform(self, x: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """Lifted states ``(..., N)`` of states ``(..., n)``; each state is lifted once.

        ``out``, optional: a float64 array ``(M, N)`` (M = number of states; any strides, e.g. a
        column block of a larger C- or Fortran-ordered matrix) to write the result into; returned.
        """
        if not hasattr(self, "centers_"):
            raise NotFittedError("this RBFLift is not fitted yet; call fit() first")
        x = np.asarray(x, dtype=float)
        n = self.n_features_in_
        if x.ndim < 1 or x.shape[-1] != n:
            raise DimensionError(f"x must have shape (..., {n}), got {x.shape}")
        flat = x.reshape(-1, n)
        c = self.centers_
        K = c.shape[0]
        off = n if self.include_state else 0
        if out is None:
            out = np.empty((flat.shape[0], off + K))
            shaped = True
        else:
            if out.shape != (flat.shape[0], off + K) or out.dtype != np.float64:
                raise DimensionError(f"out must be a float64 array of shape {(flat.shape[0], off + K)}, "
                                     f"got {out.dtype} {out.shape}")
            shaped = False
        if off:
            out[:, :n] = flat
        # the scratch block follows out's layout, so the in-place ufuncs below stream both alike
        tmp = np.empty((_BLOCK_ROWS, K), order="F" if out.strides[0] < out.strides[1] else "C")
        for start in range(0, flat.shape[0], _BLOCK_ROWS):
            xb = flat[start:start + _BLOCK_ROWS]
            r2 = out[start:start + xb.shape[0], off:]
            t = tmp[: xb.shape[0]]
            # exact squared distances (differences, not |x|^2 + |c|^2 - 2 x.c, which cancels near r = 0)
            np.subtract(xb[:, :1], c[:, 0], out=r2)
            r2 *= r2
            for j in range(1, n):
                np.subtract(xb[:, j:j + 1], c[:, j], out=t)
                t *= t
                r2 += t
            # phi in place: r2 log r2 / 2 (or sqrt(r2) log r2 / 2), one log per entry, 0 at r = 0
            # log(max(r2, tiny)) is finite, so r2 * log(...) is exactly 0 at r2 = 0 (no mask needed)
            np.maximum(r2, _TINY, out=t)
            np.log(t, out=t)
            if self.kernel == "r2logr":
                r2 *= t
            else:
                np.sqrt(r2, out=r2)
                r2 *= t
            r2 *= 0.5
        return out.reshape(x.shape[:-1] + (off + K,)) if shaped else out

    def fit_transform(self, x: np.ndarray) -> np.ndarray:
        return self.fit(x).transform(x)

    def get_params(self) -> dict:
        """The constructor arguments (JSON-able except explicit centers/bounds arrays)."""
        return {"n_centers": self.n_centers, "kernel": self.kernel, "domain": self.domain,
                "include_state": self.include_state, "centers": self.centers,
                "random_state": self.random_state}
