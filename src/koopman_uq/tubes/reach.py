"""Data-driven reachability tube of the TRUE state (any state dimension).

The state space is cut into a grid of boxes ("cells"). In every cell with enough training pairs a
local one-step model ``x+ ~ f_c(x, u) = Theta_c^T phi(x, u)``, ``phi = [x, u, x (x) u, u^2, 1]``, is fit by
least squares; for a known input it is affine in x. A sparse cell (fewer than ``pool_points`` pairs)
takes its model and residuals from the pairs in the cell grown by up to one cell on each side. The
training residuals ``r = x+ - f_c(x, u)`` span a convex hull ``H_c``; the assumption set is
``W_c = H_c (+) margin * diag(spread_c) [-1, 1]^n`` (Minkowski sum with a box whose half-widths are
``margin`` times the per-coordinate range of the residuals), held as vertices and facets.

Assumption (checked exactly by `ReachTube.check_assumption`): whenever the true state ``x_k`` lies in
cell c (half-open cells), the true residual ``x_{k+1} - f_c(x_k, u_k)`` lies in ``W_c``; and the initial
state is the given ``x0``. Under it the true state lies in the reach set
``X_{k+1} = U_c [f_c(X_k n cell_c, u_k) (+) W_c]``, propagated as one convex polytope (vertex list)
per cell: each cell's piece is mapped (exact for an affine map), summed with ``W_c`` (exact), clipped
to every cell it touches (exact), and the clipped parts landing in one cell are replaced by their
convex hull (an over-approximation, the only one). The radius is the farthest vertex of the reach
set from the prediction ``x_hat_k`` (exact for a union of polytopes). Once the reach set touches a
cell without a model (outside the data), the radius is infinite.

The margins are chosen on held-out data (the ``calibration`` set passed to ``fit``; never the test):
per cell, the smallest margin with a clean check on the held-out pairs in the cell, times a safety
factor, and at least a common base. A cell with fewer than ``validate_points`` held-out pairs is
validated on the held-out pairs of the cell grown by one cell on every side (under its own model), and
left unmodelled when even those are too few: an unvalidated cell never carries a model. Held-out data
should exercise the inputs the tube will see. Measured on the paper's data (EDMD seed 0, cell 0.1,
calibration 1000 fresh trajectories with square-wave and random inputs, seed 2024):

====================================  ==========  =======  ==========================================
margins                               test r(7s)  horizon  violations: 50 / 200 / 1000 / 2000 traj.
====================================  ==========  =======  ==========================================
200 cal., validate_points 0, safety 2   0.43        7 s      12 / 10 / 102 / -
1000 cal., validate_points 20, 1.5    0.72        7 s      0 / 0 / 0 / 19
1000 cal., 20, safety 1.75            0.87        4.8 s    0 / 0 / 0 / 15
1000 cal., 20, 1.5, grown 1/4 cell    0.99 (2 s)  2.1 s    0 / 0 / 0 / 0
====================================  ==========  =======  ==========================================

(35k, 140k, 700k and 1.4M checked steps; seeds 12345, 777, 4242, 99; "grown 1/4 cell":
``validate_grow=0.25``.) The default is the second row. Its 19 violations on the 2000 trajectories
lie in one cell at the edge of the data (x1 ~ 1.1), on two of them, where the true state passes a
corner that no training or calibration pair reached. The check reports them; validating every cell on
its grown neighbourhood removes them but costs the horizon.
"""

from __future__ import annotations

import functools
import hashlib
import itertools
import logging
import math
import time

import numpy as np
from scipy.spatial import ConvexHull, QhullError

from koopman_uq.exceptions import ConfigError, DataError, DimensionError, NotFittedError
from koopman_uq.tubes._common import AssumptionCheck, PropagationCache, cached_fit
from koopman_uq.tubes.base import SOUND, AbstractModelFreeTube, TubeRadius

logger = logging.getLogger(__name__)
# In 3+ states the vertex lists of the pieces grow with every Minkowski sum and every clip to a cell:
# the propagation stops (radius infinite from there) once it has hulled this many candidate vertices in
# all (measured: a 3-state reactor's 700-step reference trajectory kept certify busy for over 12 minutes
# without it; counting the sums only, a 3-state food chain's spent 108 s in the clips' hulls)
_MAX_HULL_POINTS = 5_000_000

_LEAVES = "the reach set leaves the modelled cells"
_COST = (f"the reach set's vertex lists passed the cost limit ({_MAX_HULL_POINTS:,} candidate vertices "
         "hulled; 3+ states)")

_CACHE = PropagationCache(200_000)  # steps in all (a step holds ~30 vertices: ~100 MB at most)
_MARGIN_GRID = np.concatenate([[0.0], np.geomspace(1e-3, 1e3, 61)])


def _assumption(margin: float) -> str:
    return ("the initial state is x0, and whenever the true state x_k lies in a grid cell c the true "
            "one-step residual x_{k+1} - f_c(x_k, u_k) of that cell's affine model lies in the cell's "
            "training-residual hull plus a box of m_c x the residuals' per-coordinate range (m_c >= "
            f"{margin:.4g}: the cell's margin)")


class _Roll:
    def __init__(self, x):
        self.x = x


def reanchor_segments(n_steps: int, every: int) -> list[tuple[int, int]]:
    """Steps ``[(a, b), ...]`` between measurements every ``every`` steps: the state is measured at
    each ``a`` and the prediction and the tube run from there to ``b``."""
    return [(a, min(a + every, n_steps)) for a in range(0, n_steps, every)]


def piecewise_prediction(model, x_true: np.ndarray, u: np.ndarray, every: int) -> np.ndarray:
    """Predictions restarted from the measured state every ``every`` steps, ``(T+1, n)``."""
    T = u.shape[0]
    out = np.empty((T + 1, x_true.shape[1]))
    for a, b in reanchor_segments(T, every):
        out[a:b + 1] = model.predict(x_true[a], u[a:b]).x
    return out


