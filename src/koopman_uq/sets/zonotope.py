"""Zonotopes ``{c + G xi : ||xi||_inf <= 1}`` and streamed sums of matrix powers of them."""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
from scipy.optimize import linprog

from koopman_uq.exceptions import CertificationError, ConfigError, DimensionError
from koopman_uq.sets._base import (
    AbstractSet,
    as_matrix,
    as_vector,
    directions,
    norm2_upper_planar,
    points,
    unit_directions,
)
from koopman_uq.sets.box import Box

# Up to this many generators the maximal 2-norm is found exactly by enumerating vertex signs.
EXACT_VERTEX_LIMIT = 14


@dataclass(frozen=True)
class Zonotope(AbstractSet):
    """The zonotope with ``center (n,)`` and ``generators (n, p)`` (one generator per column)."""

    center: np.ndarray
    generators: np.ndarray

    def __post_init__(self) -> None:
        c = as_vector(self.center, "center")
        G = np.asarray(self.generators, dtype=float)
        if G.ndim == 2 and G.shape[1] == 0:
            G = np.zeros((c.shape[0], 0))
        G = as_matrix(G, "generators", c.shape[0])
        object.__setattr__(self, "center", c)
        object.__setattr__(self, "generators", G)

    @property
    def dim(self) -> int:
        return self.center.shape[0]

    @property
    def n_generators(self) -> int:
        return self.generators.shape[1]

    def support(self, d):
        """``h(d) = c . d + ||G^T d||_1``."""
        D, single = directions(d, self.dim)
        h = D @ self.center + np.abs(D @ self.generators).sum(axis=1)
        return float(h[0]) if single else h

    def vertex(self, d) -> np.ndarray:
        """A maximiser of ``d . x`` over the set, ``(K, n)`` for ``d (K, n)``."""
        D, single = directions(d, self.dim)
        v = self.center + np.sign(D @ self.generators) @ self.generators.T
        return v[0] if single else v

    def linear_map(self, M) -> Zonotope:
        M = as_matrix(M, "M")
        if M.shape[1] != self.dim:
            raise DimensionError(f"M must have {self.dim} columns, got {M.shape}")
        return Zonotope(M @ self.center, M @ self.generators)

    def minkowski_sum(self, other: AbstractSet) -> AbstractSet:
        self._check_dim(other)
        if isinstance(other, Box):
            other = other.as_zonotope()
        if isinstance(other, Zonotope):
            return Zonotope(self.center + other.center, np.hstack([self.generators, other.generators]))
        return super().minkowski_sum(other)

    def box_hull(self) -> Box:
        return Box(self.center, np.abs(self.generators).sum(axis=1))

    def contains(self, p, tol: float = 1e-9):
        """Exact membership by a linear program per point: ``min ||xi||_inf s.t. G xi = x - c``."""
        P, single = points(p, self.dim)
        out = np.array([self._contains_one(x, tol) for x in P], dtype=bool)
        return bool(out[0]) if single else out

    def _contains_one(self, x: np.ndarray, tol: float) -> bool:
        G, r = self.generators, x - self.center
        n, q = G.shape
        if not self.box_hull().contains(x, tol):
            return False
        if q == 0:
            return bool(np.all(np.abs(r) <= tol))
        # variables (xi, t): min t s.t. -t <= xi <= t, G xi = r
        c = np.zeros(q + 1)
        c[-1] = 1.0
        eye = np.eye(q)
        A_ub = np.block([[eye, -np.ones((q, 1))], [-eye, -np.ones((q, 1))]])
        res = linprog(c, A_ub=A_ub, b_ub=np.zeros(2 * q), A_eq=np.hstack([G, np.zeros((n, 1))]), b_eq=r,
                      bounds=[(None, None)] * q + [(0, None)], method="highs")
        if res.status == 2:  # infeasible: r is outside the range of G
            return False
        if res.status != 0:
            raise CertificationError(f"containment LP failed ({res.message}); the zonotope may be too "
                                     "ill-conditioned for an exact test, use box_hull().contains")
        xi = np.clip(res.x[:q], -1, 1)
        # accept only when the clipped coefficients reproduce the point (to the LP's relative accuracy)
        slack = max(tol, 1e-9 * (1.0 + float(np.abs(r).max()) + float(np.abs(G).sum(axis=1).max())))
        return bool(res.x[-1] <= 1 + tol and np.all(np.abs(G @ xi - r) <= slack))

    def norm2_upper(self) -> float:
        """Sound upper bound on ``max ||x||_2``: exact for <= 14 generators or n <= 2 (up to
        0.001%), else the least of the box-hull corner, ``||c|| + sum_j ||g_j||`` and
        ``||c|| + sqrt(p) ||G||_2``."""
        if self.n_generators <= EXACT_VERTEX_LIMIT:
            return self._vertex_max()
        if self.dim <= 2:
            return self._planar_upper()
        return _zonotope_norm_upper(self.center, self.generators)

    def _planar_upper(self) -> float:
        if self.dim == 1:
            return float(abs(self.center[0]) + np.abs(self.generators).sum())
        return norm2_upper_planar(self.support)

    def reduce_order(self, max_generators: int) -> Zonotope:
        """An enclosing zonotope with at most ``max_generators`` (>= dim) generators (Girard 2005):
        the generators with the least ``||g||_1 - ||g||_inf`` are replaced by their box hull."""
        return Zonotope(self.center, reduce_generators(self.generators, max_generators))

    def norm2_lower(self, n_random: int = 64, n_ascent: int = 20, random_state: int = 0) -> float:
        """Lower bound ``max ||v||_2`` over vertices ``v`` found from the signed axes and random
        directions, each improved by ascent ``d <- v / ||v||`` (every ``v`` is in the set)."""
        if self.n_generators <= EXACT_VERTEX_LIMIT:
            return self._vertex_max()
        return _ascent_norm_lower(self, n_random, n_ascent, random_state,
                                  float(np.linalg.norm(self.center)))

    def _vertex_max(self) -> float:
        """Exact maximum of the (convex) norm over the vertices: all sign patterns."""
        q = self.n_generators
        if q == 0:
            return float(np.linalg.norm(self.center))
        signs = np.array(list(itertools.product((-1.0, 1.0), repeat=q)))
        V = self.center + signs @ self.generators.T
        return float(np.linalg.norm(V, axis=1).max())


