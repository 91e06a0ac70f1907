import numpy as np
import pytest

from koopman_uq.certify.invariant import (
    NO_ALPHA_BELOW_ONE,
    NOT_SCHUR_STABLE,
    alpha_of,
    outer_mrpi,
)
from koopman_uq.exceptions import DataError, DimensionError, UnstableModelError


def test_diagonal_phi_gives_exact_alpha_and_box():
    a = np.array([0.5, -0.8, 0.2])
    d = np.array([1.0, 0.5, 2.0])
    res = outer_mrpi(np.diag(a), d, eps=1e-3)
    # alpha(s) = ||D^-1 Phi^s D||_inf = max |a_j|^s for diagonal Phi
    s_all = np.arange(1, res.alphas.size + 1)
    np.testing.assert_allclose(res.alphas, np.abs(a).max() ** s_all, rtol=1e-12)
    s, alpha = res.s, res.alpha
    hull = (1 - np.abs(a) ** s) / (1 - np.abs(a)) * d / (1 - alpha)
    np.testing.assert_allclose(res.half_widths, hull, rtol=1e-12)
    # R_inf = box with d / (1 - |a|): contained, and within eps of the outer approximation
    r_inf = d / (1 - np.abs(a))
    assert np.all(r_inf <= res.half_widths + 1e-12)
    assert np.max(res.half_widths - r_inf) <= 1e-3 + 1e-12
    assert res.exists and res.eps_met and res.spectral_radius == pytest.approx(0.8)
    assert res.norm2_upper == pytest.approx(np.linalg.norm(res.half_widths))  # a box: exact


def test_epsilon_criterion_picks_smallest_s_not_first_alpha_below_one():
    # non-normal: alpha(1) < 1 already, but the criterion needs a larger s
    A = np.array([[0.6, 0.3], [0.0, 0.7]])
    d = np.array([1.0, 1.0])
    eps = 1e-2
    res = outer_mrpi(A, d, eps=eps)
    assert res.alphas[0] < 1 and res.s > 1
    box = np.zeros(2)
    P = np.eye(2)
    for s in range(1, res.s + 1):
        box += np.abs(P) @ d
        P = A @ P
        a = alpha_of(P, d)
        ok = a < 1 and a / (1 - a) * box.max() <= eps
        assert ok == (s == res.s)


def _simulate_errors(A, d, n_seq, T, rng, e0=None):
    """Error sequences e+ = A e + w with w drawn from the box: half at corners, half uniform."""
    N = A.shape[0]
    e = np.zeros((n_seq, N)) if e0 is None else np.array(e0, dtype=float)
    out = [e]
    for _ in range(T):
        corner = rng.choice([-1.0, 1.0], size=(n_seq, N)) * d
        unif = rng.uniform(-1, 1, size=(n_seq, N)) * d
        w = np.where(rng.random((n_seq, 1)) < 0.5, corner, unif)
        e = e @ A.T + w
        out.append(e)
    return np.stack(out, axis=1)  # (n_seq, T+1, N)


def test_monte_carlo_errors_never_leave_the_invariant_set():
    rng = np.random.default_rng(0)
    A = np.array([[0.7, 0.4, 0.0], [-0.3, 0.6, 0.1], [0.0, 0.2, 0.5]])
    d = np.array([0.1, 0.05, 0.2])
    res = outer_mrpi(A, d)
    assert res.exists
    Z = res.zonotope()
    E = _simulate_errors(A, d, 200, 60, rng).reshape(-1, 3)
    # every visited error: inside the box hull, below every support value, inside by LP (subsample)
    assert np.all(Z.box_hull().contains(E))
    D = rng.normal(size=(40, 3))
    assert np.all(E @ D.T <= Z.support(D)[None] + 1e-12)
    assert np.linalg.norm(E, axis=1).max() <= res.norm2_upper
    Zm = Z.materialize()
    assert np.all(Zm.contains(E[rng.choice(E.shape[0], 40, replace=False)], tol=1e-9))
    # invariance from the set's own vertices: Phi v + w stays inside
    v = Zm.vertex(rng.normal(size=(30, 3)))
    nxt = v @ A.T + rng.choice([-1.0, 1.0], size=(30, 3)) * d
    assert np.all(Zm.contains(nxt, tol=1e-9))
    # RPI in support form: h_R(A^T q) + h_W(q) <= h_R(q)
    q = rng.normal(size=(100, 3))
    assert np.all(Z.support(q @ A) + np.abs(q) @ d <= Z.support(q) + 1e-12)


def test_unstable_phi_is_reported_not_crashed():
    A = np.array([[1.01, 0.0], [0.0, 0.5]])
    with pytest.raises(UnstableModelError, match="spectral radius 1.01") as info:
        outer_mrpi(A, 0.1)
    assert info.value.result.status == NOT_SCHUR_STABLE
    rot = np.array([[np.cos(0.1), -np.sin(0.1)], [np.sin(0.1), np.cos(0.1)]])  # |lambda| = 1
    res = outer_mrpi(rot, 0.1, throw=False)
    assert not res.exists and res.status == NOT_SCHUR_STABLE
    assert res.best_alpha >= 1 and res.spectral_radius == pytest.approx(1.0)
    with pytest.raises(UnstableModelError):
        res.zonotope()


def test_stable_but_no_alpha_below_one_within_s_max():
    A = np.array([[0.5, 10.0], [0.0, 0.5]])  # Schur stable, strongly non-normal
    res = outer_mrpi(A, 1.0, s_max=3, throw=False)
    assert not res.exists and res.status == NO_ALPHA_BELOW_ONE
    assert "s_max" in res.message and res.best_alpha >= 1
    assert outer_mrpi(A, 1.0, s_max=200).exists


def test_bad_phi_is_a_named_error():
    with pytest.raises(DimensionError, match="square"):
        outer_mrpi(np.ones((2, 3)), 0.1)
    with pytest.raises(DataError, match="NaN"):
        outer_mrpi(np.array([[np.nan, 0.0], [0.0, 0.5]]), 0.1)
    with pytest.raises(DimensionError):
        outer_mrpi(np.eye(2) * 0.5, [0.1, 0.1, 0.1])
    with pytest.raises(DataError):
        outer_mrpi(np.eye(2) * 0.5, [0.1, -0.1])
