"""Held-out evaluation of uncertainty tubes: coverage, tightness, certified horizon, checks.

`heldout_trajectories` draws fresh trajectories of a system (default: the paper's Van der Pol):
initial states uniform in the data domain, half of them under square waves of random period and
phase, half under i.i.d. uniform inputs. `evaluate_tubes` runs every fitted tube method along every
trajectory and summarises, per method, a frozen `TubeEvaluation` row; `EvaluationTable` holds them and
renders JSON and Markdown (`EvaluationTable.summary` is the ``eval.json`` of `koopman-uq evaluate`).

Noisy data: predictions start from the first *measured* state ``x[:, 0]`` and coverage is checked
against the true states (``truth``, else the data's ``x_true``, else ``x`` itself); ``x0_bound`` gives
every method the box of half-widths ``x0_bound`` around the measured x0 as its initial set. Assumption
checks run along the true states.
"""

from __future__ import annotations

import inspect
import logging
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field

import numpy as np

from koopman_uq import engine
from koopman_uq.data import TrajectorySet
from koopman_uq.exceptions import ConfigError, DataError, DimensionError
from koopman_uq.models.base import Rollout

logger = logging.getLogger(__name__)

REPORT_TIMES = (0.2, 0.5, 1.0, 7.0)
HORIZON_THRESHOLD = 1.0


def heldout_trajectories(n_trajectories: int = 50, n_steps: int = 700, seed: int = 0, system=None,
                         dt: float = 0.01, x0_box=None, input_box=None,
                         period_range: tuple[float, float] = (0.2, 1.2), process_noise=None,
                         square_share: float = 0.5) -> TrajectorySet:
    """Fresh trajectories of ``system`` (default ``VanDerPol()``) in its data domain: x0 uniform in
    ``x0_box``; the first ``square_share`` of them (half) under square waves switching between the
    corners of ``input_box`` (per input: period uniform in ``period_range`` seconds, phase uniform in
    one period; with several inputs every second one of them has one period and phase for all inputs),
    the rest
    under i.i.d. inputs uniform in ``input_box``. The boxes default to the system's (``system.x0_box``,
    ``system.input_box``; ``[-1, 1]^2`` and ``[-1, 1]`` for Van der Pol). ``process_noise`` (half-widths
    W, scalar or ``(n,)``) adds uniform disturbances after every step, as `simulate` does. Seeded by
    ``seed`` (independent streams for states, periods/phases, random inputs and process noise).

    Returns x ``(n_trajectories, n_steps+1, n)``, u ``(n_trajectories, n_steps, m)``, with the
    provenance record of the system when it has a name.
    """
    from koopman_uq.systems.base import simulate
    from koopman_uq.systems.noise import noise_rng
    from koopman_uq.systems.registry import system_record
    from koopman_uq.systems.signals import box_square_wave, uniform_random
    from koopman_uq.systems.vanderpol import VanDerPol

    nt, T = int(n_trajectories), int(n_steps)
    if nt < 1 or T < 1:
        raise ConfigError(f"need n_trajectories >= 1 and n_steps >= 1, got {n_trajectories}, {n_steps}")
    lo_p, hi_p = period_range
    if not 0 < lo_p <= hi_p:
        raise ConfigError(f"period_range must be 0 < low <= high seconds, got {period_range}")
    system = (VanDerPol() if system is None else system).with_domain(x0_box, input_box)
    (low, high), (u_low, u_high) = system.x0_box, system.input_box
    n, m = system.n_states, system.n_inputs
    s_x, s_sq, s_u = np.random.SeedSequence(int(seed)).spawn(3)
    x0 = np.random.default_rng(s_x).uniform(low, high, size=(nt, n))
    if not 0.0 <= float(square_share) <= 1.0:
        raise ConfigError(f"square_share must be in [0, 1], got {square_share!r}")
    n_sq = int(nt * float(square_share))  # nt // 2 by default
    rng_sq = np.random.default_rng(s_sq)
    u = np.empty((nt, T, m))
    # each input its own period and phase; with several inputs every other trajectory switches all of
    # them together, between opposite corners of the box (as `simulate --signal square` does)
    together = waves_together(n_sq, m)
    for i in range(n_sq):
        for j in range(m):
            if j == 0 or not together[i]:
                period = rng_sq.uniform(lo_p, hi_p)
                shift = int(rng_sq.integers(0, max(1, int(round(period / dt)))))
            box_j = (u_low[j:j + 1], u_high[j:j + 1])
            u[i, :, j] = box_square_wave(T + shift, dt, box_j, kind="period", period=period)[shift:, 0]
    if nt > n_sq:
        u[n_sq:] = uniform_random(np.random.default_rng(s_u), nt - n_sq, T, m, u_low, u_high)
    rng_w = None if process_noise is None else noise_rng(seed, "process")
    data = simulate(system, x0, u, dt, process_noise=process_noise, rng=rng_w)
    if system.name is None:
        return data
    return data._replace(system=system_record(system, dt, signal="heldout (square waves and random)",
                                              seed=int(seed), period_range=[float(lo_p), float(hi_p)]))


