import numpy as np
import pytest

from koopman_uq.exceptions import ConfigError, DataError
from koopman_uq.tubes.partition import BANDS, KDPartition, kd_partition


def _cloud(seed=0, n=3):
    rng = np.random.default_rng(seed)
    # dense in the middle, sparse outside: the leaves must follow the density
    x = np.concatenate([rng.normal(scale=0.3, size=(6000, n)), rng.uniform(-2, 2, size=(1500, n))])
    held = np.concatenate([rng.normal(scale=0.3, size=(2000, n)), rng.uniform(-2, 2, size=(500, n))])
    return x, held


def test_leaves_tile_the_root_and_hold_enough_pairs():
    x, held = _cloud()
    part = kd_partition(x, held, min_train=60, min_held=20)
    assert part.n_leaves > 20
    leaf = part.locate(x)
    assert np.all(leaf >= 0)
    # each point lies in the half-open box of its leaf (closed on the root's upper faces)
    lo, hi = part.lo[leaf], part.hi[leaf]
    on_top = np.isclose(x, part.root_hi) & (hi == part.root_hi)
    assert np.all((x >= lo) & ((x < hi) | on_top))
    assert np.bincount(leaf, minlength=part.n_leaves).min() >= 60
    h_leaf = part.locate(held)
    assert np.bincount(h_leaf[h_leaf >= 0], minlength=part.n_leaves).min() >= 20
    # dense regions get small leaves
    vol = np.prod(part.hi - part.lo, axis=1)
    centre = np.all(np.abs((part.lo + part.hi) / 2) < 0.3, axis=1)
    assert np.median(vol[centre]) < 0.1 * np.median(vol[~centre])
    # the leaves' volumes add up to the root's (a tiling: no gaps, no overlaps)
    assert vol.sum() == pytest.approx(np.prod(part.root_hi - part.root_lo), rel=1e-9)


def test_points_outside_the_root_have_no_leaf():
    x, held = _cloud(1, n=2)
    part = kd_partition(x, held, 50, 10)
    far = np.array([[10.0, 0.0], [0.0, -10.0]])
    assert np.all(part.locate(far) == -1)


def test_box_queries_match_brute_force():
    x, held = _cloud(2)
    part = kd_partition(x, held, 40, 10)
    rng = np.random.default_rng(3)
    lo = rng.uniform(-2.5, 1.5, size=(400, 3))
    hi = lo + rng.uniform(0, 1.0, size=(400, 3))
    ki, li = part.overlapping_many(lo, hi)
    meet = np.all((part.lo[None] <= hi[:, None]) & (part.hi[None] >= lo[:, None]), axis=2)
    k2, l2 = np.nonzero(meet)
    assert np.array_equal(ki, k2) and np.array_equal(li, l2)
    for k in range(0, 400, 37):
        assert np.array_equal(part.overlapping(lo[k], hi[k]), l2[k2 == k])


def test_touching_leaves_match_brute_force_with_the_extension_and_refinement():
    """Leaves meet along the cuts (closed boxes): the tree's descent finds exactly the pairs the
    all-pairs test does, beyond the training box and among refined leaves too."""
    x, held = _cloud(5)
    part = kd_partition(x, held * 1.3, min_train=60, min_held=20, refine_held=30, root_extension=0.25)
    assert part.beyond_of.any() and part.n_leaves > part.model_of.max() + 1
    i, j = part.touching()
    meet = np.all((part.lo[:, None] <= part.hi[None]) & (part.hi[:, None] >= part.lo[None]), axis=2)
    i2, j2 = np.nonzero(meet)
    assert np.array_equal(i, i2) and np.array_equal(j, j2)
    assert np.all(meet[np.arange(part.n_leaves), np.arange(part.n_leaves)])


def test_round_trip_and_bad_input():
    x, held = _cloud(4, n=2)
    part = kd_partition(x, held, 50, 10)
    back = KDPartition.from_arrays(part.arrays())
    assert np.array_equal(back.locate(x), part.locate(x))
    with pytest.raises(ConfigError, match="min_train"):
        kd_partition(x, held, min_train=0)
    with pytest.raises(DataError, match="x_train"):
        kd_partition(np.zeros((0, 2)))
    single = kd_partition(x[:10], None, min_train=50)
    assert single.n_leaves == 1 and np.all(single.locate(x[:10]) == 0)


