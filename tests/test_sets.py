import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from koopman_uq.exceptions import ConfigError, DataError, DimensionError
from koopman_uq.sets import Ball, Box, Ellipsoid, MinkowskiSum, PowerSumZonotope, Zonotope

FAST = settings(max_examples=25, deadline=None)


@st.composite
def zonotopes(draw, n=None, max_gens=6):
    n = n or draw(st.integers(1, 4))
    p = draw(st.integers(0, max_gens))
    seed = draw(st.integers(0, 2**31))
    rng = np.random.default_rng(seed)
    return Zonotope(rng.normal(size=n), rng.normal(size=(n, p))), rng


def exact_max_norm(Z: Zonotope) -> float:
    signs = np.array(list(itertools.product((-1.0, 1.0), repeat=Z.n_generators)))
    if signs.size == 0:
        return float(np.linalg.norm(Z.center))
    return float(np.linalg.norm(Z.center + signs @ Z.generators.T, axis=1).max())


def test_box_hand_computed():
    b = Box([1.0, -1.0], [2.0, 0.5])
    assert b.support([1.0, 0.0]) == 3.0
    assert b.support([0.0, -1.0]) == 1.5
    np.testing.assert_allclose(b.support([[1, 1], [-1, 1]]), [2.5, 0.5])  # c.d + |d|.h
    assert b.contains([3.0, -0.5]) and not b.contains([3.1, 0.0])
    assert b.norm2_upper() == pytest.approx(np.hypot(3.0, 1.5)) == b.norm2_lower()
    s = b + Box([0, 0], [1, 1])
    np.testing.assert_allclose(s.half_widths, [3.0, 1.5])


@FAST
@given(zonotopes(), st.data())
def test_zonotope_support_properties(zr, data):
    Z, rng = zr
    n = Z.dim
    other = Zonotope(rng.normal(size=n), rng.normal(size=(n, 3)))
    D = rng.normal(size=(7, n))
    # Minkowski sum: supports add; linear map: h_{MZ}(d) = h_Z(M^T d)
    np.testing.assert_allclose((Z + other).support(D), Z.support(D) + other.support(D), atol=1e-12)
    M = rng.normal(size=(3, n))
    E = rng.normal(size=(5, 3))
    np.testing.assert_allclose(Z.linear_map(M).support(E), Z.support(E @ M), rtol=1e-12, atol=1e-12)
    # sampled points are inside, and below every support value
    xi = rng.uniform(-1, 1, size=(20, Z.n_generators))
    P = Z.center + xi @ Z.generators.T
    assert np.all(Z.contains(P, tol=1e-7))
    assert np.all(P @ D.T <= Z.support(D)[None] + 1e-9)
    assert np.all(Z.box_hull().contains(P, tol=1e-9))
    # norm bounds bracket the exact maximum (vertex enumeration)
    exact = exact_max_norm(Z)
    assert Z.norm2_lower() <= exact + 1e-9 <= Z.norm2_upper() + 2e-9


@FAST
@given(zonotopes(), st.data())
def test_order_reduction_only_enlarges(zr, data):
    Z, rng = zr
    n = Z.dim
    q = data.draw(st.integers(n, n + 4))
    R = Z.reduce_order(q)
    assert R.n_generators == min(Z.n_generators, q)
    D = rng.normal(size=(200, n))
    assert np.all(R.support(D) >= Z.support(D) - 1e-12)  # support dominance = containment
    xi = rng.choice([-1.0, 1.0], size=(50, Z.n_generators))  # vertices of Z
    assert np.all(R.contains(Z.center + xi @ Z.generators.T, tol=1e-7))
    # the batched form reduces every zonotope of a stack the same way
    from koopman_uq.sets.zonotope import reduce_generators

    stack = np.stack([Z.generators, 2 * Z.generators])
    np.testing.assert_allclose(reduce_generators(stack, q)[1], 2 * R.generators, atol=1e-12)


def test_zonotope_contains_rejects_outside_points():
    Z = Zonotope([0.0, 0.0], [[1.0, 1.0], [0.0, 1.0]])
    assert Z.contains([2.0, 1.0]) and Z.contains([0.0, 1.0])
    # inside the box hull [-2,2]x[-1,1] but outside the parallelogram
    assert not Z.contains([-1.9, 1.0])
    assert not Zonotope([0.0, 0.0], [[1.0], [1.0]]).contains([0.5, -0.5])  # off the segment


def test_zonotope_norm_bounds_many_generators():
    rng = np.random.default_rng(3)
    Z = Zonotope(rng.normal(size=5), rng.normal(size=(5, 40)))
    lo, up = Z.norm2_lower(), Z.norm2_upper()
    pts = Z.center + rng.uniform(-1, 1, size=(2000, 40)) @ Z.generators.T
    assert np.linalg.norm(pts, axis=1).max() <= lo <= up
    # planar: support sampling makes the upper bound almost exact
    Z2 = Zonotope(rng.normal(size=2), rng.normal(size=(2, 30)))
    assert Z2.norm2_lower() <= Z2.norm2_upper() <= Z2.norm2_lower() * (1 + 1e-4)