def waves_together(n_square: int, n_inputs: int) -> np.ndarray:
    """``(n_square,)`` which of `heldout_trajectories`' square waves (its first ``n_square``
    trajectories) switch all inputs together: every second one, with several inputs."""
    return (np.arange(int(n_square)) % 2 == 1) & (int(n_inputs) > 1)


@dataclass(frozen=True)
class TubeEvaluation:
    """One tube method evaluated on a set of trajectories.

    coverage_per_step : (T+1,) fraction of trajectories inside the tube at each step (an infinite
        radius counts as inside). path_coverage : fraction inside at every step. finite_fraction :
        fraction of (trajectory, step) with a finite radius. tightness_median / tightness_max :
        ``radius / ||x - x_hat||`` over finite radii and nonzero errors. horizon_* : certified horizon
        (s, last time before the radius first exceeds ``threshold``) over trajectories. radius_at :
        median radius over trajectories at the report times (s). check_* : the method's assumption
        check summed over trajectories (None when the method has no check).
    """

    method: str
    guarantee: str
    level: float | None
    assumption: str
    n_trajectories: int
    n_steps: int
    coverage_per_step: tuple[float, ...]
    coverage_min: float
    path_coverage: float
    finite_fraction: float
    tightness_median: float
    tightness_max: float
    horizon_median: float
    horizon_min: float
    horizon_max: float
    radius_at: dict[str, float]
    check_exact: bool | None
    check_steps: int | None
    check_violations: int | None
    check_trajectories_violated: int | None
    warnings: tuple[str, ...] = field(default=())
    # coverage over the steps up to each trajectory's first assumption violation (all steps when its
    # check is clean), and how many of those steps lie outside; None without a check
    coverage_where_clean: float | None = None
    outside_where_clean: int | None = None
    time_s: float = 0.0
    error: str | None = None

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class EvaluationTable:
    """Rows of `TubeEvaluation` for one model on one set of trajectories."""

    model: str
    rows: tuple[TubeEvaluation, ...]
    n_trajectories: int
    n_steps: int
    dt: float
    threshold: float
    times: tuple[float, ...]
    description: str = ""
    time_s: float = 0.0
    truth: str = "data"  # what coverage is checked against: "data", "x_true" or "truth file"
    x0_bound: tuple[float, ...] | None = None  # half-widths of the initial box, if one was used

    def row(self, method: str) -> TubeEvaluation:
        for r in self.rows:
            if r.method == method:
                return r
        raise ConfigError(f"no row for method {method!r}; rows: {[r.method for r in self.rows]}")

    def to_dict(self) -> dict:
        d = asdict(self)
        d["rows"] = [r.to_dict() for r in self.rows]
        return _jsonable(d)

    def summary(self) -> dict:
        """``{"methods": {NAME: {...}}}`` with exactly the keys of SPEC section 6 per method (plus the
        guarantee, its level and assumption, the coverage where the check is clean and any error)."""
        out = {}
        for r in self.rows:
            out[r.method] = {
                "path_coverage": r.path_coverage, "step_coverage_min": r.coverage_min,
                "median_ratio": r.tightness_median, "max_ratio": r.tightness_max,
                "horizon_median_s": r.horizon_median, "horizon_min_s": r.horizon_min,
                "check_violations": r.check_violations, "n_trajectories": r.n_trajectories,
                "n_steps": r.n_steps, "guarantee": r.guarantee, "level": r.level,
                "assumption": r.assumption, "coverage_where_check_clean": r.coverage_where_clean,
                "outside_where_check_clean": r.outside_where_clean, "check_steps": r.check_steps,
                "error": r.error}
        return _jsonable({"methods": out, "truth": self.truth, "x0_bound": self.x0_bound,
                          "horizon_threshold": self.threshold, "dt": self.dt})

    def to_markdown(self) -> str:
        t_cols = " | ".join(f"r({t:g} s)" for t in self.times)
        head = (f"| model | tube | guarantee | path coverage | min step coverage | median ratio | max ratio "
                f"| horizon median (min) s | {t_cols} | check violations |")
        sep = "|" + "---|" * (head.count("|") - 1)
        lines = [head, sep]
        for r in self.rows:
            if r.error:
                lines.append(f"| {self.model} | {r.method} | failed: {r.error} |")
                continue
            g = r.guarantee + (f" {r.level:g}" if r.level is not None else "")
            radii = " | ".join(_fmt(r.radius_at.get(f"{t:g}", np.nan)) for t in self.times)
            chk = ("-" if r.check_violations is None else
                   f"{r.check_violations}/{r.check_steps}" + ("" if r.check_exact else " (necessary)"))
            lines.append(f"| {self.model} | {r.method} | {g} | {r.path_coverage:.3f} | {r.coverage_min:.3f} "
                         f"| {_fmt(r.tightness_median)} | {_fmt(r.tightness_max)} "
                         f"| {r.horizon_median:.2f} ({r.horizon_min:.2f}) | {radii} | {chk} |")
        return "\n".join(lines) + "\n"


