"""Shared behaviour of the convex sets: validation helpers and the abstract interface.

Every set is an immutable record in ``R^n``. ``support(d)`` is the support function
``h(d) = max_{x in S} d . x``, vectorised over directions ``d`` of shape ``(n,)`` or ``(K, n)``.
"""

from __future__ import annotations

import abc

import numpy as np

from koopman_uq.exceptions import DataError, DimensionError


def as_vector(value, name: str, n: int | None = None) -> np.ndarray:
    """A finite float vector, read-only; ``n`` fixes its length."""
    return _finite_array(value, name, 1, n, f"({n},)" if n is not None else "(n,)")


def as_matrix(value, name: str, rows: int | None = None) -> np.ndarray:
    """A finite float matrix, read-only; ``rows`` fixes its first dimension."""
    return _finite_array(value, name, 2, rows, f"({rows}, p)" if rows is not None else "(n, p)")


def _finite_array(value, name: str, ndim: int, lead: int | None, want: str) -> np.ndarray:
    arr = np.array(value, dtype=float)
    if arr.ndim != ndim or (lead is not None and arr.shape[0] != lead):
        raise DimensionError(f"{name} must have shape {want}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise DataError(f"{name} contains NaN or Inf; every entry must be finite")
    arr.setflags(write=False)
    return arr


def directions(d, n: int) -> tuple[np.ndarray, bool]:
    """Directions as ``(K, n)`` and whether a single ``(n,)`` direction was given."""
    arr = np.asarray(d, dtype=float)
    single = arr.ndim == 1
    arr = np.atleast_2d(arr)
    if arr.ndim != 2 or arr.shape[1] != n:
        raise DimensionError(f"directions must have shape ({n},) or (K, {n}), got {np.shape(d)}")
    return arr, single


def points(p, n: int) -> tuple[np.ndarray, bool]:
    """Points as ``(K, n)`` and whether a single ``(n,)`` point was given."""
    arr, single = directions(p, n)
    return arr, single


def unit_directions(n: int, n_random: int, rng: np.random.Generator) -> np.ndarray:
    """The ``2n`` signed axes plus ``n_random`` random unit directions, ``(2n + n_random, n)``."""
    eye = np.eye(n)
    rand = rng.normal(size=(n_random, n))
    rand /= np.linalg.norm(rand, axis=1, keepdims=True)
    return np.vstack([eye, -eye, rand])


def norm2_upper_planar(support, n_dirs: int = 720) -> float:
    """Sound upper bound on ``max ||x||_2`` over a planar set from its support function.

    With ``K`` equally spaced unit directions, every unit ``d`` is a non-negative combination
    ``a d_i + b d_{i+1}`` with ``a + b <= 1 / cos(pi / K)``; sublinearity of ``h`` gives
    ``max_{||d||=1} h(d) <= max(0, max_i h(d_i)) / cos(pi / K)``.
    """
    ang = np.arange(n_dirs) * (2 * np.pi / n_dirs)
    d = np.stack([np.cos(ang), np.sin(ang)], axis=1)
    return float(max(0.0, float(np.max(support(d)))) / np.cos(np.pi / n_dirs))


class AbstractSet(abc.ABC):
    """Interface of every set: support, linear map, Minkowski sum, box hull, containment, norms."""

    @property
    @abc.abstractmethod
    def dim(self) -> int:
        """The ambient dimension n."""

    @abc.abstractmethod
    def support(self, d):
        """Support function at ``d (n,)`` (float) or ``(K, n)`` (array ``(K,)``)."""

    @abc.abstractmethod
    def linear_map(self, M) -> AbstractSet:
        """The exact image ``{M x : x in S}`` for ``M (p, n)``."""

    @abc.abstractmethod
    def box_hull(self):
        """The smallest axis-aligned Box containing the set."""

    @abc.abstractmethod
    def contains(self, p, tol: float = 1e-9):
        """Whether each point ``(n,)`` or ``(K, n)`` lies in the set (``tol``: absolute slack)."""

    @abc.abstractmethod
    def norm2_upper(self) -> float:
        """A sound upper bound on ``max_{x in S} ||x||_2``."""

    @abc.abstractmethod
    def norm2_lower(self) -> float:
        """A lower bound on ``max_{x in S} ||x||_2``, attained by a point of the set."""

    def minkowski_sum(self, other: AbstractSet) -> AbstractSet:
        """``{a + b}``: exact. Sums with no closed form stay lazy (`MinkowskiSum`)."""
        from koopman_uq.sets.sum import MinkowskiSum

        return MinkowskiSum((self, other))

    def __add__(self, other):
        if isinstance(other, AbstractSet):
            return self.minkowski_sum(other)
        return NotImplemented

    def _check_dim(self, other: AbstractSet) -> None:
        if other.dim != self.dim:
            raise DimensionError(f"cannot add a set in R^{other.dim} to one in R^{self.dim}")
