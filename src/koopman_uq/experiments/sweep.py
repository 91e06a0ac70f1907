"""Parameter sweeps (``koopman-uq sweep``): a grid over systems, model kinds and sizes, seeds, tube methods
and measurement-noise levels, one row per (cell, tube method) in ``results.csv``.

A *cell* is one (system, model kind, size, seed, noise level): its data are simulated, the model fitted
and certified with every requested tube method, and each tube evaluated on fresh trajectories of the
system. Cells are tasks of a `koopman_uq.engine` session; their rows are written to ``results.csv`` (and
``results.parquet`` when pyarrow is importable) as they finish, atomically, so an interrupted sweep loses
only running cells. Rerun on the same folder, a sweep skips every cell whose rows are there with the same
settings (``settings_hash``); a cell whose settings changed, or that failed, runs again.

What the numbers mean: the model trains on measured states (noisy when ``noise_std > 0``) and the tubes
calibrate on measured calibration trajectories; the evaluation predicts each fresh test trajectory
from its exact initial state and compares with its exact states, so coverage is that of the true state.
"""

from __future__ import annotations

import contextlib
import copy
import csv
import hashlib
import io
import json
import logging
import time
import tomllib
from collections.abc import Callable
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from koopman_uq.exceptions import ConfigError, DataError
from koopman_uq.io import atomic_write, write_json

logger = logging.getLogger(__name__)

RESULTS_CSV = "results.csv"
RESULTS_PARQUET = "results.parquet"
MANIFEST = "sweep.json"
SIZE_PARAMETER = {"edmd": "n_centers", "autoencoder": "hidden"}  # what "size" sets per model kind

DEFAULTS: dict[str, Any] = {
    "sweep": {
        "name": "sweep",
        "trajectories": 200,            # training data per cell (split train / validation by trajectory)
        "steps": 100,
        "dt": 0.01,
        "validation_fraction": 0.2,
        "calibration_trajectories": 100,  # fresh trajectories that calibrate the tubes
        "test_trajectories": 20,          # fresh trajectories each tube is evaluated on
        "test_steps": 200,
        "data_seed": 0,                   # training data; calibration and test use data_seed + 1, + 2
        "threshold": 1.0,                 # certified horizon: time until the radius first exceeds this
        "lipschitz_solver": "auto",
    },
    "grid": {
        "systems": ["vanderpol"],
        "models": ["edmd"],
        "sizes": [20],
        "seeds": [0],
        "methods": ["hull", "conformal-path"],
        "noise_std": [0.0],
    },
    "models": {"edmd": {}, "autoencoder": {}},  # further keyword options of each model kind
}

COLUMNS = ("system", "model", "size", "seed", "noise_std", "method", "status", "error", "guarantee", "level",
           "n_trajectories", "n_steps", "rmse", "max_error", "path_coverage", "step_coverage_min",
           "tightness_median", "tightness_max", "horizon_median_s", "horizon_min_s", "check_violations",
           "fit_s", "certify_s", "evaluate_s", "settings_hash")


@dataclass(frozen=True)
class Cell:
    """One point of the grid (its tube methods share the fit and the certificate)."""

    system: str
    model: str
    size: int
    seed: int
    noise_std: float

    @property
    def key(self) -> tuple:
        return (self.system, self.model, int(self.size), int(self.seed), float(self.noise_std))


# --- configuration -------------------------------------------------------------------------------

def default_sweep_text() -> str:
    """The sample sweep shipped in the package (``koopman_uq/experiments/sweep.toml``)."""
    return resources.files("koopman_uq.experiments").joinpath("sweep.toml").read_text(encoding="utf-8")


def load_sweep(path: str | Path | None) -> dict:
    """The sweep configuration: ``path`` (TOML) over `DEFAULTS`, validated; None: the packaged sample."""
    if path is None:
        text, where = default_sweep_text(), "the packaged sweep.toml"
    else:
        try:
            text = Path(path).read_text(encoding="utf-8")
        except OSError as exc:
            raise ConfigError(f"--config {path}: cannot read it ({exc.strerror}); give a sweep TOML file") \
                from None
        where = str(path)
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{where} is not valid TOML: {exc}") from None
    return validate_sweep(doc, where)


