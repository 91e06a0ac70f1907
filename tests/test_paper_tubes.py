import itertools

import numpy as np
import pytest
from _tube_fixtures import FixtureModel, data_from_residuals, linear_state_model

from koopman_uq.bounds.setd import reconstruction_error
from koopman_uq.certify.coverage import check_coverage
from koopman_uq.certify.finite_horizon import finite_horizon_box
from koopman_uq.exceptions import ConfigError, DataError, DimensionError, UnstableModelError
from koopman_uq.models.base import DecoderNetwork
from koopman_uq.sets import Box, PowerSumZonotope
from koopman_uq.tubes.base import ESTIMATE, SOUND, tube_method_class
from koopman_uq.tubes.paper import PaperBoxTube, PaperMRPITube


def test_diagonal_phi_tube_is_exact():
    a = np.array([0.9, -1.05, 0.3])  # one unstable mode: the tube needs no stability
    d = np.array([0.1, 0.2, 0.05])
    tube = finite_horizon_box(np.diag(a), d, 50)
    k = np.arange(51)[:, None]
    hull = np.where(np.abs(a) == 1, k, (1 - np.abs(a) ** k) / (1 - np.abs(a))) * d
    np.testing.assert_allclose(tube.half_widths, hull, rtol=1e-12, atol=1e-15)
    # R_k is itself a box: its farthest point is the corner, so both bounds are exact
    np.testing.assert_allclose(tube.norm2_upper, np.linalg.norm(hull, axis=1), rtol=1e-12)
    np.testing.assert_allclose(tube.norm2_lower, np.linalg.norm(hull, axis=1), rtol=1e-12)
    assert tube.norm2_upper[0] == 0


def test_bounds_bracket_the_exact_maximum_small_case():
    rng = np.random.default_rng(1)
    A = rng.normal(size=(2, 2))
    d = np.array([0.3, 0.1])
    tube = finite_horizon_box(A, d, 6)
    for k in range(7):
        Z = PowerSumZonotope(A, Box(np.zeros(2), d), k).materialize()
        signs = np.array(list(itertools.product((-1.0, 1.0), repeat=Z.n_generators)))
        exact = np.linalg.norm(signs @ Z.generators.T, axis=1).max() if k else 0.0
        assert tube.norm2_lower[k] <= exact + 1e-12 <= tube.norm2_upper[k] + 2e-12


def test_monte_carlo_errors_stay_in_the_finite_horizon_tube():
    rng = np.random.default_rng(2)
    A = rng.normal(size=(4, 4)) * 0.6
    A *= 1.05 / np.max(np.abs(np.linalg.eigvals(A)))  # unstable on purpose
    d = np.array([0.1, 0.02, 0.05, 0.2])
    T = 25
    tube = finite_horizon_box(A, d, T)
    e = np.zeros((300, 4))
    for k in range(T):
        corner = rng.choice([-1.0, 1.0], size=e.shape) * d
        w = np.where(rng.random((300, 1)) < 0.5, corner, rng.uniform(-1, 1, e.shape) * d)
        e = e @ A.T + w
        assert np.all(np.abs(e) <= tube.half_widths[k + 1] + 1e-12)
        assert np.linalg.norm(e, axis=1).max() <= tube.norm2_upper[k + 1]
        if k in (0, 3):  # exact LP containment on small materialised tubes
            Z = tube.zonotope(k + 1, A).materialize()
            assert np.all(Z.contains(e[:20], tol=1e-9))
    assert np.all(tube.norm2_lower <= tube.norm2_upper)


def test_tube_bad_input():
    with pytest.raises(DimensionError):
        finite_horizon_box(np.ones((3, 2)), 0.1, 5)
    with pytest.raises(DataError):
        finite_horizon_box(np.array([[np.inf]]), 0.1, 5)
    with pytest.raises(ConfigError):
        finite_horizon_box(np.eye(2), 0.1, -1)


def _diag_model(a, c=1.0):
    n = len(a)
    dec = DecoderNetwork(weights=(c * np.eye(n),), biases=(np.zeros(n),), activation="identity")
    # lift x -> x / c so that decode(lift(x)) = x exactly (r_max = 0)
    return FixtureModel(np.diag(a), np.ones((n, 1)), lambda x: x / c, dec)