def reduce_generators(G: np.ndarray, max_generators: int) -> np.ndarray:
    """Generators ``(..., n, q <= max_generators)`` of zonotopes that contain ``c + G [-1, 1]^p`` for any
    centre c (``G (..., n, p)``, a batch in the leading axes): the ``max_generators - n`` generators
    with the largest ``||g||_1 - ||g||_inf`` are kept, the rest summed into their box hull
    ``diag(sum |g|)`` (Girard 2005; the box of a set of generators contains their zonotope, so the
    result only ever enlarges the set)."""
    n, p = G.shape[-2:]
    q = int(max_generators)
    if q < n:
        raise ConfigError(f"max_generators must be >= the dimension {n}, got {q}")
    if p <= q:
        return G
    a = np.abs(G)
    order = np.argsort(a.sum(axis=-2) - a.max(axis=-2), axis=-1)
    rest, keep = order[..., :p - (q - n)], order[..., p - (q - n):]
    kept = np.take_along_axis(G, keep[..., None, :], axis=-1)
    boxed = np.take_along_axis(a, rest[..., None, :], axis=-1).sum(axis=-1)
    return np.concatenate([kept, boxed[..., :, None] * np.eye(n)], axis=-1)


def _ascent_norm_lower(zonotope, n_random: int, n_ascent: int, random_state: int, best: float) -> float:
    """Largest norm of vertices found from the signed axes and random directions, each improved by
    ascent ``d <- v / ||v||`` (every vertex lies in the set, so this is a lower bound)."""
    D = unit_directions(zonotope.dim, n_random, np.random.default_rng(random_state))
    for _ in range(n_ascent):
        V = zonotope.vertex(D)
        nv = np.linalg.norm(V, axis=1)
        best = max(best, float(nv.max()))
        keep = nv > 0
        if not np.any(keep):
            break
        D = V[keep] / nv[keep, None]
    return best


def _zonotope_norm_upper(center: np.ndarray, G: np.ndarray) -> float:
    c = float(np.linalg.norm(center))
    box = float(np.linalg.norm(np.abs(center) + np.abs(G).sum(axis=1)))
    cols = c + float(np.linalg.norm(G, axis=0).sum())
    spec = c + np.sqrt(G.shape[1]) * float(np.linalg.norm(G, 2)) if G.size else c
    return min(box, cols, spec)


def _spectral_upper(G: np.ndarray) -> float:
    """``||G||_2`` by SVD for small G, else the cheaper sound bound min(Frobenius, Holder)."""
    if G.shape[0] <= 40:
        return float(np.linalg.norm(G, 2))
    a = np.abs(G)
    return min(float(np.linalg.norm(G)), float(np.sqrt(a.sum(axis=0).max() * a.sum(axis=1).max())))


