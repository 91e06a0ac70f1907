import numpy as np
import pytest

from koopman_uq.exceptions import ConfigError, DataError, DimensionError
from koopman_uq.linalg import forward_backward, lstsq, regress, tls


@pytest.fixture(autouse=True)
def _one_blas_thread():
    # single-threaded BLAS: on a shared, busy machine multi-threaded BLAS spin-waits and runs
    # these small problems several times slower (results are the same up to rounding)
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1, user_api="blas"):
        yield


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


def _with_condition(rng, M, p, cond):
    U, _ = np.linalg.qr(rng.normal(size=(M, p)))
    V, _ = np.linalg.qr(rng.normal(size=(p, p)))
    return (U * np.logspace(0, -np.log10(cond), p)) @ V.T


@pytest.mark.parametrize("cond", [1e2, 1e6])
def test_cholqr2_gives_the_householder_solution(cond):
    # Cholesky-QR2 forms Gram matrices: show it matches Householder QR to the accuracy QR itself has.
    rng = np.random.default_rng(2)
    F = _with_condition(rng, 4000, 12, cond) * rng.uniform(0.1, 10, 12)  # badly scaled columns too
    Y = F @ rng.normal(size=(12, 3)) + 1e-3 * rng.normal(size=(4000, 3))
    hh = lstsq(F, Y, method="householder")
    cq = lstsq(F, Y, method="cholqr2")
    assert hh.method == "householder" and cq.method == "cholqr2"
    rel = np.linalg.norm(cq.coef - hh.coef) / np.linalg.norm(hh.coef)
    assert rel < 50 * cond * np.finfo(float).eps
    np.testing.assert_allclose(F @ cq.coef, F @ hh.coef, atol=1e-10 * np.abs(Y).max())
    assert cq.condition == pytest.approx(hh.condition, rel=1e-6)
    # a plain normal-equation solve is visibly worse at cond 1e6 (this is why QR is used)
    if cond > 1e5:
        ne = np.linalg.solve(F.T @ F, F.T @ Y)
        assert np.linalg.norm(ne - hh.coef) / np.linalg.norm(hh.coef) > 10 * rel


def test_cholqr2_ridge_matches_householder_ridge():
    rng = np.random.default_rng(4)
    F = rng.normal(size=(300, 6)) * [1, 10, 100, 1, 1, 0.01]
    Y = rng.normal(size=(300, 2))
    a = lstsq(F, Y, ridge=0.5, method="cholqr2")
    b = lstsq(F, Y, ridge=0.5, method="householder")
    assert a.method == "cholqr2"
    np.testing.assert_allclose(a.coef, b.coef, rtol=1e-10, atol=1e-13)
    # the ridge solution solves (F'F + ridge I) c = F'Y
    np.testing.assert_allclose((F.T @ F + 0.5 * np.eye(6)) @ a.coef, F.T @ Y, rtol=1e-8, atol=1e-8)


def test_auto_falls_back_to_householder_when_ill_conditioned():
    rng = np.random.default_rng(5)
    F = _with_condition(rng, 2000, 10, 1e11)
    Y = F @ rng.normal(size=(10, 2))  # consistent data: every sound solver reproduces F @ coef
    res = lstsq(F, Y)
    assert res.method == "householder" and res.condition > 1e10
    ref = np.linalg.lstsq(F, Y, rcond=None)[0]
    np.testing.assert_allclose(F @ res.coef, F @ ref, atol=1e-8)
    ok = lstsq(rng.normal(size=(2000, 10)), rng.normal(size=(2000, 2)))
    assert ok.method == "cholqr2" and ok.rank == 10