def features(x: np.ndarray, u: np.ndarray, x_degree: int = 1, u_degree: int = 2,
             x_quadratic: bool = False, xu_quadratic: bool = False) -> np.ndarray:
    """``phi(x, u) = [x, x (x) u, .., x (x) u^dx, u, .., u^du, 1]`` (powers elementwise per input),
    affine in x for a fixed u; with ``x_quadratic`` followed by the products ``x_i x_j`` (i <= j, in
    the order of ``numpy.triu_indices(n)``), and with ``xu_quadratic`` too by their products with every
    input, ``x_i x_j u_k`` (column ``pair * m + k``). ``x (P, n)``, ``u (P, m)``; returns
    ``(P, n (1 + m dx) + m du + 1 [+ n (n + 1) / 2 [x (1 + m)]])``."""
    P, n, m = x.shape[0], x.shape[1], u.shape[1]
    cols = [x]
    for j in range(1, int(x_degree) + 1):  # sizes spelled out: P may be 0 (no pair in a leaf)
        cols.append((x[:, :, None] * (u**j)[:, None, :]).reshape(P, n * m))
    for j in range(1, int(u_degree) + 1):
        cols.append(u**j)
    cols.append(np.ones((P, 1)))
    if x_quadratic:
        i, j = _upper_pairs(n)
        xx = x[:, i] * x[:, j]
        cols.append(xx)
        if xu_quadratic:
            cols.append((xx[:, :, None] * u[:, None, :]).reshape(P, xx.shape[1] * m))
    return np.concatenate(cols, axis=1)


@functools.cache
def _upper_pairs(n: int) -> tuple[np.ndarray, np.ndarray]:
    """``numpy.triu_indices(n)``, once per n (`features` is called per leaf, tens of thousands of times
    in a fit)."""
    i, j = np.triu_indices(n)
    i.setflags(write=False)
    j.setflags(write=False)
    return i, j


def _prune(P: np.ndarray) -> np.ndarray:
    """Vertices of conv(P). A failed hull (flat set) keeps all points: the same set, just more rows."""
    n = P.shape[1]
    if n == 1:
        return np.array([[P.min()], [P.max()]])
    if P.shape[0] <= n + 1:
        return P
    try:
        return P[ConvexHull(P).vertices]
    except (QhullError, ValueError):
        return np.unique(P, axis=0)


def _clip(P: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray | None, int]:
    """conv(P) intersected with the box [lo, hi], as a vertex list (exact), or None if empty; and the
    number of candidate vertices hulled on the way (the cost; inf, with None, where one half-space's
    crossings would pass `_MAX_HULL_POINTS` on their own).

    For a half-space: conv(P) n H = conv(inside points, crossings of every segment inside-outside);
    every edge is such a segment, so no adjacency is needed.
    """
    n = P.shape[1]
    hulled = 0
    for j in range(n):
        for bound, sign in ((hi[j], 1.0), (lo[j], -1.0)):
            s = sign * (P[:, j] - bound)
            inside = s <= 0
            if inside.all():
                continue
            if not inside.any():
                return None, hulled
            Pi, Po, si, so = P[inside], P[~inside], s[inside], s[~inside]
            if hulled + Pi.shape[0] * (1 + Po.shape[0]) > _MAX_HULL_POINTS:
                # the crossings alone would pass the whole budget (a 4-state tumour model: 54 252 x
                # 28 978 of them, 12 GiB for t and 4x that for X): stop before building them
                return None, math.inf
            t = si[:, None] / (si[:, None] - so[None, :])
            X = Pi[:, None, :] + t[..., None] * (Po[None, :, :] - Pi[:, None, :])
            X[..., j] = bound
            hulled += Pi.shape[0] * (1 + Po.shape[0])
            P = _prune(np.concatenate([Pi, X.reshape(-1, n)]))
    return P, hulled


