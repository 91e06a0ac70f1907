import numpy as np
import pytest

from koopman_uq.certify.coverage import check_coverage
from koopman_uq.exceptions import DataError, DimensionError


def test_hand_computed_coverage_and_ratios():
    x_hat = np.zeros((5, 2))
    x_true = np.array([[0.0, 0.0], [3.0, 4.0], [0.0, 1.0], [0.0, 2.0], [1.0, 0.0]])
    radius = np.array([0.0, 10.0, 0.5, 4.0, np.inf])
    rep = check_coverage(x_true, x_hat, radius)
    np.testing.assert_allclose(rep.error, [0, 5, 1, 2, 1])
    np.testing.assert_array_equal(rep.inside, [True, True, False, True, True])
    assert rep.first_violation == 2 and rep.coverage == 0.8 and not rep.all_inside
    # ratio: both zero -> 1; else radius / error; inf radius -> inf
    np.testing.assert_allclose(rep.ratio, [1.0, 2.0, 0.5, 2.0, np.inf])
    assert rep.n_zero_error == 1
    assert rep.median_ratio == 2.0 and rep.max_ratio == np.inf and rep.min_ratio == 0.5
    assert rep.summary()["first_violation"] == 2


def test_zero_error_with_positive_radius_is_infinite_ratio_and_nan_radius_is_outside():
    rep = check_coverage(np.zeros((3, 1)), np.zeros((3, 1)), np.array([1.0, 1.0, np.nan]))
    assert np.isinf(rep.ratio[0]) and np.isnan(rep.ratio[2])
    assert rep.first_violation == 2 and np.isnan(rep.median_ratio)


def test_bad_shapes_and_values():
    with pytest.raises(DimensionError):
        check_coverage(np.zeros((3, 2)), np.zeros((3, 1)), np.zeros(3))
    with pytest.raises(DimensionError):
        check_coverage(np.zeros((3, 2)), np.zeros((3, 2)), np.zeros(4))
    with pytest.raises(DataError):
        check_coverage(np.zeros((3, 2)), np.full((3, 2), np.nan), np.zeros(3))
    with pytest.raises(DataError):
        check_coverage(np.zeros((3, 2)), np.zeros((3, 2)), -np.ones(3))