def test_refined_leaves_tile_their_model_leaves_and_hold_enough_held_out_states():
    x, held = _cloud(5)
    coarse = kd_partition(x, held, min_train=300, min_held=20)
    part = kd_partition(x, held, min_train=300, min_held=20, refine_held=40)
    assert part.n_leaves > coarse.n_leaves
    model = part.model_of
    assert np.array_equal(np.unique(model), np.arange(coarse.n_leaves))
    # every refined leaf lies in its model leaf, and the model leaves are the coarse partition's
    m_lo = np.array([part.lo[model == c].min(axis=0) for c in range(coarse.n_leaves)])
    m_hi = np.array([part.hi[model == c].max(axis=0) for c in range(coarse.n_leaves)])
    assert np.array_equal(m_lo, coarse.lo) and np.array_equal(m_hi, coarse.hi)
    assert np.array_equal(model[part.locate(x)], coarse.locate(x))
    # still a tiling, each refined leaf with its held-out states
    vol = np.prod(part.hi - part.lo, axis=1)
    assert vol.sum() == pytest.approx(np.prod(part.root_hi - part.root_lo), rel=1e-9)
    h_leaf = part.locate(held)
    assert np.bincount(h_leaf[h_leaf >= 0], minlength=part.n_leaves).min() >= 20
    refined = np.bincount(model) > 1
    assert np.bincount(h_leaf[h_leaf >= 0], minlength=part.n_leaves)[refined[model]].min() >= 40
    back = KDPartition.from_arrays(part.arrays())
    assert np.array_equal(back.model_of, model) and np.array_equal(back.locate(held), h_leaf)


def test_root_reaches_toward_the_held_out_states_by_at_most_the_extension():
    """The root grows to the held-out states where they lie beyond the training box, by at most the
    given fraction of the training range, and not at all on a side without any; the leaves still tile
    it, and held-out states in the extension are kept (counted by the leaves), those beyond it not; the
    extension is cut off as leaves of their own that share the models of leaves inside."""
    rng = np.random.default_rng(4)
    x = rng.uniform(0, 1, size=(4000, 2))
    held = np.column_stack([rng.uniform(0.2, 1.3, 3000), rng.uniform(0.0, 1.04, 3000)])
    plain = kd_partition(x, held, min_train=200, min_held=20)
    part = kd_partition(x, held, min_train=200, min_held=20, root_extension=0.1)
    lo, hi, span = x.min(axis=0), x.max(axis=0), x.max(axis=0) - x.min(axis=0)
    np.testing.assert_array_equal(plain.root_lo, lo)
    np.testing.assert_array_equal(plain.root_hi, hi)
    np.testing.assert_array_equal(part.root_lo, lo)  # no held-out state below the training box
    np.testing.assert_allclose(part.root_hi, [hi[0] + 0.1 * span[0], held[:, 1].max()])
    np.testing.assert_allclose(np.prod(part.hi - part.lo, axis=1).sum(), np.prod(part.root_hi - part.root_lo))
    inside = np.all(held <= part.root_hi, axis=1)
    assert 0 < (~inside).sum() and np.all(part.locate(held[inside]) >= 0)
    assert np.all(part.locate(held[~inside]) == -1)
    assert np.all(part.locate(x) >= 0)
    # the extension is cut off as leaves of its own, each sharing the model of a leaf inside
    beyond = np.any((part.lo > hi) | (part.hi <= lo), axis=1)
    inside_leaf = ~beyond & np.all((part.lo >= lo) & (part.hi <= np.nextafter(hi, np.inf)), axis=1)
    assert beyond.any() and np.all(beyond | inside_leaf)  # no leaf straddles the training box
    assert not np.isin(part.locate(x), np.flatnonzero(beyond)).any()
    model_of = part.model_of
    assert set(model_of[beyond]) <= set(model_of[~beyond])
    assert part.n_leaves > model_of.max() + 1
    assert np.array_equal(part.beyond_of, beyond) and not plain.beyond_of.any()  # the partition says so
    back = part.arrays()
    assert np.array_equal(KDPartition.from_arrays(back).beyond_of, beyond)
    back.pop("beyond")  # a partition saved before the cut: no leaf beyond
    assert not KDPartition.from_arrays(back).beyond_of.any()
    with pytest.raises(ConfigError, match="root_extension must be >= 0"):
        kd_partition(x, held, min_train=200, root_extension=-0.1)


