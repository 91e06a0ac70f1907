"""A closed-loop experiment: the controller(s) of a `ControlSetup` on seeded episodes of a system.

`run_control` builds the MPC, the tube tightening (with its optional closed-loop calibration) and
the plain controller for comparison, runs their episodes on the same initial states and noise, and
summarises them (`koopman_uq.control.summary`). It is a pure function of its inputs; the CLI
(`koopman-uq control`) and the reproduction's control page both call it.
"""

from __future__ import annotations

import logging
import time
from dataclasses import asdict, dataclass, field

import numpy as np

from koopman_uq.control.constraints import check_constraint_set, parse_constraint, parse_reference
from koopman_uq.control.mpc import KoopmanMPC
from koopman_uq.control.simulate import Disturbance, Episode, run_episodes
from koopman_uq.control.summary import summarise
from koopman_uq.control.tightening import TubeTightening, closed_loop_scale, closed_loop_scores
from koopman_uq.exceptions import ConfigError, DimensionError
from koopman_uq.systems.base import noise_vector, rk4_step

logger = logging.getLogger(__name__)

# the stream keys of SeedSequence(seed, spawn_key=(stream,)): evaluation and calibration episodes
EVAL_STREAM, CALIBRATION_STREAM = 0, 1


@dataclass(frozen=True)
class ControlSetup:
    """Options of a closed-loop experiment (see `koopman-uq control --help`).

    track : names of the tracked states; constraints : texts like ``"x2>=-0.4"``; reference :
    ``"square:AMPLITUDE,PERIOD"`` or a CSV path; tube : a certificate's tube method or None (plain);
    tighten_steps : K of `TubeTightening` (capped at the horizon); calibrate_episodes : closed-loop
    calibration episodes (0: the open-loop tube as certified); process_noise, noise_std,
    noise_bound : scalars or one value per state; noise_states : names the scalar process noise is
    restricted to (empty: all states); x0_box, input_box : (low, high) arrays or None (defaults:
    +-0.1 around the origin, and the system's input box).
    """

    track: tuple[str, ...]
    reference: str
    constraints: tuple[str, ...] = ()
    horizon: int = 30
    q: float = 1.0
    r: float = 0.01
    tube: str | None = None
    level: float = 0.95
    tighten_steps: int = 10
    calibrate_episodes: int = 50
    episodes: int = 200
    seconds: float = 12.0
    process_noise: tuple[float, ...] = (0.0,)
    noise_states: tuple[str, ...] = ()
    noise_std: tuple[float, ...] = (0.0,)
    noise_bound: tuple[float, ...] = (0.0,)
    x0_box: tuple | None = None
    input_box: tuple | None = None
    soft: bool = True
    penalty: float = 1e3
    seed: int = 0
    compare_plain: bool = False
    coverage_stride: int = 10

    def to_dict(self) -> dict:
        d = asdict(self)
        for k in ("x0_box", "input_box"):
            if d[k] is not None:
                d[k] = [np.asarray(b, dtype=float).tolist() for b in d[k]]
        return d


@dataclass(frozen=True)
class ControllerRun:
    """The episodes and summary of one controller (``"tube"`` or ``"plain"``)."""

    name: str
    episodes: list[Episode]
    summary: dict
    label: str
    tightening: TubeTightening | None = None
    extra: dict = field(default_factory=dict)


@dataclass(frozen=True)
class ControlRun:
    """A closed-loop experiment: ``controllers`` (name -> ControllerRun), the resolved setting and the
    JSON-able ``summary`` (the main controller's metrics at top level, the plain one under "plain")."""

    controllers: dict
    summary: dict
    constraints: tuple
    track_index: tuple[int, ...]
    state_names: tuple[str, ...]
    input_names: tuple[str, ...]


def _box(box, size: int, default, name: str) -> tuple[np.ndarray, np.ndarray]:
    low, high = default if box is None else box
    low = np.broadcast_to(np.asarray(low, dtype=float), (size,)).copy()
    high = np.broadcast_to(np.asarray(high, dtype=float), (size,)).copy()
    if not (np.all(np.isfinite(low)) and np.all(np.isfinite(high)) and np.all(low <= high)):
        raise ConfigError(f"{name} needs finite low <= high for each of its {size} entries, got "
                          f"{low.tolist()}, {high.tolist()}")
    return low, high


