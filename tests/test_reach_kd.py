import numpy as np
import pytest
from _tube_fixtures import blas_threads

from koopman_uq.data import TrajectorySet
from koopman_uq.evaluation import heldout_trajectories
from koopman_uq.exceptions import ConfigError, DataError, DimensionError, NotFittedError
from koopman_uq.models.base import Rollout
from koopman_uq.sets import Box
from koopman_uq.systems import FunctionSystem
from koopman_uq.systems.base import OneStep, rk4_step, simulate
from koopman_uq.systems.datasets import random_dataset
from koopman_uq.systems.signals import square_wave
from koopman_uq.tubes.partition import kd_partition
from koopman_uq.tubes.reach_kd import (
    _ROOT_SLACK,
    KDReachTube,
    _frame_bound,
    _grouped_quantile,
    _quadratic_bounds,
    _quadratic_range,
    _smoothed,
)


def _f(t, x, u, params):
    """A pendulum with a third, driven state: nonlinear, 3 states, 1 input."""
    a, b, c = x[..., 0], x[..., 1], x[..., 2]
    return np.stack([b, -np.sin(a) - 0.3 * b + u[..., 0], -c + a * b], axis=-1)


SYSTEM = FunctionSystem(_f, ("a", "b", "c"), ("u",), x0_box=(np.full(3, -1.0), np.full(3, 1.0)),
                        input_box=(np.array([-1.0]), np.array([1.0])))


FORMS = {"quadratic in x and u": (True, True, False), "quadratic in x": (True, False, False),
         "affine": (False, False, False), "with leaf samples": (True, True, True)}


# the leaf models' forms; the first with its model leaves refined on the held-out states and margins
# per axis; the last fit on pairs of the system's step drawn in the leaves too
@pytest.fixture(scope="module", params=list(FORMS.values()), ids=list(FORMS))
def fitted(request):
    train = random_dataset(SYSTEM, seed=0, n_trajectories=300, n_steps=60, dt=0.02)
    cal = random_dataset(SYSTEM, seed=1, n_trajectories=150, n_steps=60, dt=0.02)
    x_quadratic, xu_quadratic, sampled = request.param
    tube = KDReachTube(min_train=40, min_held=15, rebox_every=15, order=2, x_quadratic=x_quadratic,
                       xu_quadratic=xu_quadratic, refine_held=50 if xu_quadratic else 0,
                       axis_margins=xu_quadratic, true_step=OneStep(SYSTEM, 0.02) if sampled else None)
    tube.fit(None, train, cal)
    assert (tube.n_leaf_samples_ > 0) == sampled
    if xu_quadratic:
        assert tube.partition_.n_leaves > int(tube.partition_.model_of.max()) + 1  # refined
    return tube, train, cal


def _roll(x):
    return Rollout(t=np.arange(x.shape[0]) * 0.02, x=x, z=x)


def test_sampled_leaf_dynamics_never_leave_the_reach_set(fitted):
    """10 000 states from an initial box, moved by the leaf models with residuals drawn anywhere in
    the assumption set (corners included), stay in the reach set's pieces at every step."""
    tube, _, _ = fitted
    rng = np.random.default_rng(7)
    box = Box([0.1, -0.2, 0.05], [0.03, 0.02, 0.04])
    T = 45
    u = square_wave(T, 0.02, amplitude=0.8).reshape(T, 1)
    sets, _ = tube.reach_boxes(box.center, u, x0_set=box)
    assert len(sets) > 20  # long enough to go through re-boxing and order reduction
    x = box.center + box.half_widths * rng.uniform(-1, 1, size=(10_000, 3))
    x[:8] = box.center + box.half_widths * np.array(np.meshgrid(*[[-1, 1]] * 3)).reshape(3, -1).T
    for k, (lo, hi) in enumerate(sets):
        inside = np.any(np.all((x[:, None] >= lo[None] - 1e-9) & (x[:, None] <= hi[None] + 1e-9), axis=2),
                        axis=1)
        assert inside.all(), f"step {k}: {np.sum(~inside)} samples outside the reach set"
        if k == u.shape[0]:
            break
        leaf = tube.partition_.locate(x)
        assert np.all(leaf >= 0)  # inside the reach set, which lies in the root
        # the leaf model by its definition: theta_c^T phi(x, u)
        F = tube._phi(x, np.repeat(u[k][None], x.shape[0], axis=0))
        y = rng.uniform(-1, 1, size=x.shape)
        y = np.where(rng.random(x.shape) < 0.3, np.sign(y), y)  # many residuals on the set's faces
        w = tube.offset_[leaf] + np.einsum("pij,pj->pi", tube.frame_[leaf], y * tube.widened_[leaf])
        x = np.einsum("pf,pfn->pn", F, tube.theta_[leaf]) + w


def test_true_trajectories_from_an_initial_box_stay_inside(fitted):
    """10 000 true trajectories from a box of initial states: every one whose assumption check is
    clean lies inside the radius around the prediction at every step where it is finite."""
    tube, _, _ = fitted
    rng = np.random.default_rng(3)
    box = Box([-0.2, 0.3, 0.1], [0.05, 0.05, 0.05])
    T = 40
    u = square_wave(T, 0.02).reshape(T, 1)
    x0 = box.center + box.half_widths * rng.uniform(-1, 1, size=(10_000, 3))
    truth = simulate(SYSTEM, x0, np.broadcast_to(u, (10_000, T, 1)).copy(), 0.02).x
    x_hat = truth.mean(axis=0)  # any prediction: the radius bounds the distance to it
    r = tube.radius(None, box.center, u, _roll(x_hat), x0_set=box).radius
    finite = np.isfinite(r)
    assert finite[0] and finite.sum() > 20
    clean = np.array([tube.check_assumption(None, truth[i], u).clean for i in range(truth.shape[0])])
    assert clean.mean() > 0.95
    dist = np.linalg.norm(truth[clean] - x_hat, axis=2)
    assert np.all(dist[:, finite] <= r[finite] + 1e-12)
    # a box of width zero is the exact initial state
    r0 = tube.radius(None, box.center, u, _roll(x_hat)).radius
    assert np.all(r0[np.isfinite(r0)] <= r[: r0.size][np.isfinite(r0)] + 1e-12)


def test_check_is_exact_and_flags_a_residual_outside(fitted):
    tube, train, _ = fitted
    x, u = train.x[0].copy(), train.u[0]
    base = tube.check_assumption(None, x, u)
    assert base.exact and base.n_checked + base.n_unchecked == u.shape[0]
    leaf = tube.partition_.locate(x[5:6])[0]
    x[6] += tube.frame_[leaf][:, 0] * tube.widened_[leaf][0] * 3 + tube.offset_[leaf]  # 3x off the box
    bad = tube.check_assumption(None, x, u)
    assert bad.n_violations >= 1 and bad.first_violation <= 6


def test_a_trajectory_wholly_outside_the_partition_is_unchecked_not_an_error(fitted):
    # e.g. a state constant along each trajectory, fresh ones beyond the training values (measured: a
    # gain held as a state crashed the check, no pair being in any leaf)
    tube, train, _ = fitted
    x, u = train.x[0] + 10.0 * (tube.partition_.root_hi - tube.partition_.root_lo), train.u[0]
    check = tube.check_assumption(None, x, u)
    assert (check.n_checked, check.n_violations, check.n_unchecked) == (0, 0, u.shape[0])
    assert check.first_violation is None and check.first_unchecked == 0


def test_state_round_trip_gives_the_same_radius(fitted):
    tube, train, _ = fitted
    meta, arrays = tube.state()
    back = KDReachTube.from_state(meta, arrays)
    x, u = train.x[3], train.u[3]
    a = tube.radius(None, x[0], u, _roll(x)).radius
    b = back.radius(None, x[0], u, _roll(x)).radius
    assert np.array_equal(a, b)
    assert meta["assumption"].startswith("the initial state is x0")
    assert meta["pool_value"] in (0.0, 0.5)


def test_a_model_leaf_takes_the_larger_pool_where_its_validated_boxes_are_smaller():
    """pool "auto": the pool chosen for all (the smaller validated boxes on average) is raised per model
    leaf to the larger pool where that fit's widened boxes are smaller on its leaves inside the
    training box, never lowered: its model, residual box and margins, each as fitted and validated
    with that pool fixed. Fails with one pool for every leaf (two model leaves switch here)."""
    train = random_dataset(SYSTEM, seed=0, n_trajectories=300, n_steps=60, dt=0.02)
    cal = random_dataset(SYSTEM, seed=1, n_trajectories=150, n_steps=60, dt=0.02)
    opts = dict(min_train=40, min_held=15, root_extension=0.1)
    auto = KDReachTube(**opts).fit(None, train, cal)
    assert (auto.pool_, auto.ridge_) == (0.0, 0.0)  # the premise: a larger pool to switch to
    fixed = [KDReachTube(pool=q, ridge=0.0, **opts).fit(None, train, cal) for q in (0.0, 0.5)]
    part = auto.partition_
    assert all(np.array_equal(tube.partition_.lo, part.lo) for tube in fixed)  # the same leaves
    model_of, inside = part.model_of, ~part.beyond_of

    def size(tube):  # per model leaf: the mean 2-norm of the widened boxes of its leaves inside
        per_leaf = np.linalg.norm(tube._widened(), axis=1)
        return np.array([per_leaf[(model_of == c) & inside].mean() for c in range(model_of.max() + 1)])

    small, large = size(fixed[0]), size(fixed[1])
    switched = large < small
    assert 0 < switched.sum() < switched.size
    for c in range(model_of.max() + 1):
        leaves, best = np.flatnonzero(model_of == c), fixed[int(switched[c])]
        for key in ("theta_", "half_", "leaf_margin_", "frame_", "offset_"):
            assert np.array_equal(getattr(auto, key)[leaves], getattr(best, key)[leaves]), (c, key)
    np.testing.assert_allclose(size(auto), np.minimum(small, large), rtol=1e-12)
    assert f"{switched.sum()} of {switched.size} model leaves at pool 0.5" in auto.margin_source_
    assert auto.margin_ == min(t.margin_ for t in fixed)


