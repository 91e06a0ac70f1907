"""Tables, figures and report.md rendered from a run folder we construct by hand."""

import json
import re

import numpy as np
import pytest

from koopman_uq.experiments.pipeline import jsonable, trajectory_metrics, tube_summary
from koopman_uq.experiments.reference import PAPER_TABLE_I
from koopman_uq.io import write_json
from koopman_uq.report import (
    certification_table,
    evaluation_table,
    plot_phase_plane,
    render_report,
    table_one,
    verdict,
    write_figures,
    write_report,
    write_tables,
)
from koopman_uq.tubes.base import CALIBRATED, SOUND, TubeRadius

DT = 0.01
T = 300


def _tube(name, radius, guarantee=SOUND, level=None):
    return TubeRadius(radius=np.asarray(radius, dtype=float), method=name, guarantee=guarantee,
                      assumption=f"assumption of {name}", level=level)


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    """A run folder of two certified models and one whose fit failed.

    Truth: the unit circle. Model A predicts it with a constant offset 0.05 (error 0.05); model B drifts
    along x1 (error 0.001 k). Tubes: A's hull 0.1 (always inside), B's hull 0.25 (B leaves it at step
    251 = 2.51 s), paper-box astronomically large or infinite, a calibrated tube.
    """
    d = tmp_path_factory.mktemp("run")
    k = np.arange(T + 1)
    t = k * DT
    x = np.stack([np.cos(t), np.sin(t)], axis=-1)
    xa = x + np.array([0.03, 0.04])
    xb = x + np.stack([0.001 * k, np.zeros_like(t)], axis=-1)
    times = [0.2, 0.5, 1.0, 2.1, 3.0]
    paper_a = 10.0 ** (k / 30.0)  # passes 1e8 at 2.4 s
    paper_b = np.where(t < 1.0, 10.0 ** (k / 10.0), np.inf)
    models = {}
    for name, label, group, xh, hull, paper in (
            ("edmd-r2logr", "EDMD r^2 log r", "edmd", xa, 0.1, paper_a),
            ("ae8-reconstruction", "AE n1=8 (paper training)", "reconstruction", xb, 0.25, paper_b)):
        err = np.linalg.norm(x - xh, axis=-1)
        methods = {"hull": _tube("hull", np.full(T + 1, hull)), "paper-box": _tube("paper-box", paper),
                   "conformal-path": _tube("conformal-path", np.full(T + 1, 0.2), CALIBRATED, 0.95)}
        metrics = {s: trajectory_metrics(x, xh + 0.001 * s, DT, [3.0, 1.0]) for s in (0, 1)}
        models[name] = {
            "kind": "edmd" if group == "edmd" else "autoencoder", "label": label, "group": group,
            "params": {}, "paper_row": "EDMD" if group == "edmd" else None,
            "seeds": {str(s): {"status": "ok", "metrics": metrics[s], "spectral_radius": 1.0001}
                      for s in (0, 1)},
            "summary": {"n_seeds": 2, "n_failed": 0, **{
                h: {m: {"mean": np.mean([metrics[s][h][m] for s in (0, 1)], axis=0).tolist(),
                        "std": np.std([metrics[s][h][m] for s in (0, 1)], axis=0, ddof=1).tolist()}
                    for m in ("ME", "MSE")} for h in ("3s", "1s")}},
            "certification": {"0": {
                "seed": 0, "status": "ok", "lipschitz": {"value": 2.5, "lower": 2.0, "trivial": 3.0},
                "r_max": 0.01, "w_max": 0.02, "spectral_radius": 1.0001, "invariant_exists": False,
                "invariant_alpha": 1.3, "invariant_s": None, "default_method": "hull", "warnings": [],
                "error_norm": err,
                "methods": {m: tube_summary(tr, err, DT, times, x, xh) for m, tr in methods.items()}}},
        }
        np.save(d / f"{name}.npy", xh)
    models["ae20-koopman"] = {
        "kind": "autoencoder", "label": "AE n1=20 (prediction-trained)", "group": "koopman", "params": {},
        "paper_row": None, "seeds": {"0": {"status": "failed", "error": "RuntimeError: boom"}},
        "summary": {"n_seeds": 0, "n_failed": 1}, "certification": {}}
    results = {
        "schema": 1, "config_name": "unit", "paper": PAPER_TABLE_I,
        "data": {"source": "test", "seed": 0, "n_trajectories": 10, "n_steps": 5, "dt": DT, "n_pairs": 50,
                 "input_sign": -1.0, "file": "data.npz", "state_names": ["x1", "x2"],
                 "split": {"fractions": [0.7, 0.2, 0.1], "seed": 0, "n_trajectories": [7, 2, 1]}},
        "test": {"x0": [1.0, 0.0], "signal": "korda", "n_steps": T, "dt": DT, "horizons_s": [3.0, 1.0],
                 "set_times_s": [0.5, 1.0, 2.1, 2.9], "report_times_s": times},
        "models": models,
        "evaluation_data": {"n_trajectories": 4},
        "evaluation": {"edmd-r2logr": {"0": {"status": "ok", "table": {"rows": [
            {"method": "hull", "guarantee": "sound", "level": None, "path_coverage": 1.0, "coverage_min": 1.0,
             "finite_fraction": 1.0, "tightness_median": 2.0, "tightness_max": "inf", "horizon_median": 3.0,
             "horizon_min": 2.5, "radius_at": {"0.2": 0.1, "3": 0.1}, "check_violations": 0,
             "check_steps": 1200, "check_exact": True, "error": None},
            {"method": "conformal-path", "guarantee": "calibrated", "level": 0.95, "path_coverage": 0.75,
             "coverage_min": 0.75, "finite_fraction": 1.0, "tightness_median": 4.0, "tightness_max": 9.0,
             "horizon_median": 3.0, "horizon_min": 3.0, "radius_at": {}, "check_violations": None,
             "error": None},
            {"method": "reach", "error": "ValueError: 2-D only"}]}}},
            "ae8-reconstruction": {"0": {"status": "failed", "error": "RuntimeError: no"}}},
        "stages": {"fit/ae20-koopman/seed0": {"status": "failed", "error": "RuntimeError: boom"}},
        "failures": [{"stage": "fit/ae20-koopman/seed0", "status": "failed", "error": "RuntimeError: boom"}],
    }
    write_json(d / "results.json", jsonable(results))
    write_json(d / "manifest.json", {"tool": "koopman-uq reproduce", "timings_s": {"data": 1.25},
                                     "stages": {"data": {"status": "ok"}}, "environment": {}})
    write_json(d / "config.json", {"run": {"name": "unit"}})
    np.savez(d / "arrays.npz", **{"test/t": t, "test/x": x, "pred/edmd-r2logr/seed0": xa,
                                  "pred/ae8-reconstruction/seed0": xb})
    return d