@dataclass(frozen=True)
class PowerSumZonotope(AbstractSet):
    """``scale * output @ ((+)_{i < n_terms} Phi^i W)`` for a Box or Zonotope ``W``, never materialised.

    ``Phi (N, N)``; ``output (q, N)`` (identity when None) maps the latent set into the space the
    set lives in. Support values, box hulls and norm bounds are computed by iterating powers of
    ``Phi``, so memory stays ``O(N^2)`` however many terms there are. Floating-point rounding in
    the powers is not bounded (relative error about ``n_terms * N * 1e-16``).
    """

    Phi: np.ndarray
    W: AbstractSet
    n_terms: int
    scale: float = 1.0
    output: np.ndarray | None = None

    def __post_init__(self) -> None:
        Phi = as_matrix(self.Phi, "Phi")
        if Phi.shape[0] != Phi.shape[1]:
            raise DimensionError(f"Phi must be square, got {Phi.shape}")
        if isinstance(self.W, Box):
            object.__setattr__(self, "W", self.W.as_zonotope())
        if not isinstance(self.W, Zonotope) or self.W.dim != Phi.shape[0]:
            raise DimensionError(f"W must be a Box or Zonotope in R^{Phi.shape[0]}")
        if int(self.n_terms) != self.n_terms or self.n_terms < 0:
            raise ConfigError(f"n_terms must be a non-negative integer, got {self.n_terms!r}")
        if not (np.isfinite(self.scale) and self.scale >= 0):
            raise ConfigError(f"scale must be finite and >= 0, got {self.scale!r}")
        if self.output is not None:
            out = as_matrix(self.output, "output")
            if out.shape[1] != Phi.shape[0]:
                raise DimensionError(f"output must have {Phi.shape[0]} columns, got {out.shape}")
            object.__setattr__(self, "output", out)
        object.__setattr__(self, "Phi", Phi)
        object.__setattr__(self, "n_terms", int(self.n_terms))
        object.__setattr__(self, "scale", float(self.scale))

    @property
    def dim(self) -> int:
        return self.Phi.shape[0] if self.output is None else self.output.shape[0]

    def _blocks(self):
        """Yield ``(output Phi^i c, output Phi^i G)`` for i < n_terms (unscaled)."""
        c, G = self.W.center, self.W.generators
        P = np.eye(self.Phi.shape[0])
        for _ in range(self.n_terms):
            OP = P if self.output is None else self.output @ P
            yield OP @ c, OP @ G
            P = self.Phi @ P

    def support(self, d):
        D, single = directions(d, self.dim)
        h = np.zeros(D.shape[0])
        for c_i, G_i in self._blocks():
            h += D @ c_i + np.abs(D @ G_i).sum(axis=1)
        h *= self.scale
        return float(h[0]) if single else h

    def vertex(self, d) -> np.ndarray:
        D, single = directions(d, self.dim)
        v = np.zeros_like(D)
        for c_i, G_i in self._blocks():
            v += c_i + np.sign(D @ G_i) @ G_i.T
        v *= self.scale
        return v[0] if single else v

    def linear_map(self, M) -> PowerSumZonotope:
        M = as_matrix(M, "M")
        if M.shape[1] != self.dim:
            raise DimensionError(f"M must have {self.dim} columns, got {M.shape}")
        out = M if self.output is None else M @ self.output
        return PowerSumZonotope(self.Phi, self.W, self.n_terms, self.scale, out)

    def box_hull(self) -> Box:
        c = np.zeros(self.dim)
        h = np.zeros(self.dim)
        for c_i, G_i in self._blocks():
            c += c_i
            h += np.abs(G_i).sum(axis=1)
        return Box(self.scale * c, self.scale * h)

    def materialize(self, max_generators: int = 5000) -> Zonotope:
        """The explicit Zonotope (only for small sets; raises ConfigError above ``max_generators``)."""
        q = self.n_terms * self.W.n_generators
        if q > max_generators:
            raise ConfigError(f"{q} generators exceed max_generators={max_generators}; use the "
                              "streamed support/box_hull/norm bounds instead")
        c = np.zeros(self.dim)
        blocks = []
        for c_i, G_i in self._blocks():
            c += c_i
            blocks.append(G_i)
        G = np.hstack(blocks) if blocks else np.zeros((self.dim, 0))
        return Zonotope(self.scale * c, self.scale * G)

    def contains(self, p, tol: float = 1e-9):
        """Exact membership by LP on the materialised zonotope (small sets only)."""
        return self.materialize().contains(p, tol)

    def norm2_upper(self) -> float:
        """Least of: box-hull corner, and ``||c|| + sum_i b_i`` with ``b_i`` the lesser of the
        generator-column-norm sum and ``sqrt(p)`` times an upper bound on ``||G_i||_2`` of block i;
        in the plane, support sampling (within 0.001%)."""
        if self.dim == 2:
            return norm2_upper_planar(self.support)
        c = np.zeros(self.dim)
        h = np.zeros(self.dim)
        blocks = 0.0
        for c_i, G_i in self._blocks():
            c += c_i
            h += np.abs(G_i).sum(axis=1)
            blocks += min(float(np.linalg.norm(G_i, axis=0).sum()),
                          np.sqrt(G_i.shape[1]) * _spectral_upper(G_i))
        box = float(np.linalg.norm(np.abs(c) + h))
        return self.scale * min(box, float(np.linalg.norm(c)) + blocks)

    def norm2_lower(self, n_random: int = 32, n_ascent: int = 3, random_state: int = 0) -> float:
        """Largest norm of streamed vertices (signed axes + random directions, ascent steps)."""
        return _ascent_norm_lower(self, n_random, max(1, n_ascent), random_state, 0.0)