def test_margins_are_validated_on_the_held_out_pairs(fitted):
    tube, _, cal = fitted
    assert tube.margin_source_.startswith("auto")
    checks = [tube.check_assumption(None, cal.x[i], cal.u[i]) for i in range(cal.n_trajectories)]
    assert sum(c.n_violations for c in checks) == 0  # clean by construction on its own held-out data
    unvalidated = KDReachTube(min_train=40).fit(None, fitted[1])
    assert unvalidated.margin_source_.startswith("default")
    x, u = cal.x[0], cal.u[0]
    assert "margin not validated on held-out data" in unvalidated.radius(None, x[0], u, _roll(x)).warnings


def test_every_leaf_box_is_widened_by_at_least_the_smallest_margin(fitted):
    """A leaf whose held-out residuals all lie inside its training box still gets ``min_margin``: the
    box of a few hundred training pairs understates where fresh residuals fall."""
    tube, train, cal = fitted
    assert tube.margin_ >= tube.min_margin and tube.leaf_margin_.min() >= tube.min_margin
    wide = KDReachTube(min_train=40, min_held=15, pool=0.0, ridge=0.0, min_margin=2.0).fit(None, train, cal)
    assert wide.leaf_margin_.min() >= 2.0
    assert np.all(wide._widened() >= 5.0 * wide.half_ * (1 - 1e-12))


def test_bad_input():
    with pytest.raises(NotFittedError):
        KDReachTube().check_assumption(None, np.zeros((3, 3)), np.zeros((2, 1)))
    train = random_dataset(SYSTEM, seed=0, n_trajectories=40, n_steps=30, dt=0.02)
    with pytest.raises(ConfigError, match="rebox_every"):
        KDReachTube(rebox_every=0).fit(None, train)
    with pytest.raises(ConfigError, match="pool"):
        KDReachTube(pool=-1.0).fit(None, train)
    tube = KDReachTube(min_train=20).fit(None, train)
    u = np.zeros((5, 1))
    with pytest.raises(DimensionError, match="x0_set"):
        tube.radius(None, np.zeros(3), u, _roll(np.zeros((6, 3))), x0_set=Box(np.zeros(2), np.ones(2)))
    with pytest.raises(DimensionError, match="rollout"):
        tube.radius(None, np.zeros(3), u, _roll(np.zeros((4, 3))))
    # a state the data hold at one value: said, not a tube that silently ends at step 1
    x = train.x.copy()
    x[..., 2] = 0.5
    flat = TrajectorySet(x, train.u, train.dt, state_names=("a", "b", "c"))
    with pytest.raises(DataError, match=r"state\(s\) c take a single value .*\(0.5\)"):
        KDReachTube(min_train=20).fit(None, flat)


def test_cost_grows_gently_with_the_dimension():
    """6 states: the partition follows the data (leaves ~ pairs / min_train, not (range / h)^6)."""
    rng = np.random.default_rng(0)
    A = 0.98 * np.linalg.qr(rng.normal(size=(6, 6)))[0]

    def f6(t, x, u, params):
        return (x @ (A - np.eye(6)).T) / 0.02 + 0.2 * np.sin(x[..., ::-1]) + u[..., :1]

    sys6 = FunctionSystem(f6, [f"x{i}" for i in range(6)], ["u"], x0_box=(np.full(6, -1.0), np.full(6, 1.0)),
                          input_box=(np.array([-1.0]), np.array([1.0])))
    train = random_dataset(sys6, seed=0, n_trajectories=200, n_steps=40, dt=0.02)
    cal = random_dataset(sys6, seed=1, n_trajectories=100, n_steps=40, dt=0.02)
    tube = KDReachTube().fit(None, train, cal)
    assert tube.partition_.n_leaves <= train.n_trajectories * train.n_steps // 50
    x, u = cal.x[0], cal.u[0]
    r = tube.radius(None, x[0], u, _roll(x)).radius
    assert np.isfinite(r[:10]).all()


def test_a_fit_on_the_same_data_is_reused_for_another_model(fitted):
    tube, train, cal = fitted
    options = dict(min_train=40, min_held=15, rebox_every=15, x_quadratic=tube.x_quadratic,
                   xu_quadratic=tube.xu_quadratic, refine_held=tube.refine_held,
                   axis_margins=tube.axis_margins, true_step=tube.true_step)
    again = KDReachTube(order=2, **options).fit("another model", train, cal)
    assert np.array_equal(again.theta_, tube.theta_) and again.theta_ is not tube.theta_
    assert again.fit_time_s_ < tube.fit_time_s_
    other = KDReachTube(order=3, **options).fit(None, train, cal)
    assert other._fingerprint() != tube._fingerprint()  # another option: another fit


def test_the_grid_tube_refuses_a_grid_too_large_for_its_cost():
    from koopman_uq.tubes.reach import ReachTube

    train = random_dataset(SYSTEM, seed=0, n_trajectories=60, n_steps=30, dt=0.02)
    with pytest.raises(ConfigError, match="max_cells=50.*reach-kd"):
        ReachTube(cell_size=0.1, max_cells=50).fit(None, train)


def _corners_and_uniform(rng, shape, n_samples):
    """``n_samples`` points of ``[-1, 1]^shape``: every third a corner (the extremes of the bounds)."""
    xi = rng.uniform(-1, 1, size=(n_samples, *shape))
    return np.where((np.arange(n_samples) % 3 == 0)[(...,) + (None,) * len(shape)], np.sign(xi), xi)


@pytest.mark.parametrize("q", [0.0, 0.25, 0.5, 0.9, 1.0])
def test_grouped_quantile_is_numpys_per_group_to_the_bit(q):
    """The neighbour smoothing's quantile, all groups at once: per group what np.quantile gives (ties,
    single values, a group of none -> 0)."""
    rng = np.random.default_rng(int(q * 100))
    group = rng.integers(0, 40, size=900)
    group = group[group != 7]  # group 7 has no value
    values = np.round(rng.exponential(size=group.size), 1)  # many ties
    got = _grouped_quantile(group, values, q, 41)
    want = np.array([np.quantile(values[group == g], q) if np.any(group == g) else 0.0 for g in range(41)])
    assert np.array_equal(got, want) and got[7] == 0.0 and got[40] == 0.0


def test_the_neighbour_smoothing_is_the_all_pairs_quantile():
    """`_smoothed` (the margins' smoothing) against the plain computation: every pair of leaves whose
    closed boxes meet, NaN where a neighbour is not counted (no held-out pair; inside the box, one
    beyond), np.nanquantile per leaf and axis."""
    from koopman_uq.tubes.partition import kd_partition

    rng = np.random.default_rng(8)
    x = rng.normal(scale=0.4, size=(5000, 3))
    part = kd_partition(x, 1.4 * rng.normal(scale=0.4, size=(2000, 3)), min_train=50, min_held=10,
                        refine_held=20, root_extension=0.5)
    L, beyond = part.n_leaves, part.beyond_of
    assert beyond.any()
    need = rng.exponential(size=(L, 3)) * (rng.random((L, 1)) < 0.7)
    seen = rng.random(L) < 0.8
    near = np.all((part.lo[:, None] <= part.hi[None]) & (part.hi[:, None] >= part.lo[None]), axis=2)
    near &= seen[None] & (beyond[:, None] | ~beyond[None])
    for q in (0.5, 0.9):
        want = np.stack([np.maximum(need[:, a], np.nan_to_num(np.nanquantile(
            np.where(near, need[None, :, a], np.nan), q, axis=1))) for a in range(3)], axis=1)
        assert np.array_equal(_smoothed(part, need, seen, q), want)


def test_quadratic_range_holds_every_sampled_value():
    """10 000 sampled xi (a third of them corners): xi^T S xi inside the bounds, for several S."""
    rng = np.random.default_rng(3)
    for p in (1, 3, 6):
        A = rng.normal(size=(p, p))
        for S in (A + A.T, np.diag(rng.normal(size=p)), A @ A.T, -(A @ A.T)):
            lo, hi = _quadratic_range(S)
            xi = _corners_and_uniform(rng, (p,), 10_000)
            val = np.einsum("si,ij,sj->s", xi, S, xi)
            assert np.all(val >= lo - 1e-12) and np.all(val <= hi + 1e-12)
            if np.allclose(S, np.diag(np.diag(S))):  # exact for a diagonal form: attained
                d = np.diag(S)
                assert np.isclose(d @ (d > 0), hi) and np.isclose(d @ (d < 0), lo)


