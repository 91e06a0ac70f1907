"""Every sound tube from a box of initial states: 10 000 true trajectories from the box never leave it.

The tubes are fitted on data that include the sampled trajectories themselves, so each method's
assumption (residuals in the training set's hull / box / cell hulls, reconstruction error at most
r_max) holds along them by construction; where a method has an assumption check, only the steps it
covers are required (up to and including the first failing residual's step). The prediction starts
from the box centre (the measurement); the truths start anywhere in the box, its corners included.
"""

import inspect

import numpy as np
import pytest

from koopman_uq.certify.certificate import certify
from koopman_uq.data import TrajectorySet
from koopman_uq.exceptions import ConfigError, DimensionError
from koopman_uq.models.autoencoder import AutoencoderKoopman
from koopman_uq.models.edmd import EDMD
from koopman_uq.sets import Box
from koopman_uq.systems import VanDerPol, paper_dataset, simulate
from koopman_uq.tubes.base import CALIBRATED, SOUND, TUBE_METHODS, tube_method_class

N_TRUTHS = 10_000
T = 20
X0 = np.array([-0.1, -0.5])
HALF = np.array([0.04, 0.03])
SOUND_METHODS = [m for m in TUBE_METHODS if tube_method_class(m).guarantee == SOUND]
CALIBRATED_METHODS = [m for m in TUBE_METHODS if tube_method_class(m).guarantee == CALIBRATED]


@pytest.fixture(scope="module")
def world():
    data = paper_dataset(seed=0, n_trajectories=40, n_steps=50)
    rng = np.random.default_rng(42)
    u = rng.uniform(-1, 1, (T, 1))
    x0s = X0 + HALF * rng.uniform(-1, 1, (N_TRUTHS, 2))
    x0s[:4] = X0 + HALF * np.array([[1, 1], [1, -1], [-1, 1], [-1, -1]])
    truth = simulate(VanDerPol(), x0s, np.broadcast_to(u, (N_TRUTHS, T, 1)).copy(), data.dt)
    models = {"edmd": EDMD(n_centers=20).fit(data),
              "ae": AutoencoderKoopman(hidden=8, max_iter=40, dtype="float64", n_threads=1).fit(data)}
    return data, u, truth, models


def _with(train: TrajectorySet, extra: TrajectorySet) -> TrajectorySet:
    """``train`` and ``extra`` as one set (the extra trajectories cut to train's length or padded)."""
    T_tr = train.n_steps
    if extra.n_steps >= T_tr:
        return TrajectorySet(np.concatenate([train.x, extra.x[:, :T_tr + 1]]),
                             np.concatenate([train.u, extra.u[:, :T_tr]]), train.dt)
    # shorter extras: fit on them alone plus train cut to their length
    return TrajectorySet(np.concatenate([train.x[:, :extra.n_steps + 1], extra.x]),
                         np.concatenate([train.u[:, :extra.n_steps], extra.u]), train.dt)


def _fit(name, model, train, calibration):
    cls = tube_method_class(name)
    params = inspect.signature(cls.__init__).parameters
    kw = {"max_steps": T} if "max_steps" in params else {}
    return cls(**kw).fit(model, train, calibration=calibration)


def _covered_steps(tube, model, truth: TrajectorySet) -> np.ndarray:
    """(n_traj, T+1) True where the method's assumption check covers the step."""
    ok = np.ones((truth.n_trajectories, truth.n_steps + 1), dtype=bool)
    if not hasattr(tube, "check_assumption"):
        return ok
    for i in range(truth.n_trajectories):
        chk = tube.check_assumption(model, truth.x[i], truth.u[i])
        if chk.first_violation is not None:  # residual k fails: steps after k are not covered
            ok[i, chk.first_violation + 1:] = False
    return ok


@pytest.mark.parametrize("kind", ["edmd", "ae"])
@pytest.mark.parametrize("name", SOUND_METHODS)
def test_sampled_truths_from_the_box_never_leave_a_sound_tube(world, name, kind):
    data, u, truth, models = world
    model = models[kind]
    train = _with(data, truth)
    tube = _fit(name, model, train, calibration=train)
    roll = model.predict(X0, u)
    box = Box(X0, HALF)
    r = tube.radius(model, X0, u, roll, x0_set=box)
    assert r.guarantee == SOUND and "box" in r.assumption
    err = np.linalg.norm(truth.x - roll.x[None], axis=2)  # (n_traj, T+1)
    covered = _covered_steps(tube, model, truth)
    finite = np.isfinite(r.radius)
    assert finite[0], f"{name}: no radius at k = 0"
    outside = (err > r.radius[None] * (1 + 1e-9) + 1e-12) & covered & finite[None]
    assert not outside.any(), (f"{name} ({kind}): {int(outside.sum())} of {int((covered & finite).sum())} "
                               f"checked steps outside, first at step {np.argwhere(outside)[0]}")
    assert covered[:, :2].mean() > 0.99  # the check covers the start, where the box matters most
    # the point tube (exact x0) is left by truths from the box: the initial set is what covers them
    r0 = tube.radius(model, X0, u, roll)
    assert np.all(r.radius[finite] >= r0.radius[finite] - 1e-12)
    assert (err[:, 0] > r0.radius[0]).any()


def test_mrpi_estimate_and_calibrated_methods_say_what_they_do_with_an_initial_set(world):
    data, u, truth, models = world
    model = models["edmd"]
    roll = model.predict(X0, u)
    box = Box(X0, HALF)
    for name in CALIBRATED_METHODS:
        tube = _fit(name, model, data, calibration=data)
        with pytest.raises(ConfigError, match="does not take an initial set"):
            tube.radius(model, X0, u, roll, x0_set=box)
    hull = _fit("hull", model, data, data)
    with pytest.raises(DimensionError, match="x0_set has 3 states"):
        hull.radius(model, X0, u, roll, x0_set=Box(np.zeros(3), np.ones(3)))
    with pytest.raises(ConfigError, match="must be a koopman_uq.sets.Box"):
        hull.radius(model, X0, u, roll, x0_set=HALF)


