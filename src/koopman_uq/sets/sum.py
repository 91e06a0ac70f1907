"""Lazy Minkowski sums of sets that have no closed-form sum (e.g. a ball plus a zonotope)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from koopman_uq.exceptions import DimensionError
from koopman_uq.sets._base import AbstractSet, directions, norm2_upper_planar, unit_directions
from koopman_uq.sets.box import Box


@dataclass(frozen=True)
class MinkowskiSum(AbstractSet):
    """``S_1 (+) ... (+) S_m``, kept as its terms: supports and box hulls add exactly."""

    terms: tuple[AbstractSet, ...]

    def __post_init__(self) -> None:
        terms = []
        for t in self.terms:  # flatten nested sums
            terms.extend(t.terms if isinstance(t, MinkowskiSum) else (t,))
        if not terms:
            raise DimensionError("a Minkowski sum needs at least one term")
        if len({t.dim for t in terms}) != 1:
            raise DimensionError(f"terms live in different dimensions {[t.dim for t in terms]}")
        object.__setattr__(self, "terms", tuple(terms))

    @property
    def dim(self) -> int:
        return self.terms[0].dim

    def support(self, d):
        D, single = directions(d, self.dim)
        h = sum(np.atleast_1d(t.support(D)) for t in self.terms)
        return float(h[0]) if single else h

    def linear_map(self, M) -> MinkowskiSum:
        return MinkowskiSum(tuple(t.linear_map(M) for t in self.terms))

    def minkowski_sum(self, other: AbstractSet) -> MinkowskiSum:
        self._check_dim(other)
        return MinkowskiSum(self.terms + (other,))

    def box_hull(self) -> Box:
        hulls = [t.box_hull() for t in self.terms]
        return Box(sum(b.center for b in hulls), sum(b.half_widths for b in hulls))

    def contains(self, p, tol: float = 1e-9):
        raise NotImplementedError("exact membership in a lazy Minkowski sum is not implemented; "
                                  "use box_hull().contains or compare support values")

    def norm2_upper(self) -> float:
        """Least of the sum of the terms' bounds and the box-hull corner (planar: support sampling)."""
        if self.dim == 2:
            return norm2_upper_planar(self.support)
        return min(sum(t.norm2_upper() for t in self.terms), self.box_hull().norm2_upper())

    def norm2_lower(self, n_random: int = 64, random_state: int = 0) -> float:
        """``max_d h(d)`` over sampled unit directions (each value is attained by a point)."""
        D = unit_directions(self.dim, n_random, np.random.default_rng(random_state))
        return float(max(0.0, float(np.max(self.support(D)))))
