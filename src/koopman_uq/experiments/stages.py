"""The stages of `reproduce`, each a pure function of its inputs returning a `StageOutcome`.

A stage never raises (a KeyboardInterrupt does): its exception becomes ``status="failed"`` with the
error text, and a stage whose input failed is ``"skipped"`` with the reason. The outcome's ``record``
is what goes into ``results.json`` (numbers that depend only on the configuration and the seeds), its
``value`` what dependent stages receive (data, a fitted model, a certificate), ``parts`` the outcomes
of pieces of a stage that failed without failing it (a tube method, a Lipschitz SDP), ``info`` what
goes into ``manifest.json`` only (fit histories with timings). Files are written by the caller from
the outcome, so that a stage can run on any machine of a cluster.
"""

from __future__ import annotations

import dataclasses
import inspect
import logging
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from koopman_uq.exceptions import ConfigError, KoopmanUQError

logger = logging.getLogger(__name__)

OK, FAILED, SKIPPED = "ok", "failed", "skipped"
# status of a tube method whose set provably does not exist for the model (UnstableModelError):
# reported, but not a failure of the run
NO_SET = "does not exist"


@dataclass(frozen=True)
class StageOutcome:
    """What one stage produced (see the module docstring)."""

    name: str
    status: str
    error: str | None
    seconds: float
    cpu_seconds: float
    record: Any = None
    value: Any = field(default=None, repr=False)
    parts: tuple[tuple[str, str, str], ...] = ()  # (name, status, error)
    info: dict = field(default_factory=dict, repr=False)

    @property
    def ok(self) -> bool:
        return self.status == OK

    def without_value(self) -> StageOutcome:
        return dataclasses.replace(self, value=None)


@dataclass(frozen=True)
class Produced:
    """The return value of a stage body: its record, value, parts and manifest info."""

    record: Any = None
    value: Any = None
    parts: tuple[tuple[str, str, str], ...] = ()
    info: dict = field(default_factory=dict)


def run_stage(name: str, body: Callable[..., Produced], *args, failed_record: Callable[[str], Any]
              | None = None, **kwargs) -> StageOutcome:
    """Run ``body(*args, **kwargs)``, timing it; an exception becomes a failed outcome whose record is
    ``failed_record(error)``."""
    t0, c0 = time.perf_counter(), time.process_time()
    try:
        out = body(*args, **kwargs)
    except Exception as exc:  # a failing stage must not stop the run (KeyboardInterrupt does)
        error = describe(exc)
        logger.warning("stage %s failed: %s", name, error)
        logger.debug("traceback of stage %s:\n%s", name, traceback.format_exc())
        return StageOutcome(name, FAILED, error, round(time.perf_counter() - t0, 3),
                            round(time.process_time() - c0, 3),
                            record=failed_record(error) if failed_record is not None else None)
    return StageOutcome(name, OK, None, round(time.perf_counter() - t0, 3),
                        round(time.process_time() - c0, 3), record=out.record, value=out.value,
                        parts=tuple(out.parts), info=dict(out.info))


def skipped(name: str, reason: str, record: Any = None) -> StageOutcome:
    return StageOutcome(name, SKIPPED, reason, 0.0, 0.0, record=record)


def describe(exc: BaseException) -> str:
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


# --- data ----------------------------------------------------------------------------------------

def data_stage(config: dict) -> Produced:
    """The paper's training data and its split. value: ``(data, train, validation, test_split)``."""
    from koopman_uq.systems.datasets import paper_dataset

    c, d = config, config["data"]
    data = paper_dataset(seed=d["seed"], n_trajectories=d["n_trajectories"], n_steps=d["n_steps"],
                         input_sign=d["input_sign"])
    train, validation, test_split = data.split(tuple(c["run"]["split_fractions"]),
                                               seed=c["run"]["split_seed"])
    record = {
        "file": "data.npz", "source": "koopman_uq.systems.datasets.paper_dataset",
        "seed": d["seed"], "n_trajectories": data.n_trajectories, "n_steps": data.n_steps,
        "dt": data.dt, "input_sign": d["input_sign"], "n_pairs": data.n_pairs,
        "split": {"fractions": c["run"]["split_fractions"], "seed": c["run"]["split_seed"],
                  "n_trajectories": [train.n_trajectories, validation.n_trajectories,
                                     test_split.n_trajectories]},
        "state_names": list(data.state_names), "input_names": list(data.input_names),
    }
    return Produced(record=record, value=(data, train, validation, test_split))


