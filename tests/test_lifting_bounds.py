"""Sound bounds of the liftings over a box (bounds/encoder, bounds/rbf, bounds/lifting).

auto_LiRPA's test style: for sampled inputs ``lb <= f(x) <= ub`` (and, for zonotopes, every sampled
point under the support in random directions); a tighter box gives nested interval bounds.
"""

import numpy as np
import pytest

from koopman_uq.bounds.encoder import NETWORK_METHODS, network_bound, tanh_lines
from koopman_uq.bounds.lifting import lifted_initial_set, lifting_methods
from koopman_uq.bounds.rbf import RBF_METHODS, rbf_bound
from koopman_uq.exceptions import ConfigError, DimensionError
from koopman_uq.lifting.rbf import RBFLift
from koopman_uq.models.base import DecoderNetwork
from koopman_uq.sets import Box

N_SAMPLES = 10_000


def _net(seed, sizes=(2, 20, 15), scale=1.5):
    rng = np.random.default_rng(seed)
    ws, bs = [], []
    for a, b in zip(sizes[:-1], sizes[1:], strict=True):
        ws.append(rng.normal(size=(b, a)) * scale / np.sqrt(a))
        bs.append(rng.normal(size=b) * 0.5)
    return DecoderNetwork(tuple(ws), tuple(bs))


def _samples(rng, c, h, k=N_SAMPLES):
    X = c + h * rng.uniform(-1, 1, size=(k, c.size))
    corners = np.array(np.meshgrid(*[[-1, 1]] * c.size)).reshape(c.size, -1).T
    X[:corners.shape[0]] = c + h * corners  # the box's vertices too
    return X


def _assert_encloses(form, Y, rng, n_dirs=64):
    tol = 1e-12 * (1 + np.abs(Y).max())
    assert np.all(Y >= form.lower - tol) and np.all(Y <= form.upper + tol)
    D = rng.normal(size=(n_dirs, Y.shape[1]))
    Z = form.zonotope()
    assert np.all((Y @ D.T).max(axis=0) <= Z.support(D) + tol)


@pytest.mark.parametrize("sizes", [(2, 20, 15), (3, 10, 10, 8)])
@pytest.mark.parametrize("method", NETWORK_METHODS)
def test_network_bounds_contain_every_sample(sizes, method):
    rng = np.random.default_rng(1)
    net = _net(2, sizes)
    for hw in (1e-4, 0.02, 0.3, 2.0):
        c = rng.uniform(-1, 1, sizes[0])
        h = np.full(sizes[0], hw)
        Y = np.tanh(net(_samples(rng, c, h)))
        _assert_encloses(network_bound(net, c, h, method), Y, rng)


def test_tanh_lines_enclose_tanh_on_every_interval_kind():
    rng = np.random.default_rng(0)
    l = rng.uniform(-4, 4, 2000)
    u = l + rng.exponential(1.5, 2000)
    s_l, c_l, s_u, c_u = tanh_lines(l, u)
    t = rng.uniform(size=(200, 1))
    a = l + t * (u - l)
    assert np.all(s_l * a + c_l <= np.tanh(a) + 1e-15)
    assert np.all(np.tanh(a) <= s_u * a + c_u + 1e-15)


def test_interval_bounds_are_nested_for_nested_boxes():
    rng = np.random.default_rng(3)
    net = _net(4)
    c = np.array([0.2, -0.4])
    outer = network_bound(net, c, np.array([0.3, 0.2]), "interval")
    inner = network_bound(net, c + 0.05, np.array([0.1, 0.1]), "interval")
    assert np.all(inner.lower >= outer.lower) and np.all(inner.upper <= outer.upper)
    lift = RBFLift(n_centers=30, random_state=1).fit(np.zeros((1, 2)))
    o = rbf_bound(lift, c, np.array([0.3, 0.2]), "interval")
    i = rbf_bound(lift, c + 0.05, np.array([0.1, 0.1]), "interval")
    assert np.all(i.lower >= o.lower - 1e-12) and np.all(i.upper <= o.upper + 1e-12)
    del rng


def test_the_three_network_methods_rank_as_expected_on_average():
    """CROWN <= about the zonotope <= interval in width, averaged over nets and boxes."""
    rng = np.random.default_rng(5)
    ratios = {m: [] for m in NETWORK_METHODS}
    for seed in range(6):
        net = _net(seed, (2, 30, 30))
        for hw in (0.01, 0.05, 0.2):
            c = rng.uniform(-1, 1, 2)
            h = np.full(2, hw)
            Y = np.tanh(net(_samples(rng, c, h, 4000)))
            hull = (Y.max(0) - Y.min(0)).sum()
            for m in NETWORK_METHODS:
                form = network_bound(net, c, h, m)
                _assert_encloses(form, Y, rng)
                ratios[m].append(2 * form.radius.sum() / hull)
    mean = {m: float(np.mean(v)) for m, v in ratios.items()}
    assert mean["crown"] <= 1.05 * mean["zonotope"] and mean["zonotope"] < mean["interval"]
    assert mean["interval"] > 2.0 and mean["crown"] < 1.5  # intervals lose the correlation