def test_quadratic_bounds_hold_every_sampled_value_and_beat_interval_arithmetic():
    """y^T H_a y for 10 000 y = E xi of a zonotope inside `_quadratic_bounds`, which is never looser
    than interval arithmetic and exact where the form is a square along one direction."""
    rng = np.random.default_rng(5)
    n, p = 3, 7
    A = rng.normal(size=(4, n, n, n))
    for H in (A + np.swapaxes(A, 2, 3), A @ np.swapaxes(A, 2, 3), -(A @ np.swapaxes(A, 2, 3))):
        E = 0.4 * rng.normal(size=(4, n, p))
        h = np.abs(E).sum(axis=2)
        y = np.einsum("kij,sj->ksi", E, _corners_and_uniform(rng, (p,), 10_000))
        lo, hi = _quadratic_bounds(H, E, h)
        val = np.einsum("ksi,koij,ksj->kso", y, H, y)
        assert np.all(val >= lo[:, None] - 1e-12) and np.all(val <= hi[:, None] + 1e-12)
        i_lo, i_hi = _quadratic_range(H * h[:, None, :, None] * h[:, None, None, :])
        assert np.all(lo >= i_lo - 1e-12) and np.all(hi <= i_hi + 1e-12)
    # (y_1 + y_2)^2 over the unit box (a zonotope of two unit generators): [0, 4] exactly; interval
    # arithmetic gives [-2, 4]
    H = np.ones((1, 1, 2, 2))
    lo, hi = _quadratic_bounds(H, np.eye(2)[None], np.ones((1, 2)))
    assert np.allclose([lo[0, 0], hi[0, 0]], [0.0, 4.0])
    assert np.allclose(_quadratic_range(H[0]), ([-2.0], [4.0]))


@pytest.mark.parametrize("quadratic", [True, False])
def test_frame_bound_holds_every_sampled_point_of_the_zonotope_and_the_box(quadratic):
    """Q^T g(x) for 10 000 x in a zonotope (and in a box) lies in the box `_frame_bound` returns."""
    rng = np.random.default_rng(4)
    n, p = 3, 5
    M, v = rng.normal(size=(1, n, n)), rng.normal(size=(1, n))
    H = rng.normal(size=(1, n, n, n)) if quadratic else None
    if quadratic:
        H = H + np.swapaxes(H, 2, 3)
    QT = np.linalg.qr(rng.normal(size=(n, n)))[0].T[None]
    z, E = rng.normal(size=(1, n)), 0.3 * rng.normal(size=(1, n, p))
    h = np.abs(E).sum(axis=2)

    def g(x):
        out = x @ M[0].T + v[0]
        if quadratic:
            out = out + np.einsum("si,oij,sj->so", x, H[0], x)
        return out @ QT[0].T

    for E_arg, x in ((E, z + _corners_and_uniform(rng, (p,), 10_000) @ E[0].T),
                     (None, z + h * _corners_and_uniform(rng, (n,), 10_000))):
        mid, half = _frame_bound(QT, M, v, H, z, E_arg, h)
        y = g(x)
        assert np.all(np.abs(y - mid) <= half + 1e-12), np.max(np.abs(y - mid) - half)


def test_ridge_leaf_model_is_the_normalised_fit_in_raw_features():
    """The leaf model fit on normalised features maps back to raw features exactly (same predictions
    everywhere), is the least-squares fit when the ridge vanishes, and a ridge keeps the extrapolation
    of a leaf whose pairs lie on a sliver bounded."""
    rng = np.random.default_rng(3)
    lo, hi = np.array([-1.0, 2.0, 0.5]), np.array([1.0, 2.5, 0.7])
    x = lo + (hi - lo) * rng.uniform(size=(200, 3))
    x[:, 1] = 2.2 + 1e-4 * rng.normal(size=200)  # the pairs span a sliver of the second coordinate
    u = rng.uniform(-1, 1, (200, 1))
    x_next = x + 0.01 * np.stack([np.sin(x[:, 0]) + u[:, 0], x[:, 2] ** 2, -x[:, 0] * u[:, 0]], axis=1)
    x_next += 1e-6 * rng.normal(size=x_next.shape)
    for x_quadratic, xu_quadratic, _ in FORMS.values():
        tube = KDReachTube(x_quadratic=x_quadratic, xu_quadratic=xu_quadratic)
        F = tube._phi(x, u)
        lsq, theta = tube._ridge_fit(x, u, x_next, F, lo, hi, (0.0, 1e-6))
        np.testing.assert_allclose(F @ lsq, F @ np.linalg.lstsq(F, x_next, rcond=None)[0], atol=1e-9)
        mid, half = (lo + hi) / 2, (hi - lo) / 2
        xs = lo + (hi - lo) * rng.uniform(size=(500, 3))
        us = rng.uniform(-1, 1, (500, 1))
        Fn = tube._phi((xs - mid) / half, us)
        Fr = tube._phi(xs, us)
        # the raw model equals x + (normalised model) at any point of the region
        theta_n = np.linalg.lstsq(Fn, Fr @ theta - xs, rcond=None)[0]
        np.testing.assert_allclose(Fn @ theta_n + xs, Fr @ theta, atol=1e-9)
        # off the sliver (the whole leaf) the ridge model's step stays of the size of the data's steps
        step = np.abs(Fr @ theta - xs).max()
        assert step < 10 * np.abs(x_next - x).max()


def test_least_squares_leaf_model_takes_collinear_features():
    """ridge 0 on a leaf whose input never varies (u, u^2 and 1 collinear): the minimum-norm least-squares
    fit, not a singular solve."""
    rng = np.random.default_rng(4)
    lo, hi = np.full(3, -1.0), np.full(3, 1.0)
    x = rng.uniform(-1, 1, (120, 3))
    u = np.full((120, 1), 0.5)
    x_next = x + 0.01 * np.stack([x[:, 1], -x[:, 0], x[:, 0] * x[:, 2]], axis=1) + 0.01 * u
    tube = KDReachTube()
    F = tube._phi(x, u)
    (theta,) = tube._ridge_fit(x, u, x_next, F, lo, hi, (0.0,))
    assert np.all(np.isfinite(theta))
    np.testing.assert_allclose(F @ theta, F @ np.linalg.lstsq(F, x_next, rcond=None)[0], atol=1e-9)


def test_tube_data_pairs_inside_the_training_box_join_the_fit_and_switch_the_auto_options_on():
    """tube_data: its pairs inside the training states' box (state and successor) join the fit, never
    the margin pairs; "auto" turns xu_quadratic and axis_margins on with it (off without), and a
    restored tube keeps what they resolved to."""
    train = random_dataset(SYSTEM, seed=0, n_trajectories=40, n_steps=30, dt=0.02)
    cal = random_dataset(SYSTEM, seed=1, n_trajectories=60, n_steps=30, dt=0.02)
    extra = heldout_trajectories(80, 30, 2, SYSTEM, 0.02)
    tube = KDReachTube(tube_data=extra)
    fit, held = tube._fit_and_margin_pairs(train, cal)
    n_train = 40 * 30
    assert np.array_equal(fit.x[:n_train], train.pairs().x) and len(held) == 60 * 30
    lo, hi = train.pairs().x.min(axis=0), train.pairs().x.max(axis=0)
    e = extra.pairs()
    inside = np.all((e.x >= lo) & (e.x <= hi) & (e.x_next >= lo) & (e.x_next <= hi), axis=1)
    assert 0 < inside.sum() < len(e.x)  # some of the square waves leave the box: they stay out
    np.testing.assert_array_equal(fit.x[n_train:], e.x[inside])
    assert tube.n_tube_pairs_ == inside.sum()
    small = train.subset(np.arange(4))  # 120 training pairs: at most 600 simulated ones join, evenly
    fit_small, _ = KDReachTube(tube_data=extra)._fit_and_margin_pairs(small, cal)
    assert 0 < len(fit_small) - 120 <= 5 * 120
    opts = dict(min_train=40, min_held=15, pool=0.0, ridge=0.0)
    with_data = KDReachTube(tube_data=extra, **opts).fit(None, train, cal)
    without = KDReachTube(**opts).fit(None, train, cal)
    assert with_data.xu_quadratic_ and with_data.axis_margins_
    assert not without.xu_quadratic_ and not without.axis_margins_ and without.n_tube_pairs_ == 0
    restored = KDReachTube.from_state(*with_data.state())
    assert restored.xu_quadratic_ and restored.axis_margins_ and restored.n_tube_pairs_ == inside.sum()
    np.testing.assert_array_equal(restored.theta_, with_data.theta_)
    with pytest.raises(DimensionError, match="tube_data"):
        KDReachTube(tube_data=extra._replace(dt=0.01))._fit_and_margin_pairs(train, cal)
    with pytest.raises(ConfigError, match="xu_quadratic"):
        KDReachTube(xu_quadratic="yes", **opts).fit(None, train, cal)
    # "auto" keeps the input-dependent forms to models of at most 50 features (their cost)
    assert tube._resolved("xu_quadratic", 4, 2) and not tube._resolved("xu_quadratic", 6, 2)
    assert not KDReachTube()._resolved("xu_quadratic", 2, 1)