@pytest.mark.parametrize("method", ["auto", "householder", "cholqr2"])
def test_non_finite_data_rejected_by_every_method(method):
    F = np.random.default_rng(6).normal(size=(50, 3))
    for bad_f, bad_y in ((np.inf, 0.0), (0.0, np.nan)):
        Fb, Yb = F.copy(), np.ones((50, 2))
        Fb[7, 1] += bad_f
        Yb[3, 0] += bad_y
        with pytest.raises(DataError, match="NaN or Inf"):
            lstsq(Fb, Yb, method=method)


def test_unknown_method():
    from koopman_uq.exceptions import ConfigError

    with pytest.raises(ConfigError, match="method"):
        lstsq(np.ones((5, 2)), np.ones(5), method="normal")


@pytest.mark.parametrize("method", ["householder", "cholqr2"])
@pytest.mark.parametrize("ridge", [0.0, 0.3])
def test_factor_leading_columns_solve_equals_separate_fit(method, ridge):
    from koopman_uq.linalg import qr_factor

    rng = np.random.default_rng(7)
    F = rng.normal(size=(400, 7)) * [1, 5, 0.2, 1, 30, 1, 1]
    Y = rng.normal(size=(400, 3))
    fac = qr_factor(F, ridge=ridge, method=method)
    assert fac.method == method
    np.testing.assert_allclose(fac.solve(Y).coef, lstsq(F, Y, ridge=ridge, method="householder").coef,
                               rtol=1e-10, atol=1e-12)
    sub = fac.solve(Y, n_leading=4)
    np.testing.assert_allclose(sub.coef, lstsq(F[:, :4], Y, ridge=ridge, method="householder").coef,
                               rtol=1e-10, atol=1e-12)
    if ridge == 0:  # a target that is one of the leading columns is recovered exactly
        np.testing.assert_allclose(fac.solve(F[:, 1], n_leading=4).coef, [0, 1, 0, 0], atol=1e-12)


def test_rank_deficient_solution_has_the_reported_rank():
    # Columns 3..5 repeat columns 0..2 up to 1e-13: numerically rank 3 at M = 2000. The minimum-norm
    # solution must be the truncated one (numpy.linalg.lstsq with its default cutoff eps * max(M, p)),
    # not a solve that keeps the 1e-13 directions and blows the coefficients up.
    rng = np.random.default_rng(7)
    base = rng.normal(size=(2000, 3))
    F = np.hstack([base, base + 1e-13 * rng.normal(size=(2000, 3))])
    Y = base @ rng.normal(size=(3, 2)) + 1e-3 * rng.normal(size=(2000, 2))
    res = lstsq(F, Y, method="householder")
    assert res.rank == 3
    ref = np.linalg.lstsq(F, Y, rcond=None)[0]
    np.testing.assert_allclose(res.coef, ref, rtol=1e-6, atol=1e-8)
    assert np.linalg.norm(res.coef) < 10 * np.linalg.norm(ref)


def test_fortran_and_c_ordered_features_give_the_same_solution():
    rng = np.random.default_rng(8)
    F = rng.normal(size=(3000, 9)) * np.logspace(0, 3, 9)
    Y = rng.normal(size=(3000, 2))
    c = lstsq(F, Y, method="cholqr2")
    f = lstsq(np.asfortranarray(F), Y, method="cholqr2")
    assert c.method == f.method == "cholqr2"
    np.testing.assert_allclose(f.coef, c.coef, rtol=1e-12, atol=1e-15)


# --- total least squares ---------------------------------------------------------------------------

def _six_state_system():
    """Three damped rotations (moduli 0.99, 0.97, 0.95) in random coordinates, one input."""
    rng = np.random.default_rng(0)
    A = np.zeros((6, 6))
    for i, (r, a) in enumerate(zip((0.99, 0.97, 0.95), (0.3, 0.7, 1.2), strict=True)):
        A[2 * i:2 * i + 2, 2 * i:2 * i + 2] = r * np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    Q, _ = np.linalg.qr(rng.standard_normal((6, 6)))
    return Q @ A @ Q.T, rng.standard_normal((6, 1))