@FAST
@given(st.integers(1, 4), st.integers(0, 2**31))
def test_ball_and_ellipsoid(n, seed):
    rng = np.random.default_rng(seed)
    B = Ball(rng.normal(size=n), 0.7)
    D = rng.normal(size=(6, n))
    np.testing.assert_allclose(B.support(D), D @ B.center + 0.7 * np.linalg.norm(D, axis=1))
    M = rng.normal(size=(3, n))
    E = rng.normal(size=(5, 3))
    img = B.linear_map(M)
    assert isinstance(img, Ellipsoid)
    np.testing.assert_allclose(img.support(E), B.support(E @ M), rtol=1e-12, atol=1e-12)
    v = rng.normal(size=(30, n))
    v *= rng.uniform(0, 1, size=(30, 1)) / np.linalg.norm(v, axis=1, keepdims=True)
    assert np.all(B.contains(B.center + 0.7 * v))
    assert np.all(img.contains(img.center + (0.7 * v) @ M.T, tol=1e-8))
    assert not B.contains(B.center + np.r_[0.71, np.zeros(n - 1)])
    pts = img.center + (0.7 * v) @ M.T
    assert np.linalg.norm(pts, axis=1).max() <= img.norm2_upper() + 1e-12
    assert img.norm2_lower() <= img.norm2_upper() + 1e-12
    if np.allclose(img.center, 0):
        assert img.norm2_lower() == pytest.approx(img.norm2_upper())
    assert B.norm2_upper() == pytest.approx(np.linalg.norm(B.center) + 0.7)


def test_lazy_minkowski_sum_of_ball_and_zonotope():
    rng = np.random.default_rng(5)
    Z = Zonotope(rng.normal(size=3), rng.normal(size=(3, 4)))
    B = Ball(np.zeros(3), 0.5)
    S = Z + B
    assert isinstance(S, MinkowskiSum)
    D = rng.normal(size=(9, 3))
    np.testing.assert_allclose(S.support(D), Z.support(D) + B.support(D))
    np.testing.assert_allclose(S.box_hull().half_widths, Z.box_hull().half_widths + 0.5)
    pts = (Z.center + rng.uniform(-1, 1, (500, 4)) @ Z.generators.T
           + 0.5 * rng.normal(size=(500, 3)) / np.sqrt(3) / 3)
    assert np.linalg.norm(pts, axis=1).max() <= S.norm2_upper()
    assert S.norm2_lower() <= S.norm2_upper()


@FAST
@given(st.integers(1, 3), st.integers(0, 6), st.integers(0, 2**31))
def test_power_sum_matches_materialised(n, k, seed):
    rng = np.random.default_rng(seed)
    Phi = rng.normal(size=(n, n)) * 0.8
    W = Box(rng.normal(size=n) * 0.1, rng.uniform(0.1, 1.0, n))
    P = PowerSumZonotope(Phi, W, k, scale=1.5)
    Z = P.materialize()
    D = rng.normal(size=(6, n))
    np.testing.assert_allclose(P.support(D), Z.support(D), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(P.box_hull().half_widths, Z.box_hull().half_widths, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(P.box_hull().center, Z.center, rtol=1e-10, atol=1e-12)
    exact = exact_max_norm(Z) if Z.n_generators <= 12 else Z.norm2_lower()
    assert P.norm2_lower() <= exact + 1e-9
    if Z.n_generators <= 12:
        assert exact <= P.norm2_upper() + 1e-9
    M = rng.normal(size=(2, n))
    E = rng.normal(size=(6, 2))
    np.testing.assert_allclose(P.linear_map(M).support(E), Z.linear_map(M).support(E), rtol=1e-10, atol=1e-12)


def test_power_sum_never_materialises_by_default():
    Phi = 0.99 * np.eye(50)
    P = PowerSumZonotope(Phi, Box(np.zeros(50), np.ones(50)), 1000)
    with pytest.raises(ConfigError, match="max_generators"):
        P.materialize()
    hw = P.box_hull().half_widths  # streamed: sum_i 0.99^i
    np.testing.assert_allclose(hw, (1 - 0.99**1000) / 0.01)
    assert P.norm2_upper() == pytest.approx(np.linalg.norm(hw))


def test_bad_inputs_are_named_errors():
    with pytest.raises(DataError, match="NaN"):
        Box([np.nan, 0.0], [1.0, 1.0])
    with pytest.raises(DataError, match=">= 0"):
        Box([0.0, 0.0], [1.0, -1.0])
    with pytest.raises(DimensionError):
        Zonotope([0.0, 0.0], np.ones((3, 2)))
    with pytest.raises(DimensionError):
        Box([0.0], [1.0]) + Box([0.0, 0.0], [1.0, 1.0])
    with pytest.raises(DimensionError, match="square"):
        PowerSumZonotope(np.ones((2, 3)), Box([0.0, 0.0], [1.0, 1.0]), 3)
    with pytest.raises(DataError):
        Ball([0.0], -1.0)
    with pytest.raises(DimensionError):
        Box([0.0, 0.0], [1.0, 1.0]).support(np.ones(3))
