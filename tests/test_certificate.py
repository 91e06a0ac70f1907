import json

import numpy as np
import pytest
from _tube_fixtures import blas_threads, data_from_residuals, linear_state_model

from koopman_uq.certify.certificate import (
    CERTIFICATE_JSON,
    CERTIFICATE_NPZ,
    certify,
    load_certificate,
    prediction_radii,
)
from koopman_uq.exceptions import ConfigError, ModelFileError
from koopman_uq.tubes.base import SOUND


@pytest.fixture(scope="module")
def setup():
    rng = np.random.default_rng(0)
    A = np.array([[0.9, 0.2], [-0.1, 0.85]])
    model = linear_state_model(A, np.array([[0.0], [1.0]]))
    u = rng.uniform(-1, 1, (12, 40, 1))
    data = data_from_residuals(model, rng.uniform(-1, 1, (12, 2)), u, rng.uniform(-0.01, 0.01, (12, 40, 2)))
    train, val = data.subset(slice(0, 8)), data.subset(slice(8, 12))
    return model, train, val


def test_certify_records_everything_and_survives_failing_methods(setup):
    model, train, val = setup
    calls = []
    cert = certify(model, train, validation=val, max_steps=60, progress=lambda *a: calls.append(a))
    assert cert.spectral_radius == pytest.approx(model.spectral_radius)
    assert cert.lipschitz["value"] == pytest.approx(1.0, rel=1e-9)  # identity decoder
    assert cert.r_max == pytest.approx(0.0, abs=1e-15) and cert.r_max_split == "train"
    assert cert.residual.split == "train" and cert.residual.check.split == "validation"
    assert cert.invariant.exists  # Schur-stable Phi with a small box
    assert {"paper-box", "paper-mrpi"} <= set(cert.methods)
    # every registered method is either fitted or recorded with its error
    from koopman_uq.tubes.base import TUBE_METHODS

    assert set(cert.methods) | set(cert.method_errors) == set(TUBE_METHODS)
    assert cert.default_method in cert.sound_methods()
    assert cert.method_info["paper-box"]["guarantee"] == SOUND
    assert calls[-1][0] == calls[-1][1]  # progress reached n_total
    ref = cert.reference["methods"][cert.default_method]
    assert ref["coverage"]["all_inside"]


def test_the_data_adapted_reach_tube_is_the_default(setup):
    model, train, val = setup
    cert = certify(model, train, validation=val, methods=["hull", "reach-kd"], max_steps=30)
    assert cert.default_method == "reach-kd"
    assert "k-d partition" in cert.method_info["reach-kd"]["assumption"]


def test_save_load_round_trip_and_prediction_radii(setup, tmp_path):
    model, train, val = setup
    cert = certify(model, train, validation=val, methods=["paper-box", "paper-mrpi"], max_steps=50)
    assert cert.default_method == "paper-box"
    assert prediction_radii(tmp_path, model, val.x[0, 0], val.u[0], None) == {}  # no certificate yet
    cert.save(tmp_path)
    doc = json.loads((tmp_path / CERTIFICATE_JSON).read_text())
    assert doc["invariant_set"]["exists"] and doc["residual_set"]["split"] == "train"
    assert "assumption" in doc["methods"]["paper-box"]["info"]
    loaded = load_certificate(tmp_path)
    x0, u = val.x[0, 0], val.u[0]
    roll = model.predict(x0, u)
    a = cert.radii(model, x0, u, roll)
    b = loaded.radii(model, x0, u, roll)
    for name in a:
        np.testing.assert_array_equal(a[name].radius, b[name].radius)
    np.testing.assert_array_equal(loaded.residual.half_widths, cert.residual.half_widths)
    np.testing.assert_array_equal(loaded.invariant.half_widths, cert.invariant.half_widths)
    out = prediction_radii(tmp_path, model, x0, u, roll)
    np.testing.assert_array_equal(out["radius"], a["paper-box"].radius)
    np.testing.assert_array_equal(prediction_radii(loaded, model, x0, u, roll)["radius"], out["radius"])
    assert "radius_calibrated" not in out
    est = prediction_radii(tmp_path, model, x0, u, roll, method="paper-mrpi")
    np.testing.assert_array_equal(est["radius"], a["paper-mrpi"].radius)
    with pytest.raises(ConfigError, match="not in the certificate"):
        prediction_radii(tmp_path, model, x0, u, roll, method="hull")
    other = linear_state_model(np.eye(2) * 0.5, np.ones((2, 1)))
    with pytest.raises(ModelFileError, match="different model"):
        prediction_radii(tmp_path, other, x0, u, roll)