@pytest.mark.parametrize("n", [2, 3])
@pytest.mark.parametrize("kernel", ["r2logr", "rlogr"])
@pytest.mark.parametrize("method", RBF_METHODS)
def test_rbf_bounds_contain_every_sample(kernel, method, n):
    rng = np.random.default_rng(7)
    lift = RBFLift(n_centers=40, kernel=kernel, random_state=2).fit(np.zeros((1, n)))
    for hw in (1e-3, 0.05, 0.3, 1.5):  # large boxes contain centres (no gradient there)
        c = rng.uniform(-1, 1, n)
        h = hw * np.linspace(1.0, 0.6, n)
        Y = lift.transform(_samples(rng, c, h))
        _assert_encloses(rbf_bound(lift, c, h, method), Y, rng)


def test_rbf_exact_ranges_are_attained():
    """The per-feature range is exact: a fine grid of the box reaches it (to the grid's spacing)."""
    lift = RBFLift(n_centers=25, random_state=3).fit(np.zeros((1, 2)))
    c, h = np.array([0.1, -0.2]), np.array([0.2, 0.15])
    g = np.linspace(-1, 1, 401)
    X = (c + h * np.stack(np.meshgrid(g, g), -1).reshape(-1, 2))
    Y = lift.transform(X)
    form = rbf_bound(lift, c, h, "interval")
    np.testing.assert_allclose(form.lower, Y.min(0), atol=2e-5)
    np.testing.assert_allclose(form.upper, Y.max(0), atol=2e-5)


def test_mean_value_form_keeps_the_dependence_on_x():
    """The mean-value form is second order: its offset error, relative to the range, shrinks like h."""
    lift = RBFLift(n_centers=25, random_state=3).fit(np.zeros((1, 2)))
    c = np.array([0.13, -0.21])
    share = []
    for hw in (0.01, 0.001):
        mv = rbf_bound(lift, c, np.full(2, hw), "mean-value")
        iv = rbf_bound(lift, c, np.full(2, hw), "interval")
        feat = slice(2, None)  # after the exact state part
        np.testing.assert_array_equal(mv.G_in[:2], np.diag(np.full(2, hw)))
        share.append(np.median(np.abs(mv.G_new[feat]).sum(axis=1) / iv.radius[feat]))
    assert share[0] < 0.2 and share[1] < 0.15 * share[0]


class _FakeAE:
    """The parts of an autoencoder that `lifted_initial_set` uses."""

    def __init__(self, net):
        self.net = net
        self.n_states_ = net.weights[0].shape[1]

    def check_fitted(self):
        pass

    def encoder_network(self):
        return self.net

    def lift(self, x):
        return np.tanh(self.net(x))


class _FakeEDMD:
    def __init__(self, lift):
        self.lift_ = lift
        self.n_states_ = lift.n_features_in_

    def check_fitted(self):
        pass

    def lift(self, x):
        return self.lift_.transform(x)


@pytest.mark.parametrize("kind", ["ae", "edmd"])
def test_lifted_initial_set_contains_every_lifted_error_for_every_method(kind):
    rng = np.random.default_rng(11)
    model = (_FakeAE(_net(8, (2, 30, 20))) if kind == "ae"
             else _FakeEDMD(RBFLift(n_centers=20, random_state=4).fit(np.zeros((1, 2)))))
    x0 = np.array([-0.1, -0.5])
    box = Box(x0, np.array([0.1, 0.05]))
    E = model.lift(_samples(rng, x0, box.half_widths)) - model.lift(x0)
    D = rng.normal(size=(64, E.shape[1]))
    tol = 1e-12
    for method in ("auto",) + lifting_methods(model):
        for splits in (1, 4):
            E0 = lifted_initial_set(model, x0, box, method=method, splits=splits)
            assert np.all(E >= E0.lower - tol) and np.all(E <= E0.upper + tol)
            assert np.all((E @ D.T).max(axis=0) <= E0.support(D) + tol)
            for enc in E0.enclosures + (E0.zonotope,):  # zonotopes and unions of pieces
                assert np.all((E @ D.T).max(axis=0) <= enc.support(D) + tol)
                if hasattr(enc, "support_pair"):
                    assert np.all((E @ D.T).min(axis=0) >= enc.support_pair(D)[1] - tol)
    # splitting tightens the interval bound; the auto choice is within 10% of the sampled hull
    one = lifted_initial_set(model, x0, box, method=lifting_methods(model)[0], splits=1)
    eight = lifted_initial_set(model, x0, box, method=lifting_methods(model)[0], splits=8)
    assert eight.width <= one.width * (1 + 1e-9)
    auto = lifted_initial_set(model, x0, box)
    assert auto.width <= 1.1 * float(np.sum(E.max(0) - E.min(0)))


def test_lifted_initial_set_rejects_bad_input():
    model = _FakeAE(_net(0))
    x0 = np.zeros(2)
    with pytest.raises(DimensionError, match="x0_set has 3 states"):
        lifted_initial_set(model, x0, Box(np.zeros(3), np.ones(3)))
    with pytest.raises(ConfigError, match="must be a koopman_uq.sets.Box"):
        lifted_initial_set(model, x0, (np.zeros(2), np.ones(2)))
    with pytest.raises(ConfigError, match="does not apply"):
        lifted_initial_set(model, x0, Box(x0, np.ones(2)), method="mean-value")
    with pytest.raises(ConfigError, match="splits"):
        lifted_initial_set(model, x0, Box(x0, np.ones(2)), method="crown", splits=0)
    with pytest.raises(ConfigError, match="no sound bound"):
        lifted_initial_set(type("M", (), {"n_states_": 2, "check_fitted": lambda s: None,
                                          "lift": lambda s, x: x})(), x0, Box(x0, np.ones(2)))
