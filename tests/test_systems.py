import numpy as np
import pytest

from koopman_uq.exceptions import ConfigError, DataError, DimensionError
from koopman_uq.systems import (
    SYSTEMS,
    FunctionSystem,
    VanDerPol,
    paper_dataset,
    paper_test,
    rk4_step,
    simulate,
    square_wave,
    uniform_random,
)


def _integrate(system, x0, u, t_end, n):
    x = np.array(x0, dtype=float)
    h = t_end / n
    for k in range(n):
        x = rk4_step(system, k * h, x, u, h)
    return x


def test_rk4_convergence_order_is_four():
    vdp = VanDerPol()
    x0 = np.array([[-0.1, -0.5], [0.6, 0.3]])
    u = np.array([[0.7], [-0.4]])  # held constant: the flow is smooth, so the global order shows
    ref = _integrate(vdp, x0, u, 0.5, 4096)
    errs = [np.abs(_integrate(vdp, x0, u, 0.5, n) - ref).max() for n in (8, 16, 32, 64)]
    orders = np.log2(np.array(errs[:-1]) / np.array(errs[1:]))
    assert np.all(np.abs(orders - 4.0) < 0.3), orders


def test_rk4_exact_on_linear_system_matches_taylor():
    # x' = a x + b u: one RK4 step equals the 4th-order Taylor polynomial of exp(a h).
    a, b, h = -1.3, 0.5, 0.2
    sys_ = FunctionSystem(lambda t, x, u, p: p["a"] * x + p["b"] * u, ["x"], ["u"], {"a": a, "b": b})
    x1 = rk4_step(sys_, 0.0, np.array([1.0]), np.array([0.0]), h)
    ah = a * h
    np.testing.assert_allclose(x1, [1 + ah + ah**2 / 2 + ah**3 / 6 + ah**4 / 24], rtol=1e-14)


def test_vanderpol_vector_field_and_sign():
    x = np.array([0.5, -0.2])
    for sign in (-1.0, 1.0):
        d = VanDerPol(input_sign=sign).f(0.0, x, np.array([0.3]))
        np.testing.assert_allclose(d, [2 * -0.2, -0.8 * 0.5 - 10 * 0.25 * -0.2 + 2 * -0.2 + sign * 0.3])
    assert VanDerPol().params["input_sign"] == -1.0
    assert SYSTEMS["vanderpol"] is VanDerPol


def test_simulate_is_vectorised_and_matches_single_runs():
    vdp = VanDerPol()
    rng = np.random.default_rng(3)
    x0 = rng.uniform(-1, 1, (5, 2))
    u = uniform_random(rng, 5, 30, 1)
    data = simulate(vdp, x0, u, 0.01)
    assert data.x.shape == (5, 31, 2) and data.state_names == ("x1", "x2") and data.input_names == ("u",)
    one = simulate(vdp, x0[2], u[2], 0.01)
    np.testing.assert_array_equal(one.x[0], data.x[2])
    np.testing.assert_allclose(data.x[:, 1], rk4_step(vdp, 0.0, x0, u[:, 0], 0.01))


def test_simulate_rejects_bad_input():
    vdp = VanDerPol()
    with pytest.raises(DimensionError, match="x0"):
        simulate(vdp, np.zeros((2, 3)), np.zeros((2, 5, 1)), 0.01)
    with pytest.raises(DimensionError, match="input sequences"):
        simulate(vdp, np.zeros((2, 2)), np.zeros((3, 5, 1)), 0.01)
    with pytest.raises(DataError, match="dt"):
        simulate(vdp, np.zeros((1, 2)), np.zeros((1, 5, 1)), -0.01)
    with pytest.raises(DataError, match="NaN"):
        simulate(vdp, np.array([[np.nan, 0.0]]), np.zeros((1, 5, 1)), 0.01)
    with pytest.raises(DataError, match="diverged"):
        simulate(vdp, np.array([[50.0, 50.0]]), np.zeros((1, 50, 1)), 0.1)


def test_square_waves():
    u = square_wave(100)[:, 0]
    k = np.arange(100)
    # Korda & Mezic: (-1)^round(k/30) with MATLAB rounding (0.5 -> 1)
    expected = np.where(np.floor(k / 30 + 0.5) % 2 == 0, 1.0, -1.0)
    np.testing.assert_array_equal(u, expected)
    assert u[14] == 1 and u[15] == -1 and u[44] == -1 and u[45] == 1 and u[75] == -1
    p = square_wave(60, kind="period", amplitude=2.0)[:, 0]
    np.testing.assert_array_equal(p[:15], 2.0)
    np.testing.assert_array_equal(p[15:30], -2.0)
    np.testing.assert_array_equal(p[30:45], 2.0)
    assert square_wave(7).shape == (7, 1)
    with pytest.raises(ConfigError, match="kind"):
        square_wave(10, kind="sine")


def test_paper_dataset_shape_ranges_and_seed():
    d = paper_dataset(seed=0, n_trajectories=200, n_steps=50)
    assert d.x.shape == (200, 51, 2) and d.u.shape == (200, 50, 1) and d.dt == 0.01
    assert np.all(np.abs(d.x[:, 0]) <= 1) and np.all(np.abs(d.u) <= 1)
    assert d.x[:, 0].min() < -0.95 and d.x[:, 0].max() > 0.95  # fills the box
    assert abs(d.u.mean()) < 0.02 and abs(d.u.var() - 1 / 3) < 0.01  # uniform on [-1, 1]
    np.testing.assert_array_equal(paper_dataset(seed=0, n_trajectories=200, n_steps=50).x, d.x)
    assert not np.array_equal(paper_dataset(seed=1, n_trajectories=200, n_steps=50).x, d.x)
    # independent streams: the horizon does not change the initial states
    np.testing.assert_array_equal(paper_dataset(seed=0, n_trajectories=200, n_steps=5).x[:, 0], d.x[:, 0])
    assert d.n_pairs == 200 * 50


def test_paper_dataset_full_size_is_fast_and_bounded():
    d = paper_dataset()
    assert d.x.shape == (1000, 201, 2) and d.n_pairs == 200_000
    assert np.all(np.isfinite(d.x)) and np.abs(d.x).max() < 3


def test_paper_test_trajectory():
    t = paper_test()
    assert t.x.shape == (1, 701, 2)
    np.testing.assert_array_equal(t.x[0, 0], [-0.1, -0.5])
    np.testing.assert_array_equal(t.u[0], square_wave(700))
    tp = paper_test("square-period", n_steps=300)
    np.testing.assert_array_equal(tp.u[0], square_wave(300, kind="period"))
    with pytest.raises(ConfigError, match="signal"):
        paper_test("sine")
