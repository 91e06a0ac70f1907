import json

import numpy as np
import pytest

from koopman_uq.data import TrajectorySet
from koopman_uq.exceptions import ConfigError, DataError, ModelFileError, NotFittedError
from koopman_uq.metrics import prediction_errors
from koopman_uq.models import load_model, model_class
from koopman_uq.models.edmd import EDMD
from koopman_uq.systems import paper_dataset, paper_test


@pytest.fixture(autouse=True)
def _one_blas_thread():
    # single-threaded BLAS: on a shared, busy machine multi-threaded BLAS spin-waits and runs
    # these small problems several times slower (results are the same up to rounding)
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1, user_api="blas"):
        yield


def _linear_data(A, B, n_traj=40, T=30, seed=0):
    rng = np.random.default_rng(seed)
    n, m = B.shape
    x = np.empty((n_traj, T + 1, n))
    x[:, 0] = rng.uniform(-1, 1, (n_traj, n))
    u = rng.uniform(-1, 1, (n_traj, T, m))
    for k in range(T):
        x[:, k + 1] = x[:, k] @ A.T + u[:, k] @ B.T
    return TrajectorySet(x, u, 0.1)


A_LIN = np.array([[0.9, 0.2], [-0.1, 0.8]])
B_LIN = np.array([[0.0], [0.5]])


@pytest.mark.parametrize("method", ["householder", "cholqr2"])
def test_exact_recovery_of_a_linear_system(method):
    data = _linear_data(A_LIN, B_LIN)
    model = EDMD(n_centers=12, lstsq_method=method).fit(data)
    n = 2
    # x is part of the lifting, so its block of the lifted model is the true discrete-time system
    np.testing.assert_allclose(model.A_[:n, :n], A_LIN, atol=1e-10)
    np.testing.assert_allclose(model.A_[:n, n:], 0.0, atol=1e-10)
    np.testing.assert_allclose(model.B_[:n], B_LIN, atol=1e-10)
    np.testing.assert_allclose(model.C_, np.eye(n, model.n_lifted_), atol=1e-12)
    assert model.fit_info_["C_identity_error"] < 1e-12
    # ... and multi-step predictions are exact
    test = _linear_data(A_LIN, B_LIN, n_traj=3, T=50, seed=9)
    pred = model.predict(test.x[:, 0], test.u)
    assert pred.x.shape == (3, 51, 2) and pred.z.shape == (3, 51, 14)
    np.testing.assert_allclose(pred.x, test.x, atol=1e-9)
    np.testing.assert_allclose(pred.t, np.arange(51) * 0.1)


def test_fit_records_info_and_shapes():
    data = paper_dataset(n_trajectories=60, n_steps=50)
    train, val, _ = data.split((0.7, 0.2, 0.1), seed=0)
    model = EDMD(n_centers=20).fit(train, val)
    assert model.A_.shape == (22, 22) and model.B_.shape == (22, 1) and model.C_.shape == (2, 22)
    info = model.fit_info_
    for key in ("condition", "rank", "lstsq_method", "fit_time_s", "lift_time_s", "factor_time_s",
                "residual_rms_validation", "spectral_radius", "n_pairs"):
        assert key in info
    assert info["n_pairs"] == train.n_pairs and info["rank"] == 23
    json.dumps(info)  # JSON-able
    # residuals: w = z+ - A z - B u; the lstsq solution is orthogonal to the features
    W = model.residuals(train)
    Z = model.lift(train.x)
    F = np.concatenate([Z[:, :-1], train.u], axis=-1).reshape(-1, 23)
    assert np.abs(F.T @ W).max() < 1e-8 * np.abs(F).max() ** 2 * len(F)
    assert model.decoder_network().n_hidden_layers == 0
    z = model.lift(data.x[0])
    np.testing.assert_allclose(model.decoder_network()(z), model.decode(z), atol=1e-14)
    np.testing.assert_allclose(model.decode(z), data.x[0], atol=1e-12)


def test_cholqr2_and_householder_give_the_same_predictions():
    # Cholesky-QR2 forms Gram matrices: show it agrees with Householder QR as closely as two
    # backward-stable solvers (Householder QR and numpy's SVD-based lstsq) agree with each other.
    data = paper_dataset(n_trajectories=40, n_steps=100)
    test = paper_test(n_steps=300)
    a = EDMD(lstsq_method="cholqr2").fit(data)
    b = EDMD(lstsq_method="householder").fit(data)
    assert a.fit_info_["lstsq_method"] == "cholqr2" and b.fit_info_["lstsq_method"] == "householder"
    assert a.fit_info_["condition"] > 1e5  # an ill-conditioned, realistic problem
    Z = b.lift(data.x)
    F = np.concatenate([Z[:, :-1], data.u], axis=-1).reshape(-1, 103)
    AB = np.linalg.lstsq(F, Z[:, 1:].reshape(-1, 102), rcond=None)[0]
    c = EDMD()  # the same model with the SVD solution
    c.__dict__.update(b.__dict__)
    c.A_, c.B_ = AB[:102].T.copy(), AB[102:].T.copy()
    pa, pb, pc = (m.predict(test.x[0, 0], test.u[0]).x for m in (a, b, c))
    assert np.abs(pa - pb).max() < 1e-6
    assert np.abs(pa - pb).max() <= 3 * np.abs(pb - pc).max() + 1e-12


