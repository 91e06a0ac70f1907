import json
import sys
import types

import numpy as np
import pytest
from click.testing import CliRunner

from koopman_uq.certify.calibration import TUBE_SLOW_SHARE, TUBE_TRAJECTORIES
from koopman_uq.cli import main
from koopman_uq.data import TrajectorySet
from koopman_uq.models import load_model
from koopman_uq.systems import paper_dataset, paper_test, square_wave


@pytest.fixture(autouse=True)
def _one_blas_thread():
    # single-threaded BLAS: on a shared, busy machine multi-threaded BLAS spin-waits and runs
    # these small problems several times slower (results are the same up to rounding)
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1, user_api="blas"):
        yield


def run(*args):
    """Run `koopman-uq ARGS` through koopman_uq.cli.main; returns (exit code, stdout, stderr)."""
    with CliRunner().isolation() as streams:
        rc = main([str(a) for a in args])
    return rc, streams[0].getvalue().decode(), streams[1].getvalue().decode()


def fails(*args, match: str) -> str:
    rc, out, err = run(*args)
    assert rc != 0, (out, err)
    lines = err.strip().splitlines()
    assert len(lines) == 1, err  # a one-line message, no traceback
    assert match.lower() in lines[0].lower(), lines[0]
    return lines[0]


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("cli")
    assert run("simulate", "--system", "vanderpol", "--trajectories", 30, "--steps", 40, "--seed", 3,
               "--out", d / "data.npz")[0] == 0
    assert run("simulate", "--x0", "-0.1,-0.5", "--signal", "square", "--steps", 120,
               "--out", d / "traj.npz")[0] == 0
    rc, out, err = run("fit", "--data", d / "data.npz", "--model", "edmd", "--centers", 10, "--seed", 1,
                       "--split-seed", 2, "--threads", 1, "--out", d / "model")
    assert rc == 0, err
    assert out.count("\n") == 1 and "fitted edmd" in out and "N = 12" in out
    return d


def test_simulate_writes_the_paper_data(files):
    data = TrajectorySet.load(files / "data.npz")
    np.testing.assert_array_equal(data.x, paper_dataset(seed=3, n_trajectories=30, n_steps=40).x)
    truth = TrajectorySet.load(files / "traj.npz")
    np.testing.assert_array_equal(truth.x, paper_test(n_steps=120).x)
    assert truth.state_names == ("x1", "x2") and truth.input_names == ("u",)


def test_simulate_variants(tmp_path):
    assert run("simulate", "--x0", "0.2,0.1", "--signal", "square-period", "--steps", 30,
               "--input-sign", 1, "--out", tmp_path / "p.npz")[0] == 0
    p = TrajectorySet.load(tmp_path / "p.npz")
    np.testing.assert_array_equal(p.u[0], square_wave(30, kind="period"))
    assert run("simulate", "--trajectories", 4, "--steps", 5, "--signal", "square",
               "--out", tmp_path / "s.npz")[0] == 0
    s = TrajectorySet.load(tmp_path / "s.npz")
    assert s.x.shape == (4, 6, 2) and np.all(s.u == square_wave(5)[None])


def test_fit_records_the_split_and_model(files):
    model = load_model(files / "model")
    assert model.fit_info_["split"] == {"fractions": [0.7, 0.2, 0.1], "seed": 2}
    meta = json.loads((files / "model" / "model.json").read_text())
    assert meta["fit_info"]["split"]["seed"] == 2 and meta["hyperparameters"]["random_state"] == 1
    assert meta["hyperparameters"]["n_threads"] == 1
    train = TrajectorySet.load(files / "data.npz").split((0.7, 0.2, 0.1), seed=2)[0]
    assert model.fit_info_["n_pairs"] == train.n_pairs


def _read_csv(path):
    lines = path.read_text().strip().splitlines()
    return lines[0].split(","), [line.split(",") for line in lines[1:]]