def _fmt(v: float) -> str:
    if v is None or not np.isfinite(v):
        return "inf" if v is not None and v == np.inf else "-"
    return f"{v:.3g}"


def _jsonable(obj):
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not np.isfinite(obj):
        return None if np.isnan(obj) else ("inf" if obj > 0 else "-inf")
    return obj


def evaluate_tubes(model, methods: Mapping[str, object] | Sequence[object], trajectories: TrajectorySet,
                   *, times: Sequence[float] = REPORT_TIMES, threshold: float = HORIZON_THRESHOLD,
                   model_name: str | None = None, progress: Callable[[int, int, str], None] | None = None,
                   description: str = "", reanchor_steps: int | None = None, truth=None,
                   x0_bound=None, level: float | None = None,
                   propagations: Mapping[str, Sequence] | None = None) -> EvaluationTable:
    """Evaluate fitted tube methods along every trajectory of ``trajectories``.

    Parameters
    ----------
    model : a fitted Koopman model (predictions lift ``x[:, 0]`` once and roll out under ``u``).
    methods : fitted `AbstractTubeMethod` objects, by name (or a sequence: their ``name``).
    trajectories : TrajectorySet, x ``(B, T+1, n)``, u ``(B, T, m)``.
    times : report times in seconds for ``radius_at``.
    progress : optional ``progress(n_done, n_total, message)``.
    reanchor_steps : if set, methods with ``radius_reanchored`` (the reach tube) get an extra row
        ``"<name>@<steps>"``: the state is measured every that many steps and prediction and tube
        restart there (receding-horizon use; errors are measured against that piecewise prediction).
    truth : None, an array ``(B, T+1, n)`` or a TrajectorySet: the true states coverage is checked
        against (default: ``trajectories.x_true`` where present, else ``trajectories.x``).
    x0_bound : None or ``(n,)`` half-widths: each method gets ``x0_set = Box(x[i, 0], x0_bound)``.
    level : coverage level asked of the methods that take one (calibrated tubes).
    propagations : ``{name: [result per trajectory]}`` from `propagate_model_free` on these very
        trajectories (and ``x0_bound``) with these very fitted methods: the model-free tubes' reach
        sets computed once for every model (else each method propagates here).
    """
    t_all = time.perf_counter()
    if not isinstance(methods, Mapping):
        methods = {m.name: m for m in methods}
    if trajectories.n_states != model.n_states_:
        raise DimensionError(f"trajectories have {trajectories.n_states} states, the model "
                             f"{model.n_states_}")
    X, U = trajectories.x, trajectories.u
    B, T = U.shape[0], U.shape[1]
    Xt, truth_source = _truth(trajectories, truth)
    boxes = _initial_boxes(X[:, 0], x0_bound)
    for name, results in (propagations or {}).items():
        if name not in methods:  # e.g. a method that failed for this model
            continue
        if len(results) != B:
            raise DimensionError(f"propagations[{name!r}] has {len(results)} entries for {B} trajectories; "
                                 "pass propagate_model_free's output for these trajectories")
        for i, result in enumerate(results):
            methods[name].remember(X[i, 0], U[i], result, None if boxes is None else boxes[i])
    roll = model.predict(X[:, 0], U)
    err = np.linalg.norm(Xt - roll.x, axis=-1)  # (B, T+1), against the true states
    dt = float(model.dt_)
    rows = []
    total = len(methods) * B
    done = 0
    with engine.current() as eng:  # the trajectories of one method run as tasks where workers exist
        for name, method in methods.items():
            t0 = time.perf_counter()
            extra = {}
            if level is not None and "level" in inspect.signature(method.radius).parameters:
                extra["level"] = float(level)
            extras = [extra if boxes is None else dict(extra, x0_set=boxes[i]) for i in range(B)]
            radii = np.full((B, T + 1), np.inf)
            horizons = np.zeros(B)
            warn: list[str] = []
            guarantee, level_i, assumption, error = getattr(method, "guarantee", "?"), None, "", None
            checks = []
            try:
                for idx, part in _radii(eng, method, model, X, U, Xt, roll, extras):
                    for i, (tr, check) in zip(idx, part, strict=True):
                        radii[i] = tr.radius
                        horizons[i] = tr.horizon(dt, threshold)
                        guarantee, level_i, assumption = tr.guarantee, tr.level, tr.assumption
                        warn.extend(w for w in tr.warnings if w not in warn and len(warn) < 5)
                        if check is not None:
                            checks.append(check)
                        done += 1
                        if progress is not None:
                            progress(done, total, f"{name}: trajectory {i + 1}/{B}")
            except Exception as exc:  # noqa: BLE001 - one failing method is a row, not a crash
                logger.warning("evaluation of %s failed: %s", name, exc)
                error = f"{type(exc).__name__}: {exc}"
            rows.append(_summarise(name, guarantee, level_i, assumption, radii, err, horizons, checks, times,
                                   dt, tuple(warn), time.perf_counter() - t0, error))
            if reanchor_steps and hasattr(method, "radius_reanchored"):
                rows.append(_reanchored_row(model, name, method, X, U, int(reanchor_steps), checks, times, dt,
                                            threshold))
    return EvaluationTable(model=model_name or getattr(model, "kind", type(model).__name__),
                           rows=tuple(rows), n_trajectories=B, n_steps=T, dt=dt, threshold=float(threshold),
                           times=tuple(float(t) for t in times), description=description,
                           time_s=time.perf_counter() - t_all, truth=truth_source,
                           x0_bound=None if boxes is None else tuple(float(v) for v in boxes[0].half_widths))