class ReachTube(AbstractModelFreeTube):
    """Reachability tube of the true state (sound under the per-cell residual assumption).

    Parameters
    ----------
    cell_size : float
        Edge of the grid cells (same in every coordinate, in state units).
    margin : float or "auto"
        Half-widths of the box added to each cell's residual hull, as a multiple of the residuals'
        per-coordinate range. "auto": chosen so the check is clean on the ``calibration`` data of
        ``fit``, times ``safety`` (see ``margin_mode``), at least ``min_margin``; without calibration
        data ``default_margin``, flagged as not validated.
    margin_mode : "cell" or "global"
        "cell": every cell with held-out data gets ``safety`` x its own smallest clean margin, all
        cells at least ``safety`` x the 90th percentile of those; "global": one margin for all.
    min_points : int
        Pairs a cell needs to get a model (fewer: the cell is unmodelled).
    x_degree, u_degree : int
        Features of the cell model: x times powers of u up to ``x_degree``, powers of u up to
        ``u_degree`` (the model stays affine in x for a known input).
    min_own_points : int or None
        With pooling, a cell needs only this many pairs of its own (its pooled neighbourhood must
        still hold ``min_points``); None: ``min_points``.
    pool_points : int
        A cell with fewer pairs fits its model and hull on the cell grown by half a cell, then one
        cell, on every side, until this many pairs are in (0: never).
    validate_points : int
        With ``margin="auto"``: a cell with fewer held-out pairs of its own has its margin validated
        on the held-out pairs in the cell grown by one cell on every side (under its own model); a cell
        with fewer there too is left unmodelled (0: every cell keeps a model, unvalidated cells get
        the base margin).
    stop_radius : float
        Propagation stops (radius infinite from there) once the reach set's bounding-box diagonal
        passes this value (state units).
    max_pieces : int
        Propagation stops when the reach set spans more cells than this.
    max_cells : int
        ``fit`` raises ConfigError when the training states occupy more grid cells than this (the
        grid grows as ``(range / h)^n``: 550 cells on Van der Pol, 3 800 on the 3-state Lorenz system
        (a 156 s fit and 4.4 s to load on a loaded machine, for a 0.08 s horizon), 77 000 on the
        4-state cart-pole).
    """

    name = "reach"
    guarantee = SOUND
    _propagations = _CACHE

    def __init__(self, cell_size: float = 0.1, margin: float | str = "auto", safety: float = 1.5,
                 min_margin: float = 0.05, default_margin: float = 1.0, margin_mode: str = "cell",
                 min_points: int = 30,
                 pool_points: int = 200, stop_radius: float = 3.0, max_pieces: int = 5000,
                 simplify_tol: float = 1e-6, x_degree: int = 1, u_degree: int = 2,
                 min_own_points: int | None = 1, validate_points: int = 20, validate_grow: float = 0.0,
                 max_cells: int = 2000):
        self.cell_size = cell_size
        self.margin = margin
        self.safety = safety
        self.min_margin = min_margin
        self.default_margin = default_margin
        self.margin_mode = margin_mode
        self.min_points = min_points
        self.pool_points = pool_points
        self.stop_radius = stop_radius
        self.max_pieces = max_pieces
        self.simplify_tol = simplify_tol
        self.x_degree = x_degree
        self.min_own_points = min_own_points
        self.u_degree = u_degree
        self.validate_points = validate_points
        self.validate_grow = validate_grow
        self.max_cells = max_cells

    # --- fitting -----------------------------------------------------------------------------------

    def fit(self, model, train, calibration=None):
        """Fit per-cell models and residual hulls on ``train``; choose the margin on ``calibration``.

        The tube describes the true system, not ``model``: a fit on the same data and options (e.g.
        for every model of a reproduction) is reused from a small cache.
        """
        cached_fit(self, train, calibration, self._fit)
        self._fp = None
        return self

    def _fit(self, train, calibration) -> None:
        t0 = time.perf_counter()
        h = float(self.cell_size)
        if not h > 0:
            raise ConfigError(f"cell_size must be > 0, got {self.cell_size}")
        p = train.pairs()
        n, m = train.n_states, train.n_inputs
        self.n_states_, self.n_inputs_ = n, m
        self.dt_ = float(train.dt)
        self.grid_lo_ = p.x.min(axis=0) - 1e-9
        self.grid_shape_ = tuple(int(s) for s in np.floor((p.x.max(axis=0) - self.grid_lo_) / h) + 1)
        keys = self._keys(p.x)
        order = np.argsort(keys, kind="stable")
        uniq, start, counts = np.unique(keys[order], return_index=True, return_counts=True)
        if uniq.size > int(self.max_cells):
            raise ConfigError(f"the training states occupy {uniq.size} grid cells of size {h:g} (more than "
                              f"max_cells={self.max_cells}: fitting would take minutes); use the reach-kd "
                              "tube, whose cost follows the data, or a larger cell_size")
        F_all = features(p.x, p.u, self.x_degree, self.u_degree)
        n_feat = F_all.shape[1]
        need = max(int(self.min_points), 2 * n_feat, n + 2)
        cells, thetas, hull_v, spreads = [], [], [], []
        own_min = need if self.min_own_points is None else max(1, int(self.min_own_points))
        for key, s0, c in zip(uniq, start, counts, strict=True):
            if c < min(need, own_min) if self.pool_points else c < need:
                continue
            idx = order[s0:s0 + c]
            if c < int(self.pool_points):
                idx = self._pooled(p.x, key, idx)
                if idx.size < need:
                    continue
            F = F_all[idx]
            theta = np.linalg.lstsq(F, p.x_next[idx], rcond=None)[0]  # small, well-posed per cell
            r = p.x_next[idx] - F @ theta
            A, _ = _hull_hrep(r)
            if A is None:  # flat residual set: no full-dimensional hull to widen
                continue
            cells.append(key)
            thetas.append(theta)
            hull_v.append(_prune(r))
            spreads.append(np.maximum(r.max(axis=0) - r.min(axis=0), 1e-12))
        if not cells:
            raise DataError(f"no grid cell of size {h} holds {need} training pairs; use a larger "
                            "cell_size or more data")
        self.cells_ = np.asarray(cells, dtype=np.int64)
        self.theta_ = np.stack(thetas)  # (C, n_feat, n)
        self.spread_ = np.stack(spreads)  # (C, n) per-coordinate residual range
        self.hull_offsets_ = np.concatenate([[0], np.cumsum([v.shape[0] for v in hull_v])])
        self.hull_v_ = np.concatenate(hull_v)
        self._index = {int(k): i for i, k in enumerate(self.cells_)}
        # --- margin -------------------------------------------------------------------------------
        self.needed_margin_ = None
        if self.margin_mode not in ("cell", "global"):
            raise ConfigError(f"margin_mode must be 'cell' or 'global', got {self.margin_mode!r}")
        if self.margin == "auto":
            if calibration is not None:
                self.margin_, self.cell_margin_, self.needed_margin_, n_held, keep = \
                    self._auto_margin(calibration.pairs())
                dropped = int(keep.size - keep.sum())
                self._keep_cells(keep)
                self.margin_source_ = (f"auto ({self.margin_mode}): clean check on {n_held} held-out pairs "
                                       f"(largest needed {self.needed_margin_:.4g}) x {self.safety:g}; "
                                       f"base {self.margin_:.4g}, largest cell margin "
                                       f"{float(self.cell_margin_.max()):.4g}; {dropped} cells left "
                                       f"unmodelled (fewer than {self.validate_points} held-out pairs in or "
                                       "next to them, or no clean margin)")
            else:
                self.margin_ = float(self.default_margin)
                self.cell_margin_ = np.full(len(cells), self.margin_)
                self.margin_source_ = "default (NOT validated: no held-out data was given to fit)"
        else:
            self.margin_ = float(self.margin)
            if not self.margin_ >= 0:
                raise ConfigError(f"margin must be >= 0 or 'auto', got {self.margin}")
            self.cell_margin_ = np.full(len(cells), self.margin_)
            self.margin_source_ = "user"
        self._forget_widened_sets()
        logger.info("reach tube: %d cells, margin %.4g (%s), %.2f s", len(cells), self.margin_,
                    self.margin_source_, time.perf_counter() - t0)

    def _widened_cell(self, i: int, margin: float):
        """Vertices and facets ``(V, A, b)`` of ``W_c = H_c (+) margin * spread_c * [-1, 1]^n``."""
        n = self.n_states_
        corners = np.array(list(itertools.product((-1.0, 1.0), repeat=n)))
        Hv = self.hull_v_[self.hull_offsets_[i]:self.hull_offsets_[i + 1]]
        V = _prune((Hv[:, None, :] + (margin * self.spread_[i]) * corners[None]).reshape(-1, n))
        A, b = _hull_hrep(V)
        if A is None:  # margin 0 on a thin hull: fall back to the hull itself
            A, b = _hull_hrep(Hv)
        return V, A, b

    def _widened(self, margin):
        """Vertex lists and H-representations of every cell's ``W_c`` (``margin``: scalar or ``(C,)``)."""
        margins = np.broadcast_to(np.asarray(margin, dtype=float), (self.cells_.size,))
        out = [self._widened_cell(i, margins[i]) for i in range(self.cells_.size)]
        return [o[0] for o in out], [o[1] for o in out], [o[2] for o in out]

    def _forget_widened_sets(self):
        """Forget the widened sets: `_widened_sets` builds them from the cells' margins on first use (a
        certificate restores every method, and a 4-state grid's hulls took predict 25 s where it used
        another method)."""
        self._sets = None

    def _widened_sets(self) -> tuple:
        """``(vertices, offsets, A, b)``: every cell's ``W_c`` as stacked vertex lists (cell i's rows
        ``offsets[i]:offsets[i + 1]``) and H-representations."""
        if getattr(self, "_sets", None) is None:
            verts, A, b = self._widened(self.cell_margin_)
            offsets = np.concatenate([[0], np.cumsum([v.shape[0] for v in verts])])
            self._sets = (np.concatenate(verts), offsets, A, b)
        return self._sets

    @property
    def w_vertices_(self) -> np.ndarray:
        return self._widened_sets()[0]

    @property
    def w_offsets_(self) -> np.ndarray:
        return self._widened_sets()[1]

    def _keep_cells(self, keep: np.ndarray) -> None:
        """Leave the cells where ``keep`` is False unmodelled (the tube stops where it reaches them)."""
        if keep.all():
            return
        sizes = np.diff(self.hull_offsets_)
        rows = np.repeat(keep, sizes)
        self.cells_, self.theta_, self.spread_ = self.cells_[keep], self.theta_[keep], self.spread_[keep]
        self.cell_margin_ = self.cell_margin_[keep]
        self.hull_v_ = self.hull_v_[rows]
        self.hull_offsets_ = np.concatenate([[0], np.cumsum(sizes[keep])])
        self._index = {int(k): i for i, k in enumerate(self.cells_)}

    def _heldout_residuals(self, pairs):
        keys = self._keys(pairs.x)
        ci = np.array([self._index.get(int(k), -1) for k in keys], dtype=np.int64)
        ok = ci >= 0
        F = features(pairs.x[ok], pairs.u[ok], self.x_degree, self.u_degree)
        ci = ci[ok]
        return ci, pairs.x_next[ok] - np.einsum("pf,pfn->pn", F, self.theta_[ci])

    @staticmethod
    def _smallest_clean(clean) -> float | None:
        """Smallest margin on a geometric grid for which ``clean(m)`` holds (it is monotone: W_c grows
        with the margin), by bisection; None if not even the largest is clean."""
        grid = _MARGIN_GRID
        if not clean(grid[-1]):
            return None
        a, b = -1, grid.size - 1
        while b - a > 1:
            mid = (a + b) // 2
            if clean(grid[mid]):
                b = mid
            else:
                a = mid
        return float(grid[b])

    def _auto_margin(self, pairs):
        """Global mode: ``safety`` x the smallest margin with no held-out violation. Cell mode: per cell,
        ``safety`` x the smallest margin that is clean on its validation pairs (see ``validate_points``),
        at least a base of ``safety`` x the 90th percentile of those over the cells with held-out data.
        Both are at least ``min_margin`` and make the held-out check clean. Returns (base, per-cell
        margins, largest needed margin, number of held-out pairs, cells to keep); a cell without enough
        validation pairs, or that no margin up to 1000 makes clean, is not kept (with
        ``validate_points=0`` a cell without any keeps its model with the base margin)."""
        ci, r = self._heldout_residuals(pairs)
        cells = np.unique(ci)
        safety, floor = float(self.safety), float(self.min_margin)
        if self.margin_mode == "global":
            found = self._smallest_clean(lambda m: all(self._clean(i, r[ci == i], m) for i in cells))
            if found is None:
                raise DataError("no margin up to 1000 x the residual spread gives a clean check on the "
                                "held-out data: the cell models do not describe it; use smaller cells")
            base = max(floor, safety * found)
            return base, np.full(self.cells_.size, base), found, int(ci.size), np.ones(self.cells_.size, bool)
        # every cell is validated on the held-out pairs in it grown by `validate_grow` cells on every
        # side, under its own model (the grown part tests the model near the cell's edges); a cell with
        # fewer than `validate_points` there is validated on the cell grown by one cell, or left
        # unmodelled if even that has too few
        need = np.full(self.cells_.size, np.inf)
        supported = np.zeros(self.cells_.size, dtype=bool)
        h, n = float(self.cell_size), self.n_states_
        hkeys = self._keys(pairs.x)
        order = np.argsort(hkeys, kind="stable")
        uniq, first, count = np.unique(hkeys[order], return_index=True, return_counts=True)
        where = {int(k): order[a:a + c] for k, a, c in zip(uniq, first, count, strict=True) if k >= 0}
        offsets = np.array(list(itertools.product((-1, 0, 1), repeat=n)))
        shape = np.asarray(self.grid_shape_)
        grows = sorted({float(self.validate_grow), 1.0})
        for i in range(self.cells_.size):
            idx0 = np.asarray(np.unravel_index(self.cells_[i], self.grid_shape_))
            nb = idx0 + offsets
            nb = nb[np.all((nb >= 0) & (nb < shape), axis=1)]
            cand = [where.get(int(k)) for k in np.ravel_multi_index(tuple(nb.T), self.grid_shape_)]
            cand = np.concatenate([c for c in cand if c is not None] or [np.empty(0, np.int64)])
            lo = self.grid_lo_ + idx0 * h
            for g in grows:
                sel = cand[np.all((pairs.x[cand] >= lo - g * h) & (pairs.x[cand] < lo + (1 + g) * h), axis=1)]
                if sel.size >= max(1, int(self.validate_points)):
                    break
            if sel.size < max(1, int(self.validate_points)):
                if int(self.validate_points) <= 0:  # unvalidated, kept with the base margin
                    need[i], supported[i] = 0.0, True
                continue
            F = features(pairs.x[sel], pairs.u[sel], self.x_degree, self.u_degree)
            rs = pairs.x_next[sel] - F @ self.theta_[i]
            f = self._smallest_clean(lambda m, i=i, rs=rs: self._clean(i, rs, m))
            if f is not None:
                need[i], supported[i] = f, True
        keep = supported & np.isfinite(need)
        if not keep.any():
            raise DataError("no grid cell has a held-out residual set that a margin up to 1000 x the "
                            f"residual spread covers, with >= {self.validate_points} held-out pairs in or "
                            "next to it: give more held-out data or use larger cells")
        ok = np.intersect1d(cells, np.flatnonzero(keep))
        base = max(floor, safety * float(np.quantile(need[ok], 0.9))) if ok.size else floor
        per_cell = np.maximum(base, safety * np.where(keep, need, 0.0))
        return base, per_cell, float(need[keep].max()), int(ci.size), keep

    def _clean(self, i: int, residuals: np.ndarray, margin: float) -> bool:
        """Whether every residual ``(P, n)`` lies in cell i's set widened by ``margin`` (facets, 1e-12
        relative tolerance)."""
        _, A, b = self._widened_cell(i, margin)
        return not np.any(residuals @ A.T - b > 1e-12 * (1 + np.abs(b)))

    def _pooled(self, x: np.ndarray, key: int, idx: np.ndarray) -> np.ndarray:
        """Pairs within the cell grown by half-cell steps (at most one cell each side) until
        ``pool_points`` are in: a sparse cell gets a model and a hull from more data."""
        h = float(self.cell_size)
        lo = self.grid_lo_ + np.asarray(np.unravel_index(key, self.grid_shape_)) * h
        for grow in (0.5 * h, h):
            inside = np.all((x >= lo - grow) & (x <= lo + h + grow), axis=1)
            idx = np.flatnonzero(inside)
            if idx.size >= int(self.pool_points):
                break
        return idx

    def _keys(self, x: np.ndarray) -> np.ndarray:
        """Flat cell index of states ``x (P, n)``; -1 outside the grid (half-open cells)."""
        idx = np.floor((x - self.grid_lo_) / float(self.cell_size)).astype(np.int64)
        shape = np.asarray(self.grid_shape_)
        ok = np.all((idx >= 0) & (idx < shape), axis=1)
        flat = np.full(x.shape[0], -1, dtype=np.int64)
        if ok.any():
            flat[ok] = np.ravel_multi_index(tuple(idx[ok].T), self.grid_shape_)
        return flat

    def _residual_excess(self, x, u, x_next):
        """For pairs: model index (-1 if unmodelled) and ``max_i (a_i^T r - b_i)`` over the facets of
        the widened set (<= 0: inside)."""
        keys = self._keys(x)
        ci = np.array([self._index.get(int(k), -1) for k in keys], dtype=np.int64)
        excess = np.full(x.shape[0], np.nan)
        F = features(x, u, self.x_degree, self.u_degree)
        _, _, A, b = self._widened_sets()
        for i in np.unique(ci[ci >= 0]):
            sel = ci == i
            r = x_next[sel] - F[sel] @ self.theta_[i]
            excess[sel] = np.max(r @ A[i].T - b[i], axis=1)
        return ci, excess

    def _check(self):
        if not hasattr(self, "theta_"):
            raise NotFittedError("this ReachTube is not fitted yet; call fit(model, train, calibration)")

    # --- propagation -------------------------------------------------------------------------------

    def _affine(self, i: int, u: np.ndarray):
        """``x+ = M x + v`` of cell model i at input ``u (m,)``."""
        n, m = self.n_states_, self.n_inputs_
        th = self.theta_[i]
        M = th[:n].T.copy()
        o = n
        for j in range(1, int(self.x_degree) + 1):
            blk = th[o:o + n * m].reshape(n, m, n)  # feature x_a u_i^j -> row a*m + i
            M += np.einsum("aib,i->ba", blk, u**j)
            o += n * m
        v = th[-1].copy()
        for j in range(1, int(self.u_degree) + 1):
            v += th[o:o + m].T @ (u**j)
            o += m
        return M, v

    def reach_sets(self, x0: np.ndarray, u: np.ndarray, x0_set=None):
        """Propagate the reach set from ``x0 (n,)`` (or from the box ``x0_set``: its vertices, clipped
        to the cells it touches) under ``u (T, m)``.

        Yields, per step k = 0..T, a list of vertex arrays (one convex piece per cell), or, at the
        step where propagation stops, why (a string): the set leaves the modelled cells, grows past
        ``max_pieces`` cells, or in 3+ states has hulled `_MAX_HULL_POINTS` candidate vertices in all.
        """
        self._check()
        n = self.n_states_
        x0 = np.asarray(x0, dtype=float).reshape(n)
        two = n == 2
        work = 0  # candidate vertices hulled so far (3+ states), against _MAX_HULL_POINTS
        if x0_set is None or not np.any(x0_set.half_widths > 0):
            x0 = x0 if x0_set is None else x0_set.center
            k0 = int(self._keys(x0[None])[0])
            if k0 < 0 or k0 not in self._index:
                yield "the initial state lies in no modelled cell"
                return
            pieces = {k0: [tuple(x0)] if two else x0[None].copy()}
        else:
            lo, hi = x0_set.lower, x0_set.upper
            corners = np.array(list(itertools.product(*zip(lo, hi, strict=True))))
            new: dict[int, list[np.ndarray]] = {}
            work = self._distribute(_hull2([tuple(p) for p in corners.tolist()]) if two else corners,
                                    lo, hi, two, new)
            if work is None:
                yield _LEAVES
                return
            pieces = self._merge(new, two)
        wlist = {}
        yield [np.asarray(V, dtype=float) for V in pieces.values()]
        w_vertices, w_offsets = self._widened_sets()[:2]
        for k in range(u.shape[0]):
            new: dict[int, list[np.ndarray]] = {}
            for key, V in pieces.items():
                i = self._index[key]
                M, v = self._affine(i, u[k])
                Wv = w_vertices[w_offsets[i]:w_offsets[i + 1]]
                if two:  # ordered polygons: exact sums and clips, hulls only to merge
                    if i not in wlist:
                        wlist[i] = _hull2([tuple(w) for w in Wv.tolist()])
                    Y = _mink2(_affine2(V, M, v), wlist[i])
                    if len(Y) > 16 and self.simplify_tol > 0:
                        Y = _simplify2(Y, self.simplify_tol)
                    ymin = np.array([min(p[0] for p in Y), min(p[1] for p in Y)])
                    ymax = np.array([max(p[0] for p in Y), max(p[1] for p in Y)])
                else:
                    work += V.shape[0] * Wv.shape[0]
                    if work > _MAX_HULL_POINTS:
                        yield _COST
                        return
                    Y = _prune(((V @ M.T + v)[:, None, :] + Wv[None]).reshape(-1, n))
                    ymin, ymax = Y.min(axis=0), Y.max(axis=0)
                hulled = self._distribute(Y, ymin, ymax, two, new)
                if hulled is None:
                    yield _LEAVES
                    return
                work += hulled
                if work > _MAX_HULL_POINTS:
                    yield _COST
                    return
            if len(new) > self.max_pieces:
                yield f"the reach set spreads over more than max_pieces = {self.max_pieces} cells"
                return
            pieces = self._merge(new, two)
            yield [np.asarray(V, dtype=float) for V in pieces.values()]

    def _distribute(self, Y, ymin, ymax, two: bool, new: dict) -> int | None:
        """Clip the convex piece ``Y`` (bounding box ``ymin``, ``ymax``) to every cell it touches and
        append the parts to ``new[cell]``; returns the candidate vertices the clips hulled (0 in two
        states: exact polygon clips), or None when it touches a cell without a model."""
        h = float(self.cell_size)
        eps = 1e-9 * h
        shape = np.asarray(self.grid_shape_)
        lo_i = np.floor((ymin - self.grid_lo_) / h).astype(np.int64)
        hi_i = np.floor((ymax - self.grid_lo_) / h).astype(np.int64)
        hulled = 0
        for idx in itertools.product(*(range(a, b + 1) for a, b in zip(lo_i, hi_i, strict=True))):
            idx = np.asarray(idx)
            # the clip box is the closed cell grown by a hair: a state that `_keys` puts
            # in this cell despite rounding at the cell's edge stays in its piece
            box_lo = self.grid_lo_ + idx * h - eps
            box_hi = box_lo + h + 2 * eps
            if two:
                C = _clip2(Y, box_lo.tolist(), box_hi.tolist(), ymin, ymax)
            else:
                C, cost = _clip(Y, box_lo, box_hi)
                hulled += cost
                if not math.isfinite(hulled):  # over the budget: the caller stops
                    return hulled
            if C is None:
                continue
            if np.any(idx < 0) or np.any(idx >= shape):
                return None
            dest = int(np.ravel_multi_index(tuple(idx), self.grid_shape_))
            if dest not in self._index:
                return None
            new.setdefault(dest, []).append(C)
        return hulled

    @staticmethod
    def _merge(new: dict, two: bool) -> dict:
        """One convex piece per cell: the hull of the parts that landed in it."""
        if two:
            return {key: (parts[0] if len(parts) == 1 else _hull2([p for q in parts for p in q]))
                    for key, parts in new.items()}
        return {key: (parts[0] if len(parts) == 1 else _prune(np.concatenate(parts)))
                for key, parts in new.items()}

    def outer_vertices(self, x0: np.ndarray, u: np.ndarray, x0_set=None):
        """Per step, the vertices of the convex hull of the whole reach set (its farthest point from
        any x_hat is one of them), or None once propagation stopped; and the stop message.

        The reach set does not depend on the Koopman model, so results are cached (an LRU keyed by
        this tube's fitted state, x0 and u; at most 200 000 steps in all): several models evaluated
        on the same trajectories propagate once.
        """
        x0 = np.asarray(x0, dtype=float)
        u = np.asarray(u, dtype=float)
        key = self._propagation_key(x0, u, x0_set)
        hit = _CACHE.get(key)
        if hit is not None:
            return hit
        out, message = [], None
        for k, sets in enumerate(self.reach_sets(x0, u, x0_set)):
            if isinstance(sets, str):
                message = f"{sets} at step {k} (t = {k * self.dt_:.3g} s): no bound from there on"
                break
            V = np.concatenate(sets)
            if V.shape[0] > self.n_states_ + 1:
                V = _prune(V)
            out.append(V)
            size = float(np.linalg.norm(V.max(axis=0) - V.min(axis=0)))
            if size > self.stop_radius:
                message = (f"propagation stopped at step {k} (reach-set diameter {size:.3g} > "
                           f"stop_radius {self.stop_radius:g})")
                break
        result = (out, message)
        _CACHE.put(key, result)
        return result

    def propagate(self, x0, u, x0_set=None):
        return self.outer_vertices(x0, u, x0_set)

    def _propagation_key(self, x0, u, x0_set=None) -> tuple:
        x0, u = np.asarray(x0, dtype=float), np.asarray(u, dtype=float)
        return (self._fingerprint(), x0.tobytes(), u.tobytes(), u.shape) + (
            () if x0_set is None else (x0_set.center.tobytes(), x0_set.half_widths.tobytes()))

    def _fingerprint(self) -> str:
        if getattr(self, "_fp", None) is None:
            h = hashlib.sha1()
            for a in (self.theta_, self.hull_v_, self.spread_, self.grid_lo_,
                      np.asarray(self.cell_margin_),
                      np.array([self.margin_, float(self.cell_size), float(self.stop_radius),
                                float(self.simplify_tol), float(self.max_pieces)])):
                h.update(np.ascontiguousarray(a).tobytes())
            self._fp = h.hexdigest()
        return self._fp

    def radius(self, model, x0, u, rollout, x0_set=None) -> TubeRadius:
        """Farthest point of the reach set from ``rollout.x`` at every step, ``(T+1,)``; with
        ``x0_set`` (a Box) the reach set starts from the whole box."""
        self._check()
        u = np.asarray(u, dtype=float)
        x_hat = np.asarray(rollout.x, dtype=float)
        T = u.shape[0]
        if x_hat.shape != (T + 1, self.n_states_):
            raise DimensionError(f"rollout.x must be ({T + 1}, {self.n_states_}), got {x_hat.shape}")
        radius = np.full(T + 1, np.inf)
        if x0_set is not None and x0_set.dim != self.n_states_:
            raise DimensionError(f"x0_set has {x0_set.dim} states; the tube has {self.n_states_}")
        verts, message = self.outer_vertices(x0, u, x0_set)
        for k, V in enumerate(verts):
            radius[k] = float(np.max(np.linalg.norm(V - x_hat[k], axis=1)))
        warnings = [message] if message else []
        if self.margin_source_.startswith("default"):
            warnings.append("margin not validated on held-out data")
        return TubeRadius(radius=radius, method=self.name, guarantee=SOUND,
                          assumption=_assumption(self.margin_) if x0_set is None else
                          _assumption(self.margin_).replace("the initial state is x0", "the initial state "
                                                            "lies in the box x0_set"),
                          warnings=tuple(warnings))

    def radius_reanchored(self, model, x_true: np.ndarray, u: np.ndarray, every: int) -> TubeRadius:
        """Receding-horizon use: every ``every`` steps the state is measured (``x_true[j*every]``),
        the model re-lifts it and predicts on, and the reach set restarts from it.

        Returns the radius around that piecewise prediction (``(T+1,)``); compare it with
        `piecewise_prediction`. Sound under the same assumption plus exact measurements.
        """
        self._check()
        x_true = np.asarray(x_true, dtype=float)
        u = np.asarray(u, dtype=float)
        every = int(every)
        if every < 1:
            raise ConfigError(f"every must be >= 1 step, got {every}")
        T = u.shape[0]
        x_hat = piecewise_prediction(model, x_true, u, every)
        radius = np.full(T + 1, np.inf)
        warnings = []
        for a, b in reanchor_segments(T, every):
            seg = self.radius(model, x_true[a], u[a:b], _Roll(x_hat[a:b + 1]))
            radius[a:b + 1] = seg.radius  # the segment's end is the next anchor (radius 0 there)
            warnings.extend(w for w in seg.warnings if w not in warnings and len(warnings) < 3)
        radius[T] = seg.radius[-1]
        return TubeRadius(radius=radius, method=f"{self.name}@{every}", guarantee=SOUND,
                          assumption=_assumption(self.margin_) + f"; the state is measured exactly every "
                          f"{every} steps and the prediction restarts there", warnings=tuple(warnings))

    # --- assumption check --------------------------------------------------------------------------

    def check_assumption(self, model, x_true: np.ndarray, u: np.ndarray) -> AssumptionCheck:
        """Exact check along ``x_true (T+1, n)``, ``u (T, m)``: every residual of the visited cell's
        model must lie in its widened hull. Steps in unmodelled cells are counted as unchecked."""
        self._check()
        x_true = np.asarray(x_true, dtype=float)
        u = np.asarray(u, dtype=float)
        ci, excess = self._residual_excess(x_true[:-1], u, x_true[1:])
        ok = ci >= 0
        bad = ok & (excess > 1e-12)
        first = int(np.flatnonzero(bad)[0]) if bad.any() else None
        return AssumptionCheck(self.name, int(ok.sum()), int(bad.sum()), first, int((~ok).sum()), True,
                               "residual of the visited cell's model inside its widened hull (exact)",
                               first_unchecked=int(np.flatnonzero(~ok)[0]) if (~ok).any() else None)

    # --- serialisation ------------------------------------------------------------------------------

    def state(self):
        self._check()
        meta = {"name": self.name, "cell_size": float(self.cell_size), "margin": self.margin,
                "safety": self.safety, "min_margin": self.min_margin, "default_margin": self.default_margin,
                "margin_mode": self.margin_mode,
                "min_points": int(self.min_points), "pool_points": int(self.pool_points),
                "stop_radius": float(self.stop_radius),
                "max_pieces": int(self.max_pieces), "simplify_tol": float(self.simplify_tol),
                "x_degree": int(self.x_degree), "u_degree": int(self.u_degree),
                "min_own_points": self.min_own_points, "validate_points": int(self.validate_points),
                "validate_grow": float(self.validate_grow), "max_cells": int(self.max_cells),
                "n_states": self.n_states_, "n_inputs": self.n_inputs_, "dt": self.dt_,
                "grid_shape": list(self.grid_shape_), "margin_value": self.margin_,
                "margin_source": self.margin_source_, "needed_margin": self.needed_margin_,
                "fit_time_s": self.fit_time_s_, "assumption": _assumption(self.margin_)}
        arrays = {"grid_lo": self.grid_lo_, "cell_margin": self.cell_margin_,
                  "cells": self.cells_.astype(float), "theta": self.theta_,
                    "spread": self.spread_, "hull_offsets": self.hull_offsets_.astype(float),
                  "hull_vertices": self.hull_v_}
        return meta, arrays

    @classmethod
    def from_state(cls, meta, arrays):
        obj = cls(cell_size=meta["cell_size"], margin=meta["margin"], safety=meta["safety"],
                  min_margin=meta["min_margin"], default_margin=meta["default_margin"],
                  margin_mode=meta["margin_mode"],
                  min_points=meta["min_points"], pool_points=meta["pool_points"],
                  stop_radius=meta["stop_radius"],
                  max_pieces=meta["max_pieces"], simplify_tol=meta["simplify_tol"],
                  x_degree=meta["x_degree"], u_degree=meta["u_degree"],
                  min_own_points=meta.get("min_own_points", 1),
                  validate_points=meta.get("validate_points", 0),
                  validate_grow=meta.get("validate_grow", 0.0), max_cells=meta.get("max_cells", 2000))
        obj.n_states_, obj.n_inputs_ = int(meta["n_states"]), int(meta["n_inputs"])
        obj.dt_ = float(meta["dt"])
        obj.grid_shape_ = tuple(int(s) for s in meta["grid_shape"])
        obj.margin_ = float(meta["margin_value"])
        obj.margin_source_ = meta["margin_source"]
        obj.needed_margin_ = meta["needed_margin"]
        obj.fit_time_s_ = float(meta["fit_time_s"])
        obj.grid_lo_ = np.asarray(arrays["grid_lo"], dtype=float)
        obj.cells_ = np.asarray(arrays["cells"]).astype(np.int64)
        obj.theta_ = np.asarray(arrays["theta"], dtype=float)
        obj.spread_ = np.asarray(arrays["spread"], dtype=float)
        obj.cell_margin_ = np.asarray(arrays["cell_margin"], dtype=float)
        obj.hull_offsets_ = np.asarray(arrays["hull_offsets"]).astype(np.int64)
        obj.hull_v_ = np.asarray(arrays["hull_vertices"], dtype=float)
        obj._index = {int(k): i for i, k in enumerate(obj.cells_)}
        obj._forget_widened_sets()
        return obj


