"""Exact support of a large finite point set in many directions, by branch and bound.

``max_j g^T w_j`` over the rows of ``W (P, N)`` for thousands of directions g is the cost of the hull
tube (`tubes.hull.hull_support_table`: 700 steps x 100 directions x 140 000 residuals x N = 100 at
the paper's size, 10^12 multiply-adds by brute force). The residuals of a Koopman model are a smooth
function of the state and the input (3 coordinates for Van der Pol), so locally they span only a few
dimensions, and a handful of them are the extreme points in every direction asked (measured: 115
distinct maximisers for 320 steps x 100 directions x max and min).

`PointClusters` groups the rows by recursive bisection (along the principal axis of each group, in
the top k principal coordinates of all of them) and encloses every group soundly: in the global
principal frame U, ``U^T w = c + V y + r`` with ``V (N, D)`` the group's own top principal axes
(within the first k coordinates), ``|y_d| <= a_d``, and ``|r_i| <= b_i`` for what V leaves out. Then
for every direction, with ``g' = U^T g``,

    max_{w in group} g^T w  <=  g'^T c + sum_d |g'^T v_d| a_d + sum_i |g'_i| b_i  (+ rounding slack).

`support_max_min` evaluates exactly (float64, rounded outward by the a-priori error bound of a dot
product) only the groups whose bound reaches the best value found so far: the maximisers of earlier
calls first (the directions of consecutive steps are alike), then the most promising group of every
direction. The answer is the same maximum as the enumeration of every row (a pruned group provably
holds no larger value), within float64 rounding instead of float32's.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from koopman_uq.exceptions import DimensionError

# float64 unit roundoff; the a-priori bound of a length-N dot product is gamma_N |g|^T |w|
_U64 = 2.0**-53
# slack on a group's bound for the rounding of its own arithmetic (centre, axes, frame: ~N u relative),
# relative to ||g||_1 max|w|: 10^5 x above that rounding, far below the gaps that pruning uses
_BOUND_SLACK = 1e-9
_ACTIVE_MAX = 4096  # maximisers kept between calls


@dataclass(frozen=True)
class PointClusters:
    """Rows of ``W`` grouped for `support_max_min` (see the module docstring).

    points : (P, N) the rows, group after group; starts : (C+1,) where each group begins; index :
    (P,) the row of ``W`` of each point; frame : (N, N) the global principal frame (columns, by
    decreasing variance). In frame coordinates ``w' = frame^T w`` every point of group c lies in
    ``centers[c] + axes[c]^T y + r`` with ``|y_d| <= axis_half[c, d]`` and ``|r_i| <= rest_half[c, i]``,
    where ``axes (C, D, k)`` use only the first k frame coordinates. wmax : max |W|.
    """

    points: np.ndarray
    starts: np.ndarray
    index: np.ndarray
    frame: np.ndarray
    centers: np.ndarray
    axes: np.ndarray
    axis_half: np.ndarray
    rest_half: np.ndarray
    wmax: float

    @property
    def n_groups(self) -> int:
        return self.centers.shape[0]


def cluster_points(W: np.ndarray, leaf: int = 512, local_dims: int = 4,
                   frame_dims: int = 16) -> PointClusters:
    """Group the rows of ``W (P, N)`` into groups of at most ``leaf`` rows (recursive bisection at the
    median along each group's principal axis, in the top ``frame_dims`` principal coordinates of W)
    and enclose each one (``local_dims`` axes of its own in those coordinates, then a box in all)."""
    W = np.asarray(W, dtype=float)
    if W.ndim != 2 or W.shape[0] == 0:
        raise DimensionError(f"points must be a non-empty (P, N) array, got shape {W.shape}")
    P, N = W.shape
    Wc = W - W.mean(axis=0)
    _, frame = np.linalg.eigh(Wc.T @ Wc)
    frame = np.ascontiguousarray(frame[:, ::-1])  # descending variance
    k = min(int(frame_dims), N)
    Wf = W @ frame
    Y = Wf[:, :k]
    groups, stack = [], [np.arange(P)]
    while stack:
        idx = stack.pop()
        if idx.size <= int(leaf):
            groups.append(idx)
            continue
        Yi = Y[idx] - Y[idx].mean(axis=0)
        _, vec = np.linalg.eigh(Yi.T @ Yi)
        order = np.argsort(Yi @ vec[:, -1], kind="stable")
        half = idx.size // 2
        stack += [idx[order[half:]], idx[order[:half]]]
    index = np.concatenate(groups)
    starts = np.concatenate([[0], np.cumsum([g.size for g in groups])])
    C, D = len(groups), min(int(local_dims), k)
    centers, axes = np.empty((C, N)), np.zeros((C, D, k))
    axis_half, rest_half = np.zeros((C, D)), np.zeros((C, N))
    for c, g in enumerate(groups):
        X = Wf[g]
        m = X.mean(axis=0)
        Xc = X - m
        _, vec = np.linalg.eigh(Xc[:, :k].T @ Xc[:, :k])
        V = vec[:, ::-1][:, :D]  # (k, D)
        y = Xc[:, :k] @ V
        y_mid, y_half = (y.min(axis=0) + y.max(axis=0)) / 2, (y.max(axis=0) - y.min(axis=0)) / 2
        rest = Xc.copy()
        rest[:, :k] -= y @ V.T
        r_mid, r_half = (rest.min(axis=0) + rest.max(axis=0)) / 2, (rest.max(axis=0) - rest.min(axis=0)) / 2
        centers[c] = m + r_mid
        centers[c, :k] += V @ y_mid
        axes[c], axis_half[c], rest_half[c] = V.T, y_half, r_half
    return PointClusters(points=W[index], starts=starts, index=index, frame=frame, centers=centers,
                         axes=axes, axis_half=axis_half, rest_half=rest_half,
                         wmax=float(np.max(np.abs(W))))


def support_max_min(pc: PointClusters, G: np.ndarray, want_min: bool = False,
                    active: np.ndarray | None = None):
    """``max_j G @ w_j`` (and ``min_j`` if ``want_min``) over the points of ``pc`` for the rows of
    ``G (q, N)``, rounded outward (never below the exact max, never above the exact min).

    active : indices into ``pc.points`` of earlier maximisers (tried first). Returns ``(hi, lo,
    active)``: ``lo`` None without ``want_min``; ``active`` with this call's maximisers added. Rows of
    ``G`` that are not finite give ``nan`` (the caller decides).
    """
    G = np.asarray(G, dtype=float)
    q, N = G.shape
    if N != pc.points.shape[1]:
        raise DimensionError(f"directions have {N} columns, the points {pc.points.shape[1]}")
    active = np.zeros(0, np.int64) if active is None else np.asarray(active, dtype=np.int64)
    hi, lo = np.full(q, np.nan), (np.full(q, np.nan) if want_min else None)
    ok = np.all(np.isfinite(G), axis=1)
    if not ok.any():
        return hi, lo, active
    Gk = G[ok]
    qk = Gk.shape[0]
    g1 = np.abs(Gk).sum(axis=1)
    C, D, k = pc.axes.shape
    Gf = Gk @ pc.frame  # the directions in frame coordinates: g^T w = (frame^T g)^T (frame^T w)
    mid = Gf @ pc.centers.T
    span = np.einsum("qcd,cd->qc", np.abs((Gf[:, :k] @ pc.axes.reshape(C * D, k).T).reshape(qk, C, D)),
                     pc.axis_half)
    span += np.abs(Gf) @ pc.rest_half.T
    span += (_BOUND_SLACK * pc.wmax) * g1[:, None]
    ub, lb = mid + span, mid - span
    best_hi, best_lo = np.full(qk, -np.inf), np.full(qk, np.inf)
    arg_hi, arg_lo = np.full(qk, -1), np.full(qk, -1)

    def take(rows: np.ndarray, a: int, b: int) -> None:
        prod = Gk[rows] @ pc.points[a:b].T
        _improve(rows, prod, np.arange(a, b))

    def _improve(rows: np.ndarray, prod: np.ndarray, cols: np.ndarray) -> None:
        r = np.arange(rows.size)
        i = prod.argmax(axis=1)
        v = prod[r, i]
        up = v > best_hi[rows]
        best_hi[rows[up]], arg_hi[rows[up]] = v[up], cols[i[up]]
        if want_min:
            i = prod.argmin(axis=1)
            v = prod[r, i]
            down = v < best_lo[rows]
            best_lo[rows[down]], arg_lo[rows[down]] = v[down], cols[i[down]]

    if active.size:
        _improve(np.arange(qk), Gk @ pc.points[active].T, active)
    else:
        # no maximisers known yet: the most promising group of every direction first
        first: dict[int, list[int]] = {}
        for r, c in enumerate(ub.argmax(axis=1)):
            first.setdefault(int(c), []).append(r)
        if want_min:
            for r, c in enumerate(lb.argmin(axis=1)):
                first.setdefault(int(c), []).append(r)
        for c, rows in first.items():
            take(np.unique(rows), pc.starts[c], pc.starts[c + 1])
    # a computed value is within `err` of the exact one: prune a group only when its bound lies below
    # the best value by more than that
    err = (N + 2) * _U64 / (1 - (N + 2) * _U64) * g1 * pc.wmax * (1 + 1e-6)
    cand = ub >= (best_hi - 2 * err)[:, None]
    if want_min:
        cand |= lb <= (best_lo + 2 * err)[:, None]
    for c in np.flatnonzero(cand.any(axis=0)):
        take(np.flatnonzero(cand[:, c]), pc.starts[c], pc.starts[c + 1])
    hi[ok] = best_hi + err
    if want_min:
        lo[ok] = best_lo - err
    found = np.concatenate([arg_hi, arg_lo if want_min else arg_hi])
    active = np.union1d(active, found[found >= 0])
    if active.size > _ACTIVE_MAX:
        active = np.unique(found[found >= 0])[:_ACTIVE_MAX]
    return hi, lo, active


__all__ = ["PointClusters", "cluster_points", "support_max_min"]