def propagate_model_free(methods: Mapping[str, object], trajectories: TrajectorySet, idx=None,
                         x0_bound=None) -> dict[str, list]:
    """The reach sets of the model-free methods among ``methods`` (`tubes.base.AbstractModelFreeTube`)
    along trajectories ``idx`` (default: all) of ``trajectories``: ``{name: [result per trajectory]}``
    for `evaluate_tubes`'s ``propagations`` (they are the same for every model: compute them once)."""
    X, U = trajectories.x, trajectories.u
    idx = range(X.shape[0]) if idx is None else idx
    boxes = _initial_boxes(X[:, 0], x0_bound)
    return {name: [m.propagate(X[i, 0], U[i], None if boxes is None else boxes[i]) for i in idx]
            for name, m in methods.items() if getattr(m, "model_free", False)}


def _radii_part(method, model, X, U, Xt, roll, extras, idx: range) -> list:
    """``[(TubeRadius, AssumptionCheck or None)]`` of ``method`` along trajectories ``idx``."""
    out = []
    for i in idx:
        tr = method.radius(model, X[i, 0], U[i], Rollout(t=roll.t, x=roll.x[i], z=roll.z[i]), **extras[i])
        check = method.check_assumption(model, Xt[i], U[i]) if hasattr(method, "check_assumption") else None
        out.append((tr, check))
    return out


