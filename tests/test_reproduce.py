"""`koopman-uq reproduce --quick`: the real pipeline (no mocks) on reduced sizes, its run folder, its
determinism, failure recording, and the atomic completion of the run folder."""

import json
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from koopman_uq import engine
from koopman_uq.cli import main
from koopman_uq.exceptions import ConfigError
from koopman_uq.experiments import load_config, run_reproduction
from koopman_uq.experiments.pipeline import RUN_MARKER

TWO_CORES = engine.available_cores() >= 2


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    """The quick run on an embedded cluster of two workers (the default on two cores)."""
    out = tmp_path_factory.mktemp("quick") / "run"
    workers = ["--workers", "2"] if TWO_CORES else []
    rc = main(["reproduce", "--quick", "--out", str(out), "--no-progress", *workers])
    return out, rc


@pytest.fixture(scope="module")
def quick_serial(tmp_path_factory):
    """The quick run in this process."""
    out = tmp_path_factory.mktemp("quick1") / "run"
    rc = main(["reproduce", "--quick", "--out", str(out), "--no-progress", "--workers", "1"])
    return out, rc


def _results(folder):
    return json.loads((folder / "results.json").read_text())


def test_quick_run_writes_the_run_folder(quick_run):
    out, rc = quick_run
    for name in ("config.json", "manifest.json", "results.json", "report.md", "arrays.npz", "data.npz"):
        assert (out / name).is_file(), name
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["complete"] is True and manifest["tool"] == RUN_MARKER
    assert manifest["environment"]["versions"]["numpy"] == np.__version__
    assert "revision" in manifest["environment"]["git"]
    assert manifest["timings_s"]["data"] >= 0 and manifest["seeds"]["data"] == 0
    results = _results(out)
    failures = results["failures"]
    assert rc == (1 if failures else 0)
    assert not failures, failures  # every stage of the quick run must work
    assert set(results["models"]) == {"edmd-r2logr", "edmd-rlogr", "ae8-reconstruction", "ae8-koopman"}
    for name, m in results["models"].items():
        seed0 = m["seeds"]["0"]
        assert seed0["status"] == "ok", name
        assert len(seed0["metrics"]["3s"]["ME"]) == 2 and seed0["spectral_radius"] > 0
        assert (out / seed0["model_dir"] / "model.json").is_file()
        cert = m["certification"]["0"]
        assert cert["status"] == "ok", (name, cert.get("error"))
        assert cert["lipschitz"]["value"] >= cert["lipschitz"]["lower"] > 0
        assert cert["w_max"] > 0 and "invariant_exists" in cert
        assert (out / seed0["model_dir"] / "certificate.json").is_file()
        for method, tube in cert["methods"].items():
            assert len(tube["radius"]) == results["test"]["n_steps"] + 1, method
            assert 0.0 <= tube["coverage"]["fraction_inside"] <= 1.0
    # EDMD's decoder is linear: its certified constant is ||C||_2 exactly, no gap to the lower bound
    lip = results["models"]["edmd-r2logr"]["certification"]["0"]["lipschitz"]
    assert lip["value"] == pytest.approx(lip["lower"], rel=1e-6)
    # mean over seeds in the summary equals the mean of the per-seed numbers
    m = results["models"]["edmd-r2logr"]
    me = np.mean([s["metrics"]["3s"]["ME"] for s in m["seeds"].values()], axis=0)
    assert m["summary"]["3s"]["ME"]["mean"] == pytest.approx(me.tolist())
    for ext in ("png", "pdf"):
        for stem in ("predictions", "phase_plane_paper", "phase_plane_sound", "radius_vs_error"):
            assert (out / "figures" / f"{stem}.{ext}").stat().st_size > 0
    assert (out / "tables" / "table1_3s.md").is_file() and (out / "tables" / "table1_3s.tex").is_file()
    report = (out / "report.md").read_text()
    assert "## Verdict" in report and "0.350" in report
    assert not list(out.parent.glob("run.partial-*"))


@pytest.mark.skipif(not TWO_CORES, reason="needs two cores")
def test_results_do_not_depend_on_the_number_of_workers(quick_run, quick_serial):
    (two, rc2), (one, rc1) = quick_run, quick_serial
    assert rc1 == rc2 == 0
    assert (two / "results.json").read_bytes() == (one / "results.json").read_bytes()
    assert (two / "tables" / "table1_3s.md").read_bytes() == (one / "tables" / "table1_3s.md").read_bytes()
    m2, m1 = (json.loads((d / "manifest.json").read_text()) for d in (two, one))
    assert m2["engine"]["kind"] == "dask" and m2["engine"]["workers"] == 2
    assert m1["engine"]["kind"] == "in-process"
    assert set(m2["stage_totals_s"]) >= {"data", "fit", "certify", "evaluation", "figures"}