def load(run_dir):
    return json.loads((run_dir / "results.json").read_text())


def test_results_json_is_strict_json(run_dir):
    text = (run_dir / "results.json").read_text()
    assert "Infinity" not in text and "NaN" not in text
    r = load(run_dir)
    radius = r["models"]["ae8-reconstruction"]["certification"]["0"]["methods"]["paper-box"]["radius"]
    assert radius[99] is not None and radius[100] is None  # inf -> null from 1.0 s on


def test_tube_summary_coverage_hand_computed(run_dir):
    r = load(run_dir)
    a = r["models"]["edmd-r2logr"]["certification"]["0"]["methods"]["hull"]
    b = r["models"]["ae8-reconstruction"]["certification"]["0"]["methods"]["hull"]
    assert a["coverage"]["first_violation_s"] is None and a["coverage"]["fraction_inside"] == 1.0
    assert a["coverage"]["median_ratio"] == pytest.approx(0.1 / 0.05)
    # error 0.001 k exceeds 0.25 first at k = 251
    assert b["coverage"]["first_violation_step"] == 251
    assert b["coverage"]["fraction_inside"] == pytest.approx(251 / 301)
    assert b["radius_at"] == {"0.2s": 0.25, "0.5s": 0.25, "1s": 0.25, "2.1s": 0.25, "3s": 0.25}
    pb = r["models"]["ae8-reconstruction"]["certification"]["0"]["methods"]["paper-box"]
    assert pb["first_infinite_s"] == pytest.approx(1.0)
    assert pb["horizon_s"] == 0.0  # 10^(k/10) > 1 from k = 1


def test_metrics_hand_computed():
    x = np.zeros((11, 2))
    xh = np.zeros((11, 2))
    xh[:, 0] = np.arange(11) * 0.1
    xh[5, 1] = -2.0
    m = trajectory_metrics(x, xh, 0.1, [1.0, 0.5])
    assert m["1s"]["ME"] == pytest.approx([1.0, 2.0])
    assert m["1s"]["MSE"] == pytest.approx([np.mean((np.arange(11) * 0.1) ** 2), 4.0 / 11])
    assert m["0.5s"]["ME"] == pytest.approx([0.5, 2.0]) and m["0.5s"]["n_steps"] == 5


def test_table_one_beside_the_paper(run_dir):
    t = table_one(load(run_dir))
    md = t.to_markdown()
    edmd = next(row for row in t.rows if row[0].startswith("EDMD"))
    assert edmd[3] == "0.350" and edmd[5] == "0.013" and edmd[7] == "0.497" and edmd[9] == "0.028"
    assert "±" in edmd[2] and edmd[10] == "2.5000" and edmd[11] == "2.0000"
    failed = next(row for row in t.rows if "n1=20" in row[0])
    assert "failed" in failed[1] and failed[2] == "failed"
    assert md.count("\n|---") == 1 and "Table I" in md
    tex = t.to_latex()
    assert r"$\pm$" in tex and r"\begin{tabular}" in tex and "±" not in tex
    assert tex.count("&") == len(t.headers) - 1 + (len(t.headers) - 1) * len(t.rows)


