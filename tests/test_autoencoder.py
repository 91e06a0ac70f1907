"""Autoencoder Koopman models: reconstruction, exact least-squares recovery, files, determinism, errors."""

import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from koopman_uq.data import TrajectorySet  # noqa: E402
from koopman_uq.exceptions import ConfigError, DimensionError, ModelFileError, NotFittedError  # noqa: E402
from koopman_uq.models import load_model  # noqa: E402
from koopman_uq.models.autoencoder import STABILITY_TOL, AutoencoderKoopman  # noqa: E402


def _vdp_rk4(x, u, dt):
    def f(x):
        x1, x2 = x[..., 0], x[..., 1]
        return np.stack([2 * x2, -0.8 * x1 - 10 * x1**2 * x2 + 2 * x2 - u[..., 0]], axis=-1)

    k1 = f(x)
    k2 = f(x + dt / 2 * k1)
    k3 = f(x + dt / 2 * k2)
    k4 = f(x + dt * k3)
    return x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)


def _vdp_data(n_traj, n_steps, seed):
    """Forced Van der Pol (paper's sign), RK4 at dt = 0.01, x0 and u uniform in [-1, 1]."""
    rng = np.random.default_rng(seed)
    u = rng.uniform(-1, 1, (n_traj, n_steps, 1))
    x = np.empty((n_traj, n_steps + 1, 2))
    x[:, 0] = rng.uniform(-1, 1, (n_traj, 2))
    for k in range(n_steps):
        x[:, k + 1] = _vdp_rk4(x[:, k], u[:, k], 0.01)
    return TrajectorySet(x, u, 0.01)


@pytest.fixture(scope="module")
def small():
    return _vdp_data(24, 60, seed=1), _vdp_data(8, 60, seed=2)


@pytest.fixture(scope="module")
def fitted(small):
    train, val = small
    return AutoencoderKoopman(hidden=12, max_iter=150, patience=6, dtype="float64",
                              n_threads=1).fit(train, val)


@pytest.fixture(scope="module")
def fitted_koopman(small):
    train, val = small
    # the same reconstruction run as `fitted` (150 iterations, patience 6), then up to 15 Adam epochs
    return AutoencoderKoopman(hidden=12, training="koopman", horizon=20, max_iter=15, pretrain_iter=150,
                              patience=6, batch_size=16, learning_rate=1e-3, dtype="float64",
                              n_threads=1).fit(train, val)


def test_autoencoder_reconstructs_small_data(fitted, small):
    _, val = small
    x = val.states
    err = np.linalg.norm(fitted.decode(fitted.lift(x)) - x, axis=-1)
    spread = np.linalg.norm(x - x.mean(axis=0), axis=-1)
    # an untrained (mean) predictor has RMS error = RMS spread; the trained one is 30x better
    assert np.sqrt(np.mean(err**2)) < np.sqrt(np.mean(spread**2)) / 30
    info = fitted.fit_info_
    assert info["iterations"] > 0 and info["lstsq"]["n_pairs"] == small[0].n_pairs
    assert np.isfinite(info["spectral_radius"]) and info["lstsq"]["condition"] >= 1
    json.dumps(info)  # JSON-able


def test_early_stopping_keeps_best_validation_weights(small):
    train, val = small
    model = AutoencoderKoopman(hidden=8, max_iter=40, check_every=2, patience=100, dtype="float64",
                               n_threads=1)
    model.fit(train, val)
    info = model.fit_info_
    vals = [h["validation"] for h in info["history"]]
    assert info["best_validation_loss"] == pytest.approx(min(vals), rel=1e-12)
    # the kept weights reproduce the best validation loss (normalised units), not the last one
    center, scale = (model.x_max_ + model.x_min_) / 2, (model.x_max_ - model.x_min_) / 2
    recon = (model.decode(model.lift(val.x)) - val.x) / scale
    assert np.mean(recon**2) == pytest.approx(info["best_validation_loss"], rel=1e-9)
    assert center.shape == (2,)


