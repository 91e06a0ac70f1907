import numpy as np
import pytest
from _tube_fixtures import data_from_residuals, linear_state_model

from koopman_uq.certify.residuals import ResidualSet, residual_box, residual_set
from koopman_uq.exceptions import ConfigError, DataError, DimensionError


def test_inf_and_box_kinds_hand_computed():
    w = np.array([[0.1, -0.5, 0.0], [-0.3, 0.2, 0.05]])
    inf = residual_box(w, kind="inf", split_name="train")
    assert inf.w_max == 0.5 and inf.split == "train" and inf.n_residuals == 2
    np.testing.assert_array_equal(inf.half_widths, [0.5, 0.5, 0.5])
    box = residual_box(w, kind="box")
    np.testing.assert_array_equal(box.half_widths, [0.3, 0.5, 0.05])
    np.testing.assert_array_equal(box.lower, [-0.3, -0.5, 0.0])
    np.testing.assert_array_equal(box.upper, [0.1, 0.2, 0.05])
    assert np.all(box.box.contains(w)) and np.all(inf.box.contains(w))


def test_heldout_check_counts_outside_and_excess():
    W = residual_box(np.array([[1.0, -2.0]]), kind="box")
    chk = W.check_residuals(np.array([[0.5, 1.0], [1.5, 0.0], [0.0, -2.5], [1.0, 2.0]]), "validation")
    assert chk.n_outside == 2 and chk.fraction_outside == 0.5
    assert chk.max_excess == pytest.approx(0.5) and chk.max_ratio == pytest.approx(1.5)
    assert not chk.all_inside and chk.split == "validation"


def test_residual_set_from_model_records_split_and_check():
    rng = np.random.default_rng(0)
    A = np.array([[0.9, 0.1], [0.0, 0.8]])
    model = linear_state_model(A, np.array([[0.0], [1.0]]))
    u = rng.uniform(-1, 1, (4, 30, 1))
    w = rng.uniform(-0.01, 0.01, (4, 30, 2))
    data = data_from_residuals(model, rng.uniform(-1, 1, (4, 2)), u, w)
    held = data_from_residuals(model, np.zeros((2, 2)), u[:2], 2 * w[:2])
    W = residual_set(model, data, kind="inf", split_name="train", holdout=held)
    assert W.w_max == pytest.approx(np.abs(w).max(), rel=1e-9)
    assert W.split == "train" and W.check.split == "validation"
    assert 0 < W.check.fraction_outside < 1 and W.check.max_ratio == pytest.approx(2.0, rel=0.05)
    assert "train" in W.assumption
    again = ResidualSet.from_state(W.to_dict(), W.arrays())
    np.testing.assert_array_equal(again.half_widths, W.half_widths)
    assert again.check.n_outside == W.check.n_outside


def test_bad_residuals_are_named_errors():
    with pytest.raises(DataError, match="no residuals"):
        residual_box(np.zeros((0, 3)))
    with pytest.raises(DataError, match="NaN"):
        residual_box(np.array([[np.nan, 1.0]]))
    with pytest.raises(DimensionError):
        residual_box(np.zeros(3))
    with pytest.raises(ConfigError, match="kind"):
        residual_box(np.zeros((2, 2)), kind="l2")
