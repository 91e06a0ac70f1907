"""Axis-aligned boxes ``{x : |x - c| <= h}`` (the paper's residual set W is one)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from koopman_uq.exceptions import DataError
from koopman_uq.sets._base import AbstractSet, as_matrix, as_vector, directions, points


@dataclass(frozen=True)
class Box(AbstractSet):
    """The box with ``center (n,)`` and non-negative ``half_widths (n,)``."""

    center: np.ndarray
    half_widths: np.ndarray

    def __post_init__(self) -> None:
        c = as_vector(self.center, "center")
        h = as_vector(self.half_widths, "half_widths", c.shape[0])
        if np.any(h < 0):
            raise DataError(f"half_widths must be >= 0, got min {h.min():.3g}")
        object.__setattr__(self, "center", c)
        object.__setattr__(self, "half_widths", h)

    @classmethod
    def from_bounds(cls, lower, upper) -> Box:
        lo, hi = np.asarray(lower, dtype=float), np.asarray(upper, dtype=float)
        if np.any(hi < lo):
            raise DataError("upper bounds must be >= lower bounds in every coordinate")
        return cls((lo + hi) / 2, (hi - lo) / 2)

    @property
    def dim(self) -> int:
        return self.center.shape[0]

    @property
    def lower(self) -> np.ndarray:
        return self.center - self.half_widths

    @property
    def upper(self) -> np.ndarray:
        return self.center + self.half_widths

    def support(self, d):
        D, single = directions(d, self.dim)
        h = D @ self.center + np.abs(D) @ self.half_widths
        return float(h[0]) if single else h

    def linear_map(self, M):
        """Exact image, a Zonotope with generators ``M diag(h)``."""
        from koopman_uq.sets.zonotope import Zonotope

        M = as_matrix(M, "M")
        return Zonotope(M @ self.center, M * self.half_widths)

    def minkowski_sum(self, other: AbstractSet) -> AbstractSet:
        self._check_dim(other)
        if isinstance(other, Box):
            return Box(self.center + other.center, self.half_widths + other.half_widths)
        from koopman_uq.sets.zonotope import Zonotope

        if isinstance(other, Zonotope):
            return self.as_zonotope().minkowski_sum(other)
        return super().minkowski_sum(other)

    def as_zonotope(self):
        from koopman_uq.sets.zonotope import Zonotope

        return Zonotope(self.center, np.diag(self.half_widths))

    def box_hull(self) -> Box:
        return self

    def contains(self, p, tol: float = 1e-9):
        P, single = points(p, self.dim)
        inside = np.all(np.abs(P - self.center) <= self.half_widths + tol, axis=1)
        return bool(inside[0]) if single else inside

    def norm2_upper(self) -> float:
        """Exact: the farthest corner, ``|| |c| + h ||_2``."""
        return float(np.linalg.norm(np.abs(self.center) + self.half_widths))

    def norm2_lower(self) -> float:
        """Exact (the farthest corner is a point of the box)."""
        return self.norm2_upper()

    def scale(self, factor: float) -> Box:
        """``factor * S`` for ``factor >= 0``."""
        return Box(factor * self.center, factor * self.half_widths)