def test_leaves_inside_the_training_box_do_not_depend_on_the_extension():
    """The extension changes only the leaves beyond the training box: inside it the same leaves (boxes
    and model leaves) for every extension, though held-out states beyond it and a wider root would
    change which coordinate is widest and which cuts keep enough held-out states. Beyond it, the
    leaves are cut at the bands."""
    rng = np.random.default_rng(6)
    x = rng.uniform(0, 1, size=(6000, 3)) ** 2  # dense near 0: leaves of many sizes
    held = np.concatenate([rng.uniform(0, 1, size=(3000, 3)) ** 2,
                           rng.uniform([-0.8, 0.0, 0.0], [0.0, 1.0, 1.6], size=(3000, 3))])
    inner = []
    for extension in (0.0, 0.1, 0.25, 0.5):
        part = kd_partition(x, held, min_train=150, min_held=20, refine_held=40, root_extension=extension)
        keep = ~part.beyond_of
        order = np.lexsort(part.lo[keep].T)
        inner.append((part.lo[keep][order], part.hi[keep][order], part.model_of[keep][order]))
        if extension:
            assert part.beyond_of.any() and part.root_lo[0] < x[:, 0].min()
        if extension > BANDS[0]:  # the extension is cut at the band: no leaf straddles it
            cut = x[:, 0].min() - BANDS[0] * np.ptp(x[:, 0])
            assert not np.any((part.lo[:, 0] < cut) & (part.hi[:, 0] > cut))
            assert np.any(part.hi[:, 0] == cut) and part.root_lo[0] < cut
    for lo, hi, model in inner[1:]:
        np.testing.assert_array_equal(lo, inner[0][0])
        np.testing.assert_array_equal(np.minimum(hi, x.max(axis=0)), np.minimum(inner[0][1], x.max(axis=0)))
        # the model leaves are numbered in the same order: the same grouping
        assert np.array_equal(model, inner[0][2])


def test_root_covers_a_given_box_within_the_extension_only():
    """``cover`` (the data's x0 box) joins the held-out states in what the root reaches to, by at most
    the extension; the parts beyond the training box are leaves of their own."""
    rng = np.random.default_rng(5)
    x = rng.uniform(0.1, 1, size=(4000, 2))
    held = rng.uniform(0.1, 1, size=(2000, 2))
    lo, hi, span = x.min(axis=0), x.max(axis=0), x.max(axis=0) - x.min(axis=0)
    part = kd_partition(x, held, min_train=200, min_held=20, root_extension=0.1,
                        cover=(np.array([0.095, -5.0]), np.array([1.0, 1.0])))
    np.testing.assert_allclose(part.root_lo, [min(lo[0], 0.095), lo[1] - 0.1 * span[1]])  # capped
    np.testing.assert_array_equal(part.root_hi, [1.0, 1.0])  # the cover's top, beyond the data
    assert part.locate(np.array([[0.095, 0.5]]))[0] >= 0
    assert part.beyond_of[part.locate(np.array([[0.095, 0.5], [0.5, lo[1] - 0.05]]))].all()
    assert not part.beyond_of[part.locate(x)].any()
    np.testing.assert_allclose(np.prod(part.hi - part.lo, axis=1).sum(), np.prod(part.root_hi - part.root_lo))
    plain = kd_partition(x, held, min_train=200, min_held=20, root_extension=0.0, cover=(lo - 1, hi + 1))
    np.testing.assert_array_equal(plain.root_lo, lo)  # no extension: the training box