@pytest.mark.parametrize("regression", ["lstsq", "tls", "fb"])
def test_least_squares_recovers_a_known_linear_latent_model(regression):
    # An invertible 2-2-2 encoder: generate latent trajectories of a known (Phi, Gamma), map them back to
    # states with the inverse encoder; the least-squares stage (plain or total) must return (Phi, Gamma)
    # exactly.
    rng = np.random.default_rng(3)
    model = AutoencoderKoopman(hidden=2, lifted=2, regression=regression)
    E0 = np.array([[0.9, 0.2], [-0.3, 0.8]])
    E1 = np.array([[0.7, -0.1], [0.25, 0.6]])
    b0, b1 = np.array([0.1, -0.05]), np.array([0.02, 0.03])
    model.weights_ = {"encoder.0.weight": E0, "encoder.0.bias": b0, "encoder.1.weight": E1,
                      "encoder.1.bias": b1, "decoder.0.weight": np.eye(2), "decoder.0.bias": np.zeros(2),
                      "decoder.1.weight": np.eye(2)}
    model.x_min_, model.x_max_ = np.array([-2.0, -1.0]), np.array([2.0, 3.0])
    model.n_states_, model.n_inputs_, model.n_lifted_, model.dt_ = 2, 1, 2, 0.1
    model.state_names_, model.input_names_ = ("x1", "x2"), ("u1",)
    Phi = np.array([[0.9, 0.2], [-0.2, 0.85]])
    Gamma = np.array([[0.05], [0.1]])
    n_traj, T = 20, 30
    u = rng.uniform(-1, 1, (n_traj, T, 1))
    z = np.empty((n_traj, T + 1, 2))
    z[:, 0] = rng.uniform(-0.3, 0.3, (n_traj, 2))
    for k in range(T):
        z[:, k + 1] = z[:, k] @ Phi.T + u[:, k] @ Gamma.T
    assert np.max(np.abs(z)) < 0.6  # stays where tanh is safely invertible
    center, scale = (model.x_max_ + model.x_min_) / 2, (model.x_max_ - model.x_min_) / 2
    h = (np.arctanh(z) - b1) @ np.linalg.inv(E1).T
    x = ((np.arctanh(h) - b0) @ np.linalg.inv(E0).T) * scale + center
    np.testing.assert_allclose(model._lift(x), z, atol=1e-13)  # the construction is right
    model.fit_linear(TrajectorySet(x, u, 0.1))
    np.testing.assert_allclose(model.A_, Phi, atol=1e-10)
    np.testing.assert_allclose(model.B_, Gamma, atol=1e-10)
    assert model.fit_info_["lstsq"]["rank"] == 3
    assert model.spectral_radius == pytest.approx(max(abs(np.linalg.eigvals(Phi))), abs=1e-10)


def test_decoder_network_equals_decode_in_physical_units(fitted):
    z = np.random.default_rng(4).uniform(-1, 1, (200, fitted.n_lifted_))
    net = fitted.decoder_network()
    assert net.n_hidden_layers == 1 and net.activation == "tanh"
    assert net.weights[0].shape == (12, 12) and net.weights[1].shape == (2, 12)
    np.testing.assert_allclose(net(z), fitted.decode(z), rtol=0, atol=1e-12)
    x = np.random.default_rng(5).uniform(-1, 1, (200, 2))
    enc = fitted.encoder_network()
    np.testing.assert_allclose(np.tanh(enc(x)), fitted.lift(x), rtol=0, atol=1e-12)


def test_predict_lifts_once_and_iterates_the_linear_model(fitted, small):
    train, _ = small
    x0, u = train.x[0, 0], train.u[0]
    roll = fitted.predict(x0, u)
    z = fitted.lift(x0)
    for k in range(u.shape[0]):
        z = fitted.A_ @ z + fitted.B_ @ u[k]
    np.testing.assert_allclose(roll.z[-1], z, atol=1e-12)
    np.testing.assert_allclose(roll.x[-1], fitted.decode(z), atol=1e-12)
    assert roll.t[-1] == pytest.approx(u.shape[0] * 0.01)


