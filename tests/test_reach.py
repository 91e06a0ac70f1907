import itertools

import numpy as np
import pytest
from scipy.spatial import ConvexHull

from koopman_uq.data import TrajectorySet
from koopman_uq.exceptions import DataError
from koopman_uq.models.base import Rollout
from koopman_uq.tubes.reach import ReachTube, _clip, _clip2, _hull2, _mink2, _prune, features


class _Dt:
    dt_ = 0.01


def _system(n=2, seed=0, nt=80, T=60, noise=2e-3):
    """x+ = 0.99 R x + 0.05 b u + w, w uniform in a box: contracting rotation with bounded noise."""
    rng = np.random.default_rng(seed)
    if n == 2:
        c, s = np.cos(0.05), np.sin(0.05)
        A = 0.99 * np.array([[c, -s], [s, c]])
    else:
        Q, _ = np.linalg.qr(rng.normal(size=(n, n)))
        A = 0.99 * (0.9 * np.eye(n) + 0.1 * Q)
    b = np.zeros(n)
    b[-1] = 0.05

    def traj(nt, T, rng, u=None):
        x = np.empty((nt, T + 1, n))
        x[:, 0] = rng.uniform(-1, 1, (nt, n))
        u = rng.uniform(-1, 1, (nt, T, 1)) if u is None else u
        for k in range(T):
            x[:, k + 1] = x[:, k] @ A.T + u[:, k] * b + rng.uniform(-noise, noise, (nt, n))
        return TrajectorySet(x, u, 0.01)

    return traj(nt, T, rng), traj(nt // 2, T, rng), traj, rng


def _inside_union(x, pieces, tol=1e-9):
    for V in pieces:
        V = np.asarray(V)
        if V.shape[0] <= V.shape[1]:
            if np.min(np.linalg.norm(V - x, axis=1)) <= tol:
                return True
            continue
        try:
            eq = ConvexHull(V).equations
        except Exception:  # flat piece: compare to its vertices' box
            if np.all(x >= V.min(0) - tol) and np.all(x <= V.max(0) + tol):
                return True
            continue
        if np.all(eq[:, :-1] @ x + eq[:, -1] <= tol):
            return True
    return False


def test_polygon_operations_are_exact():
    rng = np.random.default_rng(0)
    for _ in range(30):
        P = _hull2([tuple(p) for p in rng.normal(size=(9, 2))])
        Q = _hull2([tuple(p) for p in rng.normal(size=(6, 2)) * 0.3])
        S = np.asarray(_mink2(P, Q))
        ref = np.asarray(P)[:, None, :] + np.asarray(Q)[None]
        ref = ref.reshape(-1, 2)[ConvexHull(ref.reshape(-1, 2)).vertices]
        assert ConvexHull(S).volume == pytest.approx(ConvexHull(ref).volume, rel=1e-9)
        lo, hi = rng.uniform(-1, 0, 2), rng.uniform(0, 1, 2)
        C2 = _clip2(list(P), list(lo), list(hi))
        Cg, _ = _clip(np.asarray(P), lo, hi)
        assert (C2 is None) == (Cg is None)
        if C2 is not None and len(C2) > 2:
            # clipping = the exact intersection: compare areas with a dense point test
            pts = rng.uniform(lo, hi, size=(4000, 2))
            eqP = ConvexHull(np.asarray(P)).equations
            in_true = np.all(pts @ eqP[:, :2].T + eqP[:, 2] <= 0, axis=1)
            eqC = ConvexHull(np.asarray(C2)).equations
            in_clip = np.all(pts @ eqC[:, :2].T + eqC[:, 2] <= 1e-12, axis=1)
            assert np.array_equal(in_true, in_clip)
            assert ConvexHull(np.asarray(C2)).volume == pytest.approx(ConvexHull(Cg).volume, rel=1e-9)


@pytest.mark.parametrize("n", [2, 3])
def test_adversarial_residuals_inside_the_assumption_never_leave_the_reach_set(n):
    train, val, _, rng = _system(n=n, nt=60 if n == 2 else 80, T=50)
    tube = ReachTube(cell_size=0.5 if n == 2 else 0.7, margin=0.2, pool_points=0, min_points=20,
                     stop_radius=np.inf).fit(None, train)
    T = 25 if n == 2 else 4
    for trial in range(6 if n == 2 else 2):
        x = np.empty((T + 1, n))
        x[0] = rng.uniform(-0.3, 0.3, n)
        u = rng.uniform(-1, 1, (T, 1))
        d = rng.normal(size=n)
        for k in range(T):  # worst residual in a fixed direction: a vertex of the widened set
            i = tube._index[int(tube._keys(x[k:k + 1])[0])]
            Wv = tube.w_vertices_[tube.w_offsets_[i]:tube.w_offsets_[i + 1]]
            r = Wv[np.argmax(Wv @ (d if trial % 2 == 0 else rng.normal(size=n)))]
            M, v = tube._affine(i, u[k])
            x[k + 1] = M @ x[k] + v + r
        chk = tube.check_assumption(None, x, u)
        assert chk.exact and chk.n_violations == 0 and chk.n_checked == T
        sets = list(tube.reach_sets(x[0], u))
        tr = tube.radius(_Dt, x[0], u, Rollout(t=None, x=np.zeros((T + 1, n)), z=None))
        for k, pieces in enumerate(sets):
            if isinstance(pieces, str):  # stopped, and why
                assert np.all(np.isinf(tr.radius[k:]))
                break
            assert _inside_union(x[k], pieces, tol=1e-9), (trial, k)
            assert np.linalg.norm(x[k]) <= tr.radius[k] + 1e-9


def test_the_cost_limit_counts_the_clips_and_a_stop_says_why(monkeypatch):
    import koopman_uq.tubes.reach as reach

    # a clip's hulls are counted: a cube cut by a box costs its candidates, one inside costs nothing
    cube = np.array(list(itertools.product((-1.0, 1.0), repeat=3)))
    _, cut = _clip(cube, np.full(3, -0.5), np.full(3, 0.5))
    kept, free = _clip(cube, np.full(3, -2.0), np.full(3, 2.0))
    assert cut > 0 and free == 0 and np.array_equal(kept, cube)
    # a clip whose crossings alone pass the budget stops before building them (they took 47 GiB)
    limit = reach._MAX_HULL_POINTS
    monkeypatch.setattr(reach, "_MAX_HULL_POINTS", 20)
    assert _clip(cube, np.full(3, -0.5), np.full(3, 0.5)) == (None, np.inf)
    monkeypatch.setattr(reach, "_MAX_HULL_POINTS", limit)
    train, _, _, rng = _system(n=3, nt=80, T=50)
    tube = ReachTube(cell_size=0.7, margin=0.2, pool_points=0, min_points=20, stop_radius=np.inf)
    tube.fit(None, train)
    x0, u = np.zeros(3), rng.uniform(-1, 1, (4, 1))
    zero = Rollout(t=None, x=np.zeros((5, 3)), z=None)
    assert np.isfinite(tube.radius(_Dt, x0, u, zero).radius).all()
    monkeypatch.setattr(reach, "_MAX_HULL_POINTS", 1)
    reach._CACHE.clear()
    capped = tube.radius(_Dt, x0, u, zero)
    assert np.isinf(capped.radius[1:]).all() and "cost limit" in " ".join(capped.warnings), capped.warnings


def test_monte_carlo_trajectories_with_a_clean_check_stay_inside():
    train, val, traj, rng = _system(n=2, nt=80, T=60)
    tube = ReachTube(cell_size=0.5, pool_points=200, stop_radius=np.inf).fit(None, train, val)
    assert tube.needed_margin_ is not None and tube.cell_margin_.max() >= tube.needed_margin_
    for i in range(val.n_trajectories):  # clean on the held-out data that chose the margins
        assert tube.check_assumption(None, val.x[i], val.u[i]).n_violations == 0
    test = traj(12, 30, rng)
    n_clean = 0
    for i in range(test.n_trajectories):
        chk = tube.check_assumption(None, test.x[i], test.u[i])
        tr = tube.radius(_Dt, test.x[i, 0], test.u[i], Rollout(t=None, x=test.x[i] * 0, z=None))
        if chk.n_violations == 0 and chk.n_unchecked == 0:
            n_clean += 1
            inside = np.linalg.norm(test.x[i], axis=1) <= tr.radius + 1e-9
            assert inside.all()
    assert n_clean >= 8


def test_check_detects_violation_state_round_trip_and_features():
    train, val, _, rng = _system(n=2)
    tube = ReachTube(cell_size=0.5, margin=0.5, pool_points=0).fit(None, train)
    x = val.x[0].copy()
    u = val.u[0]
    clean = tube.check_assumption(None, x, u)
    assert clean.exact and clean.n_violations == 0
    modelled = np.flatnonzero(tube._keys(x[:-1]) >= 0)
    j = int(modelled[np.searchsorted(modelled, 5)])
    j = j if tube._index.get(int(tube._keys(x[j:j + 1])[0]), -1) >= 0 else int(modelled[-1])
    x[j + 1:] += 0.2  # a jump: the residual at step j is far outside every hull
    chk = tube.check_assumption(None, x, u)
    assert chk.n_violations >= 1 and chk.first_violation == j
    meta, arrays = tube.state()
    back = ReachTube.from_state(meta, arrays)
    roll = Rollout(t=None, x=val.x[1], z=None)
    np.testing.assert_array_equal(back.radius(_Dt, val.x[1, 0], val.u[1], roll).radius,
                                  tube.radius(_Dt, val.x[1, 0], val.u[1], roll).radius)
    F = features(np.array([[2.0, 3.0]]), np.array([[5.0]]))
    np.testing.assert_array_equal(F, [[2, 3, 10, 15, 5, 25, 1]])  # x, x u, u, u^2, 1
    # the affine form equals the feature model
    i = 0
    M, v = tube._affine(i, np.array([0.3]))
    xs = rng.normal(size=(4, 2))
    np.testing.assert_allclose(xs @ M.T + v, features(xs, np.full((4, 1), 0.3)) @ tube.theta_[i], atol=1e-12)
    assert _prune(np.array(list(itertools.product((0.0, 1.0), repeat=2)) + [[0.5, 0.5]])).shape[0] == 4


def test_simplification_only_grows_the_polygon():
    from koopman_uq.tubes.reach import _simplify2

    rng = np.random.default_rng(4)
    for _ in range(20):
        ang = np.sort(rng.uniform(0, 2 * np.pi, 300))
        P = _hull2([(np.cos(a) * 0.1, np.sin(a) * 0.05) for a in ang])
        S = _simplify2(list(P), 1e-4)
        assert len(S) < len(P)
        eq = ConvexHull(np.asarray(S)).equations
        assert np.all(np.asarray(P) @ eq[:, :2].T + eq[:, 2] <= 1e-12)  # contains the original
        dist = np.max(np.asarray(S) @ eq[:, :2].T * 0 + np.min(
            np.linalg.norm(np.asarray(S)[:, None] - np.asarray(P)[None], axis=2), axis=1)[:, None])
        assert dist < 0.05  # and stays close to it


def test_reanchored_tube_restarts_at_measurements_and_covers():
    from _tube_fixtures import linear_state_model

    from koopman_uq.tubes.reach import piecewise_prediction

    train, val, traj, rng = _system(n=2, nt=80, T=60)
    tube = ReachTube(cell_size=0.5, pool_points=200).fit(None, train, val)
    model = linear_state_model(np.eye(2), np.zeros((2, 1)))
    test = traj(4, 40, rng)
    for i in range(4):
        x, u = test.x[i], test.u[i]
        tr = tube.radius_reanchored(model, x, u, every=10)
        x_hat = piecewise_prediction(model, x, u, 10)
        np.testing.assert_allclose(x_hat[[0, 10, 20, 30]], x[[0, 10, 20, 30]])
        assert tr.radius[10] == pytest.approx(0.0, abs=1e-12) and tr.method == "reach@10"
        if tube.check_assumption(None, x, u).n_violations == 0:
            assert np.all(np.linalg.norm(x - x_hat, axis=1) <= tr.radius + 1e-9)


def test_a_repeated_fit_is_reused_and_changed_options_or_data_refit():
    train, val, traj, rng = _system(n=2, nt=60, T=40)
    first = ReachTube(cell_size=0.5, pool_points=0).fit(None, train, val)
    again = ReachTube(cell_size=0.5, pool_points=0).fit("another model", train, val)
    m1, a1 = first.state()
    m2, a2 = again.state()
    for k in a1:
        np.testing.assert_array_equal(a1[k], a2[k])
    assert m1["margin_value"] == m2["margin_value"]
    x0, u = val.x[0, 0], val.u[0]
    roll = type("R", (), {"x": val.x[0]})()
    np.testing.assert_array_equal(first.radius(None, x0, u, roll).radius,
                                  again.radius(None, x0, u, roll).radius)
    safer = ReachTube(cell_size=0.5, pool_points=0, safety=4.0).fit(None, train, val)
    assert safer.margin_ > first.margin_
    other = ReachTube(cell_size=0.5, pool_points=0).fit(None, traj(60, 40, rng), val)
    assert not np.array_equal(other.state()[1]["theta"], a1["theta"])


def test_cells_without_held_out_support_are_left_unmodelled():
    train, val, traj, rng = _system(n=2, nt=80, T=60)
    right = val.x[:, 0, 0] > 0.3  # held-out data start only on the right: the left is not validated
    held = TrajectorySet(val.x[right], val.u[right], val.dt)
    every = ReachTube(cell_size=0.5, pool_points=200, validate_points=0).fit(None, train, held)
    some = ReachTube(cell_size=0.5, pool_points=200, validate_points=40).fit(None, train, held)
    assert 0 < some.cells_.size < every.cells_.size
    fixed = ReachTube(cell_size=0.5, pool_points=200, margin=1.0).fit(None, train)  # no validation
    assert every.cells_.size == fixed.cells_.size  # validate_points=0: unvalidated cells keep models
    assert set(some.cells_.tolist()) < set(every.cells_.tolist())
    p = held.pairs()
    keys = some._keys(p.x)
    h = some.cell_size
    for key in some.cells_:  # every kept cell has enough held-out pairs in or next to it ...
        idx = np.asarray(np.unravel_index(key, some.grid_shape_))
        lo = some.grid_lo_ + idx * h
        near = np.all((p.x >= lo - h) & (p.x < lo + 2 * h), axis=1)
        assert near.sum() >= 40
    i = some._index  # ... and its margin makes the check clean on the cell's own held-out pairs
    ci, excess = some._residual_excess(p.x, p.u, p.x_next)
    assert np.all(excess[ci >= 0] <= 1e-12) and np.all(np.isin(keys[ci >= 0], list(i)))
    dropped = np.setdiff1d(every.cells_, some.cells_)
    x_left = train.x[0]
    chk = some.check_assumption(None, x_left, train.u[0])  # a step in a dropped cell is unchecked
    in_dropped = np.isin(some._keys(x_left[:-1]), dropped)
    assert chk.n_unchecked >= int(in_dropped.sum())
    with pytest.raises(DataError, match="held-out"):
        ReachTube(cell_size=0.5, pool_points=200, validate_points=10**7).fit(None, train, held)