def test_leaf_samples_fill_every_leaf_of_a_first_partition_with_the_true_step():
    """true_step: ``leaf_samples`` x min_train pairs in every leaf of the partition of the training pairs
    alone, states uniform in the leaf, inputs uniform in the input box or (half) at its corners,
    successors the system's own RK4 step; the training pairs stay in front, unchanged."""
    train = random_dataset(SYSTEM, seed=0, n_trajectories=60, n_steps=30, dt=0.02)
    cal = random_dataset(SYSTEM, seed=1, n_trajectories=60, n_steps=30, dt=0.02)
    step = OneStep(SYSTEM, 0.02)
    tube = KDReachTube(min_held=15, true_step=step, leaf_samples=0.5)
    p, held = train.pairs(), cal.pairs()
    out = tube._with_leaf_samples(p, held.x, 40)
    first = kd_partition(p.x, held.x, 40, 15)
    assert first.n_leaves > 4 and tube.n_leaf_samples_ == first.n_leaves * 20 == len(out) - len(p)
    np.testing.assert_array_equal(out.x[:len(p)], p.x)
    np.testing.assert_array_equal(out.x_next[:len(p)], p.x_next)
    x, u, x_next = out.x[len(p):], out.u[len(p):], out.x_next[len(p):]
    assert np.array_equal(np.bincount(first.locate(x), minlength=first.n_leaves),
                          np.full(first.n_leaves, 20))
    assert np.all((u >= -1) & (u <= 1))
    at_corner = np.abs(u[:, 0]) == 1  # half at the input box's corners, the rest uniform inside it
    assert abs(at_corner.mean() - 0.5) < 0.1 and abs((u[at_corner, 0] > 0).mean() - 0.5) < 0.15
    assert np.abs(u[~at_corner, 0]).max() < 1 and u[~at_corner, 0].std() > 0.5
    np.testing.assert_array_equal(x_next, rk4_step(SYSTEM, 0.0, x, u, 0.02))
    assert len(np.unique(out.trajectory)) == len(np.unique(p.trajectory)) + len(x)  # their own origins
    # a step that diverges (here: NaN where a > 0.5) is dropped, not fitted on
    def blows_up(t, x, u, params):
        return np.where(x[..., :1] > 0.5, np.nan, _f(t, x, u, params))

    broken = FunctionSystem(blows_up, ("a", "b", "c"), ("u",), input_box=SYSTEM.input_box)
    dropped = KDReachTube(min_held=15, true_step=OneStep(broken, 0.02), leaf_samples=0.5)
    kept = dropped._with_leaf_samples(p, held.x, 40)
    assert 0 < dropped.n_leaf_samples_ < first.n_leaves * 20 == len(x)
    assert np.isfinite(kept.x_next).all() and np.all(kept.x[len(p):, 0] <= 0.5)


def test_the_leaf_samples_join_the_boxes_and_the_fit_is_a_function_of_its_inputs():
    """A fit with true_step boxes every sampled residual of its leaf (they are training pairs), is the
    same when fitted again, is round-tripped with its count, and is the plain fit at leaf_samples 0."""
    from koopman_uq.tubes._common import FITTED_STATES

    train = random_dataset(SYSTEM, seed=0, n_trajectories=100, n_steps=40, dt=0.02)
    cal = random_dataset(SYSTEM, seed=1, n_trajectories=100, n_steps=40, dt=0.02)
    # min_train 40 exactly (no per-feature floor); margin 0: no held-out pairs in the first partition
    opts = dict(min_train=40, train_per_feature=0.0, min_held=15, pool=0.0, ridge=0.0, margin=0.0)
    step = OneStep(SYSTEM, 0.02)
    tube = KDReachTube(true_step=step, **opts).fit(None, train, cal)
    assert tube.n_leaf_samples_ > 0
    sampled = tube._with_leaf_samples(train.pairs(), None, 40)  # the samples the fit drew, again
    rows = slice(len(train.pairs()), None)
    leaf, y = tube._scaled_residuals(sampled.x[rows], sampled.u[rows], sampled.x_next[rows], tube.half_)
    assert np.all(leaf >= 0) and np.abs(y).max() <= 1 + 1e-9
    FITTED_STATES.clear()
    again = KDReachTube(true_step=OneStep(SYSTEM, 0.02), **opts).fit(None, train, cal)
    np.testing.assert_array_equal(again.theta_, tube.theta_)
    np.testing.assert_array_equal(again.half_, tube.half_)
    restored = KDReachTube.from_state(*tube.state())
    assert restored.n_leaf_samples_ == tube.n_leaf_samples_ and restored.leaf_samples == 1.0
    none = KDReachTube(true_step=step, leaf_samples=0, **opts).fit(None, train, cal)
    plain = KDReachTube(**opts).fit(None, train, cal)
    assert none.n_leaf_samples_ == 0
    with pytest.raises(ConfigError, match="leaf_samples"):
        KDReachTube(true_step=step, leaf_samples=-1, **opts).fit(None, train, cal)
    np.testing.assert_array_equal(none.theta_, plain.theta_)
    assert tube.partition_.n_leaves > plain.partition_.n_leaves  # the samples let the leaves split


def test_one_step_is_simulates_step_with_its_process_noise():
    rng = np.random.default_rng(0)
    x, u = rng.uniform(-1, 1, size=(50, 3)), rng.uniform(-1, 1, size=(50, 1))
    exact = simulate(SYSTEM, x, u[:, None, :], 0.02).x[:, 1]
    np.testing.assert_array_equal(OneStep(SYSTEM, 0.02)(x, u, rng), exact)
    noisy = OneStep(SYSTEM, 0.02, process_noise=[0.01, 0.0, 0.02])(x, u, rng)
    assert np.all(np.abs(noisy - exact) <= np.array([0.01, 0.0, 0.02]) + 1e-15)
    assert np.abs(noisy - exact)[:, 0].max() > 0.005
    assert repr(OneStep(SYSTEM, 0.02)) != repr(OneStep(SYSTEM, 0.01))  # the fit cache tells them apart
    with pytest.raises(DimensionError):
        OneStep(SYSTEM, 0.02)(x[:, :2], u, rng)


def test_axis_margins_are_at_most_the_leaf_margins_and_validated():
    """A margin per axis of a leaf's frame is never larger than the leaf's one margin (its worst axis),
    somewhere smaller, and still clean on the held-out pairs it was chosen on; the assumption names
    them."""
    train = random_dataset(SYSTEM, seed=0, n_trajectories=200, n_steps=60, dt=0.02)
    cal = random_dataset(SYSTEM, seed=1, n_trajectories=100, n_steps=60, dt=0.02)
    opts = dict(min_train=40, min_held=15, pool=0.0, ridge=0.0)
    one = KDReachTube(**opts).fit(None, train, cal)
    axes = KDReachTube(axis_margins=True, **opts).fit(None, train, cal)
    assert one.leaf_margin_.shape == (one.partition_.n_leaves,)
    assert axes.leaf_margin_.shape == (one.partition_.n_leaves, 3)
    assert np.all(axes.leaf_margin_ <= one.leaf_margin_[:, None])
    assert np.any(axes.leaf_margin_ < one.leaf_margin_[:, None])
    assert np.all(axes.widened_ <= one.widened_)
    checks = [axes.check_assumption(None, cal.x[i], cal.u[i]) for i in range(cal.n_trajectories)]
    assert sum(c.n_violations for c in checks) == 0
    assert "m_ci" in axes.assumption and "m_ci" not in one.assumption


def test_a_leaf_beyond_the_training_box_has_a_margin_of_its_own():
    """The root extension's leaves (beyond the training states' box) share the model of a leaf inside
    and get at least its margin; a held-out pair there that the model misses widens only them: the
    margins inside stay as they were."""
    train = random_dataset(SYSTEM, seed=0, n_trajectories=200, n_steps=60, dt=0.02)
    cal = random_dataset(SYSTEM, seed=1, n_trajectories=100, n_steps=60, dt=0.02)
    opts = dict(min_train=40, min_held=15, pool=0.0, ridge=0.0)
    tube = KDReachTube(**opts).fit(None, train, cal)
    part, x = tube.partition_, train.pairs().x
    beyond = np.any((part.lo > x.max(axis=0)) | (part.hi <= x.min(axis=0)), axis=1)
    assert beyond.any() and not np.isin(part.locate(x), np.flatnonzero(beyond)).any()
    group = np.zeros(int(part.model_of.max()) + 1)
    np.maximum.at(group, part.model_of[~beyond], tube.leaf_margin_[~beyond])  # its leaves inside
    assert np.all(tube.leaf_margin_[beyond] >= group[part.model_of[beyond]])
    # and not the other leaves beyond of its model leaf: their margins are their own (were they
    # raised to each other's, all of a model leaf's leaves beyond would have one margin)
    high = np.full(len(group), -np.inf)
    np.maximum.at(high, part.model_of[beyond], tube.leaf_margin_[beyond])
    low = np.full(len(group), np.inf)
    np.minimum.at(low, part.model_of[beyond], tube.leaf_margin_[beyond])
    assert np.any(high > low)
    # one held-out pair beyond, its input far outside the data: the leaf model misses it by far
    held_leaf = part.locate(cal.x[:, :-1].reshape(-1, 3)).reshape(cal.n_trajectories, -1)
    i, k = np.argwhere(np.isin(held_leaf, np.flatnonzero(beyond)))[0]
    u = cal.u.copy()
    u[i, k] = 40.0
    wild = KDReachTube(**opts).fit(None, train, type(cal)(x=cal.x, u=u, dt=cal.dt))
    assert np.array_equal(wild.partition_.lo, part.lo)
    changed = wild.leaf_margin_ != tube.leaf_margin_
    assert changed[held_leaf[i, k]] and not changed[~beyond].any()