def test_koopman_training_never_predicts_worse_than_its_pretrained_network(fitted, fitted_koopman, small):
    # Both start from the same reconstruction run (same seed, 150 iterations, same early stopping); the
    # joint phase keeps an epoch only if the returned model (least-squares refit) predicts the full
    # validation trajectories (60 steps, normalised units) better, or if it is stable (spectral radius
    # <= 1 + 1e-3) where the reconstruction model is not: it never ends worse in the same stability class.
    _, val = small
    info = fitted_koopman.fit_info_
    assert info["pretraining"]["iterations"] == fitted.fit_info_["iterations"]
    assert set(info["history"][-1]["train_terms"]) == {"reconstruction", "linearity", "prediction"}
    assert info["joint"]["validation_horizon"] == val.n_steps
    mse_recon = fitted._window_mse(val, fitted.A_, fitted.B_, horizon=val.n_steps)
    mse_koopman = fitted_koopman._window_mse(val, fitted_koopman.A_, fitted_koopman.B_, horizon=val.n_steps)
    assert info["joint"]["initial_validation_loss"] == pytest.approx(mse_recon, rel=1e-9)
    assert info["joint"]["spectral_radius_init"] == pytest.approx(fitted.spectral_radius, rel=1e-9)
    tol = 1 + STABILITY_TOL
    if (fitted_koopman.spectral_radius <= tol) == (fitted.spectral_radius <= tol):
        assert mse_koopman <= mse_recon * (1 + 1e-9)
    else:
        assert fitted_koopman.spectral_radius <= tol < fitted.spectral_radius
    cmp = info["koopman_vs_lstsq"]
    assert cmp["window_mse_train_lstsq"] == pytest.approx(
        fitted_koopman._window_mse(small[0], fitted_koopman.A_, fitted_koopman.B_, 20), rel=1e-12)
    assert cmp["window_mse_validation_lstsq"] == pytest.approx(
        fitted_koopman._window_mse(val, fitted_koopman.A_, fitted_koopman.B_, horizon=20), rel=1e-12)
    assert cmp["rel_diff_Phi"] > 0


def test_save_load_round_trip_gives_identical_predictions(fitted, fitted_koopman, small, tmp_path):
    train, _ = small
    for i, model in enumerate((fitted, fitted_koopman)):
        folder = model.save(tmp_path / f"m{i}")
        meta = json.loads((folder / "model.json").read_text())
        assert meta["kind"] == "autoencoder" and meta["format_version"] == 1
        assert (folder / "weights.safetensors").is_file() and (folder / "koopman.npz").is_file()
        loaded = load_model(folder)
        assert isinstance(loaded, AutoencoderKoopman)
        a, b = model.predict(train.x[:3, 0], train.u[:3]), loaded.predict(train.x[:3, 0], train.u[:3])
        np.testing.assert_array_equal(a.x, b.x)
        np.testing.assert_array_equal(a.z, b.z)
        assert loaded.get_params() == model.get_params()
        assert loaded.fit_info_["iterations"] == model.fit_info_["iterations"]
    assert np.array_equal(load_model(tmp_path / "m1").Phi_trained_, fitted_koopman.Phi_trained_)


def test_same_seed_same_weights_and_numbers(small):
    train, val = small
    kw = dict(hidden=6, max_iter=15, check_every=5, n_threads=1)
    a = AutoencoderKoopman(random_state=7, **kw).fit(train, val)
    b = AutoencoderKoopman(random_state=7, **kw).fit(train, val)
    c = AutoencoderKoopman(random_state=8, **kw).fit(train, val)
    for k in a.weights_:
        np.testing.assert_array_equal(a.weights_[k], b.weights_[k])
    np.testing.assert_array_equal(a.A_, b.A_)
    assert a.fit_info_["history"] == b.fit_info_["history"]
    assert not np.array_equal(a.weights_["encoder.0.weight"], c.weights_["encoder.0.weight"])


def test_progress_is_reported_only_when_asked(small):
    train, val = small
    calls = []
    AutoencoderKoopman(hidden=4, max_iter=10, check_every=5, patience=100, n_threads=1,
                       progress=lambda i, n, msg: calls.append((i, n, msg))).fit(train, val)
    assert [c[1] for c in calls] == [10] * len(calls) and calls[-1][0] <= 10
    assert [c[0] for c in calls] == sorted(c[0] for c in calls) and "val" in calls[-1][2]


@pytest.mark.parametrize("kwargs, match", [
    (dict(hidden=0), "hidden"), (dict(hidden=2.5), "hidden"), (dict(lifted=-1), "lifted"),
    (dict(training="prediction"), "training"), (dict(rho=-1e-3), "rho"), (dict(max_iter=0), "max_iter"),
    (dict(dtype="float16"), "dtype"), (dict(device="tpu"), "device"), (dict(ridge=float("nan")), "ridge"),
    (dict(loss_weights=(0, 1, 0)), "loss_weights"), (dict(koopman_matrices="both"), "koopman_matrices"),
    (dict(training="koopman", horizon=500), "horizon"), (dict(joint_optimizer="sgd"), "joint_optimizer"),
    (dict(joint_linear="both"), "joint_linear"), (dict(learning_rate=0.0), "learning_rate"),
    (dict(lr_decay=2.0), "lr_decay"), (dict(batch_size=0), "batch_size"),
    (dict(joint_ridge=-1.0), "joint_ridge"), (dict(training="koopman", horizon=(20, 10)), "non-decreasing"),
    (dict(training="koopman", horizon=(10, 0)), "horizon"), (dict(training="koopman", horizon=()), "horizon"),
    (dict(training="koopman", validation_horizon=61), "validation_horizon"),
])
def test_bad_hyperparameters_raise_config_error(small, kwargs, match):
    with pytest.raises(ConfigError, match=match):
        AutoencoderKoopman(**kwargs).fit(*small)