def test_predict_csv_without_certificate(files, tmp_path):
    rc, out, err = run("predict", "--model", files / "model", "--x0", "-0.1,-0.5", "--signal", "square",
                       "--steps", 100, "--truth", files / "traj.npz", "--out", tmp_path / "p.csv")
    assert rc == 0, (out, err)
    header, rows = _read_csv(tmp_path / "p.csv")
    assert header == ["t", "x1", "x2", "radius", "x1_true", "x2_true", "inside"]
    assert len(rows) == 101
    model = load_model(files / "model")
    ref = model.predict(np.array([-0.1, -0.5]), square_wave(100))
    got = np.array([[float(r[0]), float(r[1]), float(r[2])] for r in rows])
    np.testing.assert_array_equal(got[:, 0], ref.t)
    np.testing.assert_array_equal(got[:, 1:], ref.x)  # repr round-trips exactly
    assert all(r[3] == "" and r[6] == "" for r in rows)  # no certificate: no radius, no verdict
    np.testing.assert_array_equal(np.array([[float(r[4]), float(r[5])] for r in rows]),
                                  TrajectorySet.load(files / "traj.npz").x[0, :101])
    # the same prediction from an inputs CSV (with a header row), and from the truth's own inputs
    (tmp_path / "u.csv").write_text("u\n" + "\n".join(repr(float(v)) for v in square_wave(100)[:, 0]) + "\n")
    assert run("predict", "--model", files / "model", "--x0", "-0.1,-0.5", "--inputs", tmp_path / "u.csv",
               "--out", tmp_path / "q.csv")[0] == 0
    assert [r[:3] for r in _read_csv(tmp_path / "q.csv")[1]] == [r[:3] for r in rows]
    assert run("predict", "--model", files / "model", "--truth", files / "traj.npz", "--steps", 100,
               "--out", tmp_path / "r.csv")[0] == 0
    assert (tmp_path / "r.csv").read_text() == (tmp_path / "p.csv").read_text()


def test_predict_uses_prediction_radii_when_a_certificate_exists(files, tmp_path, monkeypatch):
    import shutil

    mdir = tmp_path / "m"
    shutil.copytree(files / "model", mdir)
    (mdir / "certificate.json").write_text("{}")
    calls = {}

    def fake_radii(model_dir, model, x0, u, rollout, method=None, level=0.95, x0_set=None, x_true=None):
        calls.update(method=method, level=level, T=u.shape[0])
        T1 = u.shape[0] + 1
        err = np.linalg.norm(paper_test(n_steps=120).x[0, :T1] - rollout.x, axis=-1)
        r = err + np.where(np.arange(T1) % 2 == 0, 1e-3, -1e-3)  # inside at even, outside at odd steps
        r[-1] = np.inf
        return {"radius": r, "radius_calibrated": np.full(T1, 10.0)}

    fake = types.ModuleType("koopman_uq.certify.certificate")
    fake.prediction_radii = fake_radii
    monkeypatch.setitem(sys.modules, "koopman_uq.certify.certificate", fake)
    rc, out, err = run("predict", "--model", mdir, "--truth", files / "traj.npz", "--steps", 10,
                       "--method", "hull", "--level", 0.9, "--out", tmp_path / "p.csv")
    assert rc == 0, err
    assert calls == {"method": "hull", "level": 0.9, "T": 10}
    header, rows = _read_csv(tmp_path / "p.csv")
    assert header == ["t", "x1", "x2", "radius", "radius_calibrated", "x1_true", "x2_true", "inside",
                      "inside_calibrated"]
    assert [r[7] for r in rows] == ["true", "false"] * 5 + [""]
    assert rows[-1][3] == "" and rows[0][3] != ""
    assert all(r[4] == "10.0" and r[8] == "true" for r in rows)
    assert "inside the radius at 5/10 steps" in out


def test_fit_replaces_a_model_folder_and_its_stale_certificate(files, tmp_path):
    import shutil

    mdir = tmp_path / "m"
    shutil.copytree(files / "model", mdir)
    (mdir / "certificate.json").write_text("{}")
    assert run("fit", "--data", files / "data.npz", "--model", "edmd", "--centers", 8,
               "--out", mdir)[0] == 0
    assert not (mdir / "certificate.json").exists() and load_model(mdir).n_lifted_ == 10
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temporary folders left
    (tmp_path / "user").mkdir()
    (tmp_path / "user" / "notes.txt").write_text("keep me")
    fails("fit", "--data", files / "data.npz", "--model", "edmd", "--out", tmp_path / "user",
          match="not a model folder")
    assert (tmp_path / "user" / "notes.txt").read_text() == "keep me"


def _npz(path, **arrays):
    with open(path, "wb") as fh:
        np.savez(fh, **arrays)
    return path