def validate_sweep(doc: dict, where: str = "sweep config") -> dict:
    """Merge ``doc`` over `DEFAULTS` and check every key and axis (ConfigError naming the key)."""
    cfg = copy.deepcopy(DEFAULTS)
    for section, value in doc.items():
        if section not in cfg:
            raise ConfigError(f"{where}: unknown section [{section}]; known: {sorted(cfg)}")
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: {section} must be a table [{section}], got {type(value).__name__}")
        if section == "models":
            for kind, opts in value.items():
                if kind not in SIZE_PARAMETER:
                    raise ConfigError(f"{where}: unknown key models.{kind}; known model kinds: "
                                      f"{sorted(SIZE_PARAMETER)}")
                if not isinstance(opts, dict):
                    raise ConfigError(f"{where}: models.{kind} must be a table of keyword options")
                cfg["models"][kind] = dict(opts)
            continue
        for key, v in value.items():
            if key not in cfg[section]:
                raise ConfigError(f"{where}: unknown key {section}.{key}; known: {sorted(cfg[section])}")
            cfg[section][key] = v
    for axis, values in cfg["grid"].items():
        if not isinstance(values, list):
            raise ConfigError(f"{where}: grid.{axis} must be a list of values, got {values!r}")
        if not values:
            raise ConfigError(f"{where}: grid.{axis} has no values; give at least one, e.g. "
                              f"{axis} = {DEFAULTS['grid'][axis]!r}")
        if len(set(map(repr, values))) != len(values):
            raise ConfigError(f"{where}: grid.{axis} lists a value twice: {values!r}")
    _check_values(cfg, where)
    return cfg


def _check_values(cfg: dict, where: str) -> None:
    from koopman_uq.models import MODEL_KINDS
    from koopman_uq.systems import make_system
    from koopman_uq.tubes.base import tube_method_class

    s, g = cfg["sweep"], cfg["grid"]
    for key in ("trajectories", "steps", "calibration_trajectories", "test_trajectories", "test_steps"):
        if isinstance(s[key], bool) or not isinstance(s[key], int) or s[key] < 1:
            raise ConfigError(f"{where}: sweep.{key} must be a whole number >= 1, got {s[key]!r}")
    if s["trajectories"] < 2:
        raise ConfigError(f"{where}: sweep.trajectories must be >= 2 (train and validation), "
                          f"got {s['trajectories']}")
    if not 0 < float(s["validation_fraction"]) < 1:
        raise ConfigError(f"{where}: sweep.validation_fraction must be in (0, 1), "
                          f"got {s['validation_fraction']}")
    if not float(s["dt"]) > 0:
        raise ConfigError(f"{where}: sweep.dt must be > 0, got {s['dt']}")
    for name in g["systems"]:
        try:
            make_system(str(name))
        except ConfigError as exc:
            raise ConfigError(f"{where}: grid.systems: {exc}") from None
    for kind in g["models"]:
        if kind not in MODEL_KINDS:
            raise ConfigError(f"{where}: grid.models: unknown model kind {kind!r}; choose from "
                              f"{sorted(MODEL_KINDS)}")
    for size in g["sizes"]:
        if isinstance(size, bool) or not isinstance(size, int) or size < 1:
            raise ConfigError(f"{where}: grid.sizes must be whole numbers >= 1, got {size!r}")
    for seed in g["seeds"]:
        if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
            raise ConfigError(f"{where}: grid.seeds must be whole numbers >= 0, got {seed!r}")
    for m in g["methods"]:
        try:
            tube_method_class(str(m))
        except ConfigError as exc:
            raise ConfigError(f"{where}: grid.methods: {exc}") from None
    for v in g["noise_std"]:
        if isinstance(v, bool) or not isinstance(v, int | float) or not np.isfinite(v) or v < 0:
            raise ConfigError(f"{where}: grid.noise_std must be numbers >= 0, got {v!r}")
    for kind, opts in cfg["models"].items():
        reserved = {SIZE_PARAMETER[kind], "random_state"} & set(opts)
        if reserved:
            raise ConfigError(f"{where}: models.{kind} may not set {sorted(reserved)}: the grid sets them")


def cells(cfg: dict) -> list[Cell]:
    """The grid's cells, in a fixed order (systems, models, sizes, seeds, noise levels)."""
    g = cfg["grid"]
    return [Cell(str(s), str(m), int(z), int(seed), float(noise))
            for s in g["systems"] for m in g["models"] for z in g["sizes"] for seed in g["seeds"]
            for noise in g["noise_std"]]


def settings_hash(cfg: dict, cell: Cell) -> str:
    """A digest of everything a cell's rows depend on besides its grid coordinates."""
    doc = {"sweep": cfg["sweep"], "methods": list(cfg["grid"]["methods"]),
           "options": cfg["models"].get(cell.model, {})}
    return hashlib.sha1(json.dumps(doc, sort_keys=True, default=str).encode()).hexdigest()[:12]


# --- one cell ------------------------------------------------------------------------------------

