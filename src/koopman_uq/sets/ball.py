"""Euclidean balls and ellipsoids (images of balls under linear maps)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from koopman_uq.exceptions import DataError, DimensionError
from koopman_uq.sets._base import AbstractSet, as_matrix, as_vector, directions, points
from koopman_uq.sets.box import Box


@dataclass(frozen=True)
class Ellipsoid(AbstractSet):
    """``{c + L v : ||v||_2 <= 1}`` with ``center (n,)`` and ``shape (n, k)`` (possibly degenerate)."""

    center: np.ndarray
    shape: np.ndarray

    def __post_init__(self) -> None:
        c = as_vector(self.center, "center")
        object.__setattr__(self, "center", c)
        object.__setattr__(self, "shape", as_matrix(self.shape, "shape", c.shape[0]))

    @property
    def dim(self) -> int:
        return self.center.shape[0]

    def support(self, d):
        """``h(d) = c . d + ||L^T d||_2``."""
        D, single = directions(d, self.dim)
        h = D @ self.center + np.linalg.norm(D @ self.shape, axis=1)
        return float(h[0]) if single else h

    def linear_map(self, M) -> Ellipsoid:
        M = as_matrix(M, "M")
        if M.shape[1] != self.dim:
            raise DimensionError(f"M must have {self.dim} columns, got {M.shape}")
        return Ellipsoid(M @ self.center, M @ self.shape)

    def box_hull(self) -> Box:
        return Box(self.center, np.linalg.norm(self.shape, axis=1))

    def contains(self, p, tol: float = 1e-9):
        """Minimum-norm ``v`` with ``L v = x - c`` (least squares); inside iff it solves the system
        and ``||v|| <= 1``."""
        P, single = points(p, self.dim)
        R = (P - self.center).T
        V, *_ = np.linalg.lstsq(self.shape, R, rcond=None)
        ok = (np.linalg.norm(V, axis=0) <= 1 + tol) & np.all(np.abs(self.shape @ V - R) <= tol, axis=0)
        return bool(ok[0]) if single else ok

    def norm2_upper(self) -> float:
        """``||c|| + ||L||_2`` (exact when c = 0)."""
        return float(np.linalg.norm(self.center) + np.linalg.norm(self.shape, 2))

    def norm2_lower(self) -> float:
        """Largest norm of the points ``c +- L v1`` (v1 the top right singular vector) and of the
        maximiser of ``c . x`` (exact when c = 0)."""
        if self.shape.size == 0:
            return float(np.linalg.norm(self.center))
        v1 = np.linalg.svd(self.shape)[2][0]
        cand = [self.center + self.shape @ v1, self.center - self.shape @ v1]
        g = self.shape.T @ self.center
        if np.linalg.norm(g) > 0:
            cand.append(self.center + self.shape @ (g / np.linalg.norm(g)))
        return float(max(np.linalg.norm(p) for p in cand))


@dataclass(frozen=True)
class Ball(AbstractSet):
    """The Euclidean ball with ``center (n,)`` and ``radius >= 0``."""

    center: np.ndarray
    radius: float

    def __post_init__(self) -> None:
        c = as_vector(self.center, "center")
        r = float(self.radius)
        if not (np.isfinite(r) and r >= 0):
            raise DataError(f"radius must be finite and >= 0, got {self.radius!r}")
        object.__setattr__(self, "center", c)
        object.__setattr__(self, "radius", r)

    @property
    def dim(self) -> int:
        return self.center.shape[0]

    def as_ellipsoid(self) -> Ellipsoid:
        return Ellipsoid(self.center, self.radius * np.eye(self.dim))

    def support(self, d):
        D, single = directions(d, self.dim)
        h = D @ self.center + self.radius * np.linalg.norm(D, axis=1)
        return float(h[0]) if single else h

    def linear_map(self, M) -> Ellipsoid:
        """Exact image, an Ellipsoid with shape ``r M``."""
        return self.as_ellipsoid().linear_map(M)

    def minkowski_sum(self, other: AbstractSet) -> AbstractSet:
        self._check_dim(other)
        if isinstance(other, Ball):
            return Ball(self.center + other.center, self.radius + other.radius)
        return super().minkowski_sum(other)

    def box_hull(self) -> Box:
        return Box(self.center, np.full(self.dim, self.radius))

    def contains(self, p, tol: float = 1e-9):
        P, single = points(p, self.dim)
        ok = np.linalg.norm(P - self.center, axis=1) <= self.radius + tol
        return bool(ok[0]) if single else ok

    def norm2_upper(self) -> float:
        """Exact: ``||c|| + r``."""
        return float(np.linalg.norm(self.center) + self.radius)

    def norm2_lower(self) -> float:
        """Exact (attained at ``c + r c / ||c||``)."""
        return self.norm2_upper()