def test_paper_box_exact_for_diagonal_phi_and_linear_decoder():
    rng = np.random.default_rng(3)
    a = np.array([0.95, 0.6])
    c = 2.0
    model = _diag_model(a, c)
    u = rng.uniform(-1, 1, (5, 40, 1))
    x0 = rng.uniform(-1, 1, (5, 2))
    # residuals in the lifted space; the model is linear so the data follow exactly
    w = rng.uniform(-0.01, 0.01, (5, 40, 2))
    z = np.empty((5, 41, 2))
    z[:, 0] = x0 / c
    for k in range(40):
        z[:, k + 1] = z[:, k] @ model.A_.T + u[:, k] @ model.B_.T + w[:, k]
    from koopman_uq.data import TrajectorySet

    data = TrajectorySet(c * z, u, 0.01)
    tube = PaperBoxTube(kind="box").fit(model, data)
    assert tube.r_max_ == pytest.approx(0.0, abs=1e-12)
    assert tube.lipschitz_ == pytest.approx(c, rel=1e-9)  # H4's ||C||_2 for a linear decoder
    dmax = np.abs(w.reshape(-1, 2)).max(axis=0)
    k = np.arange(41)[:, None]
    exact = c * np.linalg.norm((1 - a**k) / (1 - a) * dmax, axis=1)
    tr = tube.radius(model, x0[0], u[0], model.predict(x0[0], u[0]))
    assert tr.guarantee == SOUND
    np.testing.assert_allclose(tr.radius, exact, rtol=1e-6)
    for i in range(5):  # the trajectories the box was taken on are covered at every step
        roll = model.predict(x0[i], u[i])
        assert check_coverage(data.x[i], roll.x, tube.radius(model, x0[i], u[i], roll).radius).all_inside
    # serialisation round trip, and longer predictions than max_steps
    meta, arrays = tube.state()
    again = tube_method_class("paper-box").from_state(meta, arrays)
    np.testing.assert_array_equal(again.radius(model, x0[0], u[0], None).radius, tr.radius)
    short = PaperBoxTube(kind="box", max_steps=10, lipschitz=c).fit(model, data)
    np.testing.assert_allclose(short.radius(model, x0[0], u[0], None).radius, exact, rtol=1e-6)


def test_paper_box_includes_r_max_and_covers_monte_carlo():
    rng = np.random.default_rng(4)
    A = np.array([[0.9, 0.2], [-0.1, 0.8]])
    model = linear_state_model(A, np.array([[0.0], [1.0]]))
    w = rng.uniform(-0.02, 0.02, (20, 50, 2))
    w[:, :, 0] = np.sign(w[:, :, 0]) * 0.02  # corners in the first coordinate
    u = rng.uniform(-1, 1, (20, 50, 1))
    data = data_from_residuals(model, rng.uniform(-1, 1, (20, 2)), u, w)
    tube = PaperBoxTube(kind="inf", r_max=0.05, lipschitz=1.0).fit(model, data)
    assert tube.w_max_ == pytest.approx(0.02)
    test = data_from_residuals(model, rng.uniform(-1, 1, (30, 2)), u[:1].repeat(30, 0),
                               rng.uniform(-0.02, 0.02, (30, 50, 2)))
    for i in range(30):
        roll = model.predict(test.x[i, 0], test.u[i])
        tr = tube.radius(model, test.x[i, 0], test.u[i], roll)
        assert tr.radius[0] == pytest.approx(0.05)
        assert check_coverage(test.x[i], roll.x, tr.radius).all_inside
        assert np.all(tr.lower <= tr.radius)


def test_paper_mrpi_is_the_papers_constant_estimate():
    rng = np.random.default_rng(5)
    a = np.array([0.5, 0.8])
    model = _diag_model(a, 1.0)
    u = rng.uniform(-1, 1, (3, 30, 1))
    z = np.zeros((3, 31, 2))
    w = rng.uniform(-0.1, 0.1, (3, 30, 2))
    for k in range(30):
        z[:, k + 1] = z[:, k] @ model.A_.T + u[:, k] @ model.B_.T + w[:, k]
    from koopman_uq.data import TrajectorySet

    data = TrajectorySet(z, u, 0.01)
    m = PaperMRPITube(kind="inf", eps=1e-4).fit(model, data)
    tr = m.radius(model, z[0, 0], u[0], None)
    assert tr.guarantee == ESTIMATE and m.guarantee == ESTIMATE
    wmax = np.abs(w).max()
    r_inf = np.linalg.norm(wmax / (1 - a))  # mRPI of a diagonal system: a box, exact corner
    assert np.all(tr.radius == tr.radius[0])
    assert r_inf <= tr.radius[0] <= r_inf + 2e-4 * np.sqrt(2)
    assert any("r_max" in w for w in tr.warnings)
    again = tube_method_class("paper-mrpi").from_state(*m.state())
    assert again.radius(model, z[0, 0], u[0], None).radius[0] == tr.radius[0]
    unstable = _diag_model(np.array([1.0, 0.5]))
    with pytest.raises(UnstableModelError, match="spectral radius"):
        PaperMRPITube(lipschitz=1.0).fit(unstable, data)


def test_reconstruction_error_is_the_max_over_states():
    n = 2
    W = np.array([[1.0, 0.0], [0.0, 0.0]])  # decoder drops x2: error = |x2|
    dec = DecoderNetwork(weights=(W,), biases=(np.zeros(n),), activation="identity")
    model = FixtureModel(np.eye(2) * 0.5, np.ones((2, 1)), lambda x: x, dec)
    from koopman_uq.data import TrajectorySet

    x = np.array([[[0.1, 0.3], [0.0, -0.7], [2.0, 0.1]]])
    assert reconstruction_error(model, TrajectorySet(x, np.zeros((1, 2, 1)), 0.1)) == pytest.approx(0.7)