# --- 2-D convex polygons as counter-clockwise lists of (x, y) tuples ---------------------------------
# Plain Python on ~10-40 vertices is several times faster than numpy's per-call overhead here.


def _hull2(pts) -> list:
    """Counter-clockwise convex hull (Andrew's monotone chain); collinear points dropped."""
    P = sorted(set(pts))
    if len(P) <= 2:
        return P

    def half(seq):
        out = []
        for p in seq:
            while len(out) >= 2 and ((out[-1][0] - out[-2][0]) * (p[1] - out[-2][1])
                                     - (out[-1][1] - out[-2][1]) * (p[0] - out[-2][0])) <= 0:
                out.pop()
            out.append(p)
        return out

    lower, upper = half(P), half(reversed(P))
    return lower[:-1] + upper[:-1]


def _simplify2(P: list, tol: float) -> list:
    """Fewer vertices, outward only: drop an edge by extending its two neighbours to their crossing
    when the added triangle is lower than ``tol`` (the result contains the input polygon)."""
    passes = 0
    while len(P) > 8 and passes < 4:
        passes += 1
        out = list(P)
        i = 0
        changed = False
        while i < len(out) and len(out) > 8:
            n = len(out)
            a, b, c, d = out[(i - 1) % n], out[i], out[(i + 1) % n], out[(i + 2) % n]
            # lines a->b and c->d; the edge b->c is replaced by their crossing p
            e1 = (b[0] - a[0], b[1] - a[1])
            e2 = (d[0] - c[0], d[1] - c[1])
            den = e1[0] * e2[1] - e1[1] * e2[0]
            ex, ey = c[0] - b[0], c[1] - b[1]
            elen = math.hypot(ex, ey)
            if den > 1e-300 and elen > 0:  # the neighbours turn left by < pi: they meet outside b->c
                t = ((c[0] - a[0]) * e2[1] - (c[1] - a[1]) * e2[0]) / den
                p = (a[0] + t * e1[0], a[1] + t * e1[1])
                height = abs((p[0] - b[0]) * ey - (p[1] - b[1]) * ex) / elen
                if t >= 1.0 and height <= tol:
                    out[i] = p
                    del out[(i + 1) % n]
                    if (i + 1) % n < i:
                        i -= 1
                    changed = True
            i += 1
        P = out
        if not changed:
            break
    return P