def test_the_leaves_beyond_take_the_base_of_their_band():
    """Beyond the training box a leaf takes at least the base of the leaves beyond in its band
    (partition.BANDS), and of the nearer bands: the held-out pairs far beyond, where the models
    extrapolate worst, do not set the base near the box, and a farther band never gets less."""
    from koopman_uq.tubes.partition import BANDS

    train = random_dataset(SYSTEM, seed=0, n_trajectories=200, n_steps=60, dt=0.02)
    cal = random_dataset(SYSTEM, seed=1, n_trajectories=100, n_steps=60, dt=0.02)
    # held-out slow waves: held-out pairs far beyond the box
    held = cal.joined(heldout_trajectories(100, 60, 7, SYSTEM, 0.02, period_range=(1.2, 2.4),
                                           square_share=1.0))
    tube = KDReachTube(min_train=40, min_held=15, pool=0.0, ridge=0.0, root_extension=1.0).fit(
        None, train, held)
    part, x = tube.partition_, train.pairs().x
    lo, hi = x.min(axis=0), x.max(axis=0)
    gap = np.maximum(np.max((lo - part.hi) / (hi - lo), axis=1), np.max((part.lo - hi) / (hi - lo), axis=1))
    band = np.searchsorted(np.array(BANDS), gap + 1e-12, side="right")
    beyond = part.beyond_of
    assert np.array_equal(part.band_of, band)
    assert np.array_equal(band[~beyond], np.zeros((~beyond).sum())) and len(set(band[beyond])) >= 2
    need, count = tube._leaf_needs(held.pairs())
    seen = count > 0
    # too few judged leaves in any band here, so the base is taken over the leaves seen
    assert all(((count >= tube.reliable) & beyond & (band == b)).sum() < 10 for b in set(band[beyond]))

    def base(kind):  # the base as the docstring says it
        return max(tube.min_margin, tube.safety * np.quantile(need[seen & kind, 0], 0.9))

    bases = [base(beyond & (band == b)) for b in sorted(set(band[beyond]))]
    assert bases[-1] > base(beyond)  # the far band needs more than all the leaves beyond together
    for b, floor in enumerate(np.maximum.accumulate(bases)):
        assert tube.leaf_margin_[beyond & (band == b)].min() >= floor * (1 - 1e-12)


def test_a_thinned_leaf_fit_still_boxes_every_training_residual(monkeypatch):
    """With at most a few pairs per feature in a leaf model's fit, the model changes, but its
    residual box is still taken over every training pair of the leaf: none lies outside it."""
    import koopman_uq.tubes.reach_kd as reach_kd
    from koopman_uq.tubes._common import FITTED_STATES

    train = random_dataset(SYSTEM, seed=0, n_trajectories=200, n_steps=60, dt=0.02)
    opts = dict(min_train=40, pool=0.0, ridge=0.0, margin=0.0)
    full = KDReachTube(**opts).fit(None, train)
    monkeypatch.setattr(reach_kd, "_FIT_ROWS_PER_FEATURE", 2)
    FITTED_STATES.clear()  # the same options and data: the cached full fit would come back
    thin = KDReachTube(**opts).fit(None, train)
    assert not np.allclose(thin.theta_, full.theta_)  # the cap was active
    p = train.pairs()
    leaf, y = thin._scaled_residuals(p.x, p.u, p.x_next, thin.half_)
    FITTED_STATES.clear()  # no later fit with these options may find the thinned one
    assert np.all(leaf >= 0) and np.abs(y).max() <= 1 + 1e-9


def test_the_fit_runs_on_one_blas_thread_and_gives_the_threads_back(monkeypatch):
    """Thousands of small leaf fits: a second BLAS thread only spin-waits (the hanging arm's certify
    8 min with the default, 2 min with one; benchmarks/blas_threads.py). The limit ends with the fit."""
    from threadpoolctl import threadpool_limits

    from koopman_uq.tubes._common import FITTED_STATES

    seen = []
    fit = KDReachTube._fit
    monkeypatch.setattr(KDReachTube, "_fit", lambda self, *a: (seen.append(blas_threads()), fit(self, *a)))
    train = random_dataset(SYSTEM, seed=0, n_trajectories=100, n_steps=30, dt=0.02)
    FITTED_STATES.clear()
    with threadpool_limits(limits=2, user_api="blas"):  # (OpenBLAS caps it at the cores it has)
        before = blas_threads()
        KDReachTube(min_train=40, pool=0.0, ridge=0.0, margin=0.0).fit(None, train)
        after = blas_threads()
    FITTED_STATES.clear()
    assert seen == [{1}] and after == before


def test_a_linear_system_is_not_violated_by_rounding_alone():
    """RK4 of a linear system is linear in (x, u): every leaf model fits it exactly, and its residual
    box would be rounding-sized (1e-16) with fresh residuals outside it by rounding alone. The boxes'
    rounding floor keeps every fresh step inside, at a negligible width."""
    def chain(t, x, u, params):  # two masses on springs, force on the first
        p1, p2, v1, v2 = x[..., 0], x[..., 1], x[..., 2], x[..., 3]
        return np.stack([v1, v2, -2 * p1 + p2 - 0.2 * v1 + u[..., 0], p1 - p2 - 0.2 * v2], axis=-1)

    system = FunctionSystem(chain, [f"x{i}" for i in range(4)], ["u"],
                            x0_box=(np.full(4, -1.0), np.full(4, 1.0)),
                            input_box=(np.array([-1.0]), np.array([1.0])))
    train = random_dataset(system, seed=0, n_trajectories=200, n_steps=50, dt=0.01)
    cal = random_dataset(system, seed=1, n_trajectories=100, n_steps=50, dt=0.01)
    tube = KDReachTube(pool=0.0, ridge=0.0).fit(None, train, cal)
    assert tube.half_.min() > 1e-14  # the floor, not the fit's rounding-sized residuals (2e-17-8e-16)
    fresh = random_dataset(system, seed=2, n_trajectories=300, n_steps=50, dt=0.01)
    checks = [tube.check_assumption(None, fresh.x[j], fresh.u[j]) for j in range(fresh.n_trajectories)]
    assert sum(c.n_checked for c in checks) > 0.9 * fresh.n_trajectories * fresh.n_steps
    assert sum(c.n_violations for c in checks) == 0
    r = tube.radius(None, fresh.x[0, 0], fresh.u[0], _roll(fresh.x[0])).radius
    assert np.all(r[np.isfinite(r)] < 1e-6)  # the floor costs nothing a user would see
    assert np.isfinite(r[:20]).all()


def test_a_start_anywhere_in_the_recorded_x0_box_is_inside_the_partition():
    """The root covers the data's recorded x0 box: a corner of it, beyond every training state, is
    checked and has a finite radius from step 0."""
    train = random_dataset(SYSTEM, seed=0, n_trajectories=300, n_steps=60, dt=0.02)
    cal = random_dataset(SYSTEM, seed=1, n_trajectories=150, n_steps=60, dt=0.02)
    record = {"x0_box": [[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]]}
    corner = np.array([-1.0, -1.0, 1.0])
    assert np.any(corner < train.x.reshape(-1, 3).min(axis=0)) or np.any(corner > train.x.max(axis=(0, 1)))
    u = np.full((30, 1), 0.5)
    x = simulate(SYSTEM, corner, u, 0.02).x[0]
    fits = {}
    for system in (None, record):
        tube = KDReachTube(min_train=40, min_held=15, rebox_every=15, order=2)
        fits[str(system)] = tube.fit(None, train._replace(system=system), cal)
    bare, covered = fits["None"], fits[str(record)]
    assert bare.check_assumption(None, x, u).first_unchecked == 0  # beyond the training box
    check = covered.check_assumption(None, x, u)
    assert check.first_unchecked != 0 and check.n_violations == 0
    r = covered.radius(None, corner, u, _roll(x)).radius
    assert np.isfinite(r[0]) and np.isfinite(r[1])


def _excursions():
    """Slow square waves on SYSTEM (held at a corner of the input box for 0.6 s): they drive it
    where the i.i.d. inputs of the training data seldom go."""
    return heldout_trajectories(60, 60, 5, SYSTEM, 0.02, period_range=(1.2, 1.2), square_share=1.0)


