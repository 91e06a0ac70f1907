import itertools

import numpy as np
import pytest
from _tube_fixtures import random_decoder

from koopman_uq.bounds.decoder import (
    LatentBox,
    LatentZonotope,
    PreactivationBox,
    deviation_bound,
    preactivation_intervals,
    sampled_deviation,
    tanh_relaxation,
)
from koopman_uq.bounds.lipschitz import lipschitz_certificate
from koopman_uq.exceptions import ConfigError, DataError, DimensionError
from koopman_uq.models.base import DecoderNetwork

SOUND = ("interval", "linear", "lipschitz", "saturation", "combined")


def samples_in_box(rng, lo, hi, n):
    """(n, T, N): half box corners, half uniform."""
    u = rng.uniform(size=(n,) + lo.shape)
    u[: n // 2] = np.round(u[: n // 2])
    return lo + u * (hi - lo)


def assert_sound(dec, z, bound, e):
    """Every sampled deviation lies under every sound bound (norm and per coordinate)."""
    dx = dec(z[None] + e) - dec(z)[None]  # (S, T, n)
    nrm = np.linalg.norm(dx, axis=2).max(axis=0)
    for name in SOUND:
        if name in bound.bounds:
            assert np.all(nrm <= bound.bounds[name]), name
    assert np.all(nrm <= bound.norm)
    assert np.all(np.abs(dx).max(axis=0) <= bound.per_output)
    return nrm


@pytest.mark.parametrize("hidden,n_out", [((8,), 2), ((7, 5), 3), ((6,), 1)])
def test_box_soundness_monte_carlo(hidden, n_out):
    dec = random_decoder(5, hidden, n_out, seed=len(hidden) + n_out)
    L = lipschitz_certificate(dec, n_samples=200).value
    rng = np.random.default_rng(0)
    T = 24
    z = rng.uniform(-1, 1, size=(T, 5))
    h = np.geomspace(1e-3, 3.0, T)[:, None] * rng.uniform(0.1, 1.0, size=(T, 5))
    lo = -h * rng.uniform(0.2, 1.0, size=h.shape)  # asymmetric boxes around 0
    hi = h
    b = deviation_bound(dec, z, LatentBox(lo, hi), lipschitz=L, n_samples=64)
    nrm = assert_sound(dec, z, b, samples_in_box(rng, lo, hi, 3000))
    assert np.all(b.lower <= b.norm)
    # tighter than the Lipschitz bound, and the linear relaxation beats intervals on small sets
    assert np.all(b.norm <= b.bounds["lipschitz"])
    assert np.mean(b.norm < 0.9 * b.bounds["lipschitz"]) > 0.5
    small = slice(0, T // 3)
    assert np.all(b.bounds["linear"][small] <= b.bounds["interval"][small])
    assert np.all(b.norm <= 50 * np.maximum(nrm, 1e-12))  # not vacuous


def test_zonotope_soundness_and_sets_interop():
    from koopman_uq.sets import Box, Zonotope

    dec = random_decoder(4, (9,), 2, seed=3)
    rng = np.random.default_rng(1)
    T, g = 16, 6
    z = rng.uniform(-1, 1, size=(T, 4))
    G = rng.normal(size=(T, 4, g)) * np.geomspace(1e-3, 1.0, T)[:, None, None]
    c = 0.1 * rng.normal(size=(T, 4)) * np.geomspace(1e-3, 1.0, T)[:, None]
    b = deviation_bound(dec, z, LatentZonotope(G, c), lipschitz=lipschitz_certificate(dec).value)
    xi = rng.uniform(-1, 1, size=(4000, T, g))
    xi[:2000] = np.sign(xi[:2000])
    assert_sound(dec, z, b, c[None] + np.einsum("tng,stg->stn", G, xi))
    # one point through koopman_uq.sets gives the same numbers as the batched record
    one = deviation_bound(dec, z[3], Zonotope(c[3], G[3]))
    same = deviation_bound(dec, z[3], LatentZonotope(G[3], c[3]))
    np.testing.assert_allclose(one.norm, same.norm)
    box = deviation_bound(dec, z[3], Box(np.zeros(4), np.full(4, 0.2)))
    ref = deviation_bound(dec, z[3], LatentBox.symmetric(np.full(4, 0.2)))
    np.testing.assert_allclose(box.norm, ref.norm)


def test_preactivation_box_is_sound_and_matches_intervals():
    dec = random_decoder(6, (10,), 2, seed=4)
    rng = np.random.default_rng(2)
    T = 12
    z = rng.uniform(-1, 1, size=(T, 6))
    h = np.geomspace(1e-3, 2.0, T)[:, None] * np.ones((T, 6))
    box = LatentBox.symmetric(h)
    lo, hi = preactivation_intervals(dec, box)
    e = samples_in_box(rng, -h, h, 2000)
    pre = e @ dec.weights[0].T
    assert np.all(pre >= lo - 1e-12) and np.all(pre <= hi + 1e-12)
    L = lipschitz_certificate(dec).value
    b = deviation_bound(dec, z, PreactivationBox(lo, hi), lipschitz=L)
    assert_sound(dec, z, b, e)
    full = deviation_bound(dec, z, box, lipschitz=L)
    np.testing.assert_allclose(b.bounds["interval"], full.bounds["interval"])  # same exact intervals
    assert "lipschitz" in b.bounds  # via ||W0^+|| ||W0 e||


def test_nested_sets_give_nested_bounds():
    dec = random_decoder(5, (8,), 2, seed=5)
    rng = np.random.default_rng(3)
    z = rng.uniform(-1, 1, size=(10, 5))
    h = rng.uniform(0.01, 1.0, size=(10, 5))
    L = 3.0
    outer = deviation_bound(dec, z, LatentBox.symmetric(h), lipschitz=L)
    inner = deviation_bound(dec, z, LatentBox(-0.5 * h, 0.3 * h), lipschitz=L)
    for name in ("interval", "lipschitz", "saturation"):
        assert np.all(inner.bounds[name] <= outer.bounds[name] + 1e-12), name
    assert np.all(inner.per_output <= outer.bounds["interval"][:, None] + 1e-12)


def test_linear_decoder_is_exact_up_to_polygon_factor():
    rng = np.random.default_rng(4)
    C = rng.normal(size=(2, 4))
    dec = DecoderNetwork((C,), (np.zeros(2),))
    h = np.array([0.3, 0.1, 0.7, 0.2])
    b = deviation_bound(dec, np.zeros(4), LatentBox.symmetric(h), n_directions=64)
    exact = max(np.linalg.norm(C @ (np.array(s) * h)) for s in itertools.product((-1, 1), repeat=4))
    assert exact <= b.norm[0] <= exact / np.cos(np.pi / 64) * (1 + 1e-8)
    np.testing.assert_allclose(b.per_output[0], np.abs(C) @ h, rtol=1e-8)


def test_tanh_relaxation_encloses_and_is_tight():
    rng = np.random.default_rng(5)
    a = rng.normal(scale=2.0, size=200)
    lo = -rng.exponential(1.0, size=200)
    hi = rng.exponential(1.0, size=200)
    lo[:10] = hi[:10] = 0.0  # degenerate intervals
    s, c_lo, c_hi = tanh_relaxation(a, lo, hi)
    d = lo[:, None] + np.linspace(0, 1, 4001)[None] * (hi - lo)[:, None]
    g = np.tanh(a[:, None] + d) - np.tanh(a)[:, None] - s[:, None] * d
    assert np.all(g >= c_lo[:, None]) and np.all(g <= c_hi[:, None])
    np.testing.assert_allclose(g.max(axis=1), c_hi, atol=1e-6)
    np.testing.assert_allclose(g.min(axis=1), c_lo, atol=1e-6)
    assert np.all((s > 0) & (s <= 1))


def test_unbounded_set_falls_back_to_saturation():
    dec = random_decoder(3, (6,), 2, seed=6)
    z = np.zeros((2, 3))
    lo = np.array([[-np.inf, -0.1, -0.1], [-0.1, -0.1, -0.1]])
    hi = np.array([[0.1, 0.1, 0.1], [0.1, 0.1, np.inf]])
    b = deviation_bound(dec, z, LatentBox(lo, hi), lipschitz=2.0)
    assert np.all(np.isfinite(b.norm)) and np.all(np.isinf(b.bounds["linear"]))
    assert np.all(np.isinf(b.bounds["lipschitz"]))
    assert np.all(b.norm <= b.bounds["saturation"] * (1 + 1e-9))
    e = samples_in_box(np.random.default_rng(0), np.clip(lo, -1e3, 1e3), np.clip(hi, -1e3, 1e3), 2000)
    assert_sound(dec, z, b, e)


def test_bad_inputs():
    dec = random_decoder(3, (4,))
    with pytest.raises(DataError):
        LatentBox(np.ones(3), np.zeros(3))
    with pytest.raises(DimensionError):
        deviation_bound(dec, np.zeros(4), LatentBox.symmetric(np.ones(4)))
    with pytest.raises(DimensionError):
        deviation_bound(dec, np.zeros((5, 3)), LatentBox.symmetric(np.ones((4, 3))))
    with pytest.raises(ConfigError):
        deviation_bound(DecoderNetwork(dec.weights, dec.biases, "softplus"), np.zeros(3),
                        LatentBox.symmetric(np.ones(3)))
    with pytest.raises(ConfigError):
        deviation_bound(dec, np.zeros(3), {"half_widths": 1})
    with pytest.raises(ConfigError):
        sampled_deviation(dec, np.zeros(3), PreactivationBox(-np.ones(4), np.ones(4)))


def test_fixed_slope_linear_support_is_sound_and_beats_intervals():
    from koopman_uq.bounds.decoder import LinearSupport, linear_support_directions, slope_library

    dec = random_decoder(6, (10,), 2, seed=7)
    rng = np.random.default_rng(6)
    T, g = 20, 8
    z = rng.uniform(-1, 1, size=(T, 6))
    G = rng.normal(size=(T, 6, g)) * np.geomspace(1e-3, 1.0, T)[:, None, None] / 3
    zono = LatentZonotope(G)
    lo, hi = preactivation_intervals(dec, zono)
    slopes = slope_library(dec, rng.uniform(-1, 1, size=(200, 6)), n_slopes=3)
    assert slopes.shape == (4, 10) and np.all(slopes[0] == 0)
    D = linear_support_directions(dec, slopes, n_directions=16)  # (m, K, N)
    values = np.abs(np.einsum("mkn,tng->tmkg", D, G)).sum(axis=3)  # exact zonotope support
    pre = PreactivationBox(lo, hi, linear=LinearSupport(slopes, values, n_directions=16))
    b = deviation_bound(dec, z, pre)
    xi = np.sign(rng.uniform(-1, 1, size=(3000, T, g)))
    assert_sound(dec, z, b, np.einsum("tng,stg->stn", G, xi))
    # the zero slope row reproduces intervals, so it is never worse; on small sets it is tighter
    assert np.all(b.bounds["linear-fixed"] <= b.bounds["interval"] * (1 + 1e-9) + 1e-12)
    ratio = b.bounds["linear-fixed"][: T // 2] / b.bounds["interval"][: T // 2]
    assert np.median(ratio) < 0.8


def test_preactivation_box_from_support_tables():
    from koopman_uq.bounds.decoder import (
        preactivation_box_from_support,
        slope_library,
        support_directions,
    )

    dec = random_decoder(5, (7,), 2, seed=8)
    rng = np.random.default_rng(9)
    T, g = 6, 4
    G = rng.normal(size=(T, 5, g)) * 0.05
    slopes = slope_library(dec, rng.uniform(-1, 1, size=(50, 5)), n_slopes=2)
    Dq = support_directions(dec, slopes, n_directions=8)
    assert Dq.shape == (7 + 3 * 12, 5)
    sup = np.abs(np.einsum("qn,tng->tqg", Dq, G)).sum(axis=2)  # symmetric zonotope: min = -max
    box = preactivation_box_from_support(dec, sup, -sup, slopes, n_directions=8)
    z = rng.uniform(-1, 1, size=(T, 5))
    b = deviation_bound(dec, z, box)
    assert "linear-fixed" in b.bounds and b.info["n_directions"] == 8
    xi = np.sign(rng.uniform(-1, 1, size=(2000, T, g)))
    assert_sound(dec, z, b, np.einsum("tng,stg->stn", G, xi))
    with pytest.raises(DimensionError):
        preactivation_box_from_support(dec, sup[:, :-1], -sup[:, :-1], slopes, n_directions=8)