def _wait_for_port(port: int, proc, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        assert proc.poll() is None, "the dask process exited"
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.2)
    raise TimeoutError(f"nothing listens on 127.0.0.1:{port} after {timeout} s")


SUBSET = ("[quick.autoencoder]\nenabled = false\n[quick.evaluation]\nenabled = false\n"
          "[quick.edmd]\nkernels = ['rlogr']\nseeds = [0]\n")


def test_run_on_a_scheduler_started_by_hand(quick_serial, tmp_path):
    """`dask scheduler` and `dask worker` on the loopback, as a user starts them; a run on them (a
    subset of the quick configuration, for time) gives the in-process run's numbers for its model.
    The whole results.json across engines: `test_results_do_not_depend_on_the_number_of_workers`."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    dask = str(Path(sys.executable).with_name("dask"))
    address = f"tcp://127.0.0.1:{port}"
    procs = []
    try:
        quiet = {"stdout": subprocess.DEVNULL, "stderr": subprocess.DEVNULL}
        procs.append(subprocess.Popen([dask, "scheduler", "--host", "127.0.0.1", "--port", str(port),
                                       "--no-dashboard"], **quiet))
        _wait_for_port(port, procs[0], 60)
        procs.append(subprocess.Popen([dask, "worker", address, "--nthreads", "1", "--nworkers", "1",
                                       "--no-dashboard", "--host", "127.0.0.1"], **quiet))
        out = tmp_path / "run"
        cfg = _write(tmp_path, SUBSET)
        rc = main(["reproduce", "--quick", "--out", str(out), "--no-progress", "--config", str(cfg),
                   "--scheduler", address])
        assert rc == 0
        first, second = _results(quick_serial[0]), _results(out)
        assert set(second["models"]) == {"edmd-rlogr"}
        a, b = first["models"]["edmd-rlogr"], second["models"]["edmd-rlogr"]
        assert b["seeds"]["0"] == a["seeds"]["0"] and b["certification"] == a["certification"]
        assert second["data"] == first["data"] and second["test"] == first["test"]
        manifest = json.loads((out / "manifest.json").read_text())
        assert manifest["engine"]["scheduler"] == address
    finally:
        for p in reversed(procs):
            p.terminate()
        for p in reversed(procs):
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(timeout=10)


def test_unreachable_scheduler_is_a_one_line_error(tmp_path, capsys):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    rc = main(["reproduce", "--quick", "--out", str(tmp_path / "run"), "--no-progress",
               "--scheduler", f"tcp://127.0.0.1:{port}"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and f"tcp://127.0.0.1:{port}" in err and len(err.splitlines()) == 1
    assert not (tmp_path / "run").exists() and not list(tmp_path.glob("run.partial-*"))


def test_quick_run_has_the_noise_section(quick_run):
    out, _ = quick_run
    noise = _results(out)["noise"]
    assert noise["sigma"] == 0.02 and set(noise["fits"]) == {"lstsq", "tls", "fb"}
    assert noise["fits"]["lstsq"]["rmse_from_clean_x0"] > 0
    declared = noise["tubes"]["calibrated with the declared noise"]
    assert 0 <= declared["path_coverage"] <= 1 and "TRUE state" in declared["assumption"]
    assert "## Measurement noise (issue 11)" in (out / "report.md").read_text()


def test_same_config_same_numbers(quick_run, tmp_path):
    """A second run of a subset of the quick configuration reproduces the first run's numbers exactly."""
    out, _ = quick_run
    cfg = tmp_path / "subset.toml"
    cfg.write_text("[quick.autoencoder.koopman]\nenabled = false\n[quick.evaluation]\nenabled = false\n"
                   "[quick.edmd]\nkernels = ['rlogr']\nseeds = [0]\n[quick.autoencoder.reconstruction]\n"
                   "seeds = [0]\n")
    config = load_config(cfg, quick=True)
    again = run_reproduction(config, tmp_path / "again")
    first, second = _results(out), _results(again.path)
    assert set(second["models"]) == {"edmd-rlogr", "ae8-reconstruction"}
    # the same numbers for the same (model, seed): fit, metrics, spectral radius, and the whole
    # certification (Lipschitz SDP, W, invariant set, every tube's radius at every step, coverage)
    for name in ("edmd-rlogr", "ae8-reconstruction"):
        assert second["models"][name]["seeds"]["0"] == first["models"][name]["seeds"]["0"], name
        assert second["models"][name]["certification"] == first["models"][name]["certification"], name
    assert second["data"] == first["data"] and second["test"] == first["test"]
    with np.load(out / "arrays.npz") as a, np.load(again.path / "arrays.npz") as b:
        np.testing.assert_array_equal(a["pred/ae8-reconstruction/seed0"], b["pred/ae8-reconstruction/seed0"])