def run_cell(cell: Cell, cfg: dict) -> list[dict]:
    """Simulate, fit, certify and evaluate one cell; one row per tube method (a pure function of its
    inputs). A failure anywhere gives rows with ``status = "failed"`` and the error."""
    from koopman_uq.certify.certificate import certify
    from koopman_uq.evaluation import evaluate_tubes
    from koopman_uq.models import model_class
    from koopman_uq.systems import make_system, random_dataset
    from koopman_uq.systems.noise import add_measurement_noise, noise_rng

    s = cfg["sweep"]
    methods = [str(m) for m in cfg["grid"]["methods"]]
    base = {"system": cell.system, "model": cell.model, "size": cell.size, "seed": cell.seed,
            "noise_std": cell.noise_std, "settings_hash": settings_hash(cfg, cell)}
    times = {"fit_s": None, "certify_s": None, "evaluate_s": None}
    try:
        system = make_system(cell.system)
        dt, seed0 = float(s["dt"]), int(s["data_seed"])
        data = random_dataset(system, seed0, s["trajectories"], s["steps"], dt)
        cal = random_dataset(system, seed0 + 1, s["calibration_trajectories"], s["test_steps"], dt)
        test = random_dataset(system, seed0 + 2, s["test_trajectories"], s["test_steps"], dt)
        if cell.noise_std > 0:  # measured training and calibration states; the test stays exact
            data = add_measurement_noise(data, noise_rng(seed0, "measurement"), std=cell.noise_std)
            cal = add_measurement_noise(cal, noise_rng(seed0 + 1, "measurement"), std=cell.noise_std)
        if not np.all(np.isfinite(test.x)):
            raise DataError(f"{cell.system} diverges within {s['test_steps']} steps of {dt} s from its "
                            "x0 box; shorten sweep.test_steps or dt")
        vf = float(s["validation_fraction"])
        train, validation = data.split((1.0 - vf, vf), seed=seed0)
        t0 = time.perf_counter()
        params = dict(cfg["models"].get(cell.model, {}), random_state=cell.seed)
        params[SIZE_PARAMETER[cell.model]] = cell.size
        model = model_class(cell.model)(**params).fit(train, validation)
        times["fit_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        cert = certify(model, train, validation=validation, calibration=cal, methods=methods,
                       lipschitz_solver=s["lipschitz_solver"], max_steps=s["test_steps"])
        times["certify_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        table = evaluate_tubes(model, cert.methods, test, threshold=float(s["threshold"]), times=())
        times["evaluate_s"] = time.perf_counter() - t0
        roll = model.predict(test.x[:, 0], test.u)
        err = np.linalg.norm(test.x - roll.x, axis=-1)
    except Exception as exc:  # noqa: BLE001 - a failing cell is a row, not a crash of the sweep
        logger.warning("sweep cell %s failed: %s", cell, exc)
        return [dict(base, method=m, status="failed", error=f"{type(exc).__name__}: {exc}", **times)
                for m in methods]
    rmse = float(np.sqrt(np.mean(err**2)))
    max_error = float(np.max(err))
    rows = []
    by_name = {row.method: row for row in table.rows}
    for m in methods:
        row = by_name.get(m)
        if row is None or row.error:
            why = cert.method_errors.get(m) or (row.error if row is not None else "not fitted")
            rows.append(dict(base, method=m, status="failed", error=why, rmse=rmse, max_error=max_error,
                             **times))
            continue
        rows.append(dict(base, method=m, status="ok", error="", guarantee=row.guarantee, level=row.level,
                         n_trajectories=row.n_trajectories, n_steps=row.n_steps, rmse=rmse,
                         max_error=max_error, path_coverage=row.path_coverage,
                         step_coverage_min=row.coverage_min, tightness_median=row.tightness_median,
                         tightness_max=row.tightness_max, horizon_median_s=row.horizon_median,
                         horizon_min_s=row.horizon_min, check_violations=row.check_violations, **times))
    return rows


# --- the sweep -----------------------------------------------------------------------------------

@dataclass(frozen=True)
class SweepResult:
    """What `run_sweep` did: the folder, the cells run now and skipped, the rows written."""

    path: Path
    n_cells: int
    n_run: int
    n_skipped: int
    n_rows: int
    n_failed_rows: int
    parquet: bool
    wall_s: float


def read_rows(folder: str | Path) -> list[dict]:
    """The rows of ``folder/results.csv`` (strings, as written), or [] if there is none."""
    path = Path(folder) / RESULTS_CSV
    if not path.is_file():
        return []
    with open(path, newline="", encoding="utf-8") as fh:
        return list(csv.DictReader(fh))


def _row_key(row: dict) -> tuple:
    return (row["system"], row["model"], int(row["size"]), int(row["seed"]), float(row["noise_std"]))


def run_sweep(cfg: dict, out: str | Path, *, workers: int | None = 1, scheduler: str | None = None,
              progress: Callable[[int, int, str], None] | None = None) -> SweepResult:
    """Run every cell of ``cfg`` (see `load_sweep`) not already finished in ``out``; write the rows.

    workers, scheduler : where the cells run (`koopman_uq.engine.session`).
    progress : ``progress(n_done, n_total, message)`` after every cell (None: silent).
    """
    from koopman_uq import engine

    t_start = time.perf_counter()
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out} exists and is not a folder; choose another DIR")
    grid = cells(cfg)
    wanted = {c.key: c for c in grid}
    # rows of earlier runs: kept if their cell is in this grid with the same settings and finished
    # without failure; a cell counts as finished only with a row for every method
    previous = [r for r in read_rows(out) if _row_key(r) in wanted]
    methods = {str(m) for m in cfg["grid"]["methods"]}
    done: dict[tuple, list[dict]] = {}
    for r in previous:
        if r["settings_hash"] == settings_hash(cfg, wanted[_row_key(r)]) and r["status"] == "ok" \
                and r["method"] in methods:
            done.setdefault(_row_key(r), []).append(r)
    done = {k: v for k, v in done.items() if {r["method"] for r in v} == methods}
    todo = [c for c in grid if c.key not in done]
    rows: dict[tuple, list[dict]] = dict(done)
    n_done = len(grid) - len(todo)
    info = {"kind": "in-process", "workers": 1}
    with contextlib.ExitStack() as stack:
        # connect first: a bad --scheduler leaves no trace in the folder
        eng = stack.enter_context(engine.session(workers=workers, scheduler=scheduler)) if todo else None
        out.mkdir(parents=True, exist_ok=True)
        write_json(out / MANIFEST, {"tool": "koopman-uq sweep", "config": cfg, "n_cells": len(grid),
                                    "skipped": n_done, "complete": False})
        if progress is not None:
            progress(n_done, len(grid), "resumed" if n_done else "start")
        if eng is not None:
            info = eng.describe()
            handles = [eng.submit(run_cell, c, cfg, key=f"sweep-{c.system}-{c.model}-{c.size}") for c in todo]
            for handle in eng.as_completed(handles):
                new = handle.result()
                del handle
                rows[_row_key(new[0])] = new
                _write_rows(out, grid, rows)
                n_done += 1
                if progress is not None:
                    progress(n_done, len(grid), f"{new[0]['system']} {new[0]['model']} {new[0]['size']}")
    flat = _write_rows(out, grid, rows)
    parquet = _write_parquet(out, flat)
    n_failed = sum(r["status"] != "ok" for r in flat)
    write_json(out / MANIFEST, {"tool": "koopman-uq sweep", "config": cfg, "engine": info,
                                "n_cells": len(grid), "run": len(todo), "skipped": len(grid) - len(todo),
                                "rows": len(flat),
                                "failed_rows": n_failed, "parquet": parquet,
                                "wall_s": round(time.perf_counter() - t_start, 3), "complete": True})
    return SweepResult(path=out, n_cells=len(grid), n_run=len(todo), n_skipped=len(grid) - len(todo),
                       n_rows=len(flat), n_failed_rows=n_failed, parquet=parquet,
                       wall_s=time.perf_counter() - t_start)