def test_excursion_pairs_raise_only_the_margins_of_the_leaves_they_visit():
    """excursion_data: every leaf's margin is at least what the excursion pairs in it need (times the
    safety), so none of them is outside its widened box; a leaf they do not visit keeps its margin,
    and the base (set by the held-out pairs alone) is the same."""
    train = random_dataset(SYSTEM, seed=0, n_trajectories=200, n_steps=60, dt=0.02)
    cal = random_dataset(SYSTEM, seed=1, n_trajectories=100, n_steps=60, dt=0.02)
    slow = _excursions()
    opts = dict(min_train=40, min_held=15, pool=0.0, ridge=0.0, root_extension=0.0)  # the same root
    plain = KDReachTube(**opts).fit(None, train, cal)
    raised = KDReachTube(excursion_data=slow, **opts).fit(None, train, cal)
    assert np.array_equal(plain.partition_.lo, raised.partition_.lo)
    assert raised.margin_ == plain.margin_ and np.all(raised.leaf_margin_ >= plain.leaf_margin_)
    visited = np.zeros(plain.partition_.n_leaves, bool)
    p = slow.pairs()
    leaf = raised.partition_.locate(p.x)
    visited[leaf[leaf >= 0]] = True
    assert np.any(raised.leaf_margin_ > plain.leaf_margin_)
    assert np.array_equal(raised.leaf_margin_[~visited], plain.leaf_margin_[~visited])
    checks = [raised.check_assumption(None, slow.x[i], slow.u[i]) for i in range(slow.n_trajectories)]
    assert sum(c.n_violations for c in checks) == 0 and sum(c.n_checked for c in checks) > 0
    assert sum(plain.check_assumption(None, slow.x[i], slow.u[i]).n_violations
               for i in range(slow.n_trajectories)) > 0  # without them, some of those pairs were outside
    assert "excursion pairs" in raised.margin_source_
    with pytest.raises(DimensionError, match="excursion_data"):
        KDReachTube(excursion_data=slow._replace(dt=0.01), **opts).fit(None, train, cal)


def test_the_root_reaches_toward_the_excursions_within_the_range():
    """root_extension "auto": 1.0 x the training range with excursion data, toward their states
    (and the held-out ones) as far as they go; 0.1 without; a restored tube keeps the resolved value.
    (The data record no x0 box here: the root covers it too where they do.)"""
    train = random_dataset(SYSTEM, seed=0, n_trajectories=200, n_steps=60, dt=0.02)
    cal = random_dataset(SYSTEM, seed=1, n_trajectories=100, n_steps=60, dt=0.02)
    slow = _excursions()
    x = train.pairs().x
    lo, hi = x.min(axis=0), x.max(axis=0)
    held = cal.pairs().x
    states = np.concatenate([slow.x.reshape(-1, 3), held])
    for data, share in ((slow, 1.0), (None, 0.1)):
        tube = KDReachTube(min_train=40, min_held=15, pool=0.0, ridge=0.0, excursion_data=data).fit(
            None, train, cal)
        reach = states if data is not None else held
        want_lo = np.maximum(np.minimum(lo, reach.min(axis=0)), lo - share * (hi - lo))
        want_hi = np.minimum(np.maximum(hi, reach.max(axis=0)), hi + share * (hi - lo))
        np.testing.assert_allclose(tube.partition_.root_lo, want_lo)
        np.testing.assert_allclose(tube.partition_.root_hi, want_hi)
        assert tube.root_extension_ == share
        assert KDReachTube.from_state(*tube.state()).root_extension_ == share
    with pytest.raises(ConfigError, match="root_extension"):
        KDReachTube(root_extension="far").fit(None, train, cal)


def test_a_leaf_model_is_fit_on_its_part_inside_the_training_box(monkeypatch):
    """The root extension's leaves are cut off the outer model leaves, but a model leaf's fit region
    is its part inside the training states' box grown by the pool: the extension does not widen it."""
    import koopman_uq.tubes.reach_kd as reach_kd

    train = random_dataset(SYSTEM, seed=0, n_trajectories=200, n_steps=60, dt=0.02)
    cal = random_dataset(SYSTEM, seed=1, n_trajectories=100, n_steps=60, dt=0.02)
    regions = []
    fit = reach_kd.KDReachTube._ridge_fit
    monkeypatch.setattr(reach_kd.KDReachTube, "_ridge_fit",
                        lambda self, x, u, x_next, F, lo, hi, ridges=(0.0,): regions.append((lo, hi)) or
                        fit(self, x, u, x_next, F, lo, hi, ridges))
    monkeypatch.setattr(reach_kd, "caller_threads", lambda: 1)  # the model leaves in order
    tube = KDReachTube(min_train=40, min_held=15, pool=0.5, ridge=0.0, root_extension=0.25).fit(
        None, train, cal)
    part = tube.partition_
    assert part.beyond_of.any()
    for c, (lo, hi) in enumerate(regions):
        own = (part.model_of == c) & ~part.beyond_of
        m_lo, m_hi = part.lo[own].min(axis=0), part.hi[own].max(axis=0)
        np.testing.assert_allclose(lo, m_lo - 0.5 * (m_hi - m_lo))
        np.testing.assert_allclose(hi, m_hi + 0.5 * (m_hi - m_lo))


def test_the_fit_is_the_same_on_any_number_of_threads(monkeypatch):
    """The leaf models inside (both pools) and the models beyond (their own draws per block) are fit on
    the caller's threads: one thread and three give the same tube, array for array."""
    from koopman_uq.tubes import reach_kd
    from koopman_uq.tubes._common import FITTED_STATES

    train = random_dataset(SYSTEM, seed=0, n_trajectories=200, n_steps=60, dt=0.02)
    cal = random_dataset(SYSTEM, seed=1, n_trajectories=100, n_steps=60, dt=0.02)
    opts = dict(min_train=40, min_held=15, excursion_data=_excursions(), true_step=OneStep(SYSTEM, 0.02))
    monkeypatch.setattr(reach_kd, "_SAMPLE_ROWS", 2000)  # several blocks of leaves beyond
    states = []
    for threads in (1, 3):
        monkeypatch.setattr(reach_kd, "caller_threads", lambda t=threads: t)
        FITTED_STATES.clear()  # a fit, not the cached one
        tube = KDReachTube(**opts).fit(None, train, cal)
        assert tube._threads == threads and tube.own_model_.sum() > 50
        states.append(tube.state()[1])
    FITTED_STATES.clear()
    assert states[0].keys() == states[1].keys()
    for key in states[0]:
        np.testing.assert_array_equal(states[0][key], states[1][key], err_msg=key)


def test_the_root_reaches_a_slack_past_the_states_seen_where_the_leaves_beyond_have_models():
    """root_slack "auto": with the models beyond the training box, the root reaches _ROOT_SLACK of the
    training range past the held-out, excursion and x0-box states (within root_extension's cap);
    without them it reaches as far as those states; a restored tube keeps what was applied."""
    train = random_dataset(SYSTEM, seed=0, n_trajectories=200, n_steps=60, dt=0.02)
    cal = random_dataset(SYSTEM, seed=1, n_trajectories=100, n_steps=60, dt=0.02)
    opts = dict(min_train=40, min_held=15, pool=0.0, ridge=0.0, excursion_data=_excursions(),
                true_step=OneStep(SYSTEM, 0.02))
    slack = KDReachTube(**opts).fit(None, train, cal)
    plain = KDReachTube(beyond_models=False, **opts).fit(None, train, cal)
    assert slack.root_slack_ == _ROOT_SLACK == 0.25 and plain.root_slack_ == 0.0
    X = train.x.reshape(-1, 3)
    lo, hi = X.min(axis=0), X.max(axis=0)
    span, cap = hi - lo, slack.root_extension_
    a, b = slack.partition_, plain.partition_
    np.testing.assert_allclose(a.root_lo, np.maximum(b.root_lo - _ROOT_SLACK * span, lo - cap * span))
    np.testing.assert_allclose(a.root_hi, np.minimum(b.root_hi + _ROOT_SLACK * span, hi + cap * span))
    assert np.any(a.root_lo < b.root_lo) or np.any(a.root_hi > b.root_hi)
    meta, arrays = slack.state()
    assert KDReachTube.from_state(meta, arrays).root_slack_ == _ROOT_SLACK
    with pytest.raises(ConfigError, match="root_slack must be"):
        KDReachTube(root_slack=-1.0, **opts).fit(None, train, cal)