def test_kernels_and_seeds_change_the_model():
    data = paper_dataset(n_trajectories=30, n_steps=40)
    a = EDMD(n_centers=10, random_state=0).fit(data)
    b = EDMD(n_centers=10, random_state=1).fit(data)
    c = EDMD(n_centers=10, kernel="rlogr").fit(data)
    assert not np.allclose(a.lift_.centers_, b.lift_.centers_)
    np.testing.assert_array_equal(a.lift_.centers_, c.lift_.centers_)
    assert not np.allclose(a.A_, c.A_)
    np.testing.assert_array_equal(EDMD(n_centers=10).fit(data).A_, a.A_)  # deterministic
    one = EDMD(n_centers=10, n_threads=1).fit(data)  # a thread cap changes at most the rounding
    np.testing.assert_allclose(one.A_, a.A_, rtol=1e-9, atol=1e-12)
    assert one.fit_info_["blas_threads"] == 1


def test_save_load_roundtrip_and_dispatch(tmp_path):
    data = paper_dataset(n_trajectories=30, n_steps=40)
    model = EDMD(n_centers=15, kernel="rlogr", random_state=4).fit(data)
    model.save(tmp_path / "m")
    meta = json.loads((tmp_path / "m" / "model.json").read_text())
    assert meta["kind"] == "edmd" and meta["hyperparameters"]["kernel"] == "rlogr"
    for loaded in (EDMD.load(tmp_path / "m"), load_model(tmp_path / "m")):
        assert isinstance(loaded, EDMD)
        test = paper_test(n_steps=100)
        np.testing.assert_array_equal(loaded.predict(test.x[0, 0], test.u[0]).x,
                                      model.predict(test.x[0, 0], test.u[0]).x)
        assert loaded.state_names_ == ("x1", "x2") and loaded.dt_ == 0.01
        assert loaded.fit_info_["condition"] == model.fit_info_["condition"]
    assert model_class("edmd") is EDMD
    assert not list((tmp_path / "m").glob(".*tmp"))  # no temporary files left behind


def test_corrupt_or_missing_files(tmp_path):
    data = paper_dataset(n_trajectories=20, n_steps=30)
    EDMD(n_centers=5).fit(data).save(tmp_path / "m")
    with pytest.raises(ModelFileError, match="not found"):
        EDMD.load(tmp_path / "nothing")
    (tmp_path / "m" / "edmd.npz").write_bytes(b"garbage")
    with pytest.raises(ModelFileError, match="readable"):
        EDMD.load(tmp_path / "m")
    (tmp_path / "m" / "edmd.npz").unlink()
    with pytest.raises(ModelFileError, match="not found"):
        EDMD.load(tmp_path / "m")
    EDMD(n_centers=5).fit(data).save(tmp_path / "k")
    meta_path = tmp_path / "k" / "model.json"
    meta = json.loads(meta_path.read_text())
    meta["n_lifted"] = 9
    meta_path.write_text(json.dumps(meta))
    with pytest.raises(ModelFileError, match="shape"):
        EDMD.load(tmp_path / "k")
    del meta["hyperparameters"]
    meta_path.write_text(json.dumps(meta))
    with pytest.raises(ModelFileError, match="hyperparameters"):
        EDMD.load(tmp_path / "k")
    meta_path.write_text("{not json")
    with pytest.raises(ModelFileError, match="corrupt"):
        load_model(tmp_path / "k")


def test_bad_input():
    data = paper_dataset(n_trajectories=2, n_steps=20)
    with pytest.raises(DataError, match="fewer"):
        EDMD(n_centers=100).fit(data)  # 40 pairs < 103 features
    for bad in ({"kernel": "gauss"}, {"n_centers": 0}, {"ridge": -1.0}, {"lstsq_method": "normal"},
                {"n_threads": 0}):
        with pytest.raises(ConfigError):
            EDMD(**bad).fit(data)
    with pytest.raises(NotFittedError):
        EDMD().predict(np.zeros(2), np.zeros((5, 1)))


def test_prediction_errors_hand_computed():
    x = np.array([[0.0, 1.0], [1.0, 1.0], [2.0, 1.0]])
    xh = np.array([[0.0, 1.0], [0.5, 2.0], [3.0, 1.0]])
    e = prediction_errors(x, xh, ["a", "b"])
    assert e["ME"] == [1.0, 1.0] and e["n_steps"] == 2 and e["state_names"] == ["a", "b"]
    np.testing.assert_allclose(e["MSE"], [(0 + 0.25 + 1) / 3, 1 / 3])  # k = 0 included


def test_paper_edmd_on_small_data_is_in_the_papers_range():
    # quick guard (the seed-spread regression against the paper's row is the slow test below)
    data = paper_dataset(seed=0, n_trajectories=100)
    test = paper_test(n_steps=700)
    model = EDMD().fit(data.split((0.7, 0.2, 0.1), seed=0)[0])
    e = prediction_errors(test.x[0], model.predict(test.x[0, 0], test.u[0]).x)
    assert max(e["ME"]) < 1.0 and max(e["MSE"]) < 0.1