@pytest.mark.skipif(torch.cuda.is_available(), reason="CUDA is available here")
def test_missing_cuda_is_a_config_error(small):
    with pytest.raises(ConfigError, match="CUDA is not available"):
        AutoencoderKoopman(device="cuda").fit(*small)


def test_untrained_model_raises_not_fitted(tmp_path):
    model = AutoencoderKoopman()
    for call in (lambda: model.lift(np.zeros(2)), lambda: model.decode(np.zeros(60)),
                 lambda: model.predict(np.zeros(2), np.zeros((3, 1))), model.decoder_network,
                 lambda: model.save(tmp_path / "m")):
        with pytest.raises(NotFittedError):
            call()


def test_wrong_shapes_raise_dimension_error(fitted):
    with pytest.raises(DimensionError):
        fitted.lift(np.zeros(3))
    with pytest.raises(DimensionError):
        fitted.decode(np.zeros(5))


def test_missing_or_corrupt_files_raise_model_file_error(fitted, tmp_path):
    with pytest.raises(ModelFileError, match="not found"):
        AutoencoderKoopman.load(tmp_path / "nothing")
    folder = fitted.save(tmp_path / "m")
    (folder / "weights.safetensors").write_bytes(b"garbage")
    with pytest.raises(ModelFileError, match="safetensors"):
        load_model(folder)
    folder = fitted.save(tmp_path / "m")
    (folder / "koopman.npz").unlink()
    with pytest.raises(ModelFileError, match="koopman.npz"):
        load_model(folder)
    folder = fitted.save(tmp_path / "m")
    meta = json.loads((folder / "model.json").read_text())
    meta["n_lifted"] = 5
    (folder / "model.json").write_text(json.dumps(meta))
    with pytest.raises(ModelFileError, match="shape"):
        load_model(folder)
    meta["format_version"] = 99
    (folder / "model.json").write_text(json.dumps(meta))
    with pytest.raises(ModelFileError, match="format_version"):
        load_model(folder)
    (folder / "model.json").write_text("{not json")
    with pytest.raises(ModelFileError, match="corrupt"):
        AutoencoderKoopman.load(folder)


def test_chunked_gradient_is_the_full_batch_gradient(small):
    # chunking only splits the sum: a few float64 L-BFGS iterations agree to rounding
    train, val = small
    kw = dict(hidden=6, max_iter=5, check_every=5, dtype="float64", n_threads=1, training="koopman",
              horizon=20, pretrain_iter=5, joint_optimizer="lbfgs")
    a = AutoencoderKoopman(chunk_size=None, **kw).fit(train, val)
    b = AutoencoderKoopman(chunk_size=150, **kw).fit(train, val)  # 2 trajectories per chunk
    for k in a.weights_:
        np.testing.assert_allclose(a.weights_[k], b.weights_[k], rtol=1e-7, atol=1e-9)
    assert a.fit_info_["best_validation_loss"] == pytest.approx(b.fit_info_["best_validation_loss"],
                                                                rel=1e-9)


def test_subsample_trains_the_network_on_fewer_trajectories_but_fits_on_all(small):
    train, _ = small
    model = AutoencoderKoopman(hidden=4, max_iter=5, subsample=5, n_threads=1).fit(train)
    assert model.fit_info_["n_train_trajectories"] == 5
    assert model.fit_info_["lstsq"]["n_pairs"] == train.n_pairs
    assert model.get_params()["subsample"] == 5