def test_bad_data_files_give_one_line_errors(files, tmp_path):
    x = np.zeros((3, 11, 2))
    u = np.zeros((3, 10, 1))
    nan_x = x.copy()
    nan_x[1, 4, 0] = np.nan
    cases = {
        "nan": (_npz(tmp_path / "nan.npz", x=nan_x, u=u, dt=0.01), "NaN"),
        "inf": (_npz(tmp_path / "inf.npz", x=x, u=np.full_like(u, np.inf), dt=0.01), "NaN or Inf"),
        "rank": (_npz(tmp_path / "rank.npz", x=x[0], u=u, dt=0.01), "rank"),
        "length": (_npz(tmp_path / "len.npz", x=x, u=u[:, :7], dt=0.01), "steps"),
        "dt": (_npz(tmp_path / "dt.npz", x=x, u=u, dt=-1.0), "dt"),
        "missing key": (_npz(tmp_path / "key.npz", x=x, dt=0.01), "lacks"),
        "few": (_npz(tmp_path / "few.npz", x=np.zeros((10, 6, 2)), u=np.zeros((10, 5, 1)), dt=0.01),
                "fewer"),  # 7 training trajectories x 5 steps = 35 pairs < 103 features
    }
    (tmp_path / "garbage.npz").write_bytes(b"not a zip file")
    cases["corrupt"] = (tmp_path / "garbage.npz", "not a readable")
    cases["absent"] = (tmp_path / "absent.npz", "does not exist")
    for name, (path, match) in cases.items():
        out = tmp_path / f"model-{name}"
        fails("fit", "--data", path, "--model", "edmd", "--out", out, match=match)
        assert not out.exists(), name  # nothing half-written


def test_bad_options_and_model_folders(files, tmp_path):
    out = tmp_path / "x"
    fails("simulate", "--system", "rossler", "--out", out, match="rossler")
    fails("fit", "--data", files / "data.npz", "--model", "gp", "--out", out, match="gp")
    fails("fit", "--data", files / "data.npz", "--model", "edmd", "--kernel", "gauss", "--out", out,
          match="gauss")
    fails("fit", "--data", files / "data.npz", "--model", "edmd", "--hidden", 3, "--out", out,
          match="--hidden")
    fails("predict", "--model", files / "model", "--bogus", 1, "--out", out, match="bogus")
    fails("predict", "--model", tmp_path / "none", "--x0", "0,0", "--signal", "square", "--steps", 5,
          "--out", out, match="not found")
    fails("predict", "--model", files / "model", "--x0", "1,2,3", "--signal", "square", "--steps", 5,
          "--out", out, match="needs 2")
    fails("predict", "--model", files / "model", "--x0", "a,b", "--signal", "square", "--steps", 5,
          "--out", out, match="numbers")
    fails("predict", "--model", files / "model", "--x0", "0,0", "--signal", "square", "--out", out,
          match="--steps")
    fails("predict", "--model", files / "model", "--x0", "0,0", "--steps", 5, "--out", out,
          match="inputs")
    fails("predict", "--model", files / "model", "--x0", "0,0", "--signal", "square", "--steps", 5,
          "--method", "hull", "--out", out, match="certify")
    (tmp_path / "u.csv").write_text("1\n2\n3\n")
    fails("predict", "--model", files / "model", "--x0", "0,0", "--inputs", tmp_path / "u.csv",
          "--steps", 5, "--out", out, match="rows")
    (tmp_path / "u2.csv").write_text("1,2\n3,4\n")
    fails("predict", "--model", files / "model", "--x0", "0,0", "--inputs", tmp_path / "u2.csv",
          "--out", out, match="columns")
    (tmp_path / "u3.csv").write_text("1\nnan\n")
    fails("predict", "--model", files / "model", "--x0", "0,0", "--inputs", tmp_path / "u3.csv",
          "--out", out, match="NaN")
    fails("predict", "--model", files / "model", "--x0", "0,0", "--inputs", tmp_path / "nofile.csv",
          "--out", out, match="does not exist")
    fails("predict", "--model", files / "model", "--x0", "0.3,0", "--signal", "square", "--steps", 5,
          "--truth", files / "traj.npz", "--out", out, match="first state")
    fails("predict", "--model", files / "model", "--signal", "square", "--steps", 500,
          "--truth", files / "traj.npz", "--out", out, match="fewer")
    fails("predict", "--model", files / "model", "--signal", "square", "--steps", 5,
          "--truth", files / "data.npz", "--out", out, match="trajectories")
    assert not out.exists()
    import shutil

    shutil.copytree(files / "model", tmp_path / "broken")
    (tmp_path / "broken" / "model.json").write_text("{corrupt")
    fails("predict", "--model", tmp_path / "broken", "--x0", "0,0", "--signal", "square", "--steps", 5,
          "--out", out, match="corrupt")
    (tmp_path / "broken" / "model.json").write_text((files / "model" / "model.json").read_text())
    (tmp_path / "broken" / "edmd.npz").write_bytes(b"xx")
    fails("predict", "--model", tmp_path / "broken", "--x0", "0,0", "--signal", "square", "--steps", 5,
          "--out", out, match="readable")
    assert not out.exists()