def _radii(eng, method, model, X, U, Xt, roll, extras):
    """``(idx, part)`` pairs covering every trajectory in order: in-process one trajectory at a time,
    on a cluster as tasks of contiguous chunks (the method and the model sent once per worker), ahead
    of the other tasks waiting (a chunk pinned to one worker waited there behind a 6-minute fit)."""
    B = X.shape[0]
    if eng.workers <= 1 or B <= 1:
        for i in range(B):
            yield range(i, i + 1), _radii_part(method, model, X, U, Xt, roll, extras, range(i, i + 1))
        return
    from koopman_uq.engine import chunks

    parts = chunks(B, eng.workers)
    m, mo = eng.scatter(method), eng.scatter(model)
    handles = [eng.submit(_radii_part, m, mo, X[p.start:p.stop], U[p.start:p.stop], Xt[p.start:p.stop],
                          Rollout(t=roll.t, x=roll.x[p.start:p.stop], z=roll.z[p.start:p.stop]),
                          extras[p.start:p.stop], range(len(p)), key=f"radii-{method.name}", priority=10_000)
               for p in parts]
    yield from zip(parts, eng.gather(handles), strict=True)


def _truth(trajectories: TrajectorySet, truth) -> tuple[np.ndarray, str]:
    """The true states ``(B, T+1, n)`` and where they come from (see `evaluate_tubes`)."""
    X = trajectories.x
    if truth is None:
        x_true = getattr(trajectories, "x_true", None)
        return (X, "data") if x_true is None else (x_true, "x_true")
    if isinstance(truth, TrajectorySet):
        if truth.u.shape == trajectories.u.shape and not np.allclose(truth.u, trajectories.u):
            raise DataError("the truth file's inputs differ from the data's; pass the clean states of "
                            "these very trajectories")
        truth = truth.x
    Xt = np.asarray(truth, dtype=float)
    if Xt.shape != X.shape:
        raise DimensionError(f"the true states have shape {Xt.shape} but the measured data {X.shape}; "
                             "pass the clean states of the same trajectories")
    if not np.all(np.isfinite(Xt)):
        raise DataError("the true states contain NaN or Inf")
    return Xt, "truth file"


def _initial_boxes(x0: np.ndarray, x0_bound) -> list | None:
    """One Box of half-widths ``x0_bound`` around each measured ``x0 (B, n)``, or None."""
    if x0_bound is None:
        return None
    from koopman_uq.sets import Box
    from koopman_uq.systems.base import noise_vector

    h = noise_vector(x0_bound, x0.shape[-1], "x0_bound")
    return [Box(c, h) for c in x0]