def test_adam_joint_phase_validates_the_returned_model_and_never_ends_worse(small):
    # The joint phase is early-stopped on the multi-step window error of the least-squares refit on every
    # training pair, i.e. of the model fit() returns: its recorded best value is that model's error, and
    # it is no worse than the pretrained network's (epoch 0 is a candidate). Same seed, same numbers.
    train, val = small
    kw = dict(hidden=8, training="koopman", horizon=20, pretrain_iter=40, max_iter=6, patience=3,
              batch_size=16, dtype="float64", n_threads=1)
    a = AutoencoderKoopman(**kw).fit(train, val)
    joint = a.fit_info_["joint"]
    assert joint["optimizer"] == "adam" and joint["adam_steps"] > 0
    assert joint["best_validation_loss"] <= joint["initial_validation_loss"]
    assert a._window_mse(val, a.A_, a.B_, horizon=val.n_steps) == pytest.approx(
        joint["best_validation_loss"], rel=1e-9)
    # the kept epoch is the best of those whose refitted Phi is stable (if any is), and its radius is
    # that of the returned model
    hist = [(joint["initial_validation_loss"], joint["spectral_radius_init"])] + [
        (h["validation"], h["spectral_radius"]) for h in a.fit_info_["history"]]
    tol = 1 + STABILITY_TOL
    pool = [v for v, r in hist if r <= tol] or [v for v, _ in hist]
    lowest = min(pool)
    assert lowest <= joint["best_validation_loss"] <= lowest / (1 - a.min_delta)  # min_delta: improvement
    assert joint["spectral_radius_best"] == pytest.approx(a.spectral_radius, rel=1e-9)
    assert a.fit_info_["stable"] == (a.spectral_radius <= tol)
    b = AutoencoderKoopman(**kw).fit(train, val)
    for k in a.weights_:
        np.testing.assert_array_equal(a.weights_[k], b.weights_[k])
    np.testing.assert_array_equal(a.Phi_trained_, b.Phi_trained_)


@pytest.mark.parametrize("radii, kept", [
    ((1.0, 1.01, 0.999, 1.0), 2),      # epoch 1 validates best but is unstable: the best stable one, 2
    ((1.2, 1.01, 1.05, 1.3), 1),       # nothing stable: the best validation error
    ((1.2, 1.3, 1.0005, 1.2), 2),      # the pretrained network unstable: the only stable epoch
])
def test_joint_phase_prefers_the_best_epoch_with_a_stable_refit(small, monkeypatch, caplog, radii, kept):
    # Scripted (validation error, spectral radius) per validated epoch (epoch 0 = the pretrained network);
    # the kept weights must be those validated at the selected epoch.
    from koopman_uq.models import autoencoder as ae

    errors = (1.0, 0.5, 0.8, 0.9)
    seen: list[dict] = []

    def scripted(self, params, ls_data, validation, horizon):
        seen.append({k: v.copy() for k, v in params.items()})
        i = len(seen) - 1
        return errors[i], radii[i]

    monkeypatch.setattr(ae._Trainer, "_refit_window_mse", scripted)
    train, val = small
    with caplog.at_level("WARNING", logger="koopman_uq.models.autoencoder"):
        model = AutoencoderKoopman(hidden=4, training="koopman", horizon=10, pretrain_iter=5, max_iter=3,
                                   joint_patience=5, batch_size=32, n_threads=1).fit(train, val)
    joint = model.fit_info_["joint"]
    assert len(seen) == 4 and joint["best_iteration"] == kept
    assert joint["best_validation_loss"] == errors[kept] and joint["spectral_radius_best"] == radii[kept]
    for k in model.weights_:
        np.testing.assert_array_equal(model.weights_[k], seen[kept][k])
    # epoch 1 has the lowest error: passing it over for a stable epoch is logged
    assert ("keeping the best stable epoch" in caplog.text) == (kept != 1)


def test_horizon_curriculum_runs_its_stages_in_order(small):
    # (10, 20): the epochs split into two stages; the default (None) is (T // 2, T) of the training data
    train, val = small
    model = AutoencoderKoopman(hidden=4, training="koopman", horizon=(10, 20), pretrain_iter=5, max_iter=5,
                               joint_patience=5, batch_size=32, n_threads=1).fit(train, val)
    joint = model.fit_info_["joint"]
    assert [(st["horizon"], st["epochs"]) for st in joint["stages"]] == [(10, 2), (20, 3)]
    assert [h["horizon"] for h in model.fit_info_["history"]] == [10, 10, 20, 20, 20]
    assert [st["n_windows"] for st in joint["stages"]] == [24 * 11, 24 * 5]  # strides 5 and 10 in 60 steps
    assert AutoencoderKoopman(training="koopman").horizons_for(train.n_steps) == (30, 60)
    assert model.get_params()["horizon"] == [10, 20]  # JSON-able; load() restores the tuple