def test_leaf_corners_put_every_model_leafs_corners_in_its_residual_box():
    """leaf_corners: with true_step, the residual box of every leaf inside holds the residuals of its
    model leaf's model at that model leaf's corners with the input box's (where a smooth residual
    peaks: fresh pairs fall outside the widened boxes no more often); the models are the same; without
    it some corner lies outside; a restored tube keeps the option."""
    import itertools

    train = random_dataset(SYSTEM, seed=0, n_trajectories=200, n_steps=60, dt=0.02)
    cal = random_dataset(SYSTEM, seed=1, n_trajectories=100, n_steps=60, dt=0.02)
    opts = dict(min_train=40, min_held=15, pool=0.0, ridge=0.0, true_step=OneStep(SYSTEM, 0.02))
    on = KDReachTube(leaf_corners=True, **opts).fit(None, train, cal)
    off = KDReachTube(leaf_corners=False, **opts).fit(None, train, cal)
    part = on.partition_
    inside = np.flatnonzero(~part.beyond_of)
    np.testing.assert_array_equal(on.theta_[inside], off.theta_[inside])
    bits = np.array(list(itertools.product([0, 1], repeat=4)), dtype=bool)  # all 16 of (a, b, c, u)
    outside = {"on": 0, "off": 0}
    for c in inside[::7]:
        same = inside[part.model_of[inside] == part.model_of[c]]  # its model leaf: those leaves' union
        lo, hi = part.lo[same].min(axis=0), part.hi[same].max(axis=0)
        x, u = np.where(bits[:, :3], hi, lo), np.where(bits[:, 3:], 1.0, -1.0)
        x_next = rk4_step(SYSTEM, 0.0, x, u, 0.02)
        for name, tube in (("on", on), ("off", off)):
            r = x_next - tube._phi(x, u) @ tube.theta_[c] - tube.offset_[c]
            outside[name] += int(np.any(np.abs(r @ tube.frame_[c]) > tube.half_[c] * (1 + 1e-9)))
    assert outside["on"] == 0 and outside["off"] > 0
    rng = np.random.default_rng(4)
    lo, hi = part.lo[inside][:, None], part.hi[inside][:, None]
    x = rng.uniform(lo, hi, size=(inside.size, 30, 3)).reshape(-1, 3)
    u = rng.uniform(-1, 1, size=(x.shape[0], 1))
    x_next = rk4_step(SYSTEM, 0.0, x, u, 0.02)
    share = {}
    for name, tube in (("on", on), ("off", off)):
        leaf, y = tube._scaled_residuals(x, u, x_next, tube.widened_)
        share[name] = float(np.mean(np.abs(y).max(axis=1) > 1))
    assert share["on"] <= share["off"]
    assert KDReachTube.from_state(*on.state()).leaf_corners is True


def test_the_leaves_beyond_get_models_of_their_own_from_the_true_step():
    """With true_step, every leaf beyond the training box (the root extension) gets a model of its own,
    fit on pairs of the system's step drawn in it: its validated box is far smaller than that of its
    model leaf's model extrapolated there and holds fresh pairs drawn there at least as well; the wide
    ones are cut; the leaves inside, their models, boxes and margins are those of the fit without; the
    margins beyond still hold the held-out pairs there; a restored tube keeps the count."""
    train = random_dataset(SYSTEM, seed=0, n_trajectories=200, n_steps=60, dt=0.02)
    cal = random_dataset(SYSTEM, seed=1, n_trajectories=100, n_steps=60, dt=0.02)
    opts = dict(min_train=40, min_held=15, pool=0.0, ridge=0.0, excursion_data=_excursions(),
                true_step=OneStep(SYSTEM, 0.02), root_slack=0.0)  # the same root for both
    own = KDReachTube(**opts).fit(None, train, cal)
    shared = KDReachTube(beyond_models=False, **opts).fit(None, train, cal)
    L, beyond = shared.partition_.n_leaves, shared.partition_.beyond_of
    part = own.partition_
    assert beyond.sum() > 50 and shared.n_beyond_samples_ == 0 and not shared.own_model_.any()
    assert part.n_leaves > L and part.beyond_of[L:].all()  # the cut halves lie beyond too
    assert np.array_equal(own.own_model_, part.beyond_of) and own.n_beyond_samples_ > 0
    inside = np.flatnonzero(~beyond)
    for key in ("theta_", "offset_", "frame_", "half_", "leaf_margin_"):
        np.testing.assert_array_equal(getattr(own, key)[inside], getattr(shared, key)[inside])
    np.testing.assert_array_equal(part.lo[inside], shared.partition_.lo[inside])
    # fresh pairs of the true step, 40 uniform in every leaf beyond (of the cut partition)
    rng = np.random.default_rng(5)
    out = np.flatnonzero(part.beyond_of)
    x = rng.uniform(part.lo[out][:, None], part.hi[out][:, None], size=(out.size, 40, 3)).reshape(-1, 3)
    u = rng.uniform(-1, 1, size=(x.shape[0], 1))
    x_next = rk4_step(SYSTEM, 0.0, x, u, 0.02)
    outside, size = {}, {}
    for name, tube in (("own", own), ("shared", shared)):
        leaf, y = tube._scaled_residuals(x, u, x_next, tube.widened_)
        assert np.all(leaf >= 0) and tube.partition_.beyond_of[leaf].all()
        outside[name] = float(np.mean(np.abs(y).max(axis=1) > 1))
        size[name] = float(np.median(np.linalg.norm(tube.widened_[tube.partition_.beyond_of], axis=1)))
    assert size["own"] < size["shared"] / 5 and outside["own"] <= max(outside["shared"], 1e-3)
    held = cal.pairs()
    leaf, y = own._scaled_residuals(held.x, held.u, held.x_next, own.widened_)
    there = (leaf >= 0) & part.beyond_of[np.maximum(leaf, 0)]
    assert there.sum() > 20 and np.abs(y[there]).max() <= 1 + 1e-12
    # their fits hold every corner of their leaf with the input box's (where a smooth residual peaks)
    from koopman_uq.tubes.reach_kd import _corner_bits, _corner_pairs

    leaves = np.flatnonzero(own.own_model_)[:200]
    xc, uc = _corner_pairs(part.lo[leaves], part.hi[leaves], *SYSTEM.input_box,
                           _corner_bits(4, np.random.default_rng(0)))
    xn = opts["true_step"](xc.reshape(-1, 3), uc.reshape(-1, 1), None).reshape(xc.shape)
    for j, c in enumerate(leaves):
        r = xn[j] - own._phi(xc[j], uc[j]) @ own.theta_[c] - own.offset_[c]
        assert np.all(np.abs(r @ own.frame_[c]) <= own.widened_[c] * (1 + 1e-9))
    assert "models of their own" in own.margin_source_
    restored = KDReachTube.from_state(*own.state())
    assert restored.n_beyond_samples_ == own.n_beyond_samples_ and restored.beyond_models_
    np.testing.assert_array_equal(restored.own_model_, own.own_model_)
    meta, arrays = own.state()
    older = KDReachTube.from_state(meta, {k: v for k, v in arrays.items() if k != "own_model"})
    assert not older.own_model_.any() and older.own_model_.size == part.n_leaves  # saved before them
    # "auto": on up to 4 states (the leaves beyond grow with the dimension)
    assert own.beyond_models_ and KDReachTube()._resolved("beyond_models", 4)
    assert not KDReachTube()._resolved("beyond_models", 5)
    assert KDReachTube(beyond_models=True)._resolved("beyond_models", 6)
    # as applied: without the system's step there is nothing to fit them on
    assert not shared.beyond_models_
    bare = KDReachTube(min_train=40, min_held=15, pool=0.0, ridge=0.0).fit(None, train, cal)
    assert not bare.beyond_models_ and not bare.own_model_.any()
    with pytest.raises(ConfigError, match="beyond_models"):
        KDReachTube(beyond_models="often", **opts).fit(None, train, cal)


@pytest.mark.parametrize("ridge", [0.0, 1e-6])
def test_a_block_of_leaf_fits_is_each_leafs_own_fit(ridge):
    """`_block_fit` (the leaves beyond, fit at once) gives each leaf the model and residual box that
    `_ridge_fit` and `_residual_box` give it alone, ignoring the rows it is told to."""
    from koopman_uq.tubes.reach_kd import _residual_box

    rng = np.random.default_rng(3)
    tube = KDReachTube(x_quadratic=True)
    tube.xu_quadratic_ = True
    lo = rng.uniform(-2, 1, (6, 3))
    hi = lo + rng.uniform(0.05, 1.0, (6, 3))
    x = rng.uniform(lo[:, None], hi[:, None], (6, 120, 3))
    u = rng.uniform(-1, 1, (6, 120, 1))
    x_next = rk4_step(SYSTEM, 0.0, x.reshape(-1, 3), u.reshape(-1, 1), 0.02).reshape(6, 120, 3)
    use = rng.random((6, 120)) > 0.1
    x_next_bad = np.where(use[:, :, None], x_next, 1e6)  # rows not used must not matter
    F = tube._phi(x.reshape(-1, 3), u.reshape(-1, 1)).reshape(6, 120, -1)
    theta, offset, frame, half = tube._block_fit(x, u, x_next_bad, F, use, lo, hi, ridge)
    for b in range(6):
        r = use[b]
        th = tube._ridge_fit(x[b, r], u[b, r], x_next[b, r], F[b, r], lo[b], hi[b], (ridge,))[0]
        np.testing.assert_allclose(F[b, r] @ theta[b], F[b, r] @ th, atol=1e-9)
        size = np.abs(x_next[b, r]).max() + (np.abs(F[b, r]).max(axis=0) @ np.abs(th)).max()
        o, q, h = _residual_box(x_next[b, r] - F[b, r] @ th, size)
        np.testing.assert_allclose(half[b], h, rtol=1e-5, atol=1e-12)
        np.testing.assert_allclose(offset[b], o, atol=1e-9)
        np.testing.assert_allclose(np.abs(frame[b].T @ q), np.eye(3), atol=1e-6)  # up to signs


