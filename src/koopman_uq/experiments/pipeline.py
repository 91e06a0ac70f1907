"""The paper's experiment end to end (SPEC §1-2), writing the run folder of SPEC §3.

The stages (data, fits, certifications, evaluations: `koopman_uq.experiments.stages`) are tasks of a
`koopman_uq.engine` session: in this process (``workers=1``), on an embedded Dask cluster or on a
running one; `_Graph.submit_all` is the one place that lists them and their dependencies. Files are
written here, by the client, from the stages' outcomes, and ``results.json`` is assembled in the
graph's order, so the run folder does not depend on the engine or on the order tasks finish in.

``run_reproduction(config, out)`` builds the whole run in a sibling folder ``<out>.partial-<pid>``
and renames it onto ``out`` only when every stage has run and ``manifest.json`` says ``complete``;
an interrupted run never leaves a folder that looks complete, and an existing complete run is
replaced only after the new one completes. A stage that fails (a fit that raises, an SDP that
fails, an unstable model, a missing module) is recorded in ``results.json`` and ``manifest.json``
and the run goes on with the other models.

What does not depend on the model is computed once for all models: the model-free tubes (the reach
tubes, `tubes.base.AbstractModelFreeTube`) are fitted by one task (``model_free_tubes``, which also
propagates them along the test trajectory) and restored by every certificate, and their reach sets
along the held-out trajectories are tasks of their own (``reach_sets/trajA-B``, parts of `REACH_PART`
trajectories) whose results every model's evaluation uses; both run beside the fits. In the
manifest's ``stage_totals_s`` their times count as certify and evaluation time.

``results.json`` holds only numbers that depend on the configuration and the seeds (no timings):
the same configuration gives the same file. Timings go to ``manifest.json``. In the JSON files a
non-finite number (an infinite radius, a diverged error) is written as ``null``.
"""

from __future__ import annotations

import datetime as _dt
import json
import logging
import os
import platform
import shutil
import subprocess
import sys
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from koopman_uq import engine as _engine
from koopman_uq.exceptions import ConfigError, KoopmanUQError
from koopman_uq.experiments import stages as st
from koopman_uq.experiments.config import TRAININGS, dumps_toml
from koopman_uq.experiments.reference import PAPER_TABLE_I
from koopman_uq.experiments.stages import (
    NO_SET,
    StageOutcome,
    as_array,
    certificate_summary,
    jsonable,
    trajectory_metrics,
    tube_summary,
)
from koopman_uq.io import atomic_write, write_json, write_text

logger = logging.getLogger(__name__)

RUN_MARKER = "koopman-uq reproduce"  # manifest["tool"]: identifies a folder we may replace
# The model-free tubes (the reach tubes: they ignore the model) are fitted once for all models, and
# their reach sets along the held-out trajectories are computed once, in parts of REACH_PART
# trajectories (a fixed size: the stages, hence results.json, do not depend on the workers); their
# times count in the certify and evaluation totals of the manifest
MODEL_FREE, REACH_SETS, REACH_PART = "model_free_tubes", "reach_sets", 5
_TOTAL_OF = {MODEL_FREE: "certify", REACH_SETS: "evaluation"}
RESULTS_SCHEMA = 1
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


# --- stage bookkeeping ---------------------------------------------------------------------------

@dataclass
class _Ledger:
    """Status and timing of every stage (and of the parts of stages), in the graph's order."""

    status: dict[str, dict] = field(default_factory=dict)
    timings: dict[str, float] = field(default_factory=dict)
    cpu_timings: dict[str, float] = field(default_factory=dict)  # CPU time of the process that ran it

    def add(self, outcome: StageOutcome) -> None:
        self.status[outcome.name] = {"status": outcome.status, "error": outcome.error}
        if outcome.status != st.SKIPPED:
            self.timings[outcome.name] = outcome.seconds
            self.cpu_timings[outcome.name] = outcome.cpu_seconds
        for name, status, error in outcome.parts:
            self.status[name] = {"status": status, "error": error}

    def time(self, name: str, t0: float, c0: float) -> None:
        self.status.setdefault(name, {"status": st.OK, "error": None})
        self.timings[name] = round(time.perf_counter() - t0, 3)
        self.cpu_timings[name] = round(time.process_time() - c0, 3)

    @property
    def failures(self) -> list[dict]:
        return [{"stage": k, **v} for k, v in self.status.items() if v["status"] == st.FAILED]

    def totals(self) -> dict[str, float]:
        """Seconds per kind of stage (data, fit, certify, evaluation, ...), summed over its tasks."""
        out: dict[str, float] = {}
        for name, sec in self.timings.items():
            group = name.split("/", 1)[0]
            group = _TOTAL_OF.get(group, group)
            out[group] = round(out.get(group, 0.0) + sec, 3)
        return out


