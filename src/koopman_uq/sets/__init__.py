"""Convex sets for uncertainty quantification: boxes, zonotopes, balls, ellipsoids, and lazy sums.

All are immutable. Common interface: ``dim``, ``support(d)`` (vectorised over ``(K, n)``
directions), ``linear_map(M)``, ``minkowski_sum(other)`` (or ``+``), ``box_hull()``,
``contains(points)``, and sound ``norm2_upper()`` / attained ``norm2_lower()`` bounds on
``max ||x||_2`` over the set. `PowerSumZonotope` represents ``(+)_{i<k} Phi^i W`` by streaming
matrix powers instead of storing its ``k * p`` generators.
"""

from koopman_uq.sets._base import AbstractSet
from koopman_uq.sets.ball import Ball, Ellipsoid
from koopman_uq.sets.box import Box
from koopman_uq.sets.sum import MinkowskiSum
from koopman_uq.sets.zonotope import PowerSumZonotope, Zonotope

__all__ = ["AbstractSet", "Ball", "Box", "Ellipsoid", "MinkowskiSum", "PowerSumZonotope", "Zonotope"]
