"""Where the held-out trajectories of a certificate come from.

The calibrated tubes are calibrated, and the reachability tube's margins validated, on trajectories
the model was not fitted on. `certify` and `reproduce` get them from one place:

- `simulated_calibration`: fresh trajectories of the system the data came from (a built-in or a
  user's ``package.module:function``, rebuilt from the data's provenance record), in its data domain,
  as long as the horizon the tubes must cover, under the data's own input signal where the record
  names one `simulate` draws (``signal``: i.i.d. "random" inputs or a square wave;
  `koopman_uq.systems.datasets.signal_dataset`), else half under square waves and half under i.i.d.
  inputs (`koopman_uq.evaluation.heldout_trajectories`, the reproduction's test distribution);
- `heldout_calibration`: the trajectories of the data file outside the training split (its
  validation and test parts), when no simulator exists (measured data);
- `calibration_for` chooses: simulated where the model's data name a system that can be rebuilt,
  held out otherwise, and records which (with the reason) in a JSON-able record. Where it simulates,
  it also draws `TUBE_TRAJECTORIES` trajectories of the data's length under the square-wave / i.i.d.
  mix and half as many under slow square waves (``tube_data``, `simulated_tube_data`) whose pairs
  join the reach-kd tube's leaf models (`koopman_uq.tubes.reach_kd`): the tube bounds the residual on
  any input the user applies, and fitted on i.i.d.-input data alone its leaf models miss where square
  waves go (a two-link arm: 40% of the held-out square-wave pairs outside their leaf's training
  residual box, against 1% of the i.i.d. ones). With the tube data comes the system's own step
  (``true_step``, `koopman_uq.systems.base.OneStep`), from which reach-kd draws pairs anywhere in its
  leaves.

Why the data's signal: a calibrated tube covers at its level only trajectories exchangeable with its
calibration trajectories. Drawn like the data (x0 uniform in the same box, inputs by the same signal,
another seed), the calibration trajectories are exchangeable with fresh data of the same kind, which
is what `koopman-uq evaluate` and a user of the fitted model meet. Measured (Van der Pol, EDMD on
1000 x 200 i.i.d.-input data with Gaussian noise sigma = 0.02, 8 calibration draws of 1000 x 700,
coverage on 3000 fresh i.i.d.-input trajectories of 200 steps): the path tube at 95% covered 0.949 on
average when calibrated on the half-square-wave mix (the i.i.d. family's path scores are the larger:
0.932 vs 0.948 under one mix quantile) and 0.957 when calibrated like the data. A path tube calibrated
to T steps covers every shorter path (its scale is causal, so a prefix's score is at most the whole
path's). The number of trajectories sets the spread of the coverage between calibration draws (the
coverage given the calibration set is Beta-distributed with standard deviation about
``sqrt(L (1 - L) / n_scored)``): 2000 trajectories (1000 scored) halved it from 0.009 to 0.004,
hence `CERTIFY_CALIBRATION_TRAJECTORIES`.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from dataclasses import dataclass, replace

import numpy as np

from koopman_uq.data import TrajectorySet
from koopman_uq.exceptions import ConfigError
from koopman_uq.systems.base import OneStep
from koopman_uq.systems.datasets import DATA_SIGNALS

logger = logging.getLogger(__name__)

# The reproduction's calibration (paper.toml [certify]): 1000 fresh trajectories, seed 2024. With 200
# the reach tube's margins were not clean on fresh data (tubes/reach.py).
CALIBRATION_TRAJECTORIES = 1000
CALIBRATION_SEED = 2024
# certify's default: the path tube scores half of them, and the coverage given one calibration draw
# spreads as sqrt(L (1 - L) / n_scored) around its level (0.007 at 95% with 1000 scored)
CERTIFY_CALIBRATION_TRAJECTORIES = 2000
# Shortest simulated calibration (steps): the paper's 7 s test at 0.01 s, so the README's flow gets the
# reproduction's calibration trajectories.
MIN_CALIBRATION_STEPS = 700
# Simulated trajectories (the data's length) for the reach-kd tube's leaf models (module docstring; the
# measurements are in `koopman_uq.tubes.reach_kd`'s table)
TUBE_TRAJECTORIES = 4000
# ... and this share of as many more under slow square waves (`simulated_tube_data`)
TUBE_SLOW_SHARE = 0.5
SOURCES = ("auto", "simulated", "heldout")
_SIGNALS = ("half square waves between the input box's corners (per input: period uniform in "
            "0.2-1.2 s, random phase), half i.i.d. uniform in the input box")
# the square waves of the slow calibration family: period uniform in this range (s; see
# `_with_input_families`)
SLOW_PERIODS = (0.8, 2.4)
_SLOW_SIGNALS = (f"square waves between the input box's corners (per input: period uniform in "
                 f"{SLOW_PERIODS[0]:g}-{SLOW_PERIODS[1]:g} s, random phase)")
_DATA_SIGNAL_TEXT = {
    "random": "the data's signal: i.i.d. uniform in the input box at every step",
    "square": "the data's signal: Korda's square wave between the input box's corners, switching every 0.3 s",
    "square-period": "the data's signal: a 0.3 s-period square wave between the input box's corners"}


@dataclass(frozen=True)
class CalibrationData:
    """Held-out trajectories for a certificate and where they came from.

    data : TrajectorySet ``x (B, T+1, n)``, ``u (B, T, m)``.
    record : JSON-able: ``source`` ("simulated", "held out from FILE" or "file FILE"), and
        ``n_trajectories``, ``n_steps``, plus the system and seed (simulated) or the split and the
        trajectory indices (held out).
    """

    data: TrajectorySet
    record: dict
    margins: TrajectorySet | None = None  # validates the sound tubes' margins (None: ``data``)
    families: tuple[TrajectorySet, ...] | None = None  # calibrate the calibrated tubes (None: ``data``)
    tube_data: TrajectorySet | None = None  # joins the reach-kd tube's leaf fits (None: the data only)
    excursions: TrajectorySet | None = None  # raise the reach-kd margins where they go (None: none)
    true_step: OneStep | None = None  # the system's step: reach-kd's leaf samples (None: none)

    @property
    def calibrated_on(self):
        """What the calibrated tubes are fitted on: ``data``, or the families (a tuple) where there
        are several (`koopman_uq.tubes.conformal.calibration_families`)."""
        return self.data if self.families is None else self.families


def default_steps(data_steps: int) -> int:
    """The default horizon of certify's tubes and simulated calibration: the data's trajectory
    length, at least `MIN_CALIBRATION_STEPS`."""
    return max(int(data_steps), MIN_CALIBRATION_STEPS)


def simulated_calibration(system, n_steps: int, seed: int = CALIBRATION_SEED,
                          n_trajectories: int = CALIBRATION_TRAJECTORIES, dt: float = 0.01,
                          process_noise=None, signal: str | None = None) -> CalibrationData:
    """``n_trajectories`` fresh trajectories of ``system`` in its domain, ``n_steps`` steps of ``dt``,
    seeded by ``seed``, with the data's process noise when it had some (it is part of the dynamics the
    tubes must cover; measurement noise is declared to certify apart). Inputs: ``signal`` (one of
    `DATA_SIGNALS`, as `simulate` draws the data: `signal_dataset`), or None for half square waves,
    half i.i.d. inputs (`heldout_trajectories`)."""
    from koopman_uq.evaluation import heldout_trajectories
    from koopman_uq.systems.datasets import signal_dataset

    if signal is None:
        data = heldout_trajectories(n_trajectories=n_trajectories, n_steps=n_steps, seed=seed, system=system,
                                    dt=dt, process_noise=process_noise)
        inputs, function = _SIGNALS, "koopman_uq.evaluation.heldout_trajectories"
    else:
        data = signal_dataset(system, signal, seed, n_trajectories, n_steps, dt, process_noise=process_noise)
        inputs, function = _DATA_SIGNAL_TEXT[signal], "koopman_uq.systems.datasets.signal_dataset"
    record = {"source": "simulated", "system": system.name, "params": dict(system.params),
              "x0_box": [b.tolist() for b in system.x0_box],
              "input_box": [b.tolist() for b in system.input_box], "seed": int(seed),
              "inputs": inputs, "function": function,
              "n_trajectories": data.n_trajectories, "n_steps": data.n_steps}
    if signal is not None:
        record["signal"] = signal
    if process_noise is not None:
        record["process_noise"] = data.noise["process_noise"].tolist()
    return CalibrationData(data, record)


def heldout_calibration(data: TrajectorySet, fractions, split_seed: int, name: str = "the data file",
                        parts: tuple[int, ...] | None = None) -> CalibrationData:
    """The trajectories of ``data`` in the parts ``parts`` of its split (default: every part but the
    first, i.e. the validation and test parts of a train/validation/test split)."""
    index = data.split_indices(tuple(fractions), seed=split_seed)
    parts = tuple(range(1, len(index))) if parts is None else tuple(parts)
    if not parts:
        raise ConfigError(f"the split {list(fractions)} has no held-out part; certify needs held-out "
                          "trajectories (a split with validation/test parts, or --calibration FILE)")
    held = np.sort(np.concatenate([index[p] for p in parts]))
    sub = data.subset(held)
    record = {"source": f"held out from {name}", "split": {"fractions": [float(f) for f in fractions],
                                                          "seed": int(split_seed), "parts": list(parts)},
              "trajectory_indices": held.tolist(), "n_trajectories": sub.n_trajectories,
              "n_steps": sub.n_steps}
    return CalibrationData(sub, record)


def file_calibration(data: TrajectorySet, name: str) -> CalibrationData:
    """Calibration trajectories given as a file (``certify --calibration FILE``)."""
    return CalibrationData(data, {"source": f"file {name}", "n_trajectories": data.n_trajectories,
                                  "n_steps": data.n_steps})


def _with_input_families(cal: CalibrationData, system, n_steps: int, seed: int, dt: float,
                         process_noise, signal: str) -> CalibrationData:
    """``cal`` (drawn like the data: what the calibrated tubes need to be exchangeable with fresh data
    of that kind) with the sound tubes' margins validated on half of it plus as many trajectories under
    the square-wave / i.i.d. mix (seed + 1): a margin is a bound to hold on any input the user applies,
    and validated on i.i.d. inputs alone it failed under square waves (Lorenz: 4 of 200 steps of one
    square-wave test outside the leaf boxes, radius withdrawn from 0.97 s instead of 2.0 s).

    The calibrated tubes are calibrated on input families, taking the largest of their radii
    (`koopman_uq.tubes.conformal.calibration_families`): ``cal``, the mix, and (unless the data's
    signal is that already) as many trajectories under `simulate`'s own test signal, Korda's square
    wave on every input alike (``signal="square"``, seed + 2), from x0 uniform in the box. Calibrated
    on i.i.d. inputs alone they covered square-wave tests of systems whose data were i.i.d. at 0.91 (a
    3-state reactor: 91% of the steps of one 2 s test) and 0.88 (a two-link arm) of the steps; on the
    mix too, 1.0 and 0.925-0.935.

    A fourth family, slow square waves (periods uniform in `SLOW_PERIODS`, random phase; seed + 4; with
    several inputs two families, fourth and fifth: each input its own wave, and one wave on all of them),
    calibrates the calibrated tubes: a wave held at a corner of the input box for 0.5 s (a 1 s period)
    is a small, harder part of the mix. Measured through `certify` (benchmarks/must_hold_tests.py, 50
    tests each, under a 1 s-period wave: ``--period 1.0``): unicycle, drone, quadruple tank and reactor
    passed 43 / 35 / 24 / 24 of 50 without it (mostly a calibrated share below 0.95) and 45 / 43 / 42 /
    49 with it; the rest failed the sound tube's check. Its price: the calibrated radius is the largest
    of the families' (Van der Pol's README flow: 0.42 -> 0.91 at 1 s).

    Half of it is ``excursions``, every other one of each kind: with several inputs the waves alternate
    between each input its own and all inputs together, as ``simulate --signal square`` drives them
    (every other one of them all had been the former only; in memory the same tests passed on the
    rigid body, the aircraft, the hanging arm and Van der Pol's README flow, 2026-12-25). They raise
    the reach-kd margins of the leaves they visit, and the partition's root reaches toward them
    (`koopman_uq.tubes.reach_kd`, ``excursion_data``). Most of the failed checks left under the slow
    wave were its truths leaving the data's box (the unicycle: all 22 of 200, 10-25% of the range
    beyond it within 1 s). Among the margins' pairs instead (setting the base and the neighbours'
    margins too), half of this family cost the horizontal two-link arm's tests under simulate's wave 24
    of 50 instead of 34.
    """
    from koopman_uq.evaluation import waves_together

    half = max(1, cal.data.n_trajectories // 2)
    # as many as the data-like draw: the second calibration family must reach the same levels
    mix = simulated_calibration(system, n_steps, seed=seed + 1, n_trajectories=cal.data.n_trajectories,
                                dt=dt, process_noise=process_noise)
    # every other one of the mix: half square waves, half i.i.d. (the mix's first half are the waves)
    own, theirs = cal.data.subset(np.arange(half)), mix.data.subset(np.arange(0, 2 * half, 2))
    slow = _slow_waves(system, cal.data.n_trajectories, n_steps, seed + 4, dt, process_noise)
    margins = own.joined(theirs)
    families = [cal.data, mix.data]
    described = [{"family": 1, "draw": "the data's signal (above)",
                  "n_trajectories": cal.data.n_trajectories},
                 {"family": 2, "draw": "the mix (margins.mix)", "n_trajectories": mix.data.n_trajectories}]
    if signal != "square":
        square = simulated_calibration(system, n_steps, seed=seed + 2, n_trajectories=cal.data.n_trajectories,
                                       dt=dt, process_noise=process_noise, signal="square")
        families.append(square.data)
        described.append({"family": 3, "draw": "simulate's test signal", **{
            k: square.record[k] for k in ("inputs", "seed", "n_trajectories", "n_steps")}})
    # with several inputs the slow waves alternate between each input its own and all of them together
    # (`waves_together`): two families, so that the calibrated radius covers each at its level (one
    # family pooled them: the rigid body's tests under a 2 s wave on all three torques at once, 17 of 25
    # -> 21 covered at >= 95% of their steps in memory, its radius at 1 s 0.47 -> 0.54, the bicycle's
    # 1.01 -> 1.00; through certify the rigid body's must-hold tests 19 -> 23 of 25)
    together = waves_together(slow.n_trajectories, system.n_inputs)
    kinds = [(~together, ", each input its own"), (together, ", all inputs together")] if together.any() \
        else [(~together, "")]
    slow_families, excursion = [], np.zeros(slow.n_trajectories, dtype=bool)
    for kind, what in kinds:
        part = slow.subset(np.flatnonzero(kind))
        families.append(part)
        slow_families.append(len(families))
        described.append({"family": len(families), "draw": f"slow square waves{what}", "seed": seed + 4,
                          "inputs": _SLOW_SIGNALS,
                          "n_trajectories": part.n_trajectories, "n_steps": part.n_steps})
        # every other one of each kind: what the sound tube's leaves they visit need
        # (`koopman_uq.tubes.reach_kd`); every other one of them all would be the first kind only
        excursion[np.flatnonzero(kind)[::2]] = True
    excursions = slow.subset(np.flatnonzero(excursion))
    record = dict(cal.record, margins={"n_trajectories": margins.n_trajectories, "n_steps": margins.n_steps,
                                       "of_calibration": half, "of_mix": half, "mix": dict(mix.record),
                                       "excursions": {"n_trajectories": excursions.n_trajectories,
                                                      "n_steps": excursions.n_steps,
                                                      "of_families": slow_families}},
                  families=described)
    return CalibrationData(cal.data, record, margins, tuple(families), excursions=excursions)


def simulated_tube_data(system, n_steps: int, seed: int = CALIBRATION_SEED,
                        n_trajectories: int = TUBE_TRAJECTORIES, dt: float = 0.01,
                        process_noise=None) -> CalibrationData:
    """The tube data `certify` draws with calibration seed ``seed`` (module docstring):
    ``n_trajectories`` fresh trajectories of ``n_steps`` (the data's length) under the square-wave /
    i.i.d. mix, seeded ``seed + 3``, and `TUBE_SLOW_SHARE` x as many under slow square waves (periods
    uniform in `SLOW_PERIODS`, seed + 5; the calibration families take ``seed`` to ``seed + 2`` and
    ``seed + 4``).

    Why the slow waves: a wave held at a corner of the input box drives the state where i.i.d. inputs
    and fast waves seldom go, and the leaf models fitted without it miss there, so the margins the
    excursions raise there are large (a 4-state rotor oscillator: leaves raised to 60-200x their
    training box). Measured on the sound tube (50 tests of 2 s each, the Must-hold's radius and
    check; before -> after): the rotor oscillator 27 -> 46 under `simulate`'s wave and 24 -> 39 under a
    1 s-period wave, Moore-Greitzer 47 -> 49, the drone 48 -> 50 and 47 -> 49 (1 s), the unicycle 50 ->
    50 (1 s), the quadruple tank 49 -> 48 (1 s), the horizontal two-link arm 30 -> 29; through
    `certify`, Bergman's tests under the 1 s wave 49 -> 41 (reach-kd's table says why)."""
    mix = simulated_calibration(system, n_steps, seed=seed + 3, n_trajectories=n_trajectories, dt=dt,
                                process_noise=process_noise)
    n_slow = int(round(TUBE_SLOW_SHARE * int(n_trajectories)))
    if n_slow == 0:
        return mix
    slow = _slow_waves(system, n_slow, n_steps, seed + 5, dt, process_noise)
    data = mix.data.joined(slow)
    record = dict(mix.record, n_trajectories=data.n_trajectories, n_slow=n_slow, slow_seed=seed + 5,
                  inputs=f"{mix.record['inputs']} ({int(n_trajectories)}); {_SLOW_SIGNALS} ({n_slow})")
    return CalibrationData(data, record)


def _slow_waves(system, n_trajectories: int, n_steps: int, seed: int, dt: float, process_noise):
    """Trajectories under slow square waves (`_SLOW_SIGNALS`) from x0 uniform in the system's box: the
    calibration's slow family (or two) and part of the tube data."""
    from koopman_uq.evaluation import heldout_trajectories

    return heldout_trajectories(n_trajectories=n_trajectories, n_steps=n_steps, seed=seed, system=system,
                                dt=dt, process_noise=process_noise, period_range=SLOW_PERIODS,
                                square_share=1.0)