# --- the pipeline --------------------------------------------------------------------------------

def run_reproduction(config: dict, out: str | os.PathLike, progress: Progress | None = None,
                     on_stage: Callable[[str, str, float, str | None], None] | None = None,
                     fit_progress: Callable[[str], Progress | None] | None = None,
                     command: list[str] | None = None, *, workers: int | None = 1,
                     scheduler: str | None = None, engine: _engine.Engine | None = None) -> RunResult:
    """Run the experiment of ``config`` (see `load_config`) and write the run folder ``out``.

    progress : ``progress(n_done, n_total, message)`` over the stages (None: silent).
    on_stage : ``on_stage(name, status, seconds, error)`` after every stage, as it finishes.
    fit_progress : ``fit_progress(label)`` returns the ``progress`` callable handed to an
        autoencoder's fit (None: silent; used only when the stages run in this process).
    command : the command line, recorded in the manifest.
    workers, scheduler : where the stages run (`koopman_uq.engine.session`): 1 (default) in this
        process, N on an embedded cluster of N worker processes, None the cores available; or the
        address of a running Dask scheduler. ``engine``: an open engine instead.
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
        manifest = {"tool": RUN_MARKER, "complete": False, "started_utc": started, "command": command,
                    "config_name": config["run"]["name"], "environment": environment()}
        write_json(partial / "manifest.json", manifest)
        write_json(partial / "config.json", config)
        write_text(partial / "config.toml", dumps_toml(config))
        _validate_options(config)
        if engine is None:
            with _engine.session(workers=workers, scheduler=scheduler) as eng:
                graph = _Graph(config, partial, eng, progress, on_stage, fit_progress, t_start)
                graph.run()
        else:
            graph = _Graph(config, partial, engine, progress, on_stage, fit_progress, t_start)
            graph.run()
        ledger = graph.ledger
        manifest.update({
            "environment": environment(),  # again: torch's thread count is known once it is imported
            "engine": graph.engine_info,
            "section_timings": graph.section_timings,
            "seeds": graph.seeds_record(),
            "stages": ledger.status,
            "timings_s": ledger.timings,
            "cpu_timings_s": ledger.cpu_timings,
            "stage_totals_s": ledger.totals(),
            "load_average": {"start": load_start, "end": _load()},
            "fit_info": graph.fit_info,
            "failures": ledger.failures,
            "wall_s": round(time.perf_counter() - t_start, 3),
            "finished_utc": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
            "complete": True,
        })
        write_json(partial / "manifest.json", jsonable(manifest))  # last: marks the folder complete
        _swap_into_place(partial, out)
    except BaseException:
        shutil.rmtree(partial, ignore_errors=True)
        raise
    return RunResult(path=out, ok=not ledger.failures, failures=tuple(ledger.failures),
                     timings=dict(ledger.timings), wall_s=time.perf_counter() - t_start)


def _validate_options(config: dict) -> None:
    """Configuration checks against the library (fail fast, before any training)."""
    for spec in model_specs(config):
        if spec.kind != "autoencoder":
            continue
        try:
            from koopman_uq.models import model_class

            cls = model_class("autoencoder")
        except ImportError:
            return  # recorded by the fit stage
        st.check_keywords(cls, spec.params, f"autoencoder.{spec.group}.options")
    e = config["evaluation"]
    if e["enabled"] and e["options"]:
        try:
            from koopman_uq.evaluation import evaluate_tubes
        except ImportError:
            return
        reserved = {"model", "methods", "trajectories", "times", "model_name", "propagations"} \
            & set(e["options"])
        if reserved:
            raise ConfigError(f"evaluation.options may not set {sorted(reserved)}: the pipeline "
                              "sets them; remove them from the config")
        st.check_keywords(evaluate_tubes, e["options"], "evaluation.options")


# Tasks of the graph. Each takes the outcomes of the stages it depends on (the engine waits for them)
# and skips itself when one of them failed.

def _data_task(config):
    return st.run_stage("data", st.data_stage, config)


def _test_task(config):
    return st.run_stage("test_trajectory", st.test_stage, config)


def _heldout_task(name, config, n_trajectories, seed):
    body = st.calibration_stage if name == "calibration_data" else st.heldout_stage
    return st.run_stage(name, body, config, n_trajectories, seed)


def _fit_task(spec, seed, data, test, config, progress=None, pretrained=None):
    return st.run_stage(f"fit/{spec.name}/seed{seed}", st.fit_stage, spec, seed, data, test, config, progress,
                        pretrained, failed_record=lambda e: {"status": st.FAILED, "error": e})


def _model_free_task(config, data, calibration, test):
    return st.run_stage(MODEL_FREE, st.model_free_stage, config, data, calibration, test)


def _reach_sets_task(name, shared, heldout, idx, config):
    if not shared.ok or not heldout.ok:
        return st.skipped(name, "no shared model-free tubes" if not shared.ok else "no held-out trajectories")
    return st.run_stage(name, st.reach_sets_stage, shared, heldout, idx, config)


def _certify_task(spec, seed, fit, data, calibration, test, config, shared=None):
    name = f"certify/{spec.name}/seed{seed}"
    if not fit.ok:
        reason = "the model's fit failed"
        return st.skipped(name, reason, record={"seed": seed, "status": st.FAILED, "error": reason})
    return st.run_stage(name, st.certify_stage, spec, seed, fit, data, calibration, test, config, shared,
                        failed_record=lambda e: {"seed": seed, "status": st.FAILED, "error": e})


def _evaluate_task(spec, seed, fit, cert, heldout, config, *reach_sets):
    name = f"evaluation/{spec.name}/seed{seed}"
    if not cert.ok or not heldout.ok:
        reason = "no certificate for this model" if not cert.ok else "no held-out trajectories"
        return st.skipped(name, reason, record={"seed": seed, "status": st.SKIPPED, "error": reason})
    return st.run_stage(name, st.evaluate_stage, spec, seed, fit, cert, heldout, config, reach_sets,
                        failed_record=lambda e: {"seed": seed, "status": st.FAILED, "error": e})


def _pretraining_sources(specs: list[ModelSpec]) -> dict[tuple[str, int], tuple[str, int]]:
    """``(koopman spec, seed) -> (reconstruction spec, seed)`` where the reconstruction fit is exactly
    the koopman fit's pretraining (`AutoencoderKoopman.pretraining_params`): trained once, used twice.
    Reconstruction specs come first in `model_specs`, so the source is always submitted before."""
    try:
        from koopman_uq.models import model_class

        cls = model_class("autoencoder")
    except ImportError:
        return {}
    out = {}
    recon = [s for s in specs if s.kind == "autoencoder" and s.group == "reconstruction"]
    for spec in specs:
        if spec.kind != "autoencoder" or spec.group != "koopman" \
                or cls(**spec.params).joint_optimizer != "adam":
            continue
        for seed in spec.seeds:
            mine = cls(**spec.params, random_state=seed).pretraining_params()
            for r in recon:
                if seed in r.seeds and cls(**r.params, random_state=seed).pretraining_params() == mine:
                    out[(spec.name, seed)] = (r.name, seed)
                    break
    return out


@dataclass(frozen=True)
class Section:
    """An extra part of the reproduction, run as a task, whose record becomes ``results[key]``.

    ``compute(config)``, or with ``model=True`` ``compute(config, spec, seed, model, certificate)`` on
    the first certified (spec, seed) that ``select(spec)`` accepts; a module-level function (it may run
    on another machine) that returns a JSON-able record. ``enabled(config)`` says whether the run has
    it. The stage is named ``key`` (``key/<spec>/seed<k>`` with a model); a failure is recorded there.
    """

    key: str
    compute: Callable
    enabled: Callable[[dict], bool] = field(default=lambda config: True)
    model: bool = False
    select: Callable[[ModelSpec], bool] = field(default=lambda spec: True)


def _noise_section(config: dict):
    from koopman_uq.experiments.noise import noise_section

    return noise_section(config)


def _control_section(config: dict, spec, seed: int, model, cert) -> dict:
    from koopman_uq.experiments.control import control_record

    return control_record(model, cert, config["control"], input_sign=config["data"]["input_sign"])


# --- hooks: the extra sections of other issues, one line each (``SECTIONS.append(Section(...))``) ---
SECTIONS: list[Section] = []
SECTIONS.append(Section("noise", _noise_section, enabled=lambda c: c["noise"]["enabled"]))  # issue 11
SECTIONS.append(Section("control", _control_section, enabled=lambda c: c["control"]["enabled"], model=True,
                        select=lambda spec: spec.kind == "edmd"))  # issue 12: the closed-loop page
# --- end of hooks ---


def _section_task(name, compute, config, *model_args):
    if model_args:
        spec, seed, fit, cert = model_args
        if not cert.ok:
            return st.skipped(name, "no certificate for this model")
        return st.run_stage(name, lambda: st.Produced(record=compute(config, spec, seed, fit.value[0],
                                                                     cert.value)))
    return st.run_stage(name, lambda: st.Produced(record=compute(config)))


def _fit_cost(spec: ModelSpec) -> int:
    """A rough relative cost of one fit: the scheduler starts the longest first (shorter tail)."""
    if spec.kind != "autoencoder":
        return 1
    return int(spec.params.get("hidden", 60)) * (4 if spec.group == "koopman" else 1)


class _Graph:
    """The stages of one run as tasks of an engine, and the assembly of their outcomes."""

    def __init__(self, config, folder: Path, eng: _engine.Engine, progress, on_stage, fit_progress,
                 t_start: float):
        self.config = config
        self.folder = folder
        self.eng = eng
        self.engine_info = eng.describe()
        self.progress = progress
        self.on_stage = on_stage
        self.fit_progress = fit_progress if not eng.distributed else None
        self.specs = model_specs(config)
        self.ledger = _Ledger()
        self.order: list[str] = []  # stage names in the graph's order
        self.section_timings: dict[str, dict] = {}
        self.outcomes: dict[str, StageOutcome] = {}  # without values (those are written or passed on)
        self.fit_info: dict[str, dict] = {}
        self.arrays: dict[str, np.ndarray] = {}
        self.t_start = t_start
        self._done = 0
        n_fit = sum(len(s.seeds) for s in self.specs)
        n_cert = sum(len(s.certify_seeds) for s in self.specs)
        n_eval = n_cert if config["evaluation"]["enabled"] else 0
        self._total = 2 + n_fit + n_cert + n_eval + 1

    def seeds_record(self) -> dict:
        c = self.config
        return {"data": c["data"]["seed"], "split": c["run"]["split_seed"],
                "evaluation": c["evaluation"]["seed"], "calibration": c["certify"]["calibration_seed"],
                "models": {s.name: list(s.seeds) for s in self.specs},
                "certified": {s.name: list(s.certify_seeds) for s in self.specs}}

    def run(self) -> None:
        c = self.config
        data, test = self.eng.submit(_data_task, c, key="data"), self.eng.submit(_test_task, c, key="test")
        self._collect([data, test], ["data", "test_trajectory"])
        order = ["data", "test_trajectory"]
        if self.outcomes["data"].ok and self.outcomes["test_trajectory"].ok:
            order += self.submit_all(data, test)
        else:
            for spec in self.specs:
                name = f"fit/{spec.name}"
                self._finish(st.skipped(name, "data or test trajectory unavailable"))
                order.append(name)
        del data, test
        self.order = order
        for name in order:
            self.ledger.add(self.outcomes[name])
        self._save_arrays()
        self._write_results()
        self._render()

    def submit_all(self, data, test) -> list[str]:
        """Submit every stage after data and test, with its dependencies; collect them as they finish.
        Returns the stage names in the graph's order (that of results.json). The one place that lists
        the stages: a new stage is a task here plus its handling in `_finish`."""
        c, eng = self.config, self.eng
        order: list[str] = []
        tasks = []
        fits: dict[tuple[str, int], Any] = {}
        reuse = _pretraining_sources(self.specs)
        for spec in self.specs:
            for seed in spec.seeds:
                name = f"fit/{spec.name}/seed{seed}"
                progress = self.fit_progress(f"{spec.name} seed {seed}") if self.fit_progress else None
                source = reuse.get((spec.name, seed))  # a koopman fit starts from its reconstruction model
                after = [s for s, k in reuse.items() if k == (spec.name, seed)]
                priority = _fit_cost(spec) + sum(_fit_cost(self._spec(n)) for n, _ in after)
                fits[(spec.name, seed)] = eng.submit(
                    _fit_task, spec, seed, data, test, c, progress,
                    None if source is None else fits[source], key=name, priority=priority)
                tasks.append(fits[(spec.name, seed)])
                order.append(name)
        any_cert = any(s.certify_seeds for s in self.specs)
        evaluate = c["evaluation"]["enabled"]
        heldout = calibration = None
        if evaluate and any_cert:
            e = c["evaluation"]
            heldout = eng.submit(_heldout_task, "evaluation_data", c, e["n_trajectories"], e["seed"],
                                 key="evaluation_data", priority=1000)
            tasks.append(heldout)
            order.append("evaluation_data")
        if any_cert and c["certify"]["calibration"] == "heldout":
            cc = c["certify"]
            calibration = eng.submit(_heldout_task, "calibration_data", c, cc["calibration_trajectories"],
                                     cc["calibration_seed"], key="calibration_data", priority=1000)
            tasks.append(calibration)
            order.append("calibration_data")
        shared, reach_sets = None, []
        if any_cert and st.model_free_names(c):
            # before the short fits, after the long ones have started (they are the critical path)
            shared = eng.submit(_model_free_task, c, data, calibration, test, key=MODEL_FREE, priority=250)
            tasks.append(shared)
            order.append(MODEL_FREE)
            if evaluate:
                for idx in _parts(c["evaluation"]["n_trajectories"], REACH_PART):
                    name = f"{REACH_SETS}/traj{idx.start}-{idx.stop - 1}"
                    reach_sets.append(eng.submit(_reach_sets_task, name, shared, heldout, idx, c, key=name,
                                                 priority=250))
                    tasks.append(reach_sets[-1])
                    order.append(name)
        sections: dict[tuple[str, int], list[Section]] = {}  # model sections: on the first selected model
        for section in SECTIONS:
            where = next(((s.name, seed) for s in self.specs if section.model and section.enabled(c)
                          and section.select(s) for seed in s.certify_seeds), None)
            if where is not None:
                sections.setdefault(where, []).append(section)
        for spec in self.specs:
            for seed in spec.certify_seeds:
                name = f"certify/{spec.name}/seed{seed}"
                fit = fits[(spec.name, seed)]
                cert = eng.submit(_certify_task, spec, seed, fit, data, calibration, test, c, shared,
                                  key=name, priority=2000)
                tasks.append(cert)
                order.append(name)
                if evaluate:
                    name = f"evaluation/{spec.name}/seed{seed}"
                    tasks.append(eng.submit(_evaluate_task, spec, seed, fit, cert, heldout, c, *reach_sets,
                                            key=name, priority=3000))
                    order.append(name)
                for section in sections.get((spec.name, seed), ()):
                    name = f"{section.key}/{spec.name}/seed{seed}"
                    tasks.append(eng.submit(_section_task, name, section.compute, c, spec, seed, fit, cert,
                                            key=name, priority=1500))
                    order.append(name)
                del cert, fit
        for section in SECTIONS:
            if section.enabled(c) and not section.model:
                tasks.append(eng.submit(_section_task, section.key, section.compute, c, key=section.key,
                                        priority=1500))
                order.append(section.key)
        del fits, heldout, calibration, shared, reach_sets
        self._total = 2 + len(tasks) + 1
        self._collect(tasks, order)
        return order

    def _spec(self, name: str) -> ModelSpec:
        return next(s for s in self.specs if s.name == name)

    def _collect(self, handles: list, names: list[str]) -> None:
        """Handle each outcome as its task finishes; let go of every handle once handled (a
        certificate holds every training residual: 140 000 x N floats at the paper's size). A task
        that raised anyway (its worker died, say) is a failed stage, and so are those that needed it."""
        name_of = dict(zip(handles, names, strict=True))
        queue = deque(handles)
        handles.clear()
        for handle in self.eng.as_completed(queue):  # consumes the queue
            name = name_of.pop(handle)
            try:
                outcome = handle.result()
            except Exception as exc:  # noqa: BLE001 - the stage itself never raises: the task was lost
                outcome = _lost(name, exc)
            del handle
            self._finish(outcome)

    def _finish(self, outcome: StageOutcome) -> None:
        """Write what a finished stage produced (files, arrays) and keep its record."""
        name = outcome.name
        kind = name.split("/", 1)[0]
        folder = None
        if outcome.ok and kind == "data":
            outcome.value[0].save(self.folder / "data.npz")
        elif outcome.ok and kind == "test_trajectory":
            test = outcome.value
            self.arrays["test/t"] = np.arange(test.n_steps + 1) * test.dt
            self.arrays["test/x"] = test.x[0]
            self.arrays["test/u"] = test.u[0]
        elif kind == "fit" and outcome.ok:
            model, rollout = outcome.value
            _, spec_name, seed = name.split("/")
            folder = self.folder / "models" / f"{spec_name}-{seed}"
            model.save(folder)
            self.arrays[f"pred/{spec_name}/{seed}"] = np.asarray(rollout.x, dtype=float)
            self.fit_info[f"{spec_name}/{seed}"] = outcome.info.get("fit_info")
        elif kind == "certify" and outcome.ok:
            _, spec_name, seed = name.split("/")
            outcome.value.save(self.folder / "models" / f"{spec_name}-{seed}")
        self.outcomes[name] = outcome.without_value() if kind not in ("data", "test_trajectory") else outcome
        if self.on_stage is not None:
            self.on_stage(name, outcome.status, outcome.seconds, outcome.error)
            for part, status, error in outcome.parts:
                self.on_stage(part, status, 0.0, error)
        self._done += 1
        if self.progress is not None:
            self.progress(min(self._done, self._total), self._total, name)

    # --- results.json, in the graph's order ---
    def _results(self) -> dict:
        c = self.config
        results: dict[str, Any] = {
            "schema": RESULTS_SCHEMA,
            "config_name": c["run"]["name"],
            "notes": ["null in a number array means non-finite: an infinite radius (no bound) or a "
                      "diverged prediction"],
            "paper": {k: dict(v) for k, v in PAPER_TABLE_I.items()},
            "data": _record(self.outcomes.get("data")), "test": _record(self.outcomes.get("test_trajectory")),
            "models": {}, "evaluation": {}, "stages": {}, "failures": [],
        }
        for spec in self.specs:
            res = results["models"][spec.name] = {
                "kind": spec.kind, "label": spec.label, "group": spec.group, "params": spec.params,
                "paper_row": spec.paper_row, "seeds": {}, "summary": {}, "certification": {},
            }
            for seed in spec.seeds:
                o = self.outcomes.get(f"fit/{spec.name}/seed{seed}")
                if o is not None:
                    res["seeds"][str(seed)] = o.record
            if any(f"fit/{spec.name}/seed{seed}" in self.outcomes for seed in spec.seeds):
                res["summary"] = _summary(res["seeds"], c["test"]["horizons_s"])
            for seed in spec.certify_seeds:
                o = self.outcomes.get(f"certify/{spec.name}/seed{seed}")
                if o is not None:
                    res["certification"][str(seed)] = o.record
                o = self.outcomes.get(f"evaluation/{spec.name}/seed{seed}")
                if o is not None:
                    results["evaluation"].setdefault(spec.name, {})[str(seed)] = o.record
        for key in ("evaluation_data", "calibration_data"):
            o = self.outcomes.get(key)
            if o is not None and o.ok:
                results[key] = o.record
        for name in self.order:  # the sections, in the graph's order
            key, o = name.split("/", 1)[0], self.outcomes[name]
            if any(key == s.key for s in SECTIONS) and o.status != st.SKIPPED:
                rest = name.split("/")
                where = {"model": rest[1], "seed": int(rest[2][4:])} if len(rest) == 3 else {}
                record = ({**where, **o.record} if o.ok and isinstance(o.record, dict) else
                          o.record if o.ok else {**where, "status": o.status, "error": o.error})
                # results.json stays a function of the configuration and the seeds: timings go to the
                # manifest (section_timings), from where the report puts them back
                results[key], timings = st.split_timings(record)
                if timings:
                    self.section_timings[key] = timings
        results["stages"] = {k: dict(v) for k, v in self.ledger.status.items()}
        results["failures"] = self.ledger.failures
        return results

    def _write_results(self) -> None:
        write_json(self.folder / "results.json", jsonable(self._results()))

    def _save_arrays(self) -> None:
        arrays = {k: self.arrays[k] for k in sorted(self.arrays, key=_array_order(self.specs))}

        def write(tmp: Path) -> None:
            with open(tmp, "wb") as fh:
                np.savez(fh, **arrays)

        atomic_write(self.folder / "arrays.npz", write)

    def _render(self) -> None:
        from koopman_uq.report import write_figures, write_report, write_tables

        self._local("tables", write_tables)
        # the figures render on the workers (several at once), from the folder's data
        self._local("figures", lambda folder: write_figures(folder, map=self.eng.map))
        # the report lists the stages, so it is rendered after the manifest knows them
        self._write_results()
        write_json(self.folder / "manifest.json", jsonable({
            **json.loads((self.folder / "manifest.json").read_text(encoding="utf-8")),
            "engine": self.engine_info, "section_timings": self.section_timings,
            "stages": self.ledger.status, "timings_s": self.ledger.timings,
            "cpu_timings_s": self.ledger.cpu_timings, "stage_totals_s": self.ledger.totals(),
            "load_average": {"start": None, "end": _load()}, "seeds": self.seeds_record(),
            "wall_s": round(time.perf_counter() - self.t_start, 3)}))
        self._local("report", write_report)
        self._done += 1
        if self.progress is not None:
            self.progress(self._total, self._total, "tables, figures, report")

    def _local(self, name: str, write: Callable[[Path], Any]) -> None:
        """A rendering stage, run here (it reads the run folder)."""
        outcome = st.run_stage(name, lambda: st.Produced(record=write(self.folder)))
        self.ledger.add(outcome)
        if self.on_stage is not None:
            self.on_stage(name, outcome.status, outcome.seconds, outcome.error)


def _lost(name: str, exc: BaseException) -> StageOutcome:
    """The outcome of a task that did not return (its worker died, or a task it needed did)."""
    error = f"task lost: {st.describe(exc)}"
    kind, *rest = name.split("/")
    seed = int(rest[-1][4:]) if rest and rest[-1].startswith("seed") else None
    record = {"status": st.FAILED, "error": error} if kind == "fit" else \
        {"seed": seed, "status": st.FAILED, "error": error} if kind in ("certify", "evaluation") else None
    return StageOutcome(name, st.FAILED, error, 0.0, 0.0, record=record)


def _parts(n: int, size: int) -> list[range]:
    """``range(n)`` in consecutive parts of ``size`` (the last one shorter)."""
    return [range(a, min(a + size, n)) for a in range(0, n, size)]


def _record(outcome: StageOutcome | None):
    return None if outcome is None or not outcome.ok else outcome.record


def _array_order(specs: list[ModelSpec]):
    """arrays.npz in the graph's order: the test, then the predictions by model and seed."""
    rank = {f"pred/{s.name}/seed{seed}": (1, i, j)
            for i, s in enumerate(specs) for j, seed in enumerate(s.seeds)}
    return lambda k: rank.get(k, (0, 0, 0)) if k.startswith("pred/") else (0, 0, 0)


def _summary(seeds: dict, horizons_s) -> dict:
    """Mean, std, min and max over the successful seeds of the per-state ME and MSE."""
    ok = [s for s in seeds.values() if s["status"] == st.OK]
    summary: dict[str, Any] = {"n_seeds": len(ok), "n_failed": len(seeds) - len(ok)}
    for h in horizons_s:
        key = st.hkey(h)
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
    return summary


__all__ = ["SECTIONS", "ModelSpec", "RunResult", "Section", "model_specs", "run_reproduction",
           "trajectory_metrics", "jsonable", "as_array", "certificate_summary", "tube_summary", "environment",
           "KoopmanUQError", "NO_SET"]
