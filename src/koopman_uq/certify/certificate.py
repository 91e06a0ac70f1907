"""The certificate of a fitted model: every constant, set and fitted tube method, saved beside it.

``certify`` computes, in order: the spectral radius of Phi, the decoder's certified Lipschitz
constant (H4's LipSDP; ``||C||_2`` for EDMD), the reconstruction error ``r_max`` (training split,
checked on validation), the residual box W (training split, checked on validation), the invariant
outer approximation R(alpha, s) (or why none exists), and then fits every requested tube method; a
method that fails is recorded with its error. ``Certificate.save`` writes ``certificate.json``
(human-readable: numbers, statuses, assumptions, guarantees) and ``certificate.npz`` (arrays).
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import inspect
import json
import logging
import time
import zipfile
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from koopman_uq.bounds.setd import decoder_lipschitz, reconstruction_errors
from koopman_uq.certify.invariant import InvariantSet, outer_mrpi
from koopman_uq.certify.residuals import ResidualSet, residual_set
from koopman_uq.engine import limited_threads, threads_for
from koopman_uq.exceptions import ConfigError, KoopmanUQError, ModelFileError
from koopman_uq.io import atomic_write, write_json
from koopman_uq.tubes.base import (
    CALIBRATED,
    ESTIMATE,
    SOUND,
    TUBE_METHODS,
    AbstractTubeMethod,
    TubeRadius,
    tube_method_class,
)
from koopman_uq.tubes.conformal import DEFAULT_CONFIDENCE, calibration_families, shared_predictions

logger = logging.getLogger(__name__)

FORMAT = "koopman-uq-certificate"
FORMAT_VERSION = 1
CERTIFICATE_JSON = "certificate.json"
CERTIFICATE_NPZ = "certificate.npz"
# The default sound method is the first of these that was fitted (else any fitted sound method).
# reach-kd: the data-adapted reach tube, useful on 2-6 states (issue 10); reach: the grid tube it
# replaces as the default (2 states only in reasonable time)
DEFAULT_PREFERENCE = ("reach-kd", "reach", "hull", "paper-box")
# The calibrated method used for "radius_calibrated" when none is asked for.
CALIBRATED_PREFERENCE = ("conformal-path", "conformal-step")
HORIZON_THRESHOLD = 1.0  # radius (state units) that ends the reported "certified horizon"
# Without a list of methods, the grid tube (`reach`) only up to this many states: in 4 its cells'
# hulls took 326 s of a 462 s certify (a tumour model), and reach-kd replaces it as the default
GRID_MAX_STATES = 2
LEFT_OUT = "left out by default"

_SEP = "__"  # npz key separator: "<part>__<name>__<array>"


@dataclass(frozen=True)
class Certificate:
    """Everything certified about one model (see the module docstring).

    methods : fitted tube methods by name; method_errors : name -> error text of those that failed.
    lipschitz : H4's LipschitzCertificate as a dict (None if it failed: see lipschitz_error).
    reference : the default method on the first validation trajectory: horizon and coverage.
    Phi : (N, N) the model's lifted matrix (to detect a certificate that belongs to another model).
    """

    model_kind: str
    n_states: int
    n_inputs: int
    n_lifted: int
    dt: float
    spectral_radius: float
    lipschitz: dict | None
    lipschitz_error: str | None
    r_max: float
    r_max_split: str
    r_max_validation: float | None
    residual: ResidualSet
    invariant: InvariantSet
    methods: dict[str, AbstractTubeMethod]
    method_errors: dict[str, str]
    method_info: dict[str, dict]
    default_method: str | None
    max_steps: int
    splits: dict
    timings: dict
    Phi: np.ndarray = field(repr=False)
    reference: dict | None = None
    created: dict = field(default_factory=dict)
    noise: dict | None = None  # the declared measurement noise (MeasurementNoise.to_dict()), if any

    @property
    def lipschitz_value(self) -> float | None:
        return None if self.lipschitz is None else float(self.lipschitz["value"])

    def sound_methods(self) -> list[str]:
        return [n for n, m in self.methods.items() if self.method_info[n]["guarantee"] == SOUND]

    def calibrated_methods(self) -> list[str]:
        return [n for n, m in self.methods.items() if self.method_info[n]["guarantee"] == CALIBRATED]

    # --- radii ---------------------------------------------------------------------------------------

    def radii(self, model, x0, u, rollout, method: str | list[str] | None = None,
              x0_set=None) -> dict[str, TubeRadius]:
        """Radii of the fitted methods (all, one name, or a list of names) along one prediction;
        ``x0_set`` (a `koopman_uq.sets.Box` of true initial states) is passed on to each method."""
        self.check_model(model)
        if method is None:
            names = list(self.methods)
        else:
            names = [method] if isinstance(method, str) else list(method)
        out = {}
        for name in names:
            if name not in self.methods:
                why = self.method_errors.get(name, "it was not requested at certification")
                raise ConfigError(f"method {name!r} is not in this certificate ({why}); fitted: "
                                  f"{sorted(self.methods)}; re-run `koopman-uq certify --method {name}`")
            out[name] = self.methods[name].radius(model, x0, u, rollout, x0_set=x0_set)
        return out

    def check_model(self, model) -> None:
        """Raise ModelFileError if ``model`` is not the model this certificate was computed for."""
        A = np.asarray(getattr(model, "A_", None), dtype=float)
        if A.shape != self.Phi.shape or not np.allclose(A, self.Phi, rtol=1e-12, atol=1e-14):
            raise ModelFileError("the certificate was computed for a different model (Phi differs); "
                                 "re-run `koopman-uq certify` for this model")

    # --- files ---------------------------------------------------------------------------------------

    def serialise(self) -> tuple[dict, dict[str, np.ndarray]]:
        """(the certificate.json document, the certificate.npz arrays)."""
        methods = {}
        arrays: dict[str, np.ndarray] = {}
        for name, m in self.methods.items():
            meta, arr = m.state()
            methods[name] = {"info": self.method_info[name], "state": meta}
            for k, v in arr.items():
                arrays[f"method{_SEP}{name}{_SEP}{k}"] = np.asarray(v)
        doc = {
            "format": FORMAT, "format_version": FORMAT_VERSION, "created": self.created,
            "model": {"kind": self.model_kind, "n_states": self.n_states, "n_inputs": self.n_inputs,
                      "n_lifted": self.n_lifted, "dt": self.dt, "spectral_radius": self.spectral_radius,
                      "schur_stable": bool(self.spectral_radius < 1)},
            "splits": self.splits,
            "lipschitz": self.lipschitz, "lipschitz_error": self.lipschitz_error,
            "reconstruction": {"r_max": self.r_max, "split": self.r_max_split,
                               "r_max_validation": self.r_max_validation,
                               "definition": "max ||x - decode(lift(x))||_2 over the split's states"},
            "residual_set": self.residual.to_dict(),
            "invariant_set": self.invariant.to_dict(),
            "methods": methods, "method_errors": self.method_errors,
            "default_method": self.default_method, "max_steps": self.max_steps,
            "reference": self.reference, "timings": self.timings, "noise": self.noise,
            "guarantees": _guarantee_text(self),
        }
        for k, v in self.residual.arrays().items():
            arrays[f"residual{_SEP}{k}"] = v
        for k, v in self.invariant.arrays().items():
            arrays[f"invariant{_SEP}{k}"] = v
        arrays["Phi"] = self.Phi
        return doc, arrays

    def save(self, model_dir: str | Path) -> Path:
        """Write ``certificate.npz`` then ``certificate.json`` into ``model_dir`` (each atomically)."""
        model_dir = Path(model_dir)
        doc, arrays = self.serialise()

        def write(tmp: Path) -> None:
            with open(tmp, "wb") as fh:
                np.savez(fh, **arrays)

        atomic_write(model_dir / CERTIFICATE_NPZ, write)
        return write_json(model_dir / CERTIFICATE_JSON, doc)


def _guarantee_text(cert: Certificate) -> dict:
    out = {}
    for name, info in cert.method_info.items():
        out[name] = f"{info['guarantee']}: {info.get('assumption', '')}"
    out["set D (SPEC 2.5)"] = ("||x_k - x_hat_k||_2 <= r_max + L max_{e in R_k} ||e||_2, sound when every "
                               "lifted residual lies in W and every true state's reconstruction error "
                               "is <= r_max; both are checked on the validation split above")
    return out


def load_certificate(model_dir: str | Path) -> Certificate | None:
    """The certificate saved in ``model_dir``, or None when there is no ``certificate.json``."""
    model_dir = Path(model_dir)
    jpath, npath = model_dir / CERTIFICATE_JSON, model_dir / CERTIFICATE_NPZ
    if not jpath.is_file():
        return None
    try:
        doc = json.loads(jpath.read_text(encoding="utf-8"))
        if doc.get("format") != FORMAT or doc.get("format_version") != FORMAT_VERSION:
            raise ModelFileError(f"{jpath} is not a version-{FORMAT_VERSION} koopman-uq certificate; "
                                 "re-run `koopman-uq certify`")
        with np.load(npath, allow_pickle=False) as f:
            arrays = {k: f[k] for k in f.files}
    except FileNotFoundError:
        raise ModelFileError(f"{npath} is missing; re-run `koopman-uq certify`") from None
    except (json.JSONDecodeError, UnicodeDecodeError, zipfile.BadZipFile, ValueError, OSError) as exc:
        if isinstance(exc, ModelFileError):
            raise
        raise ModelFileError(f"the certificate in {model_dir} is corrupt ({exc}); re-run "
                             "`koopman-uq certify`") from exc
    try:
        return _from_json(doc, arrays)
    except (KeyError, TypeError) as exc:
        raise ModelFileError(f"{jpath} lacks or mangles {exc}; re-run `koopman-uq certify`") from exc


def _part(arrays: dict, *prefix: str) -> dict[str, np.ndarray]:
    p = _SEP.join(prefix) + _SEP
    return {k[len(p):]: v for k, v in arrays.items() if k.startswith(p)}


def _from_json(doc: dict, arrays: dict) -> Certificate:
    Phi = np.asarray(arrays["Phi"], dtype=float)
    residual = ResidualSet.from_state(doc["residual_set"], _part(arrays, "residual"))
    invariant = InvariantSet.from_state(doc["invariant_set"], _part(arrays, "invariant"), Phi,
                                        residual.half_widths)
    methods, errors, info = {}, dict(doc["method_errors"]), {}
    for name, entry in doc["methods"].items():
        try:
            methods[name] = tube_method_class(name).from_state(entry["state"], _part(arrays, "method", name))
            info[name] = entry["info"]
        except (KoopmanUQError, ImportError, KeyError, TypeError, ValueError) as exc:
            logger.warning("could not rebuild tube method %s from the certificate: %s", name, exc)
            errors[name] = f"not loadable: {type(exc).__name__}: {exc}"
    m = doc["model"]
    rec = doc["reconstruction"]
    default = doc["default_method"] if doc["default_method"] in methods else None
    return Certificate(
        model_kind=m["kind"], n_states=m["n_states"], n_inputs=m["n_inputs"], n_lifted=m["n_lifted"],
        dt=m["dt"], spectral_radius=m["spectral_radius"], lipschitz=doc["lipschitz"],
        lipschitz_error=doc["lipschitz_error"], r_max=rec["r_max"], r_max_split=rec["split"],
        r_max_validation=rec["r_max_validation"], residual=residual, invariant=invariant, methods=methods,
        method_errors=errors, method_info=info, default_method=default, max_steps=doc["max_steps"],
        splits=doc["splits"], timings=doc["timings"], Phi=Phi, reference=doc.get("reference"),
        created=doc.get("created", {}), noise=doc.get("noise"))


# --- certify ----------------------------------------------------------------------------------------

# what the certificate computes (or is told by its own arguments) and passes to the methods that take
# it by name: never a user's method option, or a certified constant could be replaced by any number
SHARED_QUANTITIES = ("lipschitz", "r_max", "residual_set", "invariant", "max_steps", "kind",
                     "lipschitz_solver", "noise", "confidence", "tube_data", "excursion_data", "true_step")


def _instantiate(cls: type, context: dict, options: Mapping | None = None) -> AbstractTubeMethod:
    """Construct a tube method, passing the certificate's shared quantities it accepts by name, and
    the user's ``options`` for it (keywords of its constructor, checked by `check_method_options`)."""
    params = inspect.signature(cls.__init__).parameters
    return cls(**{k: v for k, v in context.items() if k in params and v is not None}, **(options or {}))