def test_stage(config: dict) -> Produced:
    """The paper's test trajectory. value: the one-trajectory TrajectorySet."""
    from koopman_uq.systems.datasets import paper_test

    t = config["test"]
    test = paper_test(signal=t["signal"], n_steps=t["n_steps"], input_sign=config["data"]["input_sign"])
    record = {
        "x0": test.x[0, 0].tolist(), "signal": t["signal"], "n_steps": test.n_steps,
        "dt": test.dt, "horizons_s": t["horizons_s"], "set_times_s": t["set_times_s"],
        "report_times_s": t["report_times_s"], "arrays": "arrays.npz (test/t, test/x, test/u)",
    }
    return Produced(record=record, value=test)


def heldout_stage(config: dict, n_trajectories: int, seed: int) -> Produced:
    """Fresh trajectories as long as the test, on which every model is evaluated. value: TrajectorySet."""
    from koopman_uq.evaluation import heldout_trajectories
    from koopman_uq.systems.vanderpol import VanDerPol

    ts = heldout_trajectories(n_trajectories=n_trajectories, n_steps=config["test"]["n_steps"], seed=seed,
                              system=VanDerPol(input_sign=config["data"]["input_sign"]))
    record = {"source": "koopman_uq.evaluation.heldout_trajectories", "seed": seed,
              "n_trajectories": ts.n_trajectories, "n_steps": ts.n_steps}
    return Produced(record=record, value=ts)


def calibration_stage(config: dict, n_trajectories: int, seed: int) -> Produced:
    """Fresh calibration trajectories as long as the test: the same function as `koopman-uq certify`
    without --calibration (`koopman_uq.certify.calibration`). value: TrajectorySet."""
    from koopman_uq.certify.calibration import simulated_calibration
    from koopman_uq.systems.vanderpol import VanDerPol

    cal = simulated_calibration(VanDerPol(input_sign=config["data"]["input_sign"]), config["test"]["n_steps"],
                                seed=seed, n_trajectories=n_trajectories)
    return Produced(record=cal.record, value=cal.data)


# --- fit, certify, evaluate ----------------------------------------------------------------------

def fit_stage(spec, seed: int, data: StageOutcome, test: StageOutcome, config: dict,
              progress: Callable | None = None, pretrained: StageOutcome | None = None) -> Produced:
    """Fit one model of ``spec`` with ``seed`` and predict the test trajectory.

    pretrained : the fit outcome of the reconstruction model that is this koopman model's pretraining
        (the fit trains it itself when that outcome failed or is None).
    value: ``(model, rollout)``; info: the model's full fit_info_ (with timings, for the manifest).
    """
    from koopman_uq.models import model_class

    _, train, validation, _ = data.value
    x_true, u_test = test.value.x[0], test.value.u[0]
    cls = model_class(spec.kind)
    kwargs = dict(spec.params, random_state=seed)
    if spec.kind == "autoencoder" and progress is not None:
        kwargs["progress"] = progress
    model = cls(**kwargs)
    if pretrained is not None and pretrained.ok:
        model.fit(train, validation, pretrained=pretrained.value[0])
    else:
        model.fit(train, validation)
    info = dict(getattr(model, "fit_info_", {}) or {})
    info["split"] = {"fractions": list(config["run"]["split_fractions"]), "seed": config["run"]["split_seed"]}
    info["data"] = {"file": "../../data.npz", "seed": config["data"]["seed"]}
    model.fit_info_ = info
    if getattr(model, "progress", None) is not None:
        model.progress = None  # a callback of this process: not part of the model that travels on
    rollout = model.predict(x_true[0], u_test)
    x_hat = np.asarray(rollout.x, dtype=float)
    record = {
        "status": OK, "model_dir": f"models/{spec.name}-seed{seed}",
        "metrics": trajectory_metrics(x_true, x_hat, test.value.dt, config["test"]["horizons_s"]),
        "spectral_radius": float(model.spectral_radius),
        "n_lifted": int(model.n_lifted_),
        "fit": _deterministic_fit_info(info),
    }
    return Produced(record=record, value=(model, rollout), info={"fit_info": jsonable(info)})


def _calibration_set(config: dict, data: StageOutcome, calibration):
    """The trajectories that calibrate the tubes (config ``certify.calibration``) and their record."""
    c = config["certify"]
    _, _, validation, test_split = data.value
    if c["calibration"] == "test":
        return test_split, None
    if c["calibration"] == "validation":
        return validation, None
    if calibration is None or not calibration.ok:
        raise KoopmanUQError("the calibration trajectories are unavailable: "
                             + (calibration.error if calibration is not None else "not drawn"))
    return calibration.value, calibration.record


