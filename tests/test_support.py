import numpy as np
import pytest

from koopman_uq.exceptions import DimensionError
from koopman_uq.tubes.hull import hull_support_table
from koopman_uq.tubes.support import cluster_points, support_max_min


def _manifold_points(P=6000, N=30, seed=0, noise=1e-3):
    """Points on a smooth 3-dimensional surface in R^N plus a little noise, like a model's residuals."""
    rng = np.random.default_rng(seed)
    s = rng.uniform(-1, 1, size=(P, 3))
    M1, M2 = rng.normal(size=(3, N)), rng.normal(size=(6, N))
    feats = np.concatenate([s[:, :1] * s[:, 1:2], s[:, 1:2] ** 2, np.sin(2 * s[:, :1]), s[:, 2:] * s[:, :1],
                            s[:, 2:] ** 3, np.cos(s[:, 1:2])], axis=1)
    return s @ M1 + feats @ M2 + noise * rng.normal(size=(P, N)), rng


@pytest.mark.parametrize("leaf", [64, 512, 10_000])
def test_pruned_maxima_equal_the_enumeration_and_are_rounded_outward(leaf):
    W, rng = _manifold_points()
    pc = cluster_points(W, leaf=leaf)
    assert sorted(pc.index.tolist()) == list(range(W.shape[0]))  # every point in one group
    G = rng.normal(size=(300, W.shape[1])) * rng.uniform(1e-3, 1e6, size=(300, 1))
    active = None
    for part in np.array_split(G, 3):  # later calls start from the maximisers of earlier ones
        hi, lo, active = support_max_min(pc, part, want_min=True, active=active)
        prod = part @ W.T
        exact_hi, exact_lo = prod.max(axis=1), prod.min(axis=1)
        scale = np.abs(part).sum(axis=1) * np.abs(W).max()
        assert np.all(hi >= exact_hi) and np.all(lo <= exact_lo)
        np.testing.assert_array_less(hi - exact_hi, 1e-12 * scale)
        np.testing.assert_array_less(exact_lo - lo, 1e-12 * scale)
    assert 0 < active.size <= W.shape[0]


def test_every_group_lies_in_its_enclosure():
    """The bound of each group over 10 000 random directions is at or above the group's maximum."""
    W, rng = _manifold_points(P=3000, seed=2)
    pc = cluster_points(W, leaf=200)
    G = rng.normal(size=(10_000, W.shape[1]))
    Gf = G @ pc.frame
    k = pc.axes.shape[2]
    for c in range(pc.n_groups):
        X = pc.points[pc.starts[c]:pc.starts[c + 1]]
        bound = (Gf @ pc.centers[c] + np.abs(Gf[:, :k] @ pc.axes[c].T) @ pc.axis_half[c]
                 + np.abs(Gf) @ pc.rest_half[c])
        assert np.all((G @ X.T).max(axis=1) <= bound + 1e-12)
        assert np.all((G @ X.T).min(axis=1) >= 2 * Gf @ pc.centers[c] - bound - 1e-12)


def test_non_finite_directions_give_nan_and_the_table_falls_back_to_enumeration():
    W, rng = _manifold_points(P=500, N=5)
    G = rng.normal(size=(4, 5))
    G[1, 2] = np.inf
    hi, _, _ = support_max_min(cluster_points(W, leaf=50), G)
    assert np.isnan(hi[1]) and np.all(np.isfinite(hi[[0, 2, 3]]))
    # an exploding Phi: the table matches the enumeration wherever that one is finite
    Phi = np.eye(5) * 1e80
    a, _ = hull_support_table(Phi, G[[0]], W, 8, prune=True)
    b, _ = hull_support_table(Phi, G[[0]], W, 8, prune=False, fast=False)
    finite = np.isfinite(b)
    np.testing.assert_allclose(a[finite], b[finite], rtol=1e-12)
    assert np.array_equal(np.isfinite(a), finite)


def test_bad_shapes_raise_dimension_error():
    with pytest.raises(DimensionError):
        cluster_points(np.zeros((0, 3)))
    pc = cluster_points(np.random.default_rng(0).normal(size=(20, 3)))
    with pytest.raises(DimensionError):
        support_max_min(pc, np.ones((2, 4)))
