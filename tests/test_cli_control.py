"""`koopman-uq control`: the run folder and one-line errors on bad input."""

import json

import numpy as np
import pytest
from test_cli import fails, run


@pytest.fixture(autouse=True)
def _one_blas_thread():
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1, user_api="blas"):
        yield


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("control")
    assert run("simulate", "--trajectories", 100, "--steps", 60, "--seed", 3, "--out", d / "data.npz")[0] == 0
    assert run("fit", "--data", d / "data.npz", "--model", "edmd", "--centers", 12, "--threads", 1,
               "--out", d / "model")[0] == 0
    assert run("fit", "--data", d / "data.npz", "--model", "edmd", "--centers", 12, "--threads", 1,
               "--out", d / "bare")[0] == 0
    rc, out, err = run("certify", "--model", d / "model", "--data", d / "data.npz",
                       "--method", "conformal-path", "--method", "hull", "--max-steps", 60, "--no-progress")
    assert rc == 0, err
    return d


def base(files, *extra):
    return ("control", "--model", files / "model", "--reference", "square:0.5,1", "--track", "x1",
            "--constraint", "x2>=-0.4", "--horizon", 10, "--episodes", 2, "--seconds", 0.6,
            "--no-progress", *extra)


def test_control_writes_a_complete_run_folder(files, tmp_path):
    out = tmp_path / "run"
    rc, text, err = run(*base(files, "--tube", "conformal-path", "--level", 0.8, "--tighten-steps", 5,
                              "--process-noise", 0.005, "--noise-states", "x2", "--compare-plain",
                              "--out", out))
    assert rc == 0, err
    assert "RMSE ratio" in text
    s = json.loads((out / "summary.json").read_text())
    for key in ("episodes", "episodes_violating", "steps_violating_fraction", "worst_violation", "rmse",
                "solve_time_median_ms", "solve_time_p99_ms", "infeasible_steps", "fallback_steps"):
        assert key in s and key in s["plain"]
    assert s["episodes"] == 2 and s["tighten_steps"] == 5 and "calibrated at level 0.8" in s["controller"]
    assert s["setting"]["disturbance"]["process_noise"] == [0.0, 0.005]
    assert {p.name for p in (out / "figures").iterdir()} == {
        "constraint_traces.png", "constraint_traces.pdf", "violations_vs_tightening.png",
        "violations_vs_tightening.pdf"}
    csv = (out / "episodes" / "tube" / "episode_0000.csv").read_text().splitlines()
    header = csv[0].split(",")
    assert header[:3] == ["t", "x1", "x2"] and "tightening_0" in header and "solve_time_ms" in header
    assert "status" in header and "reference_x1" in header and len(csv) == 1 + 61
    assert len(list((out / "episodes" / "plain").iterdir())) == 2
    assert json.loads((out / "manifest.json").read_text())["tool"] == "koopman-uq control"
    assert not list(tmp_path.glob("run.partial-*"))
    # rerun into the same folder replaces it; a folder of someone else's files is refused
    assert run(*base(files, "--out", out))[0] == 0
    assert "plain" not in json.loads((out / "summary.json").read_text())
    other = tmp_path / "mine"
    other.mkdir()
    (other / "notes.txt").write_text("keep")
    fails(*base(files, "--out", other), match="not a 'koopman-uq control' run folder")


def test_closed_loop_calibration_through_the_cli(files, tmp_path):
    rc, _, err = run(*base(files, "--tube", "conformal-path", "--level", 0.8, "--tighten-steps", 5,
                           "--calibrate-episodes", 5, "--out", tmp_path / "cal"))
    assert rc == 0, err
    s = json.loads((tmp_path / "cal" / "summary.json").read_text())
    assert s["calibration"]["episodes"] == 5 and np.isfinite(s["scale"]) and s["scale"] > 0
    assert "closed-loop calibration" in s["controller"]


def test_bad_input_gives_one_line_errors(files, tmp_path):
    out = tmp_path / "bad"
    fails(*base(files, "--constraint", "x3<=1", "--out", out), match="unknown state 'x3'")
    fails(*base(files, "--constraint", "x2>=1", "--constraint", "x2<=0", "--out", out), match="infeasible")
    ref = tmp_path / "short.csv"
    ref.write_text("x1\n" + "\n".join(["0.1"] * 20) + "\n")
    fails("control", "--model", files / "model", "--reference", ref, "--track", "x1", "--seconds", 0.6,
          "--out", out, match="rows")
    fails("control", "--model", files / "bare", "--reference", "square:0.5,1", "--track", "x1",
          "--constraint", "x2>=-0.4", "--tube", "conformal-path", "--out", out, match="certify")
    fails(*base(files, "--tube", "banana", "--out", out), match="not a tube method")
    fails(*base(files, "--tube", "reach", "--out", out), match="not in the certificate")
    fails(*base(files, "--track", "x9", "--out", out), match="--track")
    fails(*base(files, "--process-noise", "0.1,0.2,0.3", "--out", out), match="process-noise")
    fails(*base(files, "--x0-box", "1,2,3", "--out", out), match="x0-box")
    fails(*base(files, "--x0-box", "1:0", "--out", out), match="x0_box needs low < high")
    fails(*base(files, "--system", "nosuch", "--out", out), match="unknown system")
    assert not out.exists()
