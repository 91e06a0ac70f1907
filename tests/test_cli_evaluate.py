"""`koopman-uq evaluate` and `certify --noise-std/--noise-bound` through the command line."""

import json

import pytest
from test_cli import fails, run

from koopman_uq.data import TrajectorySet

KEYS = {"path_coverage", "step_coverage_min", "median_ratio", "max_ratio", "horizon_median_s",
        "horizon_min_s", "check_violations", "n_trajectories", "n_steps"}


@pytest.fixture(autouse=True)
def _one_blas_thread():
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1, user_api="blas"):
        yield


@pytest.fixture(scope="module")
def noisy(tmp_path_factory):
    """Noisy Van der Pol data (200 x 60, sigma 0.02), a fitted EDMD certified with --noise-std, and
    40 fresh noisy test trajectories (with x_true) plus their clean states as a separate truth file.
    Calibrated on the data's held-out trajectories (noisy, with x_true), not on simulated ones: fast."""
    d = tmp_path_factory.mktemp("noisy")
    common = ("--steps", 60, "--noise-std", 0.02)
    assert run("simulate", "--trajectories", 200, "--seed", 0, *common, "--out", d / "data.npz")[0] == 0
    assert run("simulate", "--trajectories", 40, "--seed", 5, *common, "--out", d / "test.npz")[0] == 0
    assert run("fit", "--data", d / "data.npz", "--model", "edmd", "--centers", 20, "--out", d / "m")[0] == 0
    rc, out, err = run("certify", "--model", d / "m", "--data", d / "data.npz", "--noise-std", 0.02,
                       "--method", "conformal-path", "--method", "conformal-step", "--method", "hull",
                       "--calibration-source", "heldout", "--confidence", 0, "--no-progress")
    assert rc == 0, err  # 30 scored trajectories: the marginal rank (confidence 0.9 at 95% needs >= 45)
    assert "Gaussian measurement noise" in out
    test = TrajectorySet.load(d / "test.npz")
    TrajectorySet(test.x_true, test.u, test.dt).save(d / "truth.npz")
    TrajectorySet(test.x, test.u, test.dt).save(d / "measured.npz")  # no x_true inside
    return d


def test_evaluate_writes_the_documented_json(noisy):
    rc, out, err = run("evaluate", "--model", noisy / "m", "--data", noisy / "test.npz", "--out",
                       noisy / "eval.json", "--no-progress")
    assert rc == 0, err
    doc = json.loads((noisy / "eval.json").read_text())
    assert set(doc["methods"]) == {"conformal-path", "conformal-step", "hull"}
    for m in doc["methods"].values():
        assert KEYS <= set(m)
        assert m["n_trajectories"] == 40 and m["n_steps"] == 60
    assert doc["truth"] == "x_true" and doc["declared_noise"]["kind"] == "gaussian"
    assert doc["data_noise"]["scale"] == [0.02, 0.02]
    path = doc["methods"]["conformal-path"]
    assert "TRUE state" in path["assumption"] and path["level"] == 0.95
    assert 0 <= path["path_coverage"] <= 1 and path["median_ratio"] > 1
    assert "conformal-path" in out and "path cov" in out
    # a separate truth file gives the same numbers as the x_true inside the data
    rc, _, err = run("evaluate", "--model", noisy / "m", "--data", noisy / "measured.npz", "--truth",
                     noisy / "truth.npz", "--methods", "conformal-path,hull", "--out", noisy / "e2.json",
                     "--no-progress")
    assert rc == 0, err
    doc2 = json.loads((noisy / "e2.json").read_text())
    assert doc2["truth"] == "truth file" and set(doc2["methods"]) == {"conformal-path", "hull"}
    for name in doc2["methods"]:
        for key in KEYS:
            assert doc2["methods"][name][key] == doc["methods"][name][key]
    # without any truth the data themselves are the truth
    rc, _, _ = run("evaluate", "--model", noisy / "m", "--data", noisy / "measured.npz", "--methods",
                   "conformal-path", "--out", noisy / "e3.json", "--no-progress")
    assert rc == 0 and json.loads((noisy / "e3.json").read_text())["truth"] == "data"


def test_evaluate_from_an_initial_box_of_true_states(noisy, tmp_path):
    rc, out, err = run("evaluate", "--model", noisy / "m", "--data", noisy / "test.npz", "--x0-bound",
                       0.02, "--methods", "hull", "--methods", "conformal-path", "--out", tmp_path / "e.json",
                       "--no-progress")
    assert rc == 0, err
    doc = json.loads((tmp_path / "e.json").read_text())
    assert doc["x0_bound"] == [0.02, 0.02]
    # a Gaussian-calibrated tube cannot take a box: an error row, not a crash
    assert "sound method" in doc["methods"]["conformal-path"]["error"]
    hull = doc["methods"]["hull"]
    assert hull["guarantee"] == "sound" and hull["error"] is None


def test_certify_and_evaluate_bad_input(noisy, tmp_path):
    m, data, out = noisy / "m", noisy / "test.npz", tmp_path / "e.json"
    fails("certify", "--model", m, "--data", noisy / "data.npz", "--noise-std", -0.1, match="noise_std")
    fails("certify", "--model", m, "--data", noisy / "data.npz", "--noise-bound", "0.1,0.1,0.1",
          match="3 entries for 2 states")
    fails("certify", "--model", m, "--data", noisy / "data.npz", "--noise-std", 0.1, "--noise-bound", 0.1,
          match="not both")
    fails("evaluate", "--model", m, "--data", data, "--methods", "nope", "--out", out, match="nope")
    fails("evaluate", "--model", m, "--data", data, "--x0-bound", -0.02, "--out", out, match="x0-bound")
    fails("evaluate", "--model", m, "--data", data, "--x0-bound", "0.1,0.1,0.1", "--out", out,
          match="3 entries")
    fails("evaluate", "--model", m, "--data", data, "--level", 1.5, "--out", out, match="level")
    short = TrajectorySet.load(noisy / "truth.npz").subset(slice(0, 10))
    short.save(tmp_path / "short.npz")
    fails("evaluate", "--model", m, "--data", data, "--truth", tmp_path / "short.npz", "--out", out,
          match="shape")
    assert not out.exists()


def test_certify_bound_labels_and_record(noisy, tmp_path):
    import shutil

    m = tmp_path / "m"
    shutil.copytree(noisy / "m", m)
    rc, out, err = run("certify", "--model", m, "--data", noisy / "data.npz", "--noise-bound", "0.02,0.03",
                       "--method", "conformal-path", "--calibration-source", "heldout", "--no-progress")
    assert rc == 0, err
    cert = json.loads((m / "certificate.json").read_text())
    assert cert["noise"]["kind"] == "uniform" and cert["noise"]["scale"] == [0.02, 0.03]
    assert "uniform measurement noise" in cert["guarantees"]["conformal-path"]
    assert "TRUE state" in cert["guarantees"]["conformal-path"]