def check_method_options(method_options: Mapping | None, names) -> dict[str, dict]:
    """``{method: {option: value}}`` for methods among ``names`` whose constructors take those options
    by name, none of them a `SHARED_QUANTITIES` (the certificate sets those); ConfigError otherwise,
    naming what they take."""
    out = {}
    for name, options in (method_options or {}).items():
        if name not in names:
            raise ConfigError(f"options for tube method {name!r}, which is not fitted here; the methods "
                              f"fitted are {list(names)}")
        params = inspect.signature(tube_method_class(name).__init__).parameters
        shared = [k for k in options if k in SHARED_QUANTITIES]
        if shared:
            raise ConfigError(f"{shared[0]!r} of tube method {name!r} is set by the certificate (computed "
                              "and checked there, or from certify's own arguments), not by an option")
        takes = [k for k, v in params.items() if k != "self" and k not in SHARED_QUANTITIES
                 and v.kind in (v.POSITIONAL_OR_KEYWORD, v.KEYWORD_ONLY)]
        unknown = [k for k in options if k not in takes]
        if unknown:
            raise ConfigError(f"tube method {name!r} has no option {unknown[0]!r}; its options are "
                              f"{', '.join(takes) or 'none'}")
        out[name] = dict(options)
    return out


def certify(model, train, validation=None, calibration=None, methods=None, lipschitz_solver: str = "auto",
            max_steps: int = 1000, progress=None, kind: str = "inf", eps: float | None = None,
            s_max: int = 1000, default_method: str | None = None,
            calibration_record: dict | None = None, noise=None,
            confidence: float | None = DEFAULT_CONFIDENCE, margin_calibration=None,
            method_options: Mapping | None = None, tube_data=None, excursion_data=None,
            true_step=None) -> Certificate:
    """Certify a fitted model (see the module docstring). Runs with one BLAS/torch thread while the
    model is narrower than `koopman_uq.engine.SMALL_WIDTH` lifted states (`engine.threads_for`), with
    the caller's threads otherwise.

    Parameters
    ----------
    model : a fitted AbstractKoopmanModel.
    train : TrajectorySet the model was fitted on (W and r_max are taken on it).
    validation : held-out TrajectorySet: checks W and r_max, and gives the reference trajectory.
    calibration : held-out TrajectorySet for calibrated methods (default: ``validation``), or a tuple of
        them: calibration families (`koopman_uq.tubes.conformal.calibration_families`).
    methods : names in TUBE_METHODS (default: all registered; failures are recorded, not fatal).
    lipschitz_solver : "auto" | "clarabel" | "scs" (| "barrier"), passed to `lipschitz_certificate`.
    max_steps : horizon (steps) the tube methods precompute.
    progress : None or ``progress(n_done, n_total, message)``.
    kind, eps, s_max : residual box kind ("inf" = the paper's, "box") and `outer_mrpi` options.
    default_method : the default sound method (default: the first fitted of DEFAULT_PREFERENCE).
    calibration_record : where ``calibration`` came from (`koopman_uq.certify.calibration`), written
        into ``splits["calibration_data"]``.
    noise : a declared `koopman_uq.noise.MeasurementNoise` (or None): passed to the methods that take
        it (the calibrated tubes then cover the true state from a noisy x0) and recorded.
    confidence : calibration-conditional confidence of the calibrated tubes' quantiles
        (`koopman_uq.tubes.conformal.conformal_rank`; 0 or None: the marginal guarantee only).
    margin_calibration : held-out TrajectorySet on which the sound tubes validate their margins
        (default: ``calibration``, its first family if it has several;
        `koopman_uq.certify.calibration.CalibrationData.margins`).
    method_options : ``{method: {option: value}}``, keywords of those methods' constructors (e.g.
        ``{"reach-kd": {"axis_margins": True}}``), over the shared quantities; recorded per method.
    tube_data : simulated TrajectorySet of the true system whose pairs join the training pairs of the
        tubes that take it (reach-kd's leaf models;
        `koopman_uq.certify.calibration.CalibrationData.tube_data`), or None.
    excursion_data : held-out TrajectorySet of the true system under inputs that take it where the data
        seldom go, raising the margins of the tubes that take it in the leaves it visits (reach-kd;
        `koopman_uq.certify.calibration.CalibrationData.excursions`), or None.
    true_step : the true system's step from any state (`koopman_uq.systems.base.OneStep`) for the tubes
        that sample their fit pairs with it (reach-kd's leaf samples;
        `koopman_uq.certify.calibration.CalibrationData.true_step`), or None.
    """
    model.check_fitted()
    # the model's matrices are small (engine.threads_for): one BLAS/torch thread, where a second only
    # spin-waits beside any other busy process (benchmarks/blas_threads.py); a wide model keeps the
    # caller's threads (never more than a caller, e.g. a single-threaded worker, allows)
    small = threads_for(int(model.n_lifted_)) == 1
    with limited_threads(1, blas_only=True) if small else contextlib.nullcontext():
        return _certified(model, train, validation, calibration, methods, lipschitz_solver, max_steps,
                          progress, kind, eps, s_max, default_method, calibration_record, noise,
                          confidence, margin_calibration, method_options, tube_data, excursion_data,
                          true_step)