def test_unstable_model_certifies_with_a_recorded_failure(setup):
    _, train, val = setup
    model = linear_state_model(np.array([[1.001, 0.0], [0.0, 0.5]]), np.array([[0.0], [1.0]]))
    cert = certify(model, train, validation=val, methods=["paper-box", "paper-mrpi"], max_steps=20)
    assert not cert.invariant.exists and cert.invariant.status == "not_schur_stable"
    assert "paper-mrpi" in cert.method_errors and "spectral radius" in cert.method_errors["paper-mrpi"]
    assert cert.default_method == "paper-box"


def test_certify_runs_a_small_model_on_one_blas_thread_and_a_wide_one_on_the_callers(setup, monkeypatch):
    """A model narrower than engine.SMALL_WIDTH: one BLAS thread in all of certify (a second only
    spin-waits beside a busy process; benchmarks/blas_threads.py), the caller's threads afterwards."""
    from threadpoolctl import threadpool_limits

    import koopman_uq.certify.certificate as certificate

    seen = []
    mrpi = certificate.outer_mrpi

    def recorded(*args, **kwargs):
        seen.append(blas_threads())
        return mrpi(*args, **kwargs)

    monkeypatch.setattr(certificate, "outer_mrpi", recorded)
    model, train, val = setup
    with threadpool_limits(limits=2, user_api="blas"):  # (OpenBLAS caps it at the cores it has)
        before = blas_threads()
        certify(model, train, validation=val, methods=["paper-box"], max_steps=20)
        after = blas_threads()
    assert seen == [{1}] and after == before
    seen.clear()  # a wide model (engine.threads_for gives every core): the caller's single thread stays
    monkeypatch.setattr(certificate, "threads_for", lambda width: 2)
    with threadpool_limits(limits=1, user_api="blas"):
        certify(model, train, validation=val, methods=["paper-box"], max_steps=20)
    assert seen == [{1}]
    seen.clear()
    with threadpool_limits(limits=2, user_api="blas"):
        certify(model, train, validation=val, methods=["paper-box"], max_steps=20)
    assert seen == [before]


def test_bad_requests_and_corrupt_files(setup, tmp_path):
    model, train, val = setup
    with pytest.raises(ConfigError, match="unknown tube method"):
        certify(model, train, methods=["nope"])
    with pytest.raises(ConfigError, match="default_method"):
        certify(model, train, methods=["paper-box"], default_method="paper-mrpi", max_steps=5)
    (tmp_path / CERTIFICATE_JSON).write_text("{not json")
    with pytest.raises(ModelFileError, match="corrupt"):
        load_certificate(tmp_path)
    cert = certify(model, train, methods=["paper-box"], max_steps=5)
    cert.save(tmp_path)
    (tmp_path / CERTIFICATE_NPZ).unlink()
    with pytest.raises(ModelFileError, match="missing"):
        load_certificate(tmp_path)