def _affine2(V, M, v) -> list:
    m00, m01, m10, m11 = float(M[0, 0]), float(M[0, 1]), float(M[1, 0]), float(M[1, 1])
    v0, v1 = float(v[0]), float(v[1])
    Y = [(m00 * x + m01 * y + v0, m10 * x + m11 * y + v1) for x, y in V]
    return Y[::-1] if m00 * m11 - m01 * m10 < 0 else Y  # a reflection reverses the orientation


def _edges_from_lowest(P):
    i = min(range(len(P)), key=lambda j: (P[j][1], P[j][0]))
    P = P[i:] + P[:i]
    n = len(P)
    return P[0], [(P[(j + 1) % n][0] - P[j][0], P[(j + 1) % n][1] - P[j][1]) for j in range(n)]


def _mink2(P, Q) -> list:
    """Minkowski sum of two convex CCW polygons (points and segments allowed) by merging edges
    sorted by angle from the lowest vertex: exact, linear size."""
    if len(P) == 1:
        return [(q[0] + P[0][0], q[1] + P[0][1]) for q in Q]
    if len(Q) == 1:
        return [(p[0] + Q[0][0], p[1] + Q[0][1]) for p in P]
    p0, eP = _edges_from_lowest(P)
    q0, eQ = _edges_from_lowest(Q)
    two_pi = 2 * math.pi
    edges = sorted(eP + eQ, key=lambda e: math.atan2(e[1], e[0]) % two_pi)
    x, y = p0[0] + q0[0], p0[1] + q0[1]
    out = [(x, y)]
    for ex, ey in edges[:-1]:
        x += ex
        y += ey
        out.append((x, y))
    return out