def _certified(model, train, validation, calibration, methods, lipschitz_solver, max_steps, progress, kind,
               eps, s_max, default_method, calibration_record, noise, confidence, margin_calibration,
               method_options, tube_data, excursion_data, true_step) -> Certificate:
    """`certify`'s work (its parameters are documented there)."""
    if noise is not None:
        noise = noise.check_states(int(model.n_states_))
    names = list(TUBE_METHODS) if methods is None else list(methods)
    left_out = {}
    if methods is None and int(model.n_states_) > GRID_MAX_STATES and "reach" in names:
        names.remove("reach")
        left_out["reach"] = (f"{LEFT_OUT} on {model.n_states_} states (its grid's cost grows as (1/h)^n: "
                             "a 4-state certify spent 326 s of 462 in it); reach-kd is the default sound "
                             "tube; ask for it by name (certify --method reach, with the others you "
                             "want) to fit it")
    unknown = [n for n in names if n not in TUBE_METHODS]
    if unknown:
        raise ConfigError(f"unknown tube method(s) {unknown}; choose from {sorted(TUBE_METHODS)}")
    if int(max_steps) != max_steps or max_steps < 1:
        raise ConfigError(f"max_steps must be a positive integer, got {max_steps!r}")
    method_options = check_method_options(method_options, names)
    n_total = 5 + len(names)
    done = 0

    def tick(msg: str) -> None:
        nonlocal done
        done += 1
        if progress is not None:
            progress(done, n_total, msg)

    timings = {}
    t_all = time.perf_counter()
    rho = model.spectral_radius
    tick("spectral radius")

    t0 = time.perf_counter()
    lip, lip_err = None, None
    try:
        lip = decoder_lipschitz(model, solver=lipschitz_solver).to_dict()
    except (KoopmanUQError, ImportError) as exc:
        lip_err = f"{type(exc).__name__}: {exc}"
        logger.warning("Lipschitz certificate failed: %s", lip_err)
    timings["lipschitz_s"] = time.perf_counter() - t0
    tick("Lipschitz constant")

    t0 = time.perf_counter()
    r_max = float(reconstruction_errors(model, train).max())
    r_val = None if validation is None else float(reconstruction_errors(model, validation).max())
    timings["reconstruction_s"] = time.perf_counter() - t0
    tick("reconstruction error")

    W = residual_set(model, train, kind=kind, split_name="train", holdout=validation,
                     holdout_name="validation")
    timings["residual_set_s"] = W.time_s
    tick("residual set W")

    inv = outer_mrpi(model.A_, W.half_widths, eps=eps, s_max=s_max, throw=False)
    timings["invariant_set_s"] = inv.time_s
    tick("invariant set")

    cal = calibration if calibration is not None else validation
    margins = margin_calibration if margin_calibration is not None else (
        None if cal is None else calibration_families(cal)[0])
    context = {"lipschitz": None if lip is None else float(lip["value"]), "r_max": r_max,
               "residual_set": W, "invariant": inv, "max_steps": int(max_steps), "kind": kind,
               "lipschitz_solver": lipschitz_solver, "noise": noise, "confidence": confidence,
               "tube_data": tube_data, "excursion_data": excursion_data, "true_step": true_step}
    assert set(context) == set(SHARED_QUANTITIES), "SHARED_QUANTITIES must name the context"
    fitted, errors, info = {}, dict(left_out), {}
    with shared_predictions():  # the conformal tubes predict the calibration data once
        for name in names:
            t0 = time.perf_counter()
            try:
                cls = tube_method_class(name)
                held_out = margins if getattr(cls, "guarantee", SOUND) == SOUND else cal
                method = _instantiate(cls, context, method_options.get(name)).fit(model, train,
                                                                                  calibration=held_out)
            except Exception as exc:  # noqa: BLE001 - a failing method is recorded, never fatal
                errors[name] = f"{type(exc).__name__}: {exc}"
                logger.warning("tube method %s failed: %s", name, errors[name])
            else:
                fitted[name] = method
                guarantee = getattr(method, "guarantee", getattr(cls, "guarantee", SOUND))
                assumption = getattr(method, "assumption", "")
                info[name] = {"guarantee": guarantee, "assumption": assumption if isinstance(assumption, str)
                              else "", "fit_time_s": time.perf_counter() - t0}
                held = _heldout_use(method, guarantee, held_out)
                if held is not None:
                    info[name]["held_out"] = held
                if getattr(method, "n_tube_pairs_", 0):
                    info[name]["tube_pairs"] = int(method.n_tube_pairs_)  # simulated pairs in its fit
                if getattr(method, "n_leaf_samples_", 0):
                    info[name]["leaf_samples"] = int(method.n_leaf_samples_)  # pairs drawn in its leaves
                if getattr(method, "n_beyond_samples_", 0):
                    info[name]["beyond_samples"] = int(method.n_beyond_samples_)  # and in those beyond
                if name in method_options:
                    info[name]["options"] = method_options[name]
            timings[f"method_{name}_s"] = time.perf_counter() - t0
            tick(f"tube method {name}")

    sound = [n for n in fitted if info[n]["guarantee"] == SOUND]
    if default_method is not None:
        if default_method not in sound:
            raise ConfigError(f"default_method {default_method!r} is not a fitted sound method; fitted "
                              f"sound methods: {sound}")
        default = default_method
    else:
        default = next((n for n in DEFAULT_PREFERENCE if n in sound), sound[0] if sound else None)
    timings["total_s"] = time.perf_counter() - t_all
    cert = Certificate(
        model_kind=getattr(model, "kind", type(model).__name__), n_states=int(model.n_states_),
        n_inputs=int(model.n_inputs_), n_lifted=int(model.n_lifted_), dt=float(model.dt_),
        spectral_radius=rho, lipschitz=lip, lipschitz_error=lip_err, r_max=r_max, r_max_split="train",
        r_max_validation=r_val, residual=W, invariant=inv, methods=fitted, method_errors=errors,
        method_info=info, default_method=default, max_steps=int(max_steps),
        splits={"train": train.n_trajectories,
                "validation": None if validation is None else validation.n_trajectories,
                "calibration": (None if cal is None
                                else sum(f.n_trajectories for f in calibration_families(cal))),
                "calibration_source": ("calibration" if calibration is not None
                                       else "validation" if validation is not None else None),
                "calibration_data": calibration_record},
        timings=timings, Phi=np.array(model.A_, dtype=float),
        created={"utc": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
                 "koopman_uq": _version()},
        noise=None if noise is None else noise.to_dict())
    reference = _reference(cert, model, validation if validation is not None else train,
                           "validation" if validation is not None else "train")
    return _replace(cert, reference=reference)