def test_root_reaches_the_slack_past_the_states_seen_within_the_extension():
    """``slack``: the root reaches that fraction of the training range past the held-out states and
    the cover on every side, a side without any included, and never past the extension; the leaves
    inside the training box are the same."""
    rng = np.random.default_rng(7)
    x = rng.uniform(0, 1, size=(4000, 2))
    held = np.column_stack([rng.uniform(0.2, 1.05, 3000), rng.uniform(0.0, 1.0, 3000)])
    lo, hi, span = x.min(axis=0), x.max(axis=0), x.max(axis=0) - x.min(axis=0)
    plain = kd_partition(x, held, min_train=200, min_held=20, root_extension=0.5)
    part = kd_partition(x, held, min_train=200, min_held=20, root_extension=0.5, slack=0.1)
    seen_lo, seen_hi = np.minimum(lo, held.min(axis=0)), np.maximum(hi, held.max(axis=0))
    assert seen_hi[0] > hi[0] + 0.04 and seen_lo[0] == lo[0]  # held-out states beyond on one side only
    np.testing.assert_allclose(part.root_hi, seen_hi + 0.1 * span)
    np.testing.assert_allclose(part.root_lo, seen_lo - 0.1 * span)
    np.testing.assert_array_equal(plain.root_lo, seen_lo)  # without slack: as far as they go
    capped = kd_partition(x, held, min_train=200, min_held=20, root_extension=0.05, slack=0.1)
    np.testing.assert_allclose(capped.root_hi, hi + 0.05 * span)
    assert not part.beyond_of[part.locate(x)].any()
    order = [np.lexsort(a.lo[~a.beyond_of].T) for a in (plain, part)]
    np.testing.assert_array_equal(plain.lo[~plain.beyond_of][order[0]], part.lo[~part.beyond_of][order[1]])
    np.testing.assert_allclose(np.prod(part.hi - part.lo, axis=1).sum(), np.prod(part.root_hi - part.root_lo))
    with pytest.raises(ConfigError, match="slack must be >= 0"):
        kd_partition(x, held, min_train=200, root_extension=0.1, slack=-0.1)


def test_a_cut_leaf_gives_its_upper_half_to_a_new_leaf_and_the_rest_stays():
    """`KDPartition.split`: every cut leaf keeps its lower half and index, its upper half is a new leaf
    with its model leaf and side of the training box; the leaves still tile the root, every point
    outside the cut leaves keeps its leaf, and the cut partition round-trips."""
    x, held = _cloud(3)
    part = kd_partition(x, held, min_train=100, min_held=20, root_extension=0.5)
    rng = np.random.default_rng(1)
    cut = rng.choice(part.n_leaves, size=20, replace=False)
    d = rng.integers(0, 3, cut.size)
    s = part.lo[cut, d] + rng.uniform(0.2, 0.8, cut.size) * (part.hi[cut, d] - part.lo[cut, d])
    new, halves = part.split(cut, d, s)
    assert np.array_equal(halves, part.n_leaves + np.arange(cut.size))
    assert np.array_equal(new.model_of[halves], part.model_of[cut])
    assert np.array_equal(new.beyond_of[halves], part.beyond_of[cut])
    np.testing.assert_array_equal(new.hi[cut, d], s)
    np.testing.assert_array_equal(new.lo[halves, d], s)
    pts = rng.uniform(part.root_lo, part.root_hi, size=(50_000, 3))
    was, now = part.locate(pts), new.locate(pts)
    assert np.all(now >= 0) and np.all((pts >= new.lo[now]) & (pts <= new.hi[now]))
    # a point of a cut leaf moves to its new half where it lies at or above the cut; no other moves
    of = {int(c): i for i, c in enumerate(cut)}
    i = np.array([of.get(int(w), -1) for w in was])
    above = (i >= 0) & (pts[np.arange(pts.shape[0]), d[i]] >= s[i])
    np.testing.assert_array_equal(now, np.where(above, halves[i], was))
    vol = np.prod(new.hi - new.lo, axis=1)
    assert vol.sum() == pytest.approx(np.prod(part.root_hi - part.root_lo), rel=1e-9)
    back = KDPartition.from_arrays(new.arrays())
    assert np.array_equal(back.locate(pts), now) and np.array_equal(back.beyond_of, new.beyond_of)
    with pytest.raises(ConfigError, match="strictly inside"):
        part.split(cut[:1], d[:1], part.hi[cut[:1], d[:1]])
