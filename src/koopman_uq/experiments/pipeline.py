"""The paper's experiment end to end (SPEC §1-2), writing the run folder of SPEC §3.

``run_reproduction(config, out)`` builds the whole run in a sibling folder ``<out>.partial-<pid>``
and renames it onto ``out`` only when every stage has run and ``manifest.json`` says ``complete``;
an interrupted run never leaves a folder that looks complete, and an existing complete run is
replaced only after the new one completes. A stage that fails (a fit that raises, an SDP that
fails, an unstable model, a missing module) is recorded in ``results.json`` and ``manifest.json``
and the run goes on with the other models.

``results.json`` holds only numbers that depend on the configuration and the seeds (no timings):
the same configuration gives the same file. Timings go to ``manifest.json``. In the JSON files a
non-finite number (an infinite radius, a diverged error) is written as ``null``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime as _dt
import inspect
import json
import logging
import os
import platform
import shutil
import subprocess
import sys
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from koopman_uq.exceptions import ConfigError, KoopmanUQError
from koopman_uq.experiments.config import TRAININGS, dumps_toml
from koopman_uq.experiments.reference import PAPER_TABLE_I
from koopman_uq.io import atomic_write, write_json, write_text

logger = logging.getLogger(__name__)

RUN_MARKER = "koopman-uq reproduce"  # manifest["tool"]: identifies a folder we may replace
RESULTS_SCHEMA = 1
# status of a tube method whose set provably does not exist for the model (UnstableModelError):
# reported, but not a failure of the run
NO_SET = "does not exist"
Progress = Callable[[int, int, str], None]


# --- what is run ---------------------------------------------------------------------------------

@dataclass(frozen=True)
class ModelSpec:
    """One row of the table: a model configuration fitted over ``seeds``."""

    name: str  # folder-safe identifier, e.g. "ae60-reconstruction"
    kind: str  # "edmd" or "autoencoder"
    label: str  # for tables and figures
    group: str  # "edmd", "reconstruction" or "koopman"
    params: dict  # constructor keywords except random_state
    seeds: tuple[int, ...]
    certify_seeds: tuple[int, ...]
    paper_row: str | None  # key of PAPER_TABLE_I this row is compared with


def model_specs(config: dict) -> list[ModelSpec]:
    """The models the configuration asks for, in table order."""
    specs: list[ModelSpec] = []
    cert = tuple(config["certify"]["seeds"])
    e = config["edmd"]
    if e["enabled"]:
        for kernel in e["kernels"]:
            seeds = tuple(e["seeds"])
            specs.append(ModelSpec(
                name=f"edmd-{kernel}", kind="edmd",
                label="EDMD " + ("r^2 log r" if kernel == "r2logr" else "r log r"), group="edmd",
                params={"n_centers": e["n_centers"], "kernel": kernel, "ridge": e["ridge"]},
                seeds=seeds, certify_seeds=tuple(s for s in cert if s in seeds), paper_row="EDMD"))
    a = config["autoencoder"]
    if a["enabled"]:
        for training in TRAININGS:
            t = a[training]
            if not t["enabled"]:
                continue
            for n1 in a["hidden"]:
                lifted = a["lifted"] or n1
                params = {"hidden": n1, "lifted": lifted, "training": training, "device": a["device"],
                          **t["options"]}
                seeds = tuple(t["seeds"])
                paper = f"AE{n1}" if training == "reconstruction" and f"AE{n1}" in PAPER_TABLE_I else None
                specs.append(ModelSpec(
                    name=f"ae{n1}-{training}", kind="autoencoder",
                    label=f"AE n1={n1}" + (f", N={lifted}" if lifted != n1 else "")
                    + (" (paper training)" if training == "reconstruction" else " (prediction-trained)"),
                    group=training, params=params, seeds=seeds,
                    certify_seeds=tuple(s for s in cert if s in seeds), paper_row=paper))
    return specs


@dataclass(frozen=True)
class RunResult:
    """What `run_reproduction` did: the completed run folder and whether every stage succeeded."""

    path: Path
    ok: bool
    failures: tuple[dict, ...]
    timings: dict[str, float]
    wall_s: float


# --- stage bookkeeping ---------------------------------------------------------------------------

@dataclass
class _Stages:
    """Status and timing of every stage; a failing stage is recorded, never silently dropped."""

    on_done: Callable[[str, str, float, str | None], None] | None = None
    status: dict[str, dict] = field(default_factory=dict)
    timings: dict[str, float] = field(default_factory=dict)
    cpu_timings: dict[str, float] = field(default_factory=dict)  # process CPU time, all threads

    @contextlib.contextmanager
    def run(self, name: str):
        t0 = time.perf_counter()
        c0 = time.process_time()
        entry: dict[str, Any] = {"status": "ok", "error": None}
        self.status[name] = entry
        try:
            yield entry
        except Exception as exc:  # a failing stage must not stop the run (KeyboardInterrupt does)
            entry["status"] = "failed"
            entry["error"] = _describe(exc)
            logger.warning("stage %s failed: %s", name, entry["error"])
            logger.debug("traceback of stage %s:\n%s", name, traceback.format_exc())
        finally:
            dt = time.perf_counter() - t0
            self.timings[name] = round(dt, 3)
            self.cpu_timings[name] = round(time.process_time() - c0, 3)
            if self.on_done is not None:
                self.on_done(name, entry["status"], dt, entry["error"])

    def record(self, name: str, status: str, error: str) -> None:
        """The outcome of a part of another stage (e.g. one tube method of a certificate)."""
        self.status[name] = {"status": status, "error": error}
        if self.on_done is not None:
            self.on_done(name, status, 0.0, error)

    def skip(self, name: str, reason: str) -> None:
        self.status[name] = {"status": "skipped", "error": reason}
        if self.on_done is not None:
            self.on_done(name, "skipped", 0.0, reason)

    @property
    def failures(self) -> list[dict]:
        return [{"stage": k, **v} for k, v in self.status.items() if v["status"] == "failed"]


def _describe(exc: BaseException) -> str:
    if isinstance(exc, ModuleNotFoundError | ImportError):
        return f"not available: {type(exc).__name__}: {exc}"
    return f"{type(exc).__name__}: {exc}"


# --- JSON helpers --------------------------------------------------------------------------------

def jsonable(obj: Any) -> Any:
    """Plain JSON types; non-finite floats become None (strict JSON has no inf/nan)."""
    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return jsonable(obj.tolist())
    if isinstance(obj, bool | np.bool_):
        return bool(obj)
    if isinstance(obj, int | np.integer):
        return int(obj)
    if isinstance(obj, float | np.floating):
        f = float(obj)
        return f if np.isfinite(f) else None
    if isinstance(obj, str) or obj is None:
        return obj
    if isinstance(obj, Path):
        return str(obj)
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return jsonable({f.name: getattr(obj, f.name) for f in dataclasses.fields(obj)})
    return str(obj)


def as_array(values) -> np.ndarray:
    """Inverse of `jsonable` for a list of radii: None -> inf."""
    return np.array([np.inf if v is None else v for v in values], dtype=float)


# --- environment ---------------------------------------------------------------------------------

def environment() -> dict:
    """Versions of Python and of every library the run uses, the git revision, the machine."""
    import importlib.metadata as md

    versions = {"python": platform.python_version()}
    for dist in ("koopman-uq", "numpy", "scipy", "torch", "cvxpy", "clarabel", "scs", "matplotlib",
                 "safetensors", "click", "tqdm"):
        try:
            versions[dist] = md.version(dist)
        except md.PackageNotFoundError:
            versions[dist] = None
    env = {"versions": versions, "platform": platform.platform(), "machine": platform.machine(),
           "cpu_count": os.cpu_count(), "git": _git_revision()}
    if "torch" in sys.modules:
        env["torch_threads"] = sys.modules["torch"].get_num_threads()
    return env


def _load() -> list[float] | None:
    """The 1, 5 and 15 minute load averages (how busy the machine was: timings depend on it)."""
    try:
        return [round(v, 2) for v in os.getloadavg()]
    except OSError:
        return None


def _git_revision() -> dict:
    here = Path(__file__).resolve().parent
    try:
        rev = subprocess.run(["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True,
                             timeout=10, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=here,
                               capture_output=True, text=True, timeout=10, check=True).stdout.strip()
        return {"revision": rev, "dirty": bool(dirty)}
    except (OSError, subprocess.SubprocessError):
        return {"revision": None, "dirty": None}


# --- run folder ----------------------------------------------------------------------------------

def _check_replaceable(out: Path) -> None:
    """Refuse to replace a folder that is not a previous run (never delete a user's files)."""
    if not out.exists():
        return
    if not out.is_dir():
        raise ConfigError(f"--out {out} exists and is not a folder; choose another RUN_DIR")
    if not any(out.iterdir()):
        return
    try:
        tool = json.loads((out / "manifest.json").read_text(encoding="utf-8")).get("tool")
    except (OSError, ValueError, AttributeError):
        tool = None
    if tool != RUN_MARKER:
        raise ConfigError(f"--out {out} exists and is not a koopman-uq run folder (no manifest.json of a "
                          "previous run); choose an empty or new RUN_DIR")


def _remove_stale_partials(out: Path) -> None:
    """Delete ``<out>.partial-<pid>`` folders of runs whose process no longer exists."""
    for p in out.parent.glob(f"{out.name}.partial-*"):
        try:
            pid = int(p.name.rsplit("-", 1)[1])
        except ValueError:
            continue
        if pid == os.getpid() or not _pid_alive(pid):
            shutil.rmtree(p, ignore_errors=True)


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _swap_into_place(partial: Path, out: Path) -> None:
    old = out.parent / f".{out.name}.old-{os.getpid()}"
    if out.exists():
        os.replace(out, old)
    os.replace(partial, out)
    shutil.rmtree(old, ignore_errors=True)


# --- the pipeline --------------------------------------------------------------------------------

def run_reproduction(config: dict, out: str | os.PathLike, progress: Progress | None = None,
                     on_stage: Callable[[str, str, float, str | None], None] | None = None,
                     fit_progress: Callable[[str], Progress | None] | None = None,
                     command: list[str] | None = None) -> RunResult:
    """Run the experiment of ``config`` (see `load_config`) and write the run folder ``out``.

    progress : ``progress(n_done, n_total, message)`` over the stages (None: silent).
    on_stage : ``on_stage(name, status, seconds, error)`` after every stage.
    fit_progress : ``fit_progress(label)`` returns the ``progress`` callable handed to an
        autoencoder's fit (None: silent).
    command : the command line, recorded in the manifest.
    """
    out = Path(out)
    _check_replaceable(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    _remove_stale_partials(out)
    partial = out.parent / f"{out.name}.partial-{os.getpid()}"
    shutil.rmtree(partial, ignore_errors=True)
    partial.mkdir()
    t_start = time.perf_counter()
    started = _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")
    load_start = _load()
    try:
        stages = _Stages(on_done=on_stage)
        manifest = {"tool": RUN_MARKER, "complete": False, "started_utc": started, "command": command,
                    "config_name": config["run"]["name"], "environment": environment()}
        write_json(partial / "manifest.json", manifest)
        write_json(partial / "config.json", config)
        write_text(partial / "config.toml", dumps_toml(config))
        runner = _Runner(config, partial, stages, progress, fit_progress)
        runner.run()
        manifest.update({
            "environment": environment(),  # again: torch's thread count is known once it is imported
            "seeds": runner.seeds_record(),
            "stages": stages.status,
            "timings_s": stages.timings,
            "cpu_timings_s": stages.cpu_timings,
            "load_average": {"start": load_start, "end": _load()},
            "fit_info": runner.fit_info,
            "failures": stages.failures,
            "wall_s": round(time.perf_counter() - t_start, 3),
            "finished_utc": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
            "complete": True,
        })
        write_json(partial / "manifest.json", jsonable(manifest))  # last: marks the folder complete
        _swap_into_place(partial, out)
    except BaseException:
        shutil.rmtree(partial, ignore_errors=True)
        raise
    return RunResult(path=out, ok=not stages.failures, failures=tuple(stages.failures),
                     timings=dict(stages.timings), wall_s=time.perf_counter() - t_start)


class _Runner:
    """The stages, in order; all state of one run."""

    def __init__(self, config, folder: Path, stages: _Stages, progress, fit_progress):
        self.config = config
        self.folder = folder
        self.stages = stages
        self.progress = progress
        self.fit_progress = fit_progress
        self.specs = model_specs(config)
        self.fit_info: dict[str, dict] = {}
        self.arrays: dict[str, np.ndarray] = {}
        self.results: dict[str, Any] = {}
        self.models: dict[tuple[str, int], Any] = {}
        self.certificates: dict[tuple[str, int], Any] = {}
        self.heldout = None
        self.calibration = None
        self.t_start = time.perf_counter()
        self._done = 0
        n_fit = sum(len(s.seeds) for s in self.specs)
        n_cert = sum(len(s.certify_seeds) for s in self.specs)
        n_eval = n_cert if config["evaluation"]["enabled"] else 0
        self._total = 2 + n_fit + n_cert + n_eval + 1

    # progress over stages
    def _tick(self, message: str) -> None:
        self._done += 1
        if self.progress is not None:
            self.progress(min(self._done, self._total), self._total, message)

    def seeds_record(self) -> dict:
        c = self.config
        return {"data": c["data"]["seed"], "split": c["run"]["split_seed"],
                "evaluation": c["evaluation"]["seed"], "calibration": c["certify"]["calibration_seed"],
                "models": {s.name: list(s.seeds) for s in self.specs},
                "certified": {s.name: list(s.certify_seeds) for s in self.specs}}

    def run(self) -> None:
        c = self.config
        self.results = {
            "schema": RESULTS_SCHEMA,
            "config_name": c["run"]["name"],
            "notes": ["null in a number array means non-finite: an infinite radius (no bound) or a "
                      "diverged prediction"],
            "paper": {k: dict(v) for k, v in PAPER_TABLE_I.items()},
            "data": None, "test": None, "models": {}, "evaluation": {}, "stages": {}, "failures": [],
        }
        self._validate_options()
        data_ok = self._stage_data()
        test_ok = self._stage_test()
        for spec in self.specs:
            self.results["models"][spec.name] = {
                "kind": spec.kind, "label": spec.label, "group": spec.group, "params": spec.params,
                "paper_row": spec.paper_row, "seeds": {}, "summary": {}, "certification": {},
            }
        if data_ok and test_ok:
            for spec in self.specs:
                for seed in spec.seeds:
                    self._stage_fit(spec, seed)
                self._summarise(spec)
            evaluate = c["evaluation"]["enabled"]
            if evaluate and any(s.certify_seeds for s in self.specs):
                self._stage_evaluation_data()
            # certify and evaluate one model at a time, then let its certificate go: a residual-hull
            # tube holds every training residual (140 000 x N floats at the paper's size)
            for spec in self.specs:
                for seed in spec.certify_seeds:
                    self._stage_certify(spec, seed)
                    if evaluate:
                        self._stage_evaluate(spec, seed)
                    self._stage_control(spec, seed)  # issue 12: the closed-loop page
                    self.certificates.pop((spec.name, seed), None)
        else:
            for spec in self.specs:
                self.stages.skip(f"fit/{spec.name}", "data or test trajectory unavailable")
        if c["noise"]["enabled"]:  # --- hook: issue 11's noise section (experiments/noise.py) ---
            from koopman_uq.experiments.noise import noise_section

            with self.stages.run("noise") as entry:
                self.results["noise"] = None
                self.results["noise"] = noise_section(c)
            if entry["status"] != "ok":
                self.results["noise"] = {"error": entry["error"]}
        self._save_arrays()
        self.results["stages"] = {k: dict(v) for k, v in self.stages.status.items()}
        self.results["failures"] = self.stages.failures
        write_json(self.folder / "results.json", jsonable(self.results))
        self._stage_render()

    # -- configuration checks against the library (fail fast, before any training) --
    def _validate_options(self) -> None:
        c = self.config
        for spec in self.specs:
            if spec.kind != "autoencoder":
                continue
            try:
                from koopman_uq.models import model_class

                cls = model_class("autoencoder")
            except ImportError:
                return  # recorded by the fit stage
            _check_keywords(cls, spec.params, f"autoencoder.{spec.group}.options")
        if c["evaluation"]["enabled"] and c["evaluation"]["options"]:
            try:
                from koopman_uq.evaluation import evaluate_tubes
            except ImportError:
                return
            opts = set(c["evaluation"]["options"])
            reserved = {"model", "methods", "trajectories", "times", "model_name"} & opts
            if reserved:
                raise ConfigError(f"evaluation.options may not set {sorted(reserved)}: the pipeline "
                                  "sets them; remove them from the config")
            _check_keywords(evaluate_tubes, c["evaluation"]["options"], "evaluation.options")

    # -- stages --
    def _stage_data(self) -> bool:
        c = self.config
        with self.stages.run("data") as st:
            from koopman_uq.systems.datasets import paper_dataset

            d = c["data"]
            data = paper_dataset(seed=d["seed"], n_trajectories=d["n_trajectories"], n_steps=d["n_steps"],
                                 input_sign=d["input_sign"])
            data.save(self.folder / "data.npz")
            self.data = data
            self.train, self.validation, self.test_split = data.split(
                tuple(c["run"]["split_fractions"]), seed=c["run"]["split_seed"])
            self.results["data"] = {
                "file": "data.npz", "source": "koopman_uq.systems.datasets.paper_dataset",
                "seed": d["seed"], "n_trajectories": data.n_trajectories, "n_steps": data.n_steps,
                "dt": data.dt, "input_sign": d["input_sign"], "n_pairs": data.n_pairs,
                "split": {"fractions": c["run"]["split_fractions"], "seed": c["run"]["split_seed"],
                          "n_trajectories": [self.train.n_trajectories, self.validation.n_trajectories,
                                             self.test_split.n_trajectories]},
                "state_names": list(data.state_names), "input_names": list(data.input_names),
            }
        self._tick("data")
        return st["status"] == "ok"

    def _stage_test(self) -> bool:
        c = self.config
        with self.stages.run("test_trajectory") as st:
            from koopman_uq.systems.datasets import paper_test

            t = c["test"]
            test = paper_test(signal=t["signal"], n_steps=t["n_steps"], input_sign=c["data"]["input_sign"])
            self.test = test
            self.x_true = test.x[0]
            self.u_test = test.u[0]
            self.t = np.arange(test.n_steps + 1) * test.dt
            self.arrays["test/t"] = self.t
            self.arrays["test/x"] = self.x_true
            self.arrays["test/u"] = self.u_test
            self.results["test"] = {
                "x0": self.x_true[0].tolist(), "signal": t["signal"], "n_steps": test.n_steps,
                "dt": test.dt, "horizons_s": t["horizons_s"], "set_times_s": t["set_times_s"],
                "report_times_s": t["report_times_s"], "arrays": "arrays.npz (test/t, test/x, test/u)",
            }
        self._tick("test trajectory")
        return st["status"] == "ok"

    def _stage_fit(self, spec: ModelSpec, seed: int) -> None:
        entry: dict[str, Any] = {"status": "failed"}
        self.results["models"][spec.name]["seeds"][str(seed)] = entry
        with self.stages.run(f"fit/{spec.name}/seed{seed}") as st:
            from koopman_uq.models import model_class

            cls = model_class(spec.kind)
            kwargs = dict(spec.params, random_state=seed)
            if spec.kind == "autoencoder" and self.fit_progress is not None:
                kwargs["progress"] = self.fit_progress(f"{spec.name} seed {seed}")
            model = cls(**kwargs)
            model.fit(self.train, self.validation)
            info = dict(getattr(model, "fit_info_", {}) or {})
            info["split"] = {"fractions": list(self.config["run"]["split_fractions"]),
                             "seed": self.config["run"]["split_seed"]}
            info["data"] = {"file": "../../data.npz", "seed": self.config["data"]["seed"]}
            model.fit_info_ = info
            folder = self.folder / "models" / f"{spec.name}-seed{seed}"
            model.save(folder)
            self.fit_info[f"{spec.name}/seed{seed}"] = jsonable(info)
            rollout = model.predict(self.x_true[0], self.u_test)
            x_hat = np.asarray(rollout.x, dtype=float)
            self.arrays[f"pred/{spec.name}/seed{seed}"] = x_hat
            self.models[(spec.name, seed)] = (model, rollout)
            entry.update({
                "status": "ok", "model_dir": f"models/{spec.name}-seed{seed}",
                "metrics": trajectory_metrics(self.x_true, x_hat, self.test.dt,
                                              self.config["test"]["horizons_s"]),
                "spectral_radius": float(model.spectral_radius),
                "n_lifted": int(model.n_lifted_),
                "fit": _deterministic_fit_info(info),
            })
        if st["status"] != "ok":
            entry["error"] = st["error"]
        self._tick(f"fit {spec.name} seed {seed}")

    def _summarise(self, spec: ModelSpec) -> None:
        res = self.results["models"][spec.name]
        ok = [s for s in res["seeds"].values() if s["status"] == "ok"]
        summary: dict[str, Any] = {"n_seeds": len(ok), "n_failed": len(res["seeds"]) - len(ok)}
        for h in self.config["test"]["horizons_s"]:
            key = _hkey(h)
            per = {m: np.array([s["metrics"][key][m] for s in ok], dtype=float).reshape(len(ok), -1)
                   for m in ("ME", "MSE")} if ok else {}
            summary[key] = {}
            for m, arr in per.items():
                summary[key][m] = {
                    "mean": arr.mean(axis=0).tolist(),
                    "std": (arr.std(axis=0, ddof=1) if len(ok) > 1 else np.zeros(arr.shape[1])).tolist(),
                    "min": arr.min(axis=0).tolist(), "max": arr.max(axis=0).tolist(),
                }
        if ok:
            rho = np.array([s["spectral_radius"] for s in ok])
            summary["spectral_radius"] = {"mean": float(rho.mean()), "min": float(rho.min()),
                                          "max": float(rho.max())}
        res["summary"] = summary

    def _stage_certify(self, spec: ModelSpec, seed: int) -> None:
        cert_entry: dict[str, Any] = {"seed": seed, "status": "failed"}
        self.results["models"][spec.name]["certification"][str(seed)] = cert_entry
        name = f"certify/{spec.name}/seed{seed}"
        if (spec.name, seed) not in self.models:
            cert_entry["error"] = "the model's fit failed"
            self.stages.skip(name, "the model's fit failed")
            self._tick(f"certify {spec.name}")
            return
        model, rollout = self.models[(spec.name, seed)]
        with self.stages.run(name) as st:
            from koopman_uq.certify.certificate import certify

            c = self.config["certify"]
            calibration = self._calibration_data()
            cert = certify(model, self.train, validation=self.validation, calibration=calibration,
                           methods=c["methods"] or None, lipschitz_solver=c["lipschitz_solver"],
                           max_steps=c["max_steps"], calibration_record=self.results.get("calibration_data"))
            cert.save(self.folder / "models" / f"{spec.name}-seed{seed}")
            self.certificates[(spec.name, seed)] = cert
            cert_entry.update(certificate_summary(cert))
            # parts of a certificate that failed without failing `certify` are failures of their own
            if cert.lipschitz_error:
                self.stages.record(f"lipschitz/{spec.name}/seed{seed}", "failed", cert.lipschitz_error)
            for method, error in cert.method_errors.items():
                if error.startswith("UnstableModelError"):
                    # a finding, not a failure: the set does not exist for this model (e.g. the
                    # paper's invariant set when no alpha(s) < 1); recorded and reported as such
                    self.stages.record(f"tube/{spec.name}/seed{seed}/{method}", NO_SET, error)
                else:
                    self.stages.record(f"tube/{spec.name}/seed{seed}/{method}", "failed", error)
            radii = cert.radii(model, self.x_true[0], self.u_test, rollout)
            err = np.linalg.norm(self.x_true - np.asarray(rollout.x), axis=-1)
            cert_entry["error_norm"] = err
            cert_entry["methods"] = {
                m: tube_summary(tr, err, self.test.dt, self.config["test"]["report_times_s"],
                                self.x_true, np.asarray(rollout.x))
                for m, tr in radii.items()}
            cert_entry["status"] = "ok"
        if st["status"] != "ok":
            cert_entry["error"] = st["error"]
        self._tick(f"certify {spec.name}")

    def _calibration_data(self):
        """The trajectories that calibrate the conformal tubes (drawn once, on first use)."""
        c = self.config["certify"]
        if c["calibration"] == "test":
            return self.test_split
        if c["calibration"] == "validation":
            return self.validation
        if self.calibration is None:
            # the same function as `koopman-uq certify` without --calibration (certify/calibration.py)
            from koopman_uq.certify.calibration import simulated_calibration
            from koopman_uq.systems.vanderpol import VanDerPol

            cal = simulated_calibration(
                VanDerPol(input_sign=self.config["data"]["input_sign"]), self.config["test"]["n_steps"],
                seed=c["calibration_seed"], n_trajectories=c["calibration_trajectories"])
            self.calibration = cal.data
            self.results["calibration_data"] = cal.record
        return self.calibration

    def _stage_evaluation_data(self) -> bool:
        """The held-out trajectories every model is evaluated on (issue 6), drawn once."""
        with self.stages.run("evaluation_data") as st:
            from koopman_uq.evaluation import heldout_trajectories
            from koopman_uq.systems.vanderpol import VanDerPol

            e = self.config["evaluation"]
            self.heldout = heldout_trajectories(
                n_trajectories=e["n_trajectories"], n_steps=self.config["test"]["n_steps"], seed=e["seed"],
                system=VanDerPol(input_sign=self.config["data"]["input_sign"]))
            self.results["evaluation_data"] = {
                "source": "koopman_uq.evaluation.heldout_trajectories", "seed": e["seed"],
                "n_trajectories": self.heldout.n_trajectories, "n_steps": self.heldout.n_steps}
        return st["status"] == "ok"

    def _stage_evaluate(self, spec: ModelSpec, seed: int) -> None:
        name = f"evaluation/{spec.name}/seed{seed}"
        per_model = self.results["evaluation"].setdefault(spec.name, {})
        if (spec.name, seed) not in self.certificates or self.heldout is None:
            reason = "no certificate for this model" if (spec.name, seed) not in self.certificates \
                else "no held-out trajectories"
            self.stages.skip(name, reason)
            per_model[str(seed)] = {"seed": seed, "status": "skipped", "error": reason}
            self._tick(f"evaluate {spec.name}")
            return
        model, _ = self.models[(spec.name, seed)]
        cert = self.certificates[(spec.name, seed)]
        entry: dict[str, Any] = {"seed": seed, "status": "failed"}
        per_model[str(seed)] = entry
        with self.stages.run(name) as st:
            from koopman_uq.evaluation import evaluate_tubes

            table = evaluate_tubes(model, cert.methods, self.heldout,
                                   times=tuple(self.config["test"]["report_times_s"]), model_name=spec.label,
                                   **self.config["evaluation"]["options"])
            entry.update({"status": "ok", "table": _without_timings(table.to_dict())})
            for row in table.rows:
                if row.error:
                    self.stages.record(f"{name}/{row.method}", "failed", row.error)
        if st["status"] != "ok":
            entry["error"] = st["error"]
        self._tick(f"evaluate {spec.name}")

    def _stage_control(self, spec: ModelSpec, seed: int) -> None:
        """The closed-loop page (experiments/control.py) on the first certified EDMD model."""
        c = self.config["control"]
        if not c["enabled"] or spec.kind != "edmd" or "control" in self.results \
                or (spec.name, seed) not in self.certificates:
            return
        with self.stages.run(f"control/{spec.name}/seed{seed}"):
            from koopman_uq.experiments.control import control_record

            model, cert = self.models[(spec.name, seed)][0], self.certificates[(spec.name, seed)]
            record = control_record(model, cert, c, input_sign=self.config["data"]["input_sign"])
            self.results["control"] = {"model": spec.name, "seed": seed, **record}

    def _save_arrays(self) -> None:
        def write(tmp: Path) -> None:
            with open(tmp, "wb") as fh:
                np.savez(fh, **self.arrays)

        atomic_write(self.folder / "arrays.npz", write)

    def _stage_render(self) -> None:
        from koopman_uq.report import write_figures, write_report, write_tables

        with self.stages.run("tables"):
            write_tables(self.folder)
        with self.stages.run("figures"):
            write_figures(self.folder)
        # the report lists the stages, so it is rendered after the manifest knows them
        self.results["stages"] = {k: dict(v) for k, v in self.stages.status.items()}
        self.results["failures"] = self.stages.failures
        write_json(self.folder / "results.json", jsonable(self.results))
        with self.stages.run("report"):
            write_json(self.folder / "manifest.json", jsonable({
                **json.loads((self.folder / "manifest.json").read_text(encoding="utf-8")),
                "stages": self.stages.status, "timings_s": self.stages.timings,
                "cpu_timings_s": self.stages.cpu_timings, "load_average": {"start": None, "end": _load()},
                "seeds": self.seeds_record(), "wall_s": round(time.perf_counter() - self.t_start, 3)}))
            write_report(self.folder)
        self._tick("tables, figures, report")


# --- metrics and summaries -----------------------------------------------------------------------

def _hkey(h: float) -> str:
    return f"{h:g}s"


def trajectory_metrics(x_true: np.ndarray, x_hat: np.ndarray, dt: float, horizons_s) -> dict:
    """Per-state ME = max |x - x_hat| and MSE = mean (x - x_hat)^2 over steps 0..round(h/dt).

    x_true, x_hat : (T+1, n). Returns {"7s": {"ME": [n], "MSE": [n], "n_steps": k}, ...}.
    """
    out = {}
    for h in horizons_s:
        k = int(round(h / dt))
        err = x_true[: k + 1] - x_hat[: k + 1]
        with np.errstate(over="ignore", invalid="ignore"):
            out[_hkey(h)] = {"ME": np.max(np.abs(err), axis=0).tolist(),
                             "MSE": np.mean(err**2, axis=0).tolist(), "n_steps": k}
    return out


_VOLATILE = ("time", "thread", "version", "device", "progress")


def _deterministic_fit_info(info: dict) -> dict:
    """The scalar parts of fit_info_ that depend only on data, configuration and seed (no timings,
    thread counts or versions, no loss histories: those stay in the model folder's model.json)."""
    keep = {}
    for k, v in info.items():
        if any(word in k.lower() for word in _VOLATILE) or k.endswith("_s") or k in ("split", "data"):
            continue
        if isinstance(v, dict):
            v = _deterministic_fit_info(v)
        elif isinstance(v, list | tuple | np.ndarray):
            continue
        keep[k] = v
    return jsonable(keep)


def certificate_summary(cert) -> dict:
    """The numbers of H3's Certificate for results.json (no timings, no big arrays)."""
    lip = cert.lipschitz
    inv = cert.invariant
    W = cert.residual
    return jsonable({
        "lipschitz": None if lip is None else {
            k: lip.get(k) for k in ("value", "lower", "trivial", "sdp_value", "solver", "status",
                                    "certified", "max_eig", "margin", "method", "solver_status")},
        "lipschitz_error": cert.lipschitz_error,
        "r_max": cert.r_max, "r_max_split": cert.r_max_split, "r_max_validation": cert.r_max_validation,
        "w_max": W.w_max, "residual_kind": W.kind, "residual_split": W.split,
        "residual_check": None if W.check is None else W.check.to_dict(),
        "spectral_radius": cert.spectral_radius,
        "invariant_exists": bool(inv.exists), "invariant_status": inv.status,
        "invariant_message": inv.message, "invariant_s": inv.s,
        "invariant_alpha": inv.alpha if inv.exists else inv.best_alpha,
        "invariant_best_s": inv.best_s, "invariant_norm2_upper": inv.norm2_upper,
        "invariant_norm2_lower": inv.norm2_lower,
        "default_method": cert.default_method,
        "method_errors": dict(cert.method_errors),
        "calibration": cert.splits,
        "warnings": [],
    })


def tube_summary(tr, err: np.ndarray, dt: float, report_times_s, x_true, x_hat) -> dict:
    """Radius per step, coverage and tightness of one tube on the test trajectory."""
    radius = np.asarray(tr.radius, dtype=float)
    n = min(radius.size, err.size)
    r, e = radius[:n], err[:n]
    inside = e <= r
    viol = np.flatnonzero(~inside)
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(e > 0, r / e, np.inf)
    finite_ratio = ratio[np.isfinite(ratio)]
    out: dict[str, Any] = {
        "guarantee": tr.guarantee, "assumption": tr.assumption, "level": tr.level,
        "warnings": list(tr.warnings),
        "radius": r, "lower": None if tr.lower is None else np.asarray(tr.lower, dtype=float)[:n],
        "radius_at": {f"{t:g}s": (float(r[int(round(t / dt))]) if int(round(t / dt)) < n else None)
                      for t in report_times_s},
        "horizon_s": float(tr.horizon(dt)),
        "first_infinite_s": (float(np.flatnonzero(~np.isfinite(r))[0] * dt)
                             if np.any(~np.isfinite(r)) else None),
        "coverage": {
            "fraction_inside": float(inside.mean()), "n_steps": int(n),
            "first_violation_step": int(viol[0]) if viol.size else None,
            "first_violation_s": float(viol[0] * dt) if viol.size else None,
            "median_ratio": float(np.median(finite_ratio)) if finite_ratio.size else None,
            "max_ratio": float(np.max(finite_ratio)) if finite_ratio.size else None,
        },
    }
    try:  # H3's coverage check, recorded beside ours (it refuses a diverged prediction)
        from koopman_uq.certify.coverage import check_coverage

        rep = check_coverage(x_true[:n], x_hat[:n], r)
        out["coverage_report"] = rep.summary()
    except (ImportError, KoopmanUQError) as exc:
        out["coverage_report"] = {"error": _describe(exc)}
    return out


# --- evaluation (issue 6) ------------------------------------------------------------------------

def _without_timings(obj):
    """``obj`` without its wall-clock fields (``time_s``), so results.json is reproducible."""
    if isinstance(obj, dict):
        return {k: _without_timings(v) for k, v in obj.items() if k != "time_s"}
    if isinstance(obj, list):
        return [_without_timings(v) for v in obj]
    return obj


def _check_keywords(fn, keywords: dict, where: str) -> None:
    sig = inspect.signature(fn)
    if any(p.kind is p.VAR_KEYWORD for p in sig.parameters.values()):
        return
    unknown = sorted(set(keywords) - set(sig.parameters))
    if unknown:
        raise ConfigError(f"{where}: unknown keyword(s) {unknown} for {getattr(fn, '__name__', fn)}; "
                          f"known: {sorted(k for k in sig.parameters if k != 'self')}")


__all__ = ["ModelSpec", "RunResult", "model_specs", "run_reproduction", "trajectory_metrics", "jsonable",
           "as_array", "environment", "KoopmanUQError"]