def _heldout_use(method, guarantee: str, cal) -> dict | None:
    """How many held-out trajectories and steps calibrated a calibrated tube, or validated a sound
    tube's margins (a method with an ``auto`` ``margin_source_``); None for a method that used none."""
    if cal is None:
        return None
    families = calibration_families(cal)
    size = {"n_trajectories": sum(int(f.n_trajectories) for f in families),
            "n_steps": min(int(f.n_steps) for f in families),
            "n_pairs": sum(int(f.n_pairs) for f in families)}
    if len(families) > 1:
        size["families"] = [int(f.n_trajectories) for f in families]
    if guarantee == CALIBRATED:
        scored = getattr(method, "n_calibration_", None)
        return {"role": "calibrated", **size,
                "n_scored_trajectories": None if scored is None else int(scored)}
    source = getattr(method, "margin_source_", None)
    if isinstance(source, str) and source.startswith("auto"):
        return {"role": "margins validated", **size, "margin_source": source}
    return None


def _replace(cert: Certificate, **changes) -> Certificate:
    import dataclasses

    return dataclasses.replace(cert, **changes)


def _version() -> str:
    from koopman_uq import __version__

    return __version__


def _reference(cert: Certificate, model, data, split: str) -> dict | None:
    """Every fitted method on the first trajectory of ``data``: horizon (radius <= 1) and coverage."""
    from koopman_uq.certify.coverage import check_coverage

    x0, u = data.x[0, 0], data.u[0]
    try:
        roll = model.predict(x0, u)
    except KoopmanUQError as exc:
        return {"error": str(exc)}
    out = {"split": split, "trajectory": 0, "n_steps": int(u.shape[0]), "threshold": HORIZON_THRESHOLD,
           "methods": {}}
    for name, method in cert.methods.items():
        try:
            tr = method.radius(model, x0, u, roll)
            cov = check_coverage(data.x[0], roll.x, tr.radius).summary()
            out["methods"][name] = {"horizon_s": tr.horizon(cert.dt, HORIZON_THRESHOLD),
                                    "radius_final": float(tr.radius[-1]), "coverage": cov}
        except Exception as exc:  # noqa: BLE001 - the reference is informational
            out["methods"][name] = {"error": f"{type(exc).__name__}: {exc}"}
    return out