def test_cli_certify_writes_certificate_for_edmd(tmp_path):
    edmd = pytest.importorskip("koopman_uq.models.edmd")
    from koopman_uq.cli import main
    from koopman_uq.data import TrajectorySet

    rng = np.random.default_rng(1)
    x = np.empty((20, 31, 2))
    u = rng.uniform(-1, 1, (20, 30, 1))
    x[:, 0] = rng.uniform(-1, 1, (20, 2))
    for k in range(30):  # a mildly nonlinear system
        x[:, k + 1] = np.stack([x[:, k, 0] + 0.01 * x[:, k, 1],
                                x[:, k, 1] + 0.01 * (-x[:, k, 0] - 0.3 * x[:, k, 1] + u[:, k, 0]
                                                     - 0.2 * x[:, k, 0] ** 3)], axis=1)
    data = TrajectorySet(x, u, 0.01)
    data.save(tmp_path / "data.npz")
    train, _, _ = data.split((0.7, 0.2, 0.1), seed=3)
    model = edmd.EDMD(n_centers=10).fit(train)
    model.fit_info_["split"] = {"fractions": [0.7, 0.2, 0.1], "seed": 3}
    model.save(tmp_path / "m")
    code = main(["certify", "--model", str(tmp_path / "m"), "--data", str(tmp_path / "data.npz"),
                 "--method", "paper-box", "--method", "paper-mrpi", "--max-steps", "30", "--no-progress"])
    assert code == 0
    doc = json.loads((tmp_path / "m" / CERTIFICATE_JSON).read_text())
    assert doc["splits"]["train"] == train.n_trajectories
    assert doc["lipschitz"]["value"] == pytest.approx(np.linalg.norm(model.decoder_network().weights[0], 2),
                                                      rel=1e-6)
    assert main(["certify", "--model", str(tmp_path / "m"), "--data", str(tmp_path / "nope.npz")]) == 2
    model.fit_info_.pop("split")
    model.save(tmp_path / "nosplit")  # no recorded split: a named error, exit code 2
    assert main(["certify", "--model", str(tmp_path / "nosplit"), "--data", str(tmp_path / "data.npz"),
                 "--no-progress"]) == 2
    assert not (tmp_path / "nosplit" / CERTIFICATE_JSON).exists()


def test_prediction_radii_stop_the_sound_radius_after_a_failed_check_along_the_truth(setup, tmp_path):
    """predict --truth: where the true trajectory breaks the sound tube's assumption, the radius is
    not reported (inf) from the next step on; a clean truth keeps every radius."""
    model, train, val = setup
    cert = certify(model, train, validation=val, calibration=val, methods=["reach-kd"], max_steps=40)
    cert.save(tmp_path)
    x_true, u = val.x[0].copy(), val.u[0]
    roll = model.predict(x_true[0], u)
    clean = prediction_radii(tmp_path, model, x_true[0], u, roll, x_true=x_true)
    assert clean["check"].clean and clean["check"].first_failure is None
    plain = prediction_radii(tmp_path, model, x_true[0], u, roll)
    np.testing.assert_array_equal(clean["radius"], plain["radius"])
    k = 12
    assert np.isfinite(clean["radius"][k + 5])  # a radius to withdraw
    x_true[k + 1:] += 0.05  # a jump: the residual of step k is far outside every leaf's box
    bad = prediction_radii(tmp_path, model, x_true[0], u, roll, x_true=x_true)
    assert bad["check"].first_violation == k and bad["check"].first_failure == k
    np.testing.assert_array_equal(bad["radius"][: k + 1], clean["radius"][: k + 1])
    assert np.all(np.isinf(bad["radius"][k + 1:]))


def test_the_grid_tube_is_left_out_by_default_beyond_two_states_and_says_so():
    """Without a list of methods, `reach` (the grid, whose cost grows as (1/h)^n) is fitted on 2 states
    only: on 3 it is recorded as left out, with how to ask for it; asked for by name it is fitted."""
    from koopman_uq.certify.certificate import LEFT_OUT
    from koopman_uq.cli.certify import summary

    rng = np.random.default_rng(1)
    A = np.diag([0.9, 0.85, 0.8])
    model = linear_state_model(A, np.array([[0.0], [1.0], [0.5]]))
    u = rng.uniform(-1, 1, (40, 30, 1))
    data = data_from_residuals(model, rng.uniform(-1, 1, (40, 3)), u, rng.uniform(-0.01, 0.01, (40, 30, 3)))
    train, val = data.subset(slice(0, 30)), data.subset(slice(30, 40))
    cert = certify(model, train, validation=val, max_steps=20)
    assert "reach" not in cert.methods and cert.method_errors["reach"].startswith(LEFT_OUT)
    assert "--method reach" in cert.method_errors["reach"]
    assert "method left out        : reach" in summary(cert, "c.json")
    asked = certify(model, train, validation=val, methods=["reach"], max_steps=20)
    assert "reach" in asked.methods or not asked.method_errors["reach"].startswith(LEFT_OUT)