def _clip2(P, lo, hi, pmin=None, pmax=None):
    """Sutherland-Hodgman clip of a convex CCW polygon to the box [lo, hi] (exact), or None.
    ``pmin``/``pmax``: the polygon's bounding box, to skip the sides that do not cut it."""
    if pmin is None:
        pmin = (min(p[0] for p in P), min(p[1] for p in P))
        pmax = (max(p[0] for p in P), max(p[1] for p in P))
    for j, bound, sign in ((0, hi[0], 1.0), (0, lo[0], -1.0), (1, hi[1], 1.0), (1, lo[1], -1.0)):
        if (pmax[j] <= bound) if sign > 0 else (pmin[j] >= bound):
            continue  # this side does not cut the polygon (the box only shrinks as we clip)
        s = [sign * (p[j] - bound) for p in P]
        if min(s) > 0:
            return None
        out = []
        n = len(P)
        for i in range(n):
            si, sn = s[i], s[(i + 1) % n]
            if si <= 0:
                out.append(P[i])
            if (si <= 0) != (sn <= 0):
                t = si / (si - sn)
                a, b = P[i], P[(i + 1) % n]
                pt = [a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1])]
                pt[j] = bound
                out.append((pt[0], pt[1]))
        P = out
    return P


def _hull_hrep(r: np.ndarray):
    """H-representation ``A r <= b`` (unit normals) of conv(r), or (None, None) if it is flat."""
    n = r.shape[1]
    if n == 1:
        return np.array([[1.0], [-1.0]]), np.array([r.max(), -r.min()])
    try:
        eq = ConvexHull(r).equations  # rows [a, c] with a^T r + c <= 0, |a| = 1
    except (QhullError, ValueError):
        return None, None
    return eq[:, :n], -eq[:, n]