# Paper Table I, EDMD row: x1 ME 0.350 MSE 0.013, x2 ME 0.497 MSE 0.028 (7 s horizon; a single draw).
# Measured over seeds 0..9 (train split of paper_dataset(seed), centers seeded alike, Korda's square wave):
#   r^2 log r, 7 s: ME 0.225 +- 0.060, 0.437 +- 0.063; MSE 0.0070 +- 0.0030, 0.019 +- 0.006
#   r log r,   7 s: ME 0.51 +- 0.09, 0.61 +- 0.06;     MSE 0.051 +- 0.034, 0.040 +- 0.010
# The paper's numbers lie within 2.1 sample standard deviations of these means (r^2 log r: 2.1, 1.0,
# 2.0, 1.5; r log r: 1.8, 2.0, 1.1, 1.2), so the test asks for 3.5 standard deviations of its own
# 5-seed sample (whose std estimate is itself noisy) and a non-diverging prediction.
@pytest.mark.slow
@pytest.mark.parametrize("kernel", ["r2logr", "rlogr"])
def test_paper_edmd_row_over_seeds(kernel):
    test = paper_test(n_steps=700)
    rows, rows3 = [], []
    for seed in range(5):
        train = paper_dataset(seed=seed).split((0.7, 0.2, 0.1), seed=seed)[0]
        model = EDMD(kernel=kernel, random_state=seed).fit(train)
        x_hat = model.predict(test.x[0, 0], test.u[0]).x
        e = prediction_errors(test.x[0], x_hat)
        e3 = prediction_errors(test.x[0, :301], x_hat[:301])
        rows.append(e["ME"] + e["MSE"])
        rows3.append(e3["ME"] + e3["MSE"])
    rows, rows3 = np.array(rows), np.array(rows3)  # (seeds, [ME1, ME2, MSE1, MSE2])
    paper = np.array([0.350, 0.497, 0.013, 0.028])
    mean, std = rows.mean(0), rows.std(0, ddof=1)
    assert np.all(np.abs(mean - paper) <= 3.5 * std), (kernel, mean, std)
    assert np.all(rows[:, :2] < 1.0)  # no seed diverges on the 7 s test
    assert np.all(rows3[:, :2] <= rows[:, :2] + 1e-12)  # the 3 s errors are part of the 7 s ones


def test_tls_recovers_the_state_block_of_a_linear_system_exactly():
    data = _linear_data(A_LIN, B_LIN)
    model = EDMD(n_centers=12, regression="tls").fit(data)
    assert model.fit_info_["regression"] == "tls"
    np.testing.assert_allclose(model.A_[:2, :2], A_LIN, atol=1e-9)
    np.testing.assert_allclose(model.A_[:2, 2:], 0.0, atol=1e-9)
    np.testing.assert_allclose(model.B_[:2], B_LIN, atol=1e-9)
    np.testing.assert_allclose(model.C_, np.eye(2, model.n_lifted_), atol=1e-12)
    # (the RBF rows are not closed under a linear system: TLS treats that closure error as noise,
    # so only the state block, not the multi-step prediction, is exact here)


def test_tls_rejects_a_ridge():
    with pytest.raises(ConfigError, match="ridge"):
        EDMD(n_centers=4, regression="tls", ridge=1e-3).fit(_linear_data(A_LIN, B_LIN))
    with pytest.raises(ConfigError, match="regression"):
        EDMD(n_centers=4, regression="pca").fit(_linear_data(A_LIN, B_LIN))


def test_forward_backward_fit_is_exact_on_a_linear_state_block_and_less_damped_under_noise():
    from koopman_uq.systems import VanDerPol
    from koopman_uq.systems.datasets import random_dataset

    data = _linear_data(A_LIN, B_LIN)
    model = EDMD(n_centers=12, regression="fb").fit(data)
    assert model.fit_info_["regression"] == "fb"
    np.testing.assert_allclose(model.A_[:2, :2], A_LIN, atol=1e-7)
    np.testing.assert_allclose(model.B_[:2], B_LIN, atol=1e-7)
    # Van der Pol measured with sigma = 0.05: least squares' A is too damped, forward-backward less so,
    # and predicts the clean states better (measured 0.54x the RMSE at 1000 x 200, 100 centers)
    clean = random_dataset(VanDerPol(), 0, 300, 200)
    noisy = TrajectorySet(clean.x + 0.05 * np.random.default_rng(1).standard_normal(clean.x.shape),
                          clean.u, clean.dt)
    test = random_dataset(VanDerPol(), 7, 50, 200)
    rmse = {}
    for regression in ("lstsq", "fb"):
        m = EDMD(n_centers=40, regression=regression, n_threads=1).fit(noisy)
        rmse[regression] = float(np.sqrt(np.mean((m.predict(test.x[:, 0], test.u).x - test.x) ** 2)))
    assert rmse["fb"] < 0.8 * rmse["lstsq"], rmse