def test_pretrained_reconstruction_model_is_the_koopman_pretraining_exactly(small):
    train, val = small
    recon = AutoencoderKoopman(hidden=10, random_state=3, max_iter=30).fit(train, val)
    opts = dict(hidden=10, training="koopman", horizon=20, max_iter=4, pretrain_iter=30, random_state=3)
    scratch = AutoencoderKoopman(**opts).fit(train, val)
    reused = AutoencoderKoopman(**opts).fit(train, val, pretrained=recon)
    for k, w in scratch.weights_.items():
        assert np.array_equal(reused.weights_[k], w), k
    assert np.array_equal(reused.A_, scratch.A_) and np.array_equal(reused.B_, scratch.B_)
    assert reused.fit_info_["pretraining"]["iterations"] == scratch.fit_info_["pretraining"]["iterations"]
    assert "pretrained_from" in reused.fit_info_["pretraining"]
    # a reconstruction model trained otherwise is refused, naming the option
    other = AutoencoderKoopman(hidden=10, random_state=4, max_iter=30).fit(train, val)
    with pytest.raises(ConfigError, match="random_state"):
        AutoencoderKoopman(**opts).fit(train, val, pretrained=other)
    with pytest.raises(ConfigError, match="training='koopman'"):
        AutoencoderKoopman(hidden=10, max_iter=30).fit(train, val, pretrained=recon)


def test_state_stride_takes_the_reconstruction_loss_over_every_kth_state(small):
    train, _ = small
    model = AutoencoderKoopman(hidden=4, max_iter=5, state_stride=3, dtype="float64", n_threads=1).fit(train)
    scale = (model.x_max_ - model.x_min_) / 2

    def mse(x):
        xs = x.reshape(-1, 2)
        return float(np.mean(((model.decode(model.lift(xs)) - xs) / scale) ** 2))

    last = model.fit_info_["history"][-1]["train"]  # no validation: the returned weights are the last
    assert last == pytest.approx(mse(train.x[:, ::3]), rel=1e-9)
    assert last != pytest.approx(mse(train.x), rel=1e-6)
    assert model.fit_info_["lstsq"]["n_pairs"] == train.n_pairs  # the least squares on every pair
    with pytest.raises(ConfigError, match="state_stride"):
        AutoencoderKoopman(state_stride=0).fit(train)


def test_float32_network_keeps_the_joint_linear_part_in_float64(small):
    # the Adam phase's losses: encoder/decoder in float32, the latent rollout and the linearity term in
    # Phi's float64; the prediction equals an all-float64 evaluation of the same weights to float32
    # rounding (a float32 rollout through this Phi would lose it: its powers amplify the rounding)
    from koopman_uq.models.autoencoder import _Trainer

    train, val = small
    model = AutoencoderKoopman(hidden=8, training="koopman", horizon=20, max_iter=2, pretrain_iter=30,
                               batch_size=8, n_threads=1).fit(train, val)
    trainer = _Trainer(model, torch.device("cpu"), model.x_min_, model.x_max_, 2, 1)
    xw, uw = trainer._windows(train, 20, 10)
    weights = {k: np.asarray(v, dtype=float) for k, v in model.weights_.items()}
    Phi = torch.tensor(model.Phi_trained_, dtype=torch.float64)
    Gamma = torch.tensor(model.Gamma_trained_, dtype=torch.float64)
    p32 = {k: torch.tensor(v, dtype=torch.float32) for k, v in weights.items()}
    p64 = {k: torch.tensor(v, dtype=torch.float64) for k, v in weights.items()}
    mixed = trainer._window_losses(p32, xw, uw, Phi=Phi, Gamma=Gamma)
    exact = trainer._window_losses(p64, xw.double(), uw.double(), Phi=Phi, Gamma=Gamma)
    assert mixed["linearity"].dtype == torch.float64 and mixed["reconstruction"].dtype == torch.float32
    for k in exact:
        assert float(mixed[k]) == pytest.approx(float(exact[k]), rel=1e-3, abs=1e-9)
    joint = model.fit_info_["joint"]
    assert model.fit_info_["dtype"] == "float32"
    assert joint["best_validation_loss"] <= joint["initial_validation_loss"]