def test_predict_from_an_initial_box_bounds_every_truth_in_it(files, tmp_path):
    """certify (hull, conformal), then predict --x0-bound: the sound radius grows to cover truths that
    start anywhere in the box; the calibrated radius is left out, and stderr says both."""
    import shutil

    mdir = tmp_path / "m"
    shutil.copytree(files / "model", mdir)
    rc, out, err = run("certify", "--model", mdir, "--data", files / "data.npz", "--method", "hull",
                       "--method", "conformal-step", "--max-steps", 60)
    assert rc == 0, err
    rc, out, err = run("predict", "--model", mdir, "--x0", "-0.1,-0.5", "--signal", "square", "--steps", 50,
                       "--out", tmp_path / "point.csv")
    assert rc == 0, err
    rc, out, err = run("predict", "--model", mdir, "--x0", "-0.1,-0.5", "--signal", "square", "--steps", 50,
                       "--x0-bound", "0.02,0.01", "--out", tmp_path / "box.csv")
    assert rc == 0, err
    assert "every true initial state in the box" in err and "no radius_calibrated" in err
    hp, point = _read_csv(tmp_path / "point.csv")
    hb, box = _read_csv(tmp_path / "box.csv")
    assert "radius_calibrated" in hp and "radius_calibrated" not in hb
    r_point = np.array([float(r[3]) for r in point])
    r_box = np.array([float(r[3]) for r in box])
    assert np.all(r_box >= r_point) and r_box[0] >= np.hypot(0.02, 0.01) * 0.999
    # a truth from a corner of the box is inside the box radius at every step
    assert run("simulate", "--x0", "-0.08,-0.49", "--signal", "square", "--steps", 50,
               "--out", tmp_path / "corner.npz")[0] == 0
    rc, out, err = run("predict", "--model", mdir, "--x0", "-0.1,-0.5", "--truth", tmp_path / "corner.npz",
                       "--x0-bound", "0.02,0.01", "--out", tmp_path / "corner.csv")
    assert rc == 0, err
    header, rows = _read_csv(tmp_path / "corner.csv")
    assert all(r[header.index("inside")] == "true" for r in rows)
    out_csv = tmp_path / "bad.csv"
    common = ("predict", "--model", mdir, "--x0", "-0.1,-0.5", "--signal", "square", "--steps", 5)
    fails(*common, "--x0-bound", "-0.1", "--out", out_csv, match="--x0-bound '-0.1': half-widths must be")
    fails(*common, "--x0-bound", "0.1,0.1,0.1", "--out", out_csv, match="has 3 entries")
    fails(*common, "--x0-bound", "wide", "--out", out_csv, match="not a comma-separated list of numbers")
    fails(*common, "--x0-bound", "0.1", "--method", "conformal-step", "--out", out_csv,
          match="does not take an initial set")
    fails("predict", "--model", mdir, "--x0", "-0.1,-0.5", "--truth", tmp_path / "corner.npz",
          "--x0-bound", "0.001", "--out", out_csv, match="outside the box")
    assert not out_csv.exists()