def test_paper_mrpi_supports_an_initial_set_where_it_exists(world):
    """A Schur-stable lifted model (Phi = 0.9 I) on an RBF lifting: the mRPI estimate exists and
    grows by L max ||Phi^k E_0|| from a box; a model without a bounded lifting says so."""
    from _tube_fixtures import FixtureModel, linear_state_model

    from koopman_uq.lifting.rbf import RBFLift
    from koopman_uq.models.base import DecoderNetwork

    data, u, _, _ = world
    lift = RBFLift(n_centers=6, random_state=0).fit(data.x)
    N = lift.n_output_
    C = np.eye(2, N)
    model = FixtureModel(0.9 * np.eye(N), np.full((N, 1), 0.01), lift.transform,
                         DecoderNetwork((C,), (np.zeros(2),), activation="identity"))
    model.lift_ = lift
    tube = tube_method_class("paper-mrpi")().fit(model, data)
    roll = model.predict(X0, u)
    r0 = tube.radius(model, X0, u, roll).radius
    r = tube.radius(model, X0, u, roll, x0_set=Box(X0, HALF))
    assert r.guarantee == "estimate" and np.all(np.isfinite(r.radius))
    assert np.all(r.radius > r0) and r.radius[0] - r0[0] >= np.linalg.norm(HALF) * 0.99 * tube.lipschitz_
    plain = linear_state_model(np.array([[0.9, 0.2], [-0.1, 0.85]]), np.array([[0.0], [1.0]]))
    tube = tube_method_class("paper-box")(max_steps=T).fit(plain, data)
    with pytest.raises(ConfigError, match="no sound bound of the lifting"):
        tube.radius(plain, X0, u, plain.predict(X0, u), x0_set=Box(X0, HALF))


def test_certificate_passes_the_initial_set_on(world):
    data, u, truth, models = world
    model = models["edmd"]
    cert = certify(model, data, validation=data, methods=["hull", "conformal-step"], max_steps=T)
    roll = model.predict(X0, u)
    box = Box(X0, HALF)
    with_box = cert.radii(model, X0, u, roll, method="hull", x0_set=box)["hull"].radius
    without = cert.radii(model, X0, u, roll, method="hull")["hull"].radius
    assert np.all(with_box >= without) and with_box[0] > without[0]
    with pytest.raises(ConfigError, match="does not take an initial set"):
        cert.radii(model, X0, u, roll, method="conformal-step", x0_set=box)


@pytest.mark.parametrize("name", SOUND_METHODS)
def test_a_zero_width_box_gives_the_point_tube_and_an_offset_box_still_covers(world, name):
    data, u, truth, models = world
    model = models["ae"]
    train = _with(data, truth)
    tube = _fit(name, model, train, calibration=train)
    roll = model.predict(X0, u)
    r0 = tube.radius(model, X0, u, roll).radius
    rz = tube.radius(model, X0, u, roll, x0_set=Box(X0, np.zeros(2))).radius
    finite = np.isfinite(r0)
    np.testing.assert_allclose(rz[finite], r0[finite], rtol=1e-6, atol=1e-9)
    # the measured x0 need not be the box centre (nor in it): truths from a box beside it
    centre = X0 + np.array([0.6, -0.4]) * HALF
    inside = np.all(np.abs(truth.x[:, 0] - centre) <= 0.5 * HALF, axis=1)
    r = tube.radius(model, X0, u, roll, x0_set=Box(centre, 0.5 * HALF)).radius
    err = np.linalg.norm(truth.x[inside] - roll.x[None], axis=2)
    covered = _covered_steps(tube, model, truth.subset(np.flatnonzero(inside)))
    ok = covered & np.isfinite(r)[None]
    assert inside.sum() > 1000 and not np.any((err > r[None] * (1 + 1e-9) + 1e-12) & ok)


@pytest.mark.parametrize("kind", ["edmd", "ae"])
def test_support_and_norm_bounds_of_phi_powers_of_the_initial_set_hold_for_samples(world, kind):
    """tubes._common's streams of Phi^k E_0 (every enclosure: zonotopes and unions of pieces)."""
    from koopman_uq.bounds.lifting import lifted_initial_set
    from koopman_uq.tubes._common import initial_set_norms, initial_set_support

    model = world[3][kind]
    rng = np.random.default_rng(3)
    box = Box(X0, 2 * HALF)
    E = model.lift(X0 + box.half_widths * rng.uniform(-1, 1, (N_TRUTHS, 2))) - model.lift(X0)
    E0 = lifted_initial_set(model, X0, box)
    assert any(type(e).__name__ == "ZonotopeUnion" for e in E0.enclosures)
    N = E.shape[1]
    Phi = np.asarray(model.A_, dtype=float)
    G0 = rng.normal(size=(7, N))
    hi, lo = initial_set_support(E0, Phi, G0, 6)
    norms = initial_set_norms(E0, Phi, 6)
    P = np.eye(N)
    for k in range(7):
        proj = E @ P.T @ G0.T
        assert np.all(proj.max(axis=0) <= hi[k] + 1e-9) and np.all(proj.min(axis=0) >= lo[k] - 1e-9)
        assert np.linalg.norm(E @ P.T, axis=1).max() <= norms[k] * (1 + 1e-9)
        P = Phi @ P