def model_free_names(config: dict) -> list[str]:
    """The tube methods of the configuration that ignore the model (`tubes.base.AbstractModelFreeTube`)."""
    from koopman_uq.tubes.base import TUBE_METHODS, tube_method_class

    names = config["certify"]["methods"] or list(TUBE_METHODS)
    out = []
    for name in names:
        try:
            if getattr(tube_method_class(name), "model_free", False):
                out.append(name)
        except (KoopmanUQError, ImportError):
            continue  # unknown or unavailable: the certificates record it
    return out


def model_free_stage(config: dict, data: StageOutcome, calibration, test: StageOutcome) -> Produced:
    """Fit the model-free tubes once for every model (on the training split and the calibration set
    the certificates use) and propagate them along the test trajectory. value: ``(methods, test)``,
    ``{name: fitted method}`` and ``{name: propagation}``. A method that fails here is left to each
    certificate, which records its error as before."""
    from koopman_uq.tubes.base import tube_method_class

    _, train, _, _ = data.value
    cal, _ = _calibration_set(config, data, calibration)
    x0, u = test.value.x[0, 0], test.value.u[0]
    methods, test_sets, errors = {}, {}, {}
    for name in model_free_names(config):
        try:
            m = tube_method_class(name)().fit(None, train, calibration=cal)
            test_sets[name] = m.propagate(x0, u)
        except Exception as exc:  # noqa: BLE001 - recorded by every certificate that fits it
            errors[name] = describe(exc)
            continue
        methods[name] = m
    return Produced(record={"methods": sorted(methods), "errors": errors}, value=(methods, test_sets))


def share_model_free(shared: StageOutcome | None, train, calibration, test=None) -> None:
    """Make the model-free tubes of `model_free_stage` (and their test propagation) what this process
    restores instead of fitting and propagating them again (`tubes._common.remember_fit`)."""
    from koopman_uq.tubes._common import remember_fit

    if shared is None or not shared.ok:
        return
    methods, test_sets = shared.value
    for name, m in methods.items():
        remember_fit(m, train, calibration)
        if test is not None and name in test_sets:
            m.remember(test.x[0, 0], test.u[0], test_sets[name])


def reach_sets_stage(shared: StageOutcome, heldout: StageOutcome, idx: range, config: dict) -> Produced:
    """The model-free tubes' reach sets along held-out trajectories ``idx``, for every model's
    evaluation. value: ``{name: [propagation per trajectory]}``."""
    from koopman_uq.evaluation import propagate_model_free

    methods, _ = shared.value
    value = propagate_model_free(methods, heldout.value, idx,
                                 x0_bound=config["evaluation"]["options"].get("x0_bound"))
    return Produced(record={"trajectories": [idx.start, idx.stop], "methods": sorted(value)}, value=value)


def certify_stage(spec, seed: int, fit: StageOutcome, data: StageOutcome, calibration, test: StageOutcome,
                  config: dict, shared: StageOutcome | None = None) -> Produced:
    """Certify one fitted model and summarise its tubes on the test trajectory. value: Certificate.

    calibration : the StageOutcome of the held-out calibration trajectories, or None (config says
    "test"/"validation": a split is used). shared : the outcome of `model_free_stage` (or None).
    """
    from koopman_uq.certify.certificate import certify

    c = config["certify"]
    _, train, validation, _ = data.value
    cal, record = _calibration_set(config, data, calibration)
    share_model_free(shared, train, cal, test.value)
    model, rollout = fit.value
    x_true, u_test = test.value.x[0], test.value.u[0]
    cert = certify(model, train, validation=validation, calibration=cal, methods=c["methods"] or None,
                   lipschitz_solver=c["lipschitz_solver"], max_steps=c["max_steps"],
                   calibration_record=record)
    entry: dict[str, Any] = {"seed": seed, "status": FAILED}
    entry.update(certificate_summary(cert))
    parts = []
    # parts of a certificate that failed without failing `certify` are failures of their own
    if cert.lipschitz_error:
        parts.append((f"lipschitz/{spec.name}/seed{seed}", FAILED, cert.lipschitz_error))
    for method, error in cert.method_errors.items():
        # a set that provably does not exist (e.g. the paper's invariant set when no alpha(s) < 1) is a
        # finding, not a failure: recorded and reported as such
        status = NO_SET if error.startswith("UnstableModelError") else FAILED
        parts.append((f"tube/{spec.name}/seed{seed}/{method}", status, error))
    radii = cert.radii(model, x_true[0], u_test, rollout)
    err = np.linalg.norm(x_true - np.asarray(rollout.x), axis=-1)
    entry["error_norm"] = err
    entry["methods"] = {m: tube_summary(tr, err, test.value.dt, config["test"]["report_times_s"], x_true,
                                        np.asarray(rollout.x))
                        for m, tr in radii.items()}
    entry["status"] = OK
    return Produced(record=entry, value=cert, parts=tuple(parts))