def test_fit_autoencoder_through_the_cli(files, tmp_path):
    pytest.importorskip("koopman_uq.models.autoencoder")
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as the BLAS fixture: a busy shared machine makes torch threads spin
    try:
        rc, out, err = run("fit", "--data", files / "data.npz", "--model", "autoencoder", "--hidden", 4,
                           "--max-iter", 3, "--no-progress", "--out", tmp_path / "ae")
    finally:
        torch.set_num_threads(threads)
    assert rc == 0, err
    model = load_model(tmp_path / "ae")
    assert model.kind == "autoencoder" and model.n_lifted_ == 4
    assert model.fit_info_["split"]["seed"] == 0
    fails("fit", "--data", files / "data.npz", "--model", "autoencoder", "--kernel", "rlogr",
          "--out", tmp_path / "ae2", match="--kernel")


def test_predict_truth_says_where_the_sound_assumption_fails(files, tmp_path, monkeypatch):
    """A failed check along --truth is reported on stderr, with the step the radius stops at."""
    import shutil

    from koopman_uq.tubes._common import AssumptionCheck

    mdir = tmp_path / "m"
    shutil.copytree(files / "model", mdir)
    (mdir / "certificate.json").write_text("{}")

    def fake_radii(model_dir, model, x0, u, rollout, method=None, level=0.95, x0_set=None, x_true=None):
        assert x_true is not None and x_true.shape[0] == u.shape[0] + 1
        r = np.full(u.shape[0] + 1, 5.0)
        r[4:] = np.inf
        return {"radius": r, "check": AssumptionCheck("reach-kd", 10, 1, 3, 0, True, "exact")}

    fake = types.ModuleType("koopman_uq.certify.certificate")
    fake.prediction_radii = fake_radii
    monkeypatch.setitem(sys.modules, "koopman_uq.certify.certificate", fake)
    rc, out, err = run("predict", "--model", mdir, "--truth", files / "traj.npz", "--steps", 10,
                       "--out", tmp_path / "p.csv")
    assert rc == 0, err
    assert "assumption fails along --truth at step 3" in err and "not certified from step 4 on" in err
    header, rows = _read_csv(tmp_path / "p.csv")
    assert [r[3] == "" for r in rows] == [False] * 4 + [True] * 7


def test_certify_passes_method_options_and_refuses_bad_ones(files, tmp_path):
    """--option METHOD.NAME=VALUE reaches the method's constructor and is recorded; an unknown method
    or option, a malformed item or an option value the method rejects is a one-line error that leaves
    the previous certificate as it was."""
    import json
    import shutil

    mdir = tmp_path / "m"
    shutil.copytree(files / "model", mdir)
    common = ("certify", "--model", mdir, "--data", files / "data.npz", "--method", "reach-kd",
              "--max-steps", 30, "--calibration-trajectories", 60, "--no-progress")
    rc, out, err = run(*common, "--option", "reach-kd.axis_margins=true", "--option", "reach-kd.safety=3")
    assert rc == 0, err
    assert "reach-kd               : options axis_margins=True, safety=3" in out
    doc = json.loads((mdir / "certificate.json").read_text())
    entry = doc["methods"]["reach-kd"]
    assert entry["info"]["options"] == {"axis_margins": True, "safety": 3}
    assert entry["state"]["axis_margins"] is True and entry["state"]["safety"] == 3
    # the simulated tube data join the leaf fits, and the certificate says how many
    tube = doc["splits"]["calibration_data"]["tube_data"]
    assert tube["n_trajectories"] == TUBE_TRAJECTORIES + round(TUBE_SLOW_SHARE * TUBE_TRAJECTORIES)
    assert tube["n_slow"] == round(TUBE_SLOW_SHARE * TUBE_TRAJECTORIES) and "slow square waves" in out
    assert entry["info"]["tube_pairs"] > 0 and "pairs of the tube data" in out
    before = (mdir / "certificate.json").read_bytes()
    fails(*common, "--option", "reach-kd.nope=1", match="tube method 'reach-kd' has no option 'nope'")
    fails(*common, "--option", "hull.order=1", match="options for tube method 'hull', which is not fitted")
    fails(*common, "--option", "axis_margins=true", match="expected METHOD.NAME=VALUE")
    fails(*common, "--option", "reach-kd.rebox_every=0", match="failed with the given options")
    # a certified quantity (here the hull tube's Lipschitz constant) is never an option
    fails("certify", "--model", mdir, "--data", files / "data.npz", "--method", "hull", "--option",
          "hull.lipschitz=0.001", match="'lipschitz' of tube method 'hull' is set by the certificate")
    assert (mdir / "certificate.json").read_bytes() == before
