"""A k-d tree partition of the state space adapted to the data (for the reach tubes).

The root is the bounding box of the training states. A node is split at the median of its training
states along its widest coordinate (measured relative to the root's extent, so that states in
different units count alike), or the next widest, as long as both halves keep at least
``min_train`` training states and ``min_held`` held-out states; otherwise it is a leaf. Leaves
tile the root: half-open boxes ``[lo, hi)`` (closed on the root's upper faces), every point of the
root lies in exactly one leaf. Dense regions get small leaves and sparse ones large leaves, so the
number of leaves is about ``min(n_train / min_train, n_held / min_held)`` whatever the dimension
(a uniform grid needs ``(range / h)^n`` cells for the same resolution).

With ``refine_held``, a leaf of that tree (a *model leaf*: one model is fit on its training states) is
split further at the median of its held-out states, as long as both halves keep ``refine_held`` of
them: the finer leaves share their model leaf's model, but each gets its own margin, so a region the
held-out states visit far from the training states does not widen the whole model leaf.

With ``root_extension`` the root reaches beyond the training states' box toward the held-out states;
the outer model leaves grow with it, and the parts of them beyond the training box are cut off as
leaves of their own (one per coordinate on which the leaf reaches beyond: k + 1 leaves, not 2^k; each
cut further in bands, `BANDS`, and refined on its held-out states), sharing the model leaf's model:
what the model does beyond its data does not decide the margin inside (reach-kd gives them models of
their own where it can draw pairs of the system's step, and cuts the wide ones further:
`KDPartition.split`). The tree inside the training box is the same whatever the extension: the
widths are relative to the training states' range, and only the held-out states inside the training
box count toward ``min_held`` there.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from koopman_uq.exceptions import ConfigError, DataError

# the root extension beyond the training box is cut at these fractions of the training range from it,
# so that the pairs far beyond it set neither the margins nor the base near it (reach-kd takes a base
# per band; with the root at 100%, through certify on 27 systems: see reach-kd's table)
BANDS = (0.05, 0.25, 0.5)


@dataclass(frozen=True)
class KDPartition:
    """Leaves ``lo (L, n)``, ``hi (L, n)`` and the tree that finds them.

    Internal nodes are rows of ``split_dim``, ``split_value``, ``left``, ``right``; a child index
    ``>= 0`` is a node, ``-1 - j`` is leaf ``j``. A tree that is a single leaf has no nodes.
    """

    lo: np.ndarray
    hi: np.ndarray
    split_dim: np.ndarray
    split_value: np.ndarray
    left: np.ndarray
    right: np.ndarray
    model: np.ndarray | None = None  # (L,) model leaf of every leaf (None: every leaf is its own)
    beyond: np.ndarray | None = None  # (L,) leaf cut off beyond the training states' box (None: none)

    @property
    def model_of(self) -> np.ndarray:
        """``(L,)`` the model leaf of every leaf (`kd_partition`'s ``refine_held``)."""
        return np.arange(self.n_leaves) if self.model is None else self.model

    @property
    def beyond_of(self) -> np.ndarray:
        """``(L,)`` whether every leaf lies beyond the training states' box (`kd_partition`'s
        ``root_extension``)."""
        return np.zeros(self.n_leaves, dtype=bool) if self.beyond is None else self.beyond

    @property
    def band_of(self) -> np.ndarray:
        """``(L,)`` the band of the root extension every leaf lies in: 0 inside the training states'
        box or touching it, b at least ``BANDS[b - 1]`` x the training range beyond it."""
        inner = ~self.beyond_of
        lo, hi = self.lo[inner].min(axis=0), self.hi[inner].max(axis=0)  # they tile the training box
        span = np.maximum(hi - lo, 1e-300)
        gap = np.maximum(np.max((lo - self.hi) / span, axis=1), np.max((self.lo - hi) / span, axis=1))
        return np.searchsorted(np.asarray(BANDS), gap * (1 + 1e-9), side="right")

    @property
    def n_leaves(self) -> int:
        return self.lo.shape[0]

    @property
    def root_lo(self) -> np.ndarray:
        return self.lo.min(axis=0)

    @property
    def root_hi(self) -> np.ndarray:
        return self.hi.max(axis=0)

    def locate(self, x: np.ndarray) -> np.ndarray:
        """Leaf index of every state ``x (P, n)``; -1 outside the root box."""
        x = np.asarray(x, dtype=float)
        P = x.shape[0]
        inside = np.all((x >= self.root_lo) & (x <= self.root_hi), axis=1)
        out = np.full(P, -1, dtype=np.int64)
        if self.split_dim.size == 0:
            out[inside] = 0
            return out
        node = np.zeros(P, dtype=np.int64)
        active = np.flatnonzero(inside)
        while active.size:
            nd = node[active]
            go_left = x[active, self.split_dim[nd]] < self.split_value[nd]
            child = np.where(go_left, self.left[nd], self.right[nd])
            done = child < 0
            out[active[done]] = -1 - child[done]
            node[active[~done]] = child[~done]
            active = active[~done]
        return out

    def overlapping(self, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        """Indices of the leaves whose closed boxes meet the closed box ``[lo, hi]``."""
        return np.flatnonzero(np.all((self.lo <= hi) & (self.hi >= lo), axis=1))

    def overlapping_many(self, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pairs ``(k, leaf)``, sorted by k, of the closed boxes ``[lo[k], hi[k]]`` (``(K, n)``) and the
        leaves whose closed boxes meet them (a descent of the tree: O(pairs x depth))."""
        lo, hi = np.asarray(lo, dtype=float), np.asarray(hi, dtype=float)
        inside = np.all((hi >= self.root_lo) & (lo <= self.root_hi), axis=1)
        k = np.flatnonzero(inside)
        if self.split_dim.size == 0:
            return k, np.zeros(k.size, dtype=np.int64)
        node = np.zeros(k.size, dtype=np.int64)
        out_k, out_leaf = [], []
        while k.size:
            d, s = self.split_dim[node], self.split_value[node]
            go_l = lo[k, d] <= s
            go_r = hi[k, d] >= s
            k = np.concatenate([k[go_l], k[go_r]])
            child = np.concatenate([self.left[node[go_l]], self.right[node[go_r]]])
            leaf = child < 0
            out_k.append(k[leaf])
            out_leaf.append(-1 - child[leaf])
            k, node = k[~leaf], child[~leaf]
        ks, ls = np.concatenate(out_k), np.concatenate(out_leaf)
        order = np.lexsort((ls, ks))
        return ks[order], ls[order]

    def touching(self) -> tuple[np.ndarray, np.ndarray]:
        """Pairs ``(i, j)``, sorted by i, of the leaves whose closed boxes meet (every leaf meets
        itself): `overlapping_many` of the leaves' own boxes, O(pairs x depth) where the dense
        all-pairs test is O(L^2 n) time and memory."""
        return self.overlapping_many(self.lo, self.hi)

    def split(self, leaves: np.ndarray, dims: np.ndarray,
              values: np.ndarray) -> tuple[KDPartition, np.ndarray]:
        """The partition with every leaf ``leaves[i]`` cut at ``values[i]`` along ``dims[i]`` (strictly
        inside it): its lower half keeps its index, the upper half is a new leaf (the second array, in
        order) with the same model leaf and side of the training box; the rest is unchanged."""
        leaves, dims = np.asarray(leaves, dtype=np.int64), np.asarray(dims, dtype=np.int64)
        values = np.asarray(values, dtype=float)
        L, N = self.n_leaves, self.split_dim.size
        if L == 1 and N == 0:
            raise ConfigError("a partition that is a single leaf has no node to hang a cut on")
        if np.any((values <= self.lo[leaves, dims]) | (values >= self.hi[leaves, dims])):
            raise ConfigError("every cut must lie strictly inside its leaf")
        left, right = self.left.copy(), self.right.copy()
        # the reference to every cut leaf (-1 - j) in its parent node becomes the new node
        ref = np.full(L, -1, dtype=np.int64)
        is_left = np.zeros(L, dtype=bool)
        for side, child in ((True, left), (False, right)):
            at = np.flatnonzero(child < 0)
            ref[-1 - child[at]] = at
            is_left[-1 - child[at]] = side
        nodes = N + np.arange(leaves.size)
        new = L + np.arange(leaves.size)
        parent = ref[leaves]
        left[parent[is_left[leaves]]] = nodes[is_left[leaves]]
        right[parent[~is_left[leaves]]] = nodes[~is_left[leaves]]
        lo, hi = self.lo.copy(), self.hi.copy()
        new_lo, new_hi = lo[leaves].copy(), hi[leaves].copy()
        hi[leaves, dims] = values
        new_lo[np.arange(leaves.size), dims] = values
        return KDPartition(lo=np.concatenate([lo, new_lo]), hi=np.concatenate([hi, new_hi]),
                           split_dim=np.concatenate([self.split_dim, dims]),
                           split_value=np.concatenate([self.split_value, values]),
                           left=np.concatenate([left, -1 - leaves]), right=np.concatenate([right, -1 - new]),
                           model=np.concatenate([self.model_of, self.model_of[leaves]]),
                           beyond=np.concatenate([self.beyond_of, self.beyond_of[leaves]])), new

    def arrays(self) -> dict[str, np.ndarray]:
        return {"lo": self.lo, "hi": self.hi, "split_dim": self.split_dim.astype(float),
                "split_value": self.split_value, "left": self.left.astype(float),
                "right": self.right.astype(float), "model": self.model_of.astype(float),
                "beyond": self.beyond_of.astype(float)}

    @classmethod
    def from_arrays(cls, arrays: dict) -> KDPartition:
        ints = {k: np.asarray(arrays[k]).astype(np.int64) for k in ("split_dim", "left", "right", "model")
                if k in arrays}  # partitions saved before refine_held have no "model"
        beyond = None if "beyond" not in arrays else np.asarray(arrays["beyond"]) > 0  # nor "beyond"
        return cls(lo=np.asarray(arrays["lo"], dtype=float), hi=np.asarray(arrays["hi"], dtype=float),
                   split_value=np.asarray(arrays["split_value"], dtype=float), beyond=beyond, **ints)


def kd_partition(x_train: np.ndarray, x_held: np.ndarray | None = None, min_train: int = 100,
                 min_held: int = 30, refine_held: int = 0, root_extension: float = 0.0,
                 cover=None, slack: float = 0.0) -> KDPartition:
    """Partition the bounding box of ``x_train (P, n)`` (see the module docstring).

    ``x_held (Q, n)`` are held-out states (None or empty: only ``min_train`` constrains the splits);
    held-out states outside the root are ignored. ``refine_held > 0``: model leaves refined on them.
    ``root_extension``: the root reaches beyond the training states' bounding box toward the held-out
    states, as far as they go but at most this fraction of the training states' range on every side
    (the outer model leaves grow; the cuts are still at medians of the training states, and the parts
    beyond the training box become leaves of their own). ``cover`` ``(lo, hi)``: a box the root reaches
    to as well, within the same bound (the domain the data's initial states were drawn from: a test
    starts there, and a start just beyond the training states would leave the partition at once).
    ``slack``: the root reaches this fraction of the training range further than those states and
    that box on every side (within the same bound): a state a little past the furthest one seen.
    """
    x_train = np.asarray(x_train, dtype=float)
    if x_train.ndim != 2 or x_train.shape[0] < 1:
        raise DataError(f"x_train must be (P, n) with P >= 1, got shape {x_train.shape}")
    if int(min_train) < 1:
        raise ConfigError(f"min_train must be >= 1, got {min_train}")
    if not float(root_extension) >= 0:
        raise ConfigError(f"root_extension must be >= 0 (a fraction of the training range), got "
                          f"{root_extension}")
    if not float(slack) >= 0:
        raise ConfigError(f"slack must be >= 0 (a fraction of the training range), got {slack}")
    n = x_train.shape[1]
    held = np.empty((0, n)) if x_held is None else np.asarray(x_held, dtype=float)
    root_lo, root_hi = x_train.min(axis=0), x_train.max(axis=0)
    train_lo, train_above, span = root_lo.copy(), np.nextafter(root_hi, np.inf), root_hi - root_lo
    if float(root_extension) > 0:
        want_lo, want_hi = root_lo.copy(), root_hi.copy()
        if held.shape[0]:
            want_lo, want_hi = np.minimum(want_lo, held.min(axis=0)), np.maximum(want_hi, held.max(axis=0))
        if cover is not None:
            c_lo, c_hi = (np.asarray(b, dtype=float).reshape(n) for b in cover)
            want_lo, want_hi = np.minimum(want_lo, c_lo), np.maximum(want_hi, c_hi)
        want_lo, want_hi = want_lo - float(slack) * span, want_hi + float(slack) * span
        reach = float(root_extension) * span
        root_lo = np.maximum(want_lo, root_lo - reach)
        root_hi = np.minimum(want_hi, root_hi + reach)
    # the tree inside the training box independent of the extension (module docstring; before, a 50%
    # extension changed the rotor oscillator's inner leaves, their fits and margins: 46 -> 33 of 50
    # tests; see reach-kd's table)
    extent = np.where(span > 0, span, 1.0)
    held = held[np.all((held >= root_lo) & (held <= root_hi), axis=1)]
    in_train = np.all((held >= train_lo) & (held < train_above), axis=1)
    need_held = int(min_held) if in_train.any() else 0
    leaves_lo, leaves_hi = [], []
    split_dim, split_value, left, right, model, beyond = [], [], [], [], [], []

    def split(pts: np.ndarray, ok, lo: np.ndarray, hi: np.ndarray):
        """The first cut at the median of ``pts`` along their widest coordinates (relative to the
        root) for which ``ok(dimension, value)`` holds: (dimension, value, the left box's hi, the right
        box's lo), or None."""
        width = (pts.max(axis=0) - pts.min(axis=0)) / extent
        for d in np.argsort(-width, kind="stable"):
            if width[d] <= 0:
                break
            s = float(np.median(pts[:, d]))
            if s <= pts[:, d].min():  # many equal values: split just above the smallest
                s = float(np.min(pts[pts[:, d] > pts[:, d].min(), d]))
            if ok(d, s):
                lhi, rlo = hi.copy(), lo.copy()
                lhi[d], rlo[d] = s, s
                return int(d), s, lhi, rlo
        return None

    def node_of(d: int, s: float) -> int:
        split_dim.append(d)
        split_value.append(s)
        left.append(0)
        right.append(0)
        return len(split_dim) - 1

    def refine(hi_idx: np.ndarray, lo: np.ndarray, hi: np.ndarray, m: int, out: bool = False) -> int:
        """Subtree of model leaf ``m`` over [lo, hi), split on its held-out states (``out``: beyond the
        training states' box)."""
        pts = held[hi_idx]
        cut = None
        if int(refine_held) > 0 and pts.shape[0] >= 2 * int(refine_held):
            def ok(d, s):
                below = pts[:, d] < s
                return min(below.sum(), (~below).sum()) >= int(refine_held)
            cut = split(pts, ok, lo, hi)
        if cut is None:
            leaves_lo.append(lo)
            leaves_hi.append(hi)
            model.append(m)
            beyond.append(out)
            return -len(leaves_lo)
        d, s, lhi, rlo = cut
        node = node_of(d, s)
        below = pts[:, d] < s
        left[node] = refine(hi_idx[below], lo, lhi, m, out)
        right[node] = refine(hi_idx[~below], rlo, hi, m, out)
        return node

    def peel(hi_idx: np.ndarray, lo: np.ndarray, hi: np.ndarray, m: int) -> int:
        """Subtree of model leaf ``m`` over [lo, hi): the parts beyond the training states' box (the
        root extension) cut off as leaves of their own, so that their margins are their own."""
        for d in range(n):
            if lo[d] < train_lo[d] < hi[d]:  # [lo, train_lo) is beyond
                s = float(train_lo[d])
            elif lo[d] < train_above[d] < hi[d]:  # [train_above, hi] is beyond; train_hi stays inside
                s = float(train_above[d])
            else:
                continue
            node = node_of(d, s)
            below = held[hi_idx, d] < s
            lhi, rlo = hi.copy(), lo.copy()
            lhi[d], rlo[d] = s, s
            # the part beyond is cut in bands only (`beyond_bands`); the rest is peeled on the others
            if s == train_lo[d]:
                left[node] = beyond_bands(hi_idx[below], lo, lhi, m, d, -1)
                right[node] = peel(hi_idx[~below], rlo, hi, m)
            else:
                left[node] = peel(hi_idx[below], lo, lhi, m)
                right[node] = beyond_bands(hi_idx[~below], rlo, hi, m, d, +1)
            return node
        return refine(hi_idx, lo, hi, m)

    def beyond_bands(hi_idx: np.ndarray, lo: np.ndarray, hi: np.ndarray, m: int, d: int, side: int) -> int:
        """Subtree of the part of model leaf ``m`` beyond the training box along ``d`` (below it: side
        -1, above: +1), cut at `BANDS` x the training range from the box: the margins near the data are
        not set by pairs far beyond it."""
        for band in BANDS:
            s = float(train_lo[d] - band * span[d] if side < 0 else train_above[d] + band * span[d])
            if lo[d] < s < hi[d]:
                node = node_of(d, s)
                below = held[hi_idx, d] < s
                lhi, rlo = hi.copy(), lo.copy()
                lhi[d], rlo[d] = s, s
                left[node] = beyond_bands(hi_idx[below], lo, lhi, m, d, side)
                right[node] = beyond_bands(hi_idx[~below], rlo, hi, m, d, side)
                return node
        return refine(hi_idx, lo, hi, m, out=True)

    def build(ti: np.ndarray, hi_idx: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> int:
        """Node index (>= 0) or -1 - leaf index of the subtree over the box [lo, hi)."""
        pts = x_train[ti]
        inner = hi_idx[in_train[hi_idx]]  # the held-out states inside the training box

        def ok(d, s):
            below, hb = pts[:, d] < s, held[inner, d] < s
            return (min(below.sum(), (~below).sum()) >= int(min_train)
                    and min(hb.sum(), (~hb).sum()) >= need_held)
        cut = split(pts, ok, lo, hi)
        if cut is None:  # a model leaf: the next index (leaves are appended in order)
            return peel(hi_idx, lo, hi, model[-1] + 1 if model else 0)
        d, s, lhi, rlo = cut
        node = node_of(d, s)
        below, hb = pts[:, d] < s, held[hi_idx, d] < s
        left[node] = build(ti[below], hi_idx[hb], lo, lhi)
        right[node] = build(ti[~below], hi_idx[~hb], rlo, hi)
        return node

    build(np.arange(x_train.shape[0]), np.arange(held.shape[0]), root_lo.copy(), root_hi.copy())
    return KDPartition(model=np.array(model, dtype=np.int64), beyond=np.array(beyond, dtype=bool),
                       lo=np.array(leaves_lo), hi=np.array(leaves_hi),
                       split_dim=np.array(split_dim, dtype=np.int64),
                       split_value=np.array(split_value, dtype=float),
                       left=np.array(left, dtype=np.int64), right=np.array(right, dtype=np.int64))