@pytest.mark.parametrize("n, m, x_degree, u_degree, xu", [(3, 1, 1, 2, True), (4, 2, 1, 2, True),
                                                        (2, 1, 1, 2, False), (3, 0, 1, 2, True),
                                                        (2, 2, 2, 2, True)])
def test_the_closed_form_normaliser_maps_the_raw_features_to_the_normalised_ones(n, m, x_degree,
                                                                                 u_degree, xu):
    """`_normaliser`: phi(x, u) T = phi((x - mid) / scale, u) for every leaf form, and None where the
    raw features cannot span the normalised ones."""
    rng = np.random.default_rng(0)
    tube = KDReachTube(x_degree=x_degree, u_degree=u_degree)
    tube.xu_quadratic_ = xu
    mid, scale = rng.normal(size=(5, n)) * 10, rng.uniform(0.01, 2, (5, n))
    T = tube._normaliser(mid, scale, m)
    x = mid[:, None] + scale[:, None] * rng.uniform(-1, 1, (5, 50, n))
    u = rng.uniform(-3, 3, (5 * 50, m))
    F = tube._phi(x.reshape(-1, n), u).reshape(5, 50, -1)
    Z = tube._phi(((x - mid[:, None]) / scale[:, None]).reshape(-1, n), u).reshape(5, 50, -1)
    np.testing.assert_allclose(F @ T, Z, atol=1e-11 * np.abs(Z).max())
    wider = KDReachTube(x_degree=2, u_degree=1)
    wider.xu_quadratic_ = False
    assert wider._normaliser(mid, scale, 1) is None  # z_i u^2 needs u^2



def test_a_model_leafs_fit_is_the_same_with_the_closed_form_normaliser(monkeypatch):
    """`_ridge_fit` normalises a model leaf's features in closed form where `_normaliser` can, else on
    generic points of its region: the same models either way (least squares and ridge)."""
    rng = np.random.default_rng(3)
    tube = KDReachTube()
    tube.xu_quadratic_ = True
    n, m = 3, 2
    lo, hi = np.array([-1.0, 2.0, 0.0]), np.array([0.5, 3.0, 0.1])
    x = rng.uniform(lo, hi, (400, n))
    u = rng.uniform(-1, 1, (400, m))
    x_next = x + 0.01 * np.sin(x * u[:, :1]) + 0.02 * x[:, ::-1] ** 2
    F = tube._phi(x, u)
    closed = tube._ridge_fit(x, u, x_next, F, lo, hi, ridges=(0.0, 1e-2))
    monkeypatch.setattr(KDReachTube, "_normaliser", lambda self, mid, scale, m: None)
    generic = tube._ridge_fit(x, u, x_next, F, lo, hi, ridges=(0.0, 1e-2))
    for a, b in zip(closed, generic, strict=True):
        np.testing.assert_allclose(F @ a, F @ b, rtol=0, atol=1e-9)

def test_corner_pairs_are_the_corners_of_the_leaf_and_input_boxes(monkeypatch):
    """Every leaf beyond fits on its box's corners with the input box's: all 2^(n + m) of them, each
    once, or `_MAX_CORNERS` distinct ones where there are more."""
    from koopman_uq.tubes import reach_kd

    lo, hi = np.array([[0.0, -1.0, 2.0], [1.0, 1.0, 1.0]]), np.array([[1.0, 0.0, 3.0], [2.0, 4.0, 5.0]])
    u_lo, u_hi = np.array([-1.0, 0.0]), np.array([1.0, 0.5])
    x, u = reach_kd._corner_pairs(lo, hi, u_lo, u_hi, reach_kd._corner_bits(5, np.random.default_rng(0)))
    assert x.shape == (2, 32, 3) and u.shape == (2, 32, 2)
    for b in range(2):
        assert np.all((x[b] == lo[b]) | (x[b] == hi[b])) and np.all((u[b] == u_lo) | (u[b] == u_hi))
        assert len({tuple(row) for row in np.concatenate([x[b], u[b]], axis=1)}) == 32
    monkeypatch.setattr(reach_kd, "_MAX_CORNERS", 10)
    x, u = reach_kd._corner_pairs(lo, hi, u_lo, u_hi, reach_kd._corner_bits(5, np.random.default_rng(0)))
    assert x.shape == (2, 10, 3) and len({tuple(r) for r in np.concatenate([x[0], u[0]], axis=1)}) == 10
    lo70, hi70 = np.zeros((1, 70)), np.ones((1, 70))  # more corners than int64 codes
    x, u = reach_kd._corner_pairs(lo70, hi70, np.zeros(1), np.ones(1),
                                  reach_kd._corner_bits(71, np.random.default_rng(0)))
    assert x.shape == (1, 10, 70) and np.all((x == 0) | (x == 1)) and np.all((u == 0) | (u == 1))


def _f_saturated(t, x, u, params):
    """SYSTEM driven through a saturating amplifier (gain 2, limits +-1.2): a kink in u."""
    a, b, c = x[..., 0], x[..., 1], x[..., 2]
    return np.stack([b, -np.sin(a) - 0.3 * b + np.clip(2 * u[..., 0], -1.2, 1.2), -c + a * b], axis=-1)


SATURATED = FunctionSystem(_f_saturated, ("a", "b", "c"), ("u",), x0_box=(np.full(3, -1.0), np.full(3, 1.0)),
                           input_box=(np.array([-1.0]), np.array([1.0])))


def test_corner_inputs_give_every_leaf_a_validated_box_at_each_corner_of_the_input_box():
    """corner_inputs: at a corner of the input box (a square wave's input) every leaf uses a residual
    box of its own there where that is smaller once widened (never a larger one); every held-out pair
    at that corner lies inside it; the reach sets under a square wave are tighter, with the truth's
    check passed the same way as `check_assumption` computes it; the tables survive the round trip,
    and a tube saved before them has none."""
    train = random_dataset(SATURATED, seed=0, n_trajectories=200, n_steps=60, dt=0.02)
    cal = heldout_trajectories(150, 60, 1, SATURATED, 0.02)  # half under square waves: at the corners
    opts = dict(min_train=40, min_held=15, pool=0.0, ridge=0.0, true_step=OneStep(SATURATED, 0.02))
    on = KDReachTube(**opts).fit(None, train, cal)
    off = KDReachTube(corner_inputs=False, **opts).fit(None, train, cal)
    assert on.corner_u_.tolist() == [[-1.0], [1.0]] and not off.corner_u_.size
    np.testing.assert_array_equal(on.widened_, off.widened_)  # the leaves' own boxes are the same
    held = cal.pairs()
    for j, cu in enumerate(on.corner_u_):
        w = on.corner_widened_[j]
        assert np.all(np.linalg.norm(w, axis=1) <= np.linalg.norm(on.widened_, axis=1))
        inside = ~on.partition_.beyond_of
        assert np.mean(np.any(w != on.widened_, axis=1)[inside]) > 0.5  # most leaves inside have one
        at = np.flatnonzero(held.u[:, 0] == cu[0])
        offset, frame, widened = on._table(j)
        leaf, y = on._scaled_residuals(held.x[at], held.u[at], held.x_next[at], widened, offset=offset,
                                       frame=frame)
        assert at.size > 1000 and np.all(np.abs(y[leaf >= 0]) <= 1 + 1e-9)
    # a square wave from the middle of the box: smaller reach sets, the same check as by hand
    u = square_wave(50, 0.02, period=0.3)
    truth = simulate(SATURATED, np.zeros((1, 3)), u[None], 0.02)
    x = truth.x[0]
    roll = _roll(x)
    r_on = np.array(on.radius(None, x[0], u, roll).radius)
    r_off = np.array(off.radius(None, x[0], u, roll).radius)
    assert np.isfinite(r_on[25]) and r_on[25] < 0.75 * r_off[25]  # measured: 0.33 vs 0.64
    check = on.check_assumption(None, x, u)
    by_hand = 0
    for k in range(50):
        offset, frame, widened = on._table(int(on._table_of(u[k:k + 1])[0]))
        leaf, y = on._scaled_residuals(x[k:k + 1], u[k:k + 1], x[k + 1:k + 2], widened, offset=offset,
                                       frame=frame)
        by_hand += int(leaf[0] >= 0 and np.abs(y).max() > 1 + 1e-12)
    assert check.n_violations == by_hand
    again = KDReachTube.from_state(*on.state())
    np.testing.assert_array_equal(np.array(again.radius(None, x[0], u, roll).radius), r_on)
    meta, arrays = on.state()
    meta = {k: v for k, v in meta.items() if k != "corner_inputs"}
    old = KDReachTube.from_state(meta, {k: v for k, v in arrays.items() if not k.startswith("corner_")})
    assert not old.corner_u_.size
    np.testing.assert_array_equal(np.array(old.radius(None, x[0], u, roll).radius), r_off)
