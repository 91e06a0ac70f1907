import numpy as np
import pytest
from _tube_fixtures import linear_state_model

from koopman_uq.certify.conformal import ConformalPathTube, ConformalStepTube, conformal_rank
from koopman_uq.data import TrajectorySet
from koopman_uq.exceptions import DataError


def _walks(rng, nt, T, drift):
    """Exchangeable trajectories: random walks with a random drift; the model predicts x_k = x_0."""
    steps = rng.normal(size=(nt, T, 2)) * 0.01 + drift * rng.uniform(-1, 1, (nt, 1, 2)) * 0.01
    x = np.concatenate([np.zeros((nt, 1, 2)), np.cumsum(steps, axis=1)], axis=1)
    return TrajectorySet(x, np.zeros((nt, T, 1)), 0.01)


def test_conformal_rank():
    assert conformal_rank(19, 0.95) == 19 and conformal_rank(18, 0.95) == 19
    assert conformal_rank(200, 0.95) == 191


@pytest.mark.parametrize("cls", [ConformalStepTube, ConformalPathTube])
def test_coverage_at_nominal_level_on_exchangeable_data(cls):
    model = linear_state_model(np.eye(2), np.zeros((2, 1)))
    rng = np.random.default_rng(0)
    T, level = 25, 0.9
    covs = []
    for _ in range(40):  # average over calibration draws: E[coverage] is in [level, level + 1/(n+1)]
        cal = _walks(rng, 60, T, drift=1.0)
        tube = cls(level=level).fit(model, None, cal)
        test = _walks(rng, 400, T, drift=1.0)
        roll = model.predict(test.x[:, 0], test.u)
        err = np.linalg.norm(test.x - roll.x, axis=-1)
        r = tube.radius(model, test.x[0, 0], test.u[0], None).radius
        assert r.shape == (T + 1,)
        inside = err <= r
        covs.append(inside.mean(axis=0)[1:] if cls is ConformalStepTube else inside.all(axis=1).mean())
    cov = np.mean(covs, axis=0)
    n = 60 if cls is ConformalStepTube else 30
    # the sampling error of the mean over 40 x 400 draws is ~0.01 at most
    assert np.all(cov >= level - 0.02) and np.all(cov <= level + 1 / (n + 1) + 0.03)


def test_labels_levels_horizon_and_round_trip():
    model = linear_state_model(np.eye(2), np.zeros((2, 1)))
    rng = np.random.default_rng(1)
    cal = _walks(rng, 100, 20, 1.0)
    for cls in (ConformalStepTube, ConformalPathTube):
        tube = cls().fit(model, None, cal)
        u = np.zeros((30, 1))
        r = tube.radius(model, np.zeros(2), u, None)
        assert r.guarantee == "calibrated" and r.level == 0.95 and "exchangeable" in r.assumption
        assert np.all(np.isfinite(r.radius[:21])) and np.all(np.isinf(r.radius[21:]))
        assert any("calibrated only up to step 20" in w for w in r.warnings)
        r99 = tube.radius(model, np.zeros(2), u, None, level=0.99).radius
        assert np.all(r99[:21] >= r.radius[:21])
        meta, arrays = tube.state()
        back = cls.from_state(meta, arrays)
        np.testing.assert_array_equal(back.radius(model, np.zeros(2), u, None).radius, r.radius)
    small = ConformalStepTube(level=0.99).fit(model, None, _walks(rng, 10, 5, 1.0))
    assert np.all(np.isinf(small.radius(model, np.zeros(2), np.zeros((5, 1)), None).radius))
    with pytest.raises(DataError, match="calibration"):
        ConformalStepTube().fit(model, cal, None)