def _with_tube_data(cal: CalibrationData, system, data: TrajectorySet, seed: int, n_trajectories: int,
                    process_noise) -> CalibrationData:
    """``cal`` with ``n_trajectories`` (0: none) of `simulated_tube_data` as ``tube_data``, recorded in
    ``record["tube_data"]``."""
    if int(n_trajectories) < 0:
        raise ConfigError(f"the number of tube trajectories must be >= 0, got {n_trajectories}")
    if int(n_trajectories) == 0:
        return cal
    tube = simulated_tube_data(system, data.n_steps, seed, int(n_trajectories), data.dt, process_noise)
    record = dict(cal.record, tube_data={k: tube.record[k] for k in (
        "inputs", "seed", "n_trajectories", "n_steps", "n_slow", "slow_seed") if k in tube.record})
    return replace(cal, record=record, tube_data=tube.data,
                   true_step=OneStep(system, data.dt, process_noise))


def calibration_for(system_record: Mapping | None, data: TrajectorySet, fractions, split_seed: int,
                    n_steps: int, source: str = "auto", seed: int = CALIBRATION_SEED,
                    n_trajectories: int = CERTIFY_CALIBRATION_TRAJECTORIES,
                    data_name: str = "the data file",
                    n_tube_trajectories: int = TUBE_TRAJECTORIES) -> CalibrationData:
    """Simulated calibration where ``system_record`` (the model's data provenance) rebuilds a
    simulator, held out from ``data`` otherwise (``source="auto"``); ``"simulated"`` fails with the
    reason when it cannot, ``"heldout"`` never simulates. Simulated trajectories are ``n_steps`` long,
    drawn at the data's dt, with the data's process noise (``data.noise["process_noise"]``) and under
    the data's recorded input signal (``system_record["simulation"]["signal"]``) where it is one of
    `DATA_SIGNALS` (else half square waves, half i.i.d.), with ``n_tube_trajectories`` more as
    ``tube_data`` (see the module docstring). ConfigError when ``seed`` is the data's own
    recorded seed (the calibration would repeat the data's initial states)."""
    from koopman_uq.systems.registry import system_from_record
    from koopman_uq.systems.user import looped_note

    if source not in SOURCES:
        raise ConfigError(f"calibration source must be one of {SOURCES}, got {source!r}")
    why_not = "calibration source 'heldout' was asked for"
    if source != "heldout":
        try:
            system = system_from_record(system_record)
        except ConfigError as exc:
            if source == "simulated":
                raise
            why_not = str(exc)
        else:
            if system.batching == "looped":  # `koopman_uq.systems.user`: tens of times slower
                logger.warning("%s; or certify on held-out trajectories of the data (--calibration-source "
                               "heldout), which simulates nothing", looped_note(system))
            if (system.n_states, system.n_inputs) != (data.n_states, data.n_inputs):
                raise ConfigError(f"the recorded system has n={system.n_states}, m={system.n_inputs} but "
                                  f"the data n={data.n_states}, m={data.n_inputs}; pass --calibration FILE")
            simulation = dict(system_record.get("simulation") or {})
            if simulation.get("seed") is not None and int(simulation["seed"]) == int(seed):
                raise ConfigError(f"the calibration seed {seed} is the data's own seed: the calibration "
                                  "trajectories would start where the training ones do; pass another "
                                  "--calibration-seed")
            signal = simulation.get("signal")
            signal = signal if signal in DATA_SIGNALS else None
            noise = data.noise.get("process_noise")
            cal = simulated_calibration(system, n_steps, seed=seed, n_trajectories=n_trajectories,
                                        dt=data.dt, process_noise=noise, signal=signal)
            if signal is not None:
                cal = _with_input_families(cal, system, n_steps, seed, data.dt, noise, signal)
            return _with_tube_data(cal, system, data, seed, n_tube_trajectories, noise)
    cal = heldout_calibration(data, fractions, split_seed, name=data_name)
    cal.record["why_not_simulated"] = why_not
    logger.info("calibrating on %d held-out trajectories of %s (%s)", cal.data.n_trajectories, data_name,
                why_not)
    return cal