def _snapshots(A, B, T, noise, seed):
    """T pairs of one trajectory under i.i.d. inputs; states measured with Gaussian noise of
    ``noise`` x each state's RMS. Returns features [y_k, u_k] (T, 7) and targets y_{k+1} (T, 6)."""
    rng = np.random.default_rng(seed)
    x = np.zeros((T + 1, 6))
    x[0] = rng.standard_normal(6)
    u = rng.uniform(-1, 1, (T, 1))
    for k in range(T):
        x[k + 1] = A @ x[k] + B @ u[k]
    y = x + noise * np.sqrt(np.mean(x ** 2, axis=0)) * rng.standard_normal(x.shape)
    return np.hstack([y[:-1], u]), y[1:]


def test_tls_recovers_exact_data_like_least_squares():
    rng = np.random.default_rng(1)
    F = rng.normal(size=(200, 5))
    coef = rng.normal(size=(5, 2))
    for exact in ((), (4,), (0, 3)):
        np.testing.assert_allclose(tls(F, F @ coef, exact_columns=exact).coef, coef, atol=1e-10)
    np.testing.assert_allclose(tls(F, F @ coef[:, 0]).coef, coef[:, 0], atol=1e-10)
    A, B = _six_state_system()
    F, Y = _snapshots(A, B, 300, 0.0, seed=3)
    for regression in ("lstsq", "tls"):
        AB = regress(F, Y, regression=regression, exact_columns=[6]).coef
        np.testing.assert_allclose(AB[:6].T, A, atol=1e-9)
        np.testing.assert_allclose(AB[6:].T, B, atol=1e-9)


def test_tls_removes_the_eigenvalue_damping_bias_of_least_squares():
    # 6-state linear system, 300 snapshots, noise 10% / 20% of the signal RMS, 10 noise draws:
    # least squares shrinks the eigenvalue moduli (-0.03 / -0.10 measured), TLS stays within 0.002
    A, B = _six_state_system()
    true = np.sort(np.abs(np.linalg.eigvals(A)))
    for noise, ls_at_most in ((0.1, -0.02), (0.2, -0.07)):
        bias = {"lstsq": [], "tls": []}
        for seed in range(10):
            F, Y = _snapshots(A, B, 300, noise, seed=100 + seed)
            for regression in bias:
                Ah = regress(F, Y, regression=regression, exact_columns=[6]).coef[:6].T
                bias[regression].append(np.mean(np.sort(np.abs(np.linalg.eigvals(Ah))) - true))
        ls, tl = np.mean(bias["lstsq"]), np.mean(bias["tls"])
        assert ls < ls_at_most
        assert abs(tl) < 0.002 and abs(tl) < abs(ls) / 20


def test_tls_bad_input():
    F = np.ones((50, 3)) + np.arange(150).reshape(50, 3) ** 0.5
    with pytest.raises(DimensionError, match="exact_columns"):
        tls(F, F[:, 0], exact_columns=[3])
    with pytest.raises(DimensionError):
        tls(F, F[:10, 0])
    with pytest.raises(DataError, match="too few"):
        tls(F[:3], F[:3, :2])
    with pytest.raises(ConfigError, match="ridge"):
        regress(F, F[:, 0], regression="tls", ridge=1.0)
    with pytest.raises(ConfigError, match="regression must be"):
        regress(F, F[:, 0], regression="pca")


