import math

import numpy as np
import pytest

from koopman_uq.exceptions import ConfigError, DimensionError, NotFittedError
from koopman_uq.lifting import RBFLift, thin_plate


def test_thin_plate_hand_computed_values():
    # r = 5, 1, 0.5, 0 (r2 = 25, 1, 0.25, 0)
    r2 = np.array([25.0, 1.0, 0.25, 0.0])
    np.testing.assert_allclose(thin_plate(r2, "r2logr"),
                               [25 * math.log(5), 0.0, 0.25 * math.log(0.5), 0.0], rtol=1e-15)
    np.testing.assert_allclose(thin_plate(r2, "rlogr"),
                               [5 * math.log(5), 0.0, 0.5 * math.log(0.5), 0.0], rtol=1e-15)
    assert 25 * math.log(5) == pytest.approx(40.23594781085251)
    with pytest.raises(ConfigError, match="kernel"):
        thin_plate(r2, "gauss")


@pytest.mark.parametrize("kernel", ["r2logr", "rlogr"])
def test_lift_layout_and_values(kernel):
    centers = np.array([[0.0, 0.0], [3.0, 4.0], [1.0, 1.0]])
    lift = RBFLift(kernel=kernel, centers=centers).fit(np.zeros((1, 2)))
    x = np.array([[0.0, 0.0], [3.0, 4.0], [1.0, 0.0]])
    z = lift.transform(x)
    assert z.shape == (3, 5) and lift.n_output_ == 5
    np.testing.assert_array_equal(z[:, :2], x)  # the state comes first
    phi = (lambda r: r * r * math.log(r)) if kernel == "r2logr" else (lambda r: r * math.log(r))
    expected = np.array([[0.0, phi(5.0), phi(math.sqrt(2))],
                         [phi(5.0), 0.0, phi(math.sqrt(13))],
                         [phi(1.0), phi(math.sqrt(20)), phi(1.0)]])
    np.testing.assert_allclose(z[:, 2:], expected, rtol=1e-14, atol=0)
    assert np.all(np.isfinite(z))


def test_lift_matches_direct_formula_on_many_points_and_any_batch_shape():
    rng = np.random.default_rng(0)
    lift = RBFLift(n_centers=37, random_state=3).fit(np.zeros((1, 3)))
    x = rng.uniform(-1.5, 1.5, size=(10_000, 3))  # more rows than one block
    x[17] = lift.centers_[5]  # exactly at a center: r = 0 -> 0
    d2 = ((x[:, None, :] - lift.centers_[None]) ** 2).sum(-1)
    ref = 0.5 * d2 * np.log(np.where(d2 > 0, d2, 1.0))
    z = lift.transform(x)
    np.testing.assert_allclose(z[:, 3:], ref, rtol=1e-12, atol=1e-15)
    assert z[17, 3 + 5] == 0.0
    np.testing.assert_array_equal(lift.transform(x.reshape(20, 500, 3)), z.reshape(20, 500, 40))


def test_centers_are_seeded_and_in_the_domain():
    a = RBFLift(random_state=1).fit(np.zeros((1, 2)))
    b = RBFLift(random_state=1).fit(np.zeros((1, 2)))
    c = RBFLift(random_state=2).fit(np.zeros((1, 2)))
    np.testing.assert_array_equal(a.centers_, b.centers_)
    assert not np.array_equal(a.centers_, c.centers_)
    assert a.centers_.shape == (100, 2) and np.all(np.abs(a.centers_) <= 1)
    x = np.random.default_rng(0).uniform([0, 10], [5, 20], size=(500, 2))
    d = RBFLift(n_centers=400, domain="data").fit(x)
    assert np.all(d.centers_ >= x.min(0)) and np.all(d.centers_ <= x.max(0))
    assert d.centers_[:, 1].min() > 10
    e = RBFLift(n_centers=10, domain=([0, 0], [2, 3])).fit(x)
    assert np.all(e.centers_ <= [2, 3]) and np.all(e.centers_ >= 0)
    no_state = RBFLift(n_centers=10, include_state=False).fit(x)
    assert no_state.transform(x).shape == (500, 10)


def test_bad_arguments():
    with pytest.raises(NotFittedError):
        RBFLift().transform(np.zeros((2, 2)))
    with pytest.raises(ConfigError, match="kernel"):
        RBFLift(kernel="gauss").fit(np.zeros((1, 2)))
    with pytest.raises(ConfigError, match="n_centers"):
        RBFLift(n_centers=0).fit(np.zeros((1, 2)))
    with pytest.raises(ConfigError, match="domain"):
        RBFLift(domain="sphere").fit(np.zeros((1, 2)))
    with pytest.raises(DimensionError, match="centers"):
        RBFLift(centers=np.zeros((4, 3))).fit(np.zeros((1, 2)))
    lift = RBFLift().fit(np.zeros((1, 2)))
    with pytest.raises(DimensionError):
        lift.transform(np.zeros((5, 3)))


def test_transform_into_a_column_block():
    lift = RBFLift(n_centers=7).fit(np.zeros((1, 2)))
    x = np.random.default_rng(1).uniform(-1, 1, (50, 2))
    big = np.full((50, 12), 7.0)
    assert lift.transform(x, out=big[:, :9]) is not None
    np.testing.assert_array_equal(big[:, :9], lift.transform(x))
    np.testing.assert_array_equal(big[:, 9:], 7.0)  # the other columns are untouched
    fbig = np.asfortranarray(np.full((50, 12), 7.0))
    lift.transform(x, out=fbig[:, 1:10])
    np.testing.assert_array_equal(fbig[:, 1:10], lift.transform(x))
    np.testing.assert_array_equal(fbig[:, [0, 10, 11]], 7.0)
    with pytest.raises(DimensionError, match="out"):
        lift.transform(x, out=np.empty((50, 8)))
