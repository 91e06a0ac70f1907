"""`koopman-uq sweep`: one row per (cell, method), resumable, the same rows on any number of workers,
and one-line errors for bad configurations."""

import csv

import pytest

from koopman_uq import engine
from koopman_uq.cli import main
from koopman_uq.exceptions import ConfigError
from koopman_uq.experiments.sweep import (
    COLUMNS,
    cells,
    default_sweep_text,
    load_sweep,
    read_rows,
    run_sweep,
    validate_sweep,
)

TINY = """
[sweep]
trajectories = 40
steps = 50
calibration_trajectories = 30
test_trajectories = 4
test_steps = 60
[grid]
systems = ["vanderpol"]
models = ["edmd"]
sizes = [8, 12]
seeds = [0, 1]
methods = ["hull", "conformal-path"]
"""

_VOLATILE = ("fit_s", "certify_s", "evaluate_s")


def _write(tmp_path, text, name="sweep.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


def _stable(rows):
    return [{k: v for k, v in r.items() if k not in _VOLATILE} for r in rows]


@pytest.mark.skipif(engine.available_cores() < 2, reason="needs two cores")
def test_two_by_two_by_two_grid_on_two_workers_writes_eight_rows_and_resumes(tmp_path, capsys):
    cfg = _write(tmp_path, TINY)
    out = tmp_path / "out"
    assert main(["sweep", "--config", str(cfg), "--out", str(out), "--workers", "2", "--no-progress"]) == 0
    assert "8 rows (4 cells run, 0 already finished)" in capsys.readouterr().out
    rows = read_rows(out)
    assert len(rows) == 8 and list(rows[0]) == list(COLUMNS)
    assert {(r["size"], r["seed"], r["method"]) for r in rows} == {
        (z, s, m) for z in ("8", "12") for s in ("0", "1") for m in ("hull", "conformal-path")}
    assert all(r["status"] == "ok" for r in rows), [r["error"] for r in rows]
    hull = [r for r in rows if r["method"] == "hull"]
    assert all(r["guarantee"] == "sound" and 0 <= float(r["path_coverage"]) <= 1 for r in hull)
    assert all(float(r["rmse"]) > 0 and float(r["fit_s"]) >= 0 for r in rows)
    before = (out / "results.csv").read_bytes()
    # rerun: nothing is recomputed, the file is unchanged
    assert main(["sweep", "--config", str(cfg), "--out", str(out), "--workers", "2", "--no-progress"]) == 0
    assert "(0 cells run, 4 already finished)" in capsys.readouterr().out
    assert (out / "results.csv").read_bytes() == before
    # the same rows in this process (timings aside)
    serial = run_sweep(load_sweep(cfg), tmp_path / "serial", workers=1)
    assert serial.n_run == 4 and _stable(read_rows(serial.path)) == _stable(rows)


def test_only_missing_or_changed_cells_run_again(tmp_path):
    cfg = load_sweep(_write(tmp_path, TINY))
    cfg["grid"]["sizes"] = [8]
    out = tmp_path / "out"
    first = run_sweep(cfg, out)
    assert (first.n_run, first.n_rows) == (2, 4)
    rows = read_rows(out)
    # a cell with a row missing (an interrupted write of an older version, say) runs again
    with open(out / "results.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=COLUMNS)
        w.writeheader()
        w.writerows(rows[:3])
    again = run_sweep(cfg, out)
    assert (again.n_run, again.n_skipped, again.n_rows) == (1, 1, 4)
    assert _stable(read_rows(out)) == _stable(rows)
    # a larger grid runs only its new cells; changed settings rerun everything
    cfg["grid"]["seeds"] = [0, 1, 2]
    assert run_sweep(cfg, out).n_run == 1
    cfg["sweep"]["test_steps"] = 50
    assert run_sweep(cfg, out).n_run == 3


def test_packaged_sample_is_valid():
    cfg = validate_sweep(__import__("tomllib").loads(default_sweep_text()))
    assert len(cells(cfg)) == 2 * 1 * 2 * 2 * 2
    assert load_sweep(None) == cfg


@pytest.mark.parametrize(("text", "match"), [
    ("[grid]\nsytems = ['vanderpol']\n", "unknown key grid.sytems"),
    ("[sweep]\ntrajectorys = 3\n", "unknown key sweep.trajectorys"),
    ("[grids]\nseeds = [0]\n", r"unknown section \[grids\]"),
    ("[grid]\nseeds = []\n", "grid.seeds has no values"),
    ("[grid]\nmethods = []\n", "grid.methods has no values"),
    ("[grid]\nsystems = ['nosuch']\n", "grid.systems: unknown system 'nosuch'"),
    ("[grid]\nmethods = ['nosuch']\n", "grid.methods"),
    ("[grid]\nmodels = ['gp']\n", "grid.models: unknown model kind 'gp'"),
    ("[grid]\nsizes = [0]\n", "grid.sizes"),
    ("[grid]\nnoise_std = [-1.0]\n", "grid.noise_std"),
    ("[models.edmd]\nn_centers = 5\n", "models.edmd may not set"),
    ("[models.gp]\n", "unknown key models.gp"),
])
def test_bad_sweep_configs_are_one_line_errors(tmp_path, capsys, text, match):
    cfg = _write(tmp_path, text)
    with pytest.raises(ConfigError, match=match):
        load_sweep(cfg)
    assert main(["sweep", "--config", str(cfg), "--out", str(tmp_path / "o"), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "ConfigError" in err
    assert not (tmp_path / "o").exists()


def test_noise_axis_gives_rows_per_level(tmp_path):
    cfg = load_sweep(_write(tmp_path, TINY))
    cfg["grid"].update(sizes=[8], seeds=[0], methods=["conformal-path"], noise_std=[0.0, 0.05])
    result = run_sweep(cfg, tmp_path / "out")
    rows = read_rows(result.path)
    assert [r["noise_std"] for r in rows] == ["0.0", "0.05"] and all(r["status"] == "ok" for r in rows)
    assert rows[0]["rmse"] != rows[1]["rmse"]  # the noisy data give another model


def test_parquet_beside_the_csv_when_pyarrow_is_importable(tmp_path):
    pq = pytest.importorskip("pyarrow.parquet")
    cfg = load_sweep(_write(tmp_path, TINY))
    cfg["grid"].update(sizes=[8], seeds=[0])
    result = run_sweep(cfg, tmp_path / "out")
    assert result.parquet
    table = pq.read_table(result.path / "results.parquet")
    assert table.num_rows == 2 and table.column_names == list(COLUMNS)
    assert table.column("rmse").to_pylist() == [float(r["rmse"]) for r in read_rows(result.path)]


def test_unreachable_scheduler_leaves_no_folder(tmp_path, capsys):
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        address = f"tcp://127.0.0.1:{s.getsockname()[1]}"
    cfg = _write(tmp_path, TINY)
    assert main(["sweep", "--config", str(cfg), "--out", str(tmp_path / "o"), "--no-progress",
                 "--scheduler", address]) == 2
    err = capsys.readouterr().err.strip()
    assert address in err and len(err.splitlines()) == 1 and not (tmp_path / "o").exists()