def _tiny_config(**certify):
    c = load_config(quick=True)
    c["autoencoder"]["enabled"] = False
    c["evaluation"]["enabled"] = False
    c["edmd"]["kernels"] = ["r2logr"]
    c["edmd"]["seeds"] = [0]
    c["certify"].update(certify)
    return c


def test_failing_stage_is_recorded_and_the_run_goes_on(tmp_path):
    out = tmp_path / "run"
    cfg = _write(tmp_path, "[quick.certify]\nmethods = ['no-such-method']\n[quick.autoencoder]\n"
                           "enabled = false\n[quick.edmd]\nseeds = [0]\n"
                           "[quick.evaluation]\nenabled = false\n")
    rc = main(["reproduce", "--quick", "--out", str(out), "--no-progress", "--config", str(cfg)])
    assert rc == 1  # some stage failed
    results = _results(out)
    stages = {f["stage"] for f in results["failures"]}
    assert stages == {"certify/edmd-r2logr/seed0", "certify/edmd-rlogr/seed0"}
    assert results["models"]["edmd-rlogr"]["seeds"]["0"]["status"] == "ok"  # the run went on
    cert = results["models"]["edmd-r2logr"]["certification"]["0"]
    assert cert["status"] == "failed" and "no-such-method" in cert["error"]
    report = (out / "report.md").read_text()
    assert "certify/edmd-r2logr/seed0" in report and "2 stage(s) failed" in report
    assert json.loads((out / "manifest.json").read_text())["complete"] is True


def _write(tmp_path, text):
    p = tmp_path / "c.toml"
    p.write_text(text)
    return p


@pytest.mark.parametrize("workers", [1, 2] if TWO_CORES else [1])
def test_interrupted_run_leaves_the_previous_run_intact(tmp_path, workers):
    out = tmp_path / "run"
    c = _tiny_config()
    c["certify"]["seeds"] = []  # nothing to certify: fast
    first = run_reproduction(c, out)
    before = (out / "results.json").read_bytes()

    def interrupt(n_done, n_total, message):
        if message.startswith("fit"):
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_reproduction(c, out, progress=interrupt, workers=workers)
    assert first.ok and (out / "results.json").read_bytes() == before
    assert json.loads((out / "manifest.json").read_text())["complete"] is True
    assert not list(tmp_path.glob("run.partial-*"))
    # a half-written folder of a killed run (its process is gone) is cleaned up by the next run
    stale = tmp_path / "run.partial-999999999"
    (stale / "models").mkdir(parents=True)
    run_reproduction(c, out)
    assert not stale.exists()


def test_refuses_to_replace_a_folder_that_is_not_a_run(tmp_path):
    keep = tmp_path / "mine"
    keep.mkdir()
    (keep / "thesis.tex").write_text("precious")
    with pytest.raises(ConfigError, match="not a koopman-uq run folder"):
        run_reproduction(_tiny_config(), keep)
    assert (keep / "thesis.tex").read_text() == "precious"
    assert main(["reproduce", "--quick", "--out", str(keep), "--no-progress"]) == 2


def test_a_lost_task_is_a_failed_stage_and_so_are_its_dependents(tmp_path, monkeypatch):
    from koopman_uq.experiments import pipeline

    def crash(*args, **kwargs):
        raise MemoryError("worker killed")

    monkeypatch.setattr(pipeline, "_certify_task", crash)
    c = _tiny_config()
    c["evaluation"].update(enabled=True, n_trajectories=2)
    result = run_reproduction(c, tmp_path / "run", workers=1)
    stages = {f["stage"]: f["error"] for f in result.failures}
    # the certificate's dependents: its evaluation (and the control page where the config has one)
    assert {"certify/edmd-r2logr/seed0", "evaluation/edmd-r2logr/seed0"} <= set(stages)
    assert set(stages) <= {"certify/edmd-r2logr/seed0", "evaluation/edmd-r2logr/seed0",
                           "control/edmd-r2logr/seed0"}
    assert all("task lost: MemoryError: worker killed" in e for e in stages.values())
    results = _results(result.path)
    assert results["models"]["edmd-r2logr"]["seeds"]["0"]["status"] == "ok"
    assert results["models"]["edmd-r2logr"]["certification"]["0"]["status"] == "failed"