def evaluate_stage(spec, seed: int, fit: StageOutcome, cert: StageOutcome, heldout: StageOutcome,
                   config: dict, reach_sets: tuple[StageOutcome, ...] = ()) -> Produced:
    """Evaluate every tube of one certificate on the held-out trajectories; ``reach_sets``: the
    outcomes of `reach_sets_stage` over all of them, in order (used when every part succeeded)."""
    from koopman_uq.evaluation import evaluate_tubes

    model, _ = fit.value
    propagations = None
    if reach_sets and all(o.ok for o in reach_sets):
        propagations = {name: [r for o in reach_sets for r in o.value[name]] for name in reach_sets[0].value}
    table = evaluate_tubes(model, cert.value.methods, heldout.value,
                           times=tuple(config["test"]["report_times_s"]), model_name=spec.label,
                           propagations=propagations, **config["evaluation"]["options"])
    name = f"evaluation/{spec.name}/seed{seed}"
    parts = tuple((f"{name}/{row.method}", FAILED, row.error) for row in table.rows if row.error)
    return Produced(record={"seed": seed, "status": OK, "table": _without_timings(table.to_dict())},
                    parts=parts)


# --- metrics and summaries -----------------------------------------------------------------------

def hkey(h: float) -> str:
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
            out[hkey(h)] = {"ME": np.max(np.abs(err), axis=0).tolist(),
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
    """The numbers of a Certificate for results.json (no timings, no big arrays)."""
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
    try:  # the coverage check of certify/coverage.py, recorded beside ours (it refuses a diverged prediction)
        from koopman_uq.certify.coverage import check_coverage

        rep = check_coverage(x_true[:n], x_hat[:n], r)
        out["coverage_report"] = rep.summary()
    except (ImportError, KoopmanUQError) as exc:
        out["coverage_report"] = {"error": describe(exc)}
    return out


def _without_timings(obj):
    """``obj`` without its wall-clock fields (``time_s``), so results.json is reproducible."""
    if isinstance(obj, dict):
        return {k: _without_timings(v) for k, v in obj.items() if k != "time_s"}
    if isinstance(obj, list):
        return [_without_timings(v) for v in obj]
    return obj


def _volatile(key: str) -> bool:
    k = key.lower()
    return "time" in k or k.endswith("_s") or k.endswith("_ms")


def split_timings(obj):
    """``(obj without its wall-clock fields, those fields)``, nested alike: a record for results.json
    and its timings for manifest.json (a field is a timing if its name has "time" or ends in _s/_ms)."""
    if not isinstance(obj, dict):
        return obj, None
    clean, timings = {}, {}
    for k, v in obj.items():
        if _volatile(str(k)) and not isinstance(v, dict):
            timings[k] = v
            continue
        c, t = split_timings(v)
        clean[k] = c
        if t:
            timings[k] = t
    return clean, timings


def with_timings(record, timings):
    """Inverse of `split_timings`: the record with its timings put back (for rendering)."""
    if not isinstance(record, dict) or not isinstance(timings, dict):
        return record
    out = dict(record)
    for k, v in timings.items():
        out[k] = with_timings(out[k], v) if isinstance(v, dict) and k in out else v
    return out


def check_keywords(fn, keywords: dict, where: str) -> None:
    """ConfigError naming ``where`` if ``keywords`` holds a name ``fn`` does not accept."""
    sig = inspect.signature(fn)
    if any(p.kind is p.VAR_KEYWORD for p in sig.parameters.values()):
        return
    unknown = sorted(set(keywords) - set(sig.parameters))
    if unknown:
        raise ConfigError(f"{where}: unknown keyword(s) {unknown} for {getattr(fn, '__name__', fn)}; "
                          f"known: {sorted(k for k in sig.parameters if k != 'self')}")