def model_check(model, system, x0_box, input_box, seed: int = 0, n: int = 256) -> dict:
    """One-step prediction of the model against the true system at states and inputs drawn from the
    boxes: the median of the error beyond the model's own reconstruction error, relative to the step's
    size (large: the model is not of this system, e.g. a different Van der Pol input sign)."""
    rng = np.random.default_rng(seed)
    x = rng.uniform(x0_box[0], x0_box[1], size=(n, system.n_states))
    u = rng.uniform(input_box[0], input_box[1], size=(n, system.n_inputs))
    nxt = rk4_step(system, 0.0, x, u, model.dt_)
    pred = model.decode(model.lift(x) @ model.A_.T + u @ model.B_.T)
    err = np.linalg.norm(pred - nxt, axis=1)
    recon = np.linalg.norm(model.decode(model.lift(nxt)) - nxt, axis=1)
    rel = np.maximum(err - recon, 0.0) / np.maximum(np.linalg.norm(nxt - x, axis=1), 1e-12)
    out = {"one_step_error_median": float(np.median(err)),
           "one_step_relative_error_median": float(np.median(rel))}
    if out["one_step_relative_error_median"] > 0.5:
        logger.warning("the model's one-step prediction misses the true system by %.0f%% of the step "
                       "(median); is it a model of this system (input sign, units)?",
                       100 * out["one_step_relative_error_median"])
    return out


