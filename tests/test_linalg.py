import numpy as np
import pytest

from koopman_uq.exceptions import DataError
from koopman_uq.linalg import lstsq


def test_matches_numpy_lstsq_on_ill_conditioned_data():
    rng = np.random.default_rng(0)
    F = rng.normal(size=(500, 8))
    F[:, 1] = F[:, 0] + 1e-7 * rng.normal(size=500)  # nearly collinear: scaling cannot help
    Y = rng.normal(size=(500, 3))
    res = lstsq(F, Y)
    ref = np.linalg.lstsq(F, Y, rcond=None)[0]
    np.testing.assert_allclose(F @ res.coef, F @ ref, atol=1e-9)
    assert res.rank == 8 and res.condition > 1e5


def test_exact_recovery_and_ridge_shrinks():
    rng = np.random.default_rng(1)
    F = rng.normal(size=(200, 5))
    coef = rng.normal(size=(5, 2))
    np.testing.assert_allclose(lstsq(F, F @ coef).coef, coef, atol=1e-12)
    shrunk = lstsq(F, F @ coef, ridge=10.0).coef
    assert np.linalg.norm(shrunk) < np.linalg.norm(coef)


def test_too_few_samples():
    with pytest.raises(DataError, match="fewer"):
        lstsq(np.ones((3, 5)), np.ones(3))