def _reanchored_row(model, name, method, X, U, every, checks, times, dt, threshold) -> TubeEvaluation:
    from koopman_uq.tubes.reach import piecewise_prediction

    t0 = time.perf_counter()
    B, T = U.shape[0], U.shape[1]
    radii = np.full((B, T + 1), np.inf)
    err = np.zeros((B, T + 1))
    horizons = np.zeros(B)
    warn: list[str] = []
    label = f"{name}@{every}"
    guarantee, assumption, error = "sound", "", None
    try:
        for i in range(B):
            tr = method.radius_reanchored(model, X[i], U[i], every)
            radii[i] = tr.radius
            err[i] = np.linalg.norm(X[i] - piecewise_prediction(model, X[i], U[i], every), axis=-1)
            horizons[i] = tr.horizon(dt, threshold)
            guarantee, assumption = tr.guarantee, tr.assumption
            warn.extend(w for w in tr.warnings if w not in warn and len(warn) < 5)
    except Exception as exc:  # noqa: BLE001
        logger.warning("re-anchored evaluation of %s failed: %s", name, exc)
        error = f"{type(exc).__name__}: {exc}"
    # the re-anchored row's checks are those of the whole trajectories (no per-segment first violation)
    return _summarise(label, guarantee, None, assumption, radii, err, horizons, [], times, dt,
                      tuple(warn), time.perf_counter() - t0, error, checks_summary=checks)


def _summarise(name, guarantee, level, assumption, radii, err, horizons, checks, times, dt, warnings,
               elapsed, error, checks_summary=None) -> TubeEvaluation:
    B, T1 = radii.shape
    inside = err <= radii
    finite = np.isfinite(radii)
    ratio_ok = finite & (err > 1e-12)
    ratios = radii[ratio_ok] / err[ratio_ok]
    radius_at = {}
    for t in times:
        k = int(round(t / dt))
        radius_at[f"{t:g}"] = float(np.median(radii[:, k])) if k < T1 else float("nan")
    clean_cov = clean_out = None
    if checks and len(checks) == B:
        # a violation at transition j voids the guarantee from step j + 1 on
        last = np.array([T1 - 1 if c.first_violation is None else c.first_violation for c in checks])
        mask = np.arange(T1)[None, :] <= last[:, None]
        clean_cov = float(inside[mask].mean())
        clean_out = int((~inside & mask).sum())
    checks = checks or checks_summary or []
    if checks:
        check_exact = all(c.exact for c in checks)
        check_steps = int(sum(c.n_checked for c in checks))
        check_viol = int(sum(c.n_violations for c in checks))
        check_traj = int(sum(c.n_violations > 0 for c in checks))
    else:
        check_exact = check_steps = check_viol = check_traj = None
    return TubeEvaluation(
        method=name, guarantee=guarantee, level=level, assumption=assumption, n_trajectories=B,
        n_steps=T1 - 1, coverage_per_step=tuple(float(c) for c in inside.mean(axis=0)),
        coverage_min=float(inside.mean(axis=0).min()), path_coverage=float(inside.all(axis=1).mean()),
        finite_fraction=float(finite.mean()),
        tightness_median=float(np.median(ratios)) if ratios.size else float("nan"),
        tightness_max=float(np.max(ratios)) if ratios.size else float("nan"),
        horizon_median=float(np.median(horizons)), horizon_min=float(np.min(horizons)),
        horizon_max=float(np.max(horizons)), radius_at=radius_at, check_exact=check_exact,
        check_steps=check_steps, check_violations=check_viol, check_trajectories_violated=check_traj,
        warnings=warnings, time_s=float(elapsed), error=error, coverage_where_clean=clean_cov,
        outside_where_clean=clean_out)