def _write_rows(out: Path, grid: list[Cell], rows: dict[tuple, list[dict]]) -> list[dict]:
    """results.csv in grid order (atomically), whatever order the cells finished in."""
    flat = [r for c in grid for r in rows.get(c.key, [])]
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=COLUMNS, extrasaction="ignore", lineterminator="\n")
    writer.writeheader()
    for r in flat:
        writer.writerow({k: _cell_text(r.get(k)) for k in COLUMNS})
    text = buf.getvalue()
    atomic_write(out / RESULTS_CSV, lambda p: p.write_text(text, encoding="utf-8"))
    return flat


def _cell_text(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return "inf" if v == np.inf else ("-inf" if v == -np.inf else ("nan" if v != v else repr(v)))
    return str(v)


def _write_parquet(out: Path, rows: list[dict]) -> bool:
    """results.parquet beside the CSV when pyarrow is importable (read back from the CSV, typed)."""
    try:
        import pyarrow.csv as pacsv
        import pyarrow.parquet as pq
    except ImportError:
        return False
    table = pacsv.read_csv(out / RESULTS_CSV)
    atomic_write(out / RESULTS_PARQUET, lambda p: pq.write_table(table, p))
    return True


__all__ = ["COLUMNS", "Cell", "SweepResult", "cells", "default_sweep_text", "load_sweep", "read_rows",
           "run_cell", "run_sweep", "settings_hash", "validate_sweep"]