def run_control(model, certificate, system, setup: ControlSetup, progress=None) -> ControlRun:
    """Run the experiment (see the module docstring). ``progress(done, total, message)`` after every
    episode (None: silent)."""
    t_start = time.perf_counter()
    names = tuple(model.state_names_)
    if tuple(system.state_names) != names or system.n_inputs != model.n_inputs_:
        raise DimensionError(f"the model has states {list(names)} and {model.n_inputs_} input(s); the system "
                             f"{system!r} has {list(system.state_names)} and {system.n_inputs}")
    n, m = len(names), int(model.n_inputs_)
    unknown = [s for s in setup.track if s not in names]
    if unknown or not setup.track:
        raise ConfigError(f"--track {list(setup.track)}: unknown or no state(s) {unknown}; the states are "
                          f"{list(names)}")
    track = tuple(names.index(s) for s in setup.track)
    constraints = tuple(parse_constraint(c, names) for c in setup.constraints)
    check_constraint_set(constraints, n)
    if setup.tube is not None and not constraints:
        raise ConfigError(f"--tube {setup.tube} tightens state constraints, but none is given; add "
                          "--constraint or use --tube none")
    if int(setup.episodes) < 1 or not (np.isfinite(setup.seconds) and setup.seconds > 0):
        raise ConfigError(f"need --episodes >= 1 and --seconds > 0, got {setup.episodes}, {setup.seconds}")
    dt = float(model.dt_)
    T = int(round(setup.seconds / dt))
    if T < 1:
        raise ConfigError(f"--seconds {setup.seconds} is shorter than one step of {dt} s")
    reference = parse_reference(setup.reference, T + 1, dt, len(track))
    x0_box = _box(setup.x0_box, n, (-0.1, 0.1), "--x0-box")
    input_box = _box(setup.input_box, m, system.input_box, "--input-box")
    process = noise_vector(np.asarray(setup.process_noise, dtype=float).squeeze(), n, "--process-noise")
    if setup.noise_states:
        bad = [s for s in setup.noise_states if s not in names]
        if bad:
            raise ConfigError(f"--noise-states names unknown state(s) {bad}; the states are {list(names)}")
        if np.asarray(setup.process_noise).size != 1:
            raise ConfigError("--noise-states restricts a scalar --process-noise; give one value, not one "
                              "per state")
        process = np.where([s in setup.noise_states for s in names], process, 0.0)
    disturbance = Disturbance(process,
                              noise_vector(np.asarray(setup.noise_std).squeeze(), n, "--noise-std"),
                              noise_vector(np.asarray(setup.noise_bound).squeeze(), n, "--noise-bound"))
    mpc = KoopmanMPC(horizon=setup.horizon, track=track, q=setup.q, r=setup.r, u_low=input_box[0],
                     u_high=input_box[1], constraints=constraints, soft=setup.soft,
                     penalty=setup.penalty).fit(model)
    check = model_check(model, system, x0_box, input_box, seed=setup.seed)

    n_cal = int(setup.calibrate_episodes) if setup.tube is not None else 0
    total = (int(setup.episodes) * ((setup.tube is not None) + (setup.tube is None or setup.compare_plain))
             + n_cal)
    done = [0]

    def tick(label):
        def inner(i, _n):
            if progress is not None:
                progress(done[0] + i, total, label)
            if i == _n:
                done[0] += _n
        return inner

    def episodes(tightening, stream, count, label):
        seed = np.random.SeedSequence(int(setup.seed), spawn_key=(stream,))
        return run_episodes(system, mpc, reference, T, dt, x0_box, disturbance, count, seed, tightening,
                            progress=tick(label))

    controllers = {}
    if setup.tube is not None:
        K = min(int(setup.tighten_steps), int(setup.horizon))
        x0_bound = disturbance.noise_bound if np.any(disturbance.noise_bound > 0) else None
        tt = TubeTightening(setup.tube, setup.level, steps=K, x0_bound=x0_bound).fit(
            model, certificate, constraints, setup.horizon)
        extra = {"tighten_steps": K, "scale": 1.0}
        if n_cal > 0:
            cal = episodes(tt, CALIBRATION_STREAM, n_cal, "calibration")
            scores = [float(np.max(closed_loop_scores(tt, e.y, e.x, e.u, stride=1))) for e in cal]
            gamma = closed_loop_scale(scores, setup.level)
            tt = TubeTightening(setup.tube, setup.level, steps=K, scale=gamma, x0_bound=x0_bound).fit(
                model, certificate, constraints, setup.horizon)
            extra.update(scale=gamma, calibration={
                "episodes": n_cal, "level": setup.level, "stream": CALIBRATION_STREAM,
                "controller": f"tightened by the open-loop {setup.tube} tube (gamma = 1)",
                "episode_scores_median": float(np.median(scores)),
                "episode_scores_max": float(np.max(scores)),
                "calibration_summary": summarise(cal, track)})
        eps = episodes(tt, EVAL_STREAM, int(setup.episodes), "tube")
        extra["closed_loop_coverage"] = closed_loop_coverage(tt, eps, setup.coverage_stride)
        label = tt.label()
        if n_cal > 0:
            label += (f"; gamma is calibrated at level {setup.level:g} on {n_cal} closed-loop episodes "
                      "(own seed stream) of the controller tightened by the unscaled tube: with "
                      f"probability >= {setup.level:g} an episode exchangeable with those has every "
                      f"{K}-step window inside gamma times the tube (this controller's own coverage is "
                      "measured below)")
        controllers["tube"] = ControllerRun("tube", eps, summarise(eps, track), label, tt, extra)
    if setup.tube is None or setup.compare_plain:
        eps = episodes(None, EVAL_STREAM, int(setup.episodes), "plain")
        controllers["plain"] = ControllerRun("plain", eps, summarise(eps, track),
                                             "plain Koopman MPC (no tightening)")
    main = controllers["tube" if "tube" in controllers else "plain"]
    summary = dict(main.summary)
    summary["controller"] = main.label
    summary.update({k: v for k, v in main.extra.items()})
    if "tube" in controllers and "plain" in controllers:
        summary["plain"] = dict(controllers["plain"].summary)
        summary["rmse_ratio_vs_plain"] = summary["rmse"] / summary["plain"]["rmse"]
    summary["setting"] = {
        "system": repr(system), "dt": dt, "steps_per_episode": T, "horizon": int(setup.horizon),
        "mpc": {"q": setup.q, "r": setup.r, "soft": setup.soft, "penalty": setup.penalty,
                "decoder": ("linear (exact)" if mpc.linear_decoder_ else
                            "nonlinear: linearised along the predicted trajectory at every step")},
        "state_names": list(names), "input_names": list(model.input_names_),
        "constraints": [c.to_dict() for c in constraints], "track": list(setup.track),
        "reference": setup.reference, "x0_box": [b.tolist() for b in x0_box],
        "input_box": [b.tolist() for b in input_box], "disturbance": disturbance.to_dict(),
        "seed": int(setup.seed),
        "seed_streams": {"evaluation": EVAL_STREAM, "calibration": CALIBRATION_STREAM},
        "violation_counted": "true state, steps 1..T (the initial state is not controlled)",
        "model_check": check,
    }
    summary["wall_s"] = time.perf_counter() - t_start
    return ControlRun(controllers=controllers, summary=summary, constraints=constraints, track_index=track,
                      state_names=names, input_names=tuple(model.input_names_))


def closed_loop_coverage(tightening: TubeTightening, episodes, stride: int) -> dict:
    """How often the (scaled) tube covered the true state on closed-loop episodes: windows of K steps
    from every ``stride``-th measured state under the applied inputs, and the one-step tube at every
    step (the radius at step 1 that the controller used)."""
    scores = [closed_loop_scores(tightening, e.y, e.x, e.u, stride=stride) for e in episodes]
    flat = np.concatenate(scores)
    one = np.concatenate([np.linalg.norm(e.x[1:] - e.x_pred1, axis=1) <= e.radius1 for e in episodes])
    return {"windows": int(flat.size), "window_steps": tightening.steps_, "stride": int(stride),
            "windows_covered_fraction": float(np.mean(flat <= 1.0)),
            "episodes_all_windows_covered_fraction": float(np.mean([np.all(s <= 1.0) for s in scores])),
            "one_step_covered_fraction": float(np.mean(one)),
            "label": (f"coverage of the true state by the tube on the controller's own closed-loop episodes "
                      f"(inputs as applied, noise as simulated); the tube's level is "
                      f"{tightening.level if tightening.guarantee_ == 'calibrated' else 'n/a (sound)'}")}