# --- for `koopman-uq predict` -------------------------------------------------------------------------

def prediction_radii(model_dir, model, x0, u, rollout, method: str | None = None,
                     level: float = 0.95, x0_set=None, x_true=None) -> dict:
    """Radii for one prediction from the certificate in ``model_dir`` (or ``model_dir`` itself, a
    loaded `Certificate`: many predictions with one certificate read once).

    Returns {} without a certificate; else ``"radius"`` (T+1,): the sound radius of ``method`` (if
    it is sound, or an estimate asked for by name) or of the default sound method (``inf`` where
    none exists), and ``"radius_calibrated"`` when a calibrated method is fitted (``method`` if it
    is calibrated, else the first of CALIBRATED_PREFERENCE), at ``level`` where the method accepts it.

    ``x0_set`` (a `koopman_uq.sets.Box` of true initial states) is passed on: the sound radius then
    bounds every truth from the box. A calibrated method that does not take an initial set is
    left out (no ``"radius_calibrated"``) unless it was asked for by name, when its error is raised.

    ``x_true (T+1, n)``, the true trajectory (``predict --truth``): the sound method's assumption is
    checked along it (``"check"``: its `AssumptionCheck`); from the step after the first residual
    that fails the check or cannot be checked the sound radius is ``inf``: it is not certified there.
    """
    cert = model_dir if isinstance(model_dir, Certificate) else load_certificate(model_dir)
    if cert is None:
        return {}
    cert.check_model(model)
    T = int(np.asarray(u).shape[-2])
    if method is not None and method not in cert.methods:
        why = cert.method_errors.get(method, "not requested at certification")
        raise ConfigError(f"method {method!r} is not in the certificate ({why}); fitted: "
                          f"{sorted(cert.methods)}")
    guarantee = None if method is None else cert.method_info[method]["guarantee"]
    sound = method if guarantee in (SOUND, ESTIMATE) else cert.default_method
    if guarantee == ESTIMATE:
        logger.warning("method %s is an estimate, not a sound bound", method)
    out = {"radius": np.full(T + 1, np.inf)}
    if sound is not None:
        out["radius"] = np.array(cert.methods[sound].radius(model, x0, u, rollout, x0_set=x0_set).radius,
                                 dtype=float)
        if x_true is not None and hasattr(cert.methods[sound], "check_assumption"):
            check = cert.methods[sound].check_assumption(model, np.asarray(x_true, dtype=float)[: T + 1],
                                                         np.asarray(u, dtype=float))
            out["check"] = check
            if check.first_failure is not None:
                out["radius"][check.first_failure + 1:] = np.inf
    calibrated = method if guarantee == CALIBRATED else next(
        (n for n in CALIBRATED_PREFERENCE if n in cert.calibrated_methods()),
        (cert.calibrated_methods() or [None])[0])
    if calibrated is not None:
        m = cert.methods[calibrated]
        params = inspect.signature(m.radius).parameters
        try:
            tr = (m.radius(model, x0, u, rollout, x0_set=x0_set, level=level) if "level" in params
                  else m.radius(model, x0, u, rollout, x0_set=x0_set))
        except ConfigError as exc:
            if x0_set is None or method == calibrated:
                raise
            logger.warning("no calibrated radius from an initial set: %s", exc)
            return out
        if tr.level is not None and not np.isclose(tr.level, level):
            raise ConfigError(f"method {calibrated!r} gives level {tr.level:.3g}, not the requested "
                              f"{level:.3g}; pass --level {tr.level:.3g} or re-run certify at that level")
        out["radius_calibrated"] = np.asarray(tr.radius, dtype=float)
        for text in tr.warnings:  # e.g. too few calibration trajectories, or a horizon beyond them
            logger.warning("%s: %s", calibrated, text)
    return out
