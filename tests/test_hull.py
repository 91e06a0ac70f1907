import itertools

import numpy as np
import pytest
from _tube_fixtures import FixtureModel, data_from_residuals, linear_state_model, random_tanh_decoder

from koopman_uq.tubes._common import directions, norm_bound_from_support
from koopman_uq.tubes.hull import HullTube, hull_support_table


def _small_system(seed=0, N=2):
    rng = np.random.default_rng(seed)
    Q, _ = np.linalg.qr(rng.normal(size=(N, N)))
    A = Q * 0.97  # spectral radius 0.97, rotating
    B = rng.normal(size=(N, 1)) * 0.1
    return A, B, rng


@pytest.mark.parametrize(("fast", "prune"), [(False, False), (True, False), (True, True)])
def test_support_table_equals_brute_force_enumeration(fast, prune):
    A, _, rng = _small_system(0, N=3)
    W = rng.normal(size=(5, 3)) * 0.1
    G0 = rng.normal(size=(4, 3))
    K = 5
    hi, lo = hull_support_table(A, G0, W, K, fast=fast, want_min=True, block=2, prune=prune)
    for k in range(1, K + 1):
        # all 5^k vertex sequences: the max of a linear functional over R_k is at a vertex sequence
        best_hi = np.full(4, -np.inf)
        best_lo = np.full(4, np.inf)
        for seq in itertools.product(range(5), repeat=k):
            e = np.zeros(3)
            for j in seq:
                e = A @ e + W[j]
            v = G0 @ e
            best_hi = np.maximum(best_hi, v)
            best_lo = np.minimum(best_lo, v)
        tol = 1e-5 if fast and not prune else 1e-12
        assert np.all(hi[k] >= best_hi - 1e-14) and np.all(lo[k] <= best_lo + 1e-14)  # sound
        np.testing.assert_allclose(hi[k], best_hi, atol=tol)  # and exact
        np.testing.assert_allclose(lo[k], best_lo, atol=tol)
    assert np.all(hi[0] == 0)


def test_norm_bound_from_support_is_sound_and_tight():
    rng = np.random.default_rng(3)
    D, factor = directions(2, 16)
    for _ in range(50):
        P = rng.normal(size=(7, 2)) * rng.uniform(0.1, 3) + rng.normal(size=2)
        h = (P @ D.T).max(axis=0)
        ub = norm_bound_from_support(h, 2)
        true = np.linalg.norm(P, axis=1).max()
        assert true <= ub + 1e-12 and ub <= true * factor + 1e-12
    D3, _ = directions(3)
    P = rng.normal(size=(9, 3))
    assert np.linalg.norm(P, axis=1).max() <= norm_bound_from_support((P @ D3.T).max(0), 3) + 1e-12


def _fit_linear(seed=0, n_pts=40):
    A, B, rng = _small_system(seed)
    model = linear_state_model(A, B)
    T = 60
    u = rng.uniform(-1, 1, size=(3, T, 1))
    w = rng.uniform(-1, 1, size=(3, T, 2)) * np.array([0.01, 0.004])
    train = data_from_residuals(model, rng.uniform(-1, 1, (3, 2)), u, w)
    tube = HullTube(max_steps=40, n_directions=32).fit(model, train)
    return model, tube, train, rng


def test_linear_tube_contains_monte_carlo_and_adversarial_errors():
    model, tube, train, rng = _fit_linear()
    W = model.residuals(train)
    T = 40
    u = rng.uniform(-1, 1, (T, 1))
    x0 = np.array([0.2, -0.3])
    roll = model.predict(x0, u)
    tr = tube.radius(model, x0, u, roll)
    assert tr.guarantee == "sound" and tr.radius.shape == (T + 1,)
    assert tube.r_max_ == pytest.approx(0.0, abs=1e-12)
    # Monte-Carlo: residuals drawn as random convex combinations of the training residuals
    for _ in range(200):
        lam = rng.dirichlet(np.full(W.shape[0], 0.05), size=T)
        w = lam @ W
        x = data_from_residuals(model, x0, u[None], w[None]).x[0]
        assert np.all(np.linalg.norm(x - roll.x, axis=1) <= tr.radius + 1e-12)
    # adversarial: the vertex sequence that maximises each direction at each step hits the support
    D, _ = directions(2, 32)
    A = model.A_
    for k in (1, 5, 20, 40):
        for d in D[::4]:
            seq = [W[np.argmax(W @ (np.linalg.matrix_power(A, k - 1 - i).T @ d))] for i in range(k)]
            e = np.zeros(2)
            for w in seq:
                e = A @ e + w
            assert np.linalg.norm(e) <= tr.radius[k] + 1e-12
            assert d @ e <= tr.radius[k] + 1e-12
            assert d @ e == pytest.approx(tube.hi_[k, np.argmin(np.linalg.norm(D - d, axis=1))], abs=1e-6)
    # lower bound below upper bound, and the upper bound is within the polygon factor
    assert np.all(tr.lower <= tr.radius + 1e-15)
    assert np.all(tr.radius[1:] <= tr.lower[1:] / np.cos(np.pi / 32) + 1e-12)