def _config_section(config):
    return {"n_trajectories": config["data"]["n_trajectories"]}


def _model_section(config, spec, seed, model, cert):
    return {"kind": model.kind, "methods": sorted(cert.methods)}


def test_extra_sections_run_as_tasks_into_results(tmp_path, monkeypatch):
    from koopman_uq.experiments import pipeline

    monkeypatch.setattr(pipeline, "SECTIONS", [
        pipeline.Section("extra", _config_section),
        pipeline.Section("closed_loop", _model_section, model=True, select=lambda s: s.kind == "edmd"),
        pipeline.Section("off", _config_section, enabled=lambda c: False)])
    c = _tiny_config(methods=["hull"])
    result = run_reproduction(c, tmp_path / "run", workers=1)
    assert result.ok, result.failures
    results = _results(result.path)
    assert results["extra"] == {"n_trajectories": c["data"]["n_trajectories"]}
    assert results["closed_loop"] == {"model": "edmd-r2logr", "seed": 0, "kind": "edmd", "methods": ["hull"]}
    assert "off" not in results and "closed_loop/edmd-r2logr/seed0" in results["stages"]


def test_quick_run_has_the_closed_loop_page(quick_run):
    out, _ = quick_run
    rec = _results(out)["control"]
    assert rec["model"] == "edmd-r2logr" and rec["options"]["tube"] == "conformal-path"
    s = rec["summary"]
    assert s["episodes"] == 2 and s["plain"]["episodes"] == 2 and "rmse_ratio_vs_plain" in s
    assert "conformal-path tube (calibrated at level 0.95" in s["controller"]
    report = (out / "report.md").read_text()
    assert "## Closed loop: Koopman MPC with a tube-tightened constraint" in report


def test_reproduce_calibrates_with_the_function_certify_uses(quick_run):
    # `koopman-uq certify` without --calibration and `reproduce` draw calibration trajectories with one
    # function (certify/calibration.py): same system, seed, count and length give the same record
    from koopman_uq.certify.calibration import simulated_calibration
    from koopman_uq.systems import VanDerPol

    out, _ = quick_run
    results = _results(out)
    c = load_config(quick=True)
    expected = simulated_calibration(VanDerPol(input_sign=c["data"]["input_sign"]), c["test"]["n_steps"],
                                     seed=c["certify"]["calibration_seed"],
                                     n_trajectories=c["certify"]["calibration_trajectories"]).record
    assert results["calibration_data"] == expected
    model_dir = results["models"]["edmd-r2logr"]["seeds"]["0"]["model_dir"]
    cert = json.loads((out / model_dir / "certificate.json").read_text())
    assert cert["splits"]["calibration_data"] == expected


def test_failing_shared_tube_stage_is_recorded_and_every_model_computes_its_own(tmp_path, monkeypatch):
    """The model-free tubes' shared fit and reach sets are an optimisation: when that stage fails, the
    certificates and evaluations compute the same numbers themselves, and the failure is recorded."""
    from koopman_uq.experiments import stages as st

    c = _tiny_config(methods=["reach-kd", "hull"])
    c["evaluation"].update(enabled=True, n_trajectories=7)
    c["control"]["enabled"] = c["noise"]["enabled"] = False
    ref = run_reproduction(c, tmp_path / "ref", workers=1)
    assert ref.ok
    stages = _results(ref.path)["stages"]
    assert [k for k in stages if k.startswith(("model_free", "reach_sets"))] == [
        "model_free_tubes", "reach_sets/traj0-4", "reach_sets/traj5-6"]
    totals = json.loads((ref.path / "manifest.json").read_text())["stage_totals_s"]
    assert "model_free_tubes" not in totals and "reach_sets" not in totals  # in certify / evaluation

    def crash(*args, **kwargs):
        raise MemoryError("out of memory")

    monkeypatch.setattr(st, "model_free_stage", crash)
    lost = run_reproduction(c, tmp_path / "lost", workers=1)
    assert {f["stage"] for f in lost.failures} == {"model_free_tubes"}
    b = _results(lost.path)
    assert b["stages"]["reach_sets/traj0-4"]["status"] == "skipped"
    a = _results(ref.path)
    assert a["models"] == b["models"] and a["evaluation"] == b["evaluation"]