def test_certification_table(run_dir):
    t = certification_table(load(run_dir))
    rows = {(r[0], r[1]): r for r in t.rows}
    hull_a = rows[("EDMD r^2 log r", "hull (default)")]
    assert hull_a[-3:] == ("100.0%", "never", "2.000")
    hull_b = rows[("AE n1=8 (paper training)", "hull (default)")]
    assert hull_b[-2] == "2.51 s"
    assert rows[("AE n1=8 (paper training)", "paper-box")][t.headers.index("r(2.1s)")] == "∞"
    assert "calibrated 95%" in rows[("EDMD r^2 log r", "conformal-path")]


def test_evaluation_table(run_dir):
    t = evaluation_table(load(run_dir))
    rows = {(r[0], r[1]): r for r in t.rows}
    hull = rows[("EDMD r^2 log r", "hull")]
    col = t.headers.index
    assert hull[col("path coverage")] == "100.0%" and hull[col("max ratio")] == "∞"
    assert hull[col("r(0.2s)")] == "0.100" and hull[col("r(0.5s)")] == "—"  # not reported
    assert hull[col("horizon median (min)")] == "3.00 (2.50) s" and hull[col("check")] == "0/1200 steps"
    assert rows[("EDMD r^2 log r", "conformal-path")][col("guarantee")] == "calibrated 95%"
    assert rows[("EDMD r^2 log r", "reach")][2].startswith("failed: ValueError")
    assert rows[("AE n1=8 (paper training)", "failed: RuntimeError: no")]
    assert "4 held-out trajectories" in t.notes[0]


def test_verdict_is_computed_from_results(run_dir):
    text = "\n".join(verdict(load(run_dir)))
    assert "AE n1=8 (paper training) at 2.51 s" in text
    assert "stayed inside D for 1 of 2 model(s)" in text
    assert "calibrated" in text and "unbounded" in text
    assert "**hull** on the 4 held-out trajectories: path coverage 100.0% over 1 model(s); its assumption " \
           "check found 0 violating step(s)" in text
    assert "exists for 0 of 2 certified model(s)" in text
    assert "useful longest on this trajectory is **hull**" in text  # hull 0.1/0.25 < 1 all along


def _panel_texts(fig):
    return " ".join([ax.get_title(loc="left") for ax in fig.axes] + [t.get_text() for ax in fig.axes
                                                                   for t in ax.texts])


def test_phase_plane_says_when_the_set_is_not_drawn(run_dir):
    with np.load(run_dir / "arrays.npz") as f:
        arrays = {k: f[k] for k in f.files}
    fig = plot_phase_plane(load(run_dir), arrays, "paper")
    texts = _panel_texts(fig)
    assert "NOT DRAWN (infinite)" in texts  # model B: infinite from 1 s
    assert re.search(r"NOT DRAWN \(\d\.\de\+\d+ x the orbit\)", texts)  # model A: 10^(210/30) at 2.1 s
    # model A at 0.5 s: 10^(50/30) = 46 > 10 x the extent 2; B at 0.5 s: 1e5
    assert not [p for ax in fig.axes for p in ax.patches]
    fig = plot_phase_plane(load(run_dir), arrays, "sound")
    patches = [p for ax in fig.axes for p in ax.patches]
    assert len(patches) == 8  # hull disks at four times for both models
    assert "true state OUTSIDE" in _panel_texts(fig)  # B at 2.9 s: error 0.29 > 0.25
    assert _panel_texts(fig).count("OUTSIDE") == 1


def test_write_everything_and_report_links(run_dir):
    written = write_tables(run_dir) + write_figures(run_dir)
    names = {p.name for p in written}
    for stem in ("predictions", "phase_plane_paper", "phase_plane_sound", "phase_plane_calibrated",
                 "radius_vs_error", "evaluation"):
        assert {f"{stem}.png", f"{stem}.pdf"} <= names
    assert {"table1_3s.md", "table1_3s.tex", "table1_1s.md", "certification.tex", "evaluation.md"} <= names
    for p in written:
        assert p.stat().st_size > 0
    path = write_report(run_dir)
    text = path.read_text()
    assert text == render_report(run_dir)
    for section in ("## What was run", "## Results", "## Figures", "## Verdict", "## Deviations",
                    "## Failures"):
        assert section in text
    for link in re.findall(r"\]\(((?:figures|tables)/[^)]+)\)", text):
        assert (run_dir / link).is_file(), link
    assert "fit/ae20-koopman/seed0" in text and "RuntimeError: boom" in text
    assert "r^2 log r" in text and "L-BFGS" in text and "r_max" in text
    assert "| data | ok | 1.2 |  |" in text or "| data | ok | 1.3 |  |" in text


def test_config_deviations_follow_the_configuration():
    from koopman_uq.experiments import load_config
    from koopman_uq.report.report import config_deviations

    c = load_config()
    titles = [t for t, _ in config_deviations(c)]
    assert "Calibration trajectories" in titles
    c["autoencoder"]["koopman"]["seeds"] = [0]
    c["autoencoder"]["reconstruction"]["options"] = {"subsample": 150}
    notes = dict(config_deviations(c))
    assert "koopman [0]" in notes["Seeds"]
    assert "subsample = 150" in notes["Autoencoder options (reconstruction)"]
    assert "every training pair" in notes["Autoencoder options (reconstruction)"]