def test_residual_outside_hull_is_detected_and_state_round_trip():
    model, tube, train, rng = _fit_linear(1)
    T = 30
    u = rng.uniform(-1, 1, (T, 1))
    w = np.zeros((1, T, 2))
    x_ok = data_from_residuals(model, [0.1, 0.1], u[None], w).x[0]
    chk = tube.check_assumption(model, x_ok, u)
    assert chk.n_checked == T and chk.n_violations == 0
    w[0, 7] = [0.5, 0.0]  # far outside the hull (training residuals are <= 0.01)
    x_bad = data_from_residuals(model, [0.1, 0.1], u[None], w).x[0]
    chk = tube.check_assumption(model, x_bad, u)
    assert chk.n_violations >= 1 and chk.first_violation == 7 and not chk.exact
    meta, arrays = tube.state()
    back = HullTube.from_state(meta, arrays)
    roll = model.predict(np.zeros(2), u)
    np.testing.assert_array_equal(back.radius(model, np.zeros(2), u, roll).radius,
                                  tube.radius(model, np.zeros(2), u, roll).radius)


def test_tanh_decoder_tube_is_sound_and_warns_on_saturation():
    rng = np.random.default_rng(5)
    N, n1 = 4, 6
    Q, _ = np.linalg.qr(rng.normal(size=(N, N)))
    A = Q * 0.99
    B = rng.normal(size=(N, 1)) * 0.1
    dec = random_tanh_decoder(rng, N, n1, 2)
    enc_M = rng.normal(size=(N, 2))
    model = FixtureModel(A, B, lambda x: np.tanh(x @ enc_M.T), dec)
    T = 80
    train = _random_traj(rng, 6, T)
    tube = HullTube(max_steps=60).fit(model, train)
    assert not tube.linear_ and tube.r_max_ > 0
    W = model.residuals(train)
    x0 = np.array([0.3, -0.2])
    u = rng.uniform(-1, 1, (T, 1))
    roll = model.predict(x0, u)
    tr = tube.radius(model, x0, u, roll)
    bound = tr.radius - tube.r_max_
    assert np.all(np.isfinite(tr.radius))  # beyond max_steps: the decoder's range, still finite
    for trial in range(300):
        if trial < 150:
            lam = rng.dirichlet(np.full(W.shape[0], 0.02), size=T)
            ws = lam @ W
        else:  # adversarial vertex sequences for a random pre-activation direction
            g = rng.normal(size=n1) @ dec.weights[0]
            ws = np.stack([W[np.argmax(W @ (np.linalg.matrix_power(A, T - 1 - i).T @ g))]
                           for i in range(T)])
        e = np.zeros(N)
        for k in range(T):
            e = A @ e + ws[k]
            diff = np.linalg.norm(dec(roll.z[k + 1] + e) - dec(roll.z[k + 1]))
            assert diff <= bound[k + 1] + 1e-10
    big = HullTube(max_steps=60).fit(model, _random_traj(rng, 6, T, noise=3.0))
    assert any("saturates" in w for w in big.radius(model, x0, u, roll).warnings)


def _random_traj(rng, nt, T, noise=0.0):
    from koopman_uq.data import TrajectorySet
    x = np.cumsum(rng.normal(size=(nt, T + 1, 2)) * 0.05, axis=1) + noise * rng.normal(size=(nt, T + 1, 2))
    return TrajectorySet(x, rng.uniform(-1, 1, (nt, T, 1)), 0.01)