def test_forward_backward_is_exact_without_noise_and_removes_most_of_the_damping_bias():
    A, B = _six_state_system()
    F, Y = _snapshots(A, B, 300, 0.0, seed=3)
    AB = regress(F, Y, regression="fb", exact_columns=[6]).coef
    np.testing.assert_allclose(AB[:6].T, A, atol=1e-8)
    np.testing.assert_allclose(AB[6:].T, B, atol=1e-8)
    # the exact columns may sit anywhere among the features
    perm = [6, 0, 1, 2, 3, 4, 5]
    np.testing.assert_allclose(forward_backward(F[:, perm], Y, exact_columns=[0]).coef, AB[perm], atol=1e-8)
    true = np.sort(np.abs(np.linalg.eigvals(A)))
    for noise in (0.1, 0.2):
        bias = {"lstsq": [], "fb": []}
        for seed in range(10):
            F, Y = _snapshots(A, B, 300, noise, seed=100 + seed)
            for regression in bias:
                Ah = regress(F, Y, regression=regression, exact_columns=[6]).coef[:6].T
                bias[regression].append(np.mean(np.sort(np.abs(np.linalg.eigvals(Ah))) - true))
        ls, fb = np.mean(bias["lstsq"]), np.mean(bias["fb"])
        assert ls < -0.02 and abs(fb) < abs(ls) / 3, (noise, ls, fb)


def test_forward_backward_bad_input():
    F = np.ones((50, 3)) + np.arange(150).reshape(50, 3) ** 0.5
    with pytest.raises(DimensionError, match="square one-step map"):
        forward_backward(F, F[:, :1], exact_columns=[2])
    with pytest.raises(DimensionError, match="exact_columns"):
        forward_backward(F, F[:, :2], exact_columns=[3])
    with pytest.raises(ConfigError, match="ridge"):
        regress(F, F[:, :2], regression="fb", ridge=1.0, exact_columns=[2])
    # x+ = -0.9 x + u: A_f A_b^-1 ~ 0.81, whose principal root 0.9 would not be the map: refused
    rng = np.random.default_rng(0)
    u = rng.uniform(-1, 1, 400)
    x = np.zeros(401)
    for k in range(400):
        x[k + 1] = -0.9 * x[k] + u[k]
    with pytest.raises(DataError, match="negative real part"):
        forward_backward(np.c_[x[:-1], u], x[1:, None], exact_columns=[1])
    # so is a small one (a fast mode of -0.05 next to 0.95): its root would be +0.05
    A2 = np.diag([0.95, -0.05])
    x2, u2 = np.zeros((401, 2)), rng.uniform(-1, 1, (400, 1))
    x2[0] = rng.standard_normal(2)
    for k in range(400):
        x2[k + 1] = A2 @ x2[k] + np.array([1.0, 0.5]) * u2[k]
    with pytest.raises(DataError, match="negative real part"):
        forward_backward(np.c_[x2[:-1], u2], x2[1:], exact_columns=[2])
        regress(F, F[:, 0], regression="fb")


@pytest.mark.parametrize("ridge", [0.0, 1e-3])
@pytest.mark.parametrize("one_target", [False, True])
def test_single_solve_equals_the_reusable_householder_factor(ridge, one_target):
    # lstsq applies the reflectors to the targets without forming Q; the reusable factor forms Q: the
    # same solution, rank and condition, also where the data are numerically rank deficient
    from koopman_uq.linalg import qr_factor

    rng = np.random.default_rng(11)
    F = rng.normal(size=(3000, 9)) * [1, 5, 0.2, 1, 30, 1, 1, 1, 1]
    F[:, 7] = F[:, 6] + 1e-14 * rng.normal(size=3000)  # cond ~1e15: Cholesky-QR2 is not trusted
    Y = rng.normal(size=3000) if one_target else rng.normal(size=(3000, 4))
    fast = lstsq(F, Y, ridge=ridge, method="householder")
    ref = qr_factor(F, ridge=ridge, method="householder").solve(Y)
    assert fast.method == ref.method == "householder"
    assert (fast.rank, fast.coef.shape) == (ref.rank, ref.coef.shape)
    assert fast.condition == pytest.approx(ref.condition, rel=1e-6)
    np.testing.assert_allclose(F @ fast.coef, F @ ref.coef, rtol=1e-9, atol=1e-9)
    auto = lstsq(F, Y, ridge=ridge)
    assert auto.method == ("cholqr2" if ridge else "householder")
