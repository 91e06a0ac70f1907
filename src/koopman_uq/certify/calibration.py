"""Where the held-out trajectories of a certificate come from.

The calibrated tubes are calibrated, and the reachability tube's margins validated, on trajectories
the model was not fitted on. `certify` and `reproduce` get them from one place:

- `simulated_calibration`: fresh trajectories of the system the data came from (a built-in or a
  user's ``package.module:function``, rebuilt from the data's provenance record), in its data domain,
  half under square waves and half under i.i.d. inputs (`koopman_uq.evaluation.heldout_trajectories`),
  as long as the horizon the tubes must cover;
- `heldout_calibration`: the trajectories of the data file outside the training split (its
  validation and test parts), when no simulator exists (measured data);
- `calibration_for` chooses: simulated where the model's data name a system that can be rebuilt,
  held out otherwise, and records which (with the reason) in a JSON-able record.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from koopman_uq.data import TrajectorySet
from koopman_uq.exceptions import ConfigError

logger = logging.getLogger(__name__)

# The reproduction's calibration (paper.toml [certify]): 1000 fresh trajectories, seed 2024. With 200
# the reach tube's margins were not clean on fresh data (tubes/reach.py).
CALIBRATION_TRAJECTORIES = 1000
CALIBRATION_SEED = 2024
# Shortest simulated calibration (steps): the paper's 7 s test at 0.01 s, so the README's flow gets the
# reproduction's calibration trajectories.
MIN_CALIBRATION_STEPS = 700
SOURCES = ("auto", "simulated", "heldout")
_SIGNALS = ("half square waves between the input box's corners (per input: period uniform in "
            "0.2-1.2 s, random phase), half i.i.d. uniform in the input box")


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


def default_steps(data_steps: int) -> int:
    """The default horizon of certify's tubes and simulated calibration: the data's trajectory
    length, at least `MIN_CALIBRATION_STEPS`."""
    return max(int(data_steps), MIN_CALIBRATION_STEPS)


def simulated_calibration(system, n_steps: int, seed: int = CALIBRATION_SEED,
                          n_trajectories: int = CALIBRATION_TRAJECTORIES, dt: float = 0.01,
                          process_noise=None) -> CalibrationData:
    """``n_trajectories`` fresh trajectories of ``system`` in its domain, ``n_steps`` steps of ``dt``
    (`heldout_trajectories`, seeded by ``seed``), with the data's process noise when it had some (it
    is part of the dynamics the tubes must cover; measurement noise is declared to certify apart)."""
    from koopman_uq.evaluation import heldout_trajectories

    data = heldout_trajectories(n_trajectories=n_trajectories, n_steps=n_steps, seed=seed, system=system,
                                dt=dt, process_noise=process_noise)
    record = {"source": "simulated", "system": system.name, "params": dict(system.params),
              "x0_box": [b.tolist() for b in system.x0_box],
              "input_box": [b.tolist() for b in system.input_box], "seed": int(seed),
              "inputs": _SIGNALS, "function": "koopman_uq.evaluation.heldout_trajectories",
              "n_trajectories": data.n_trajectories, "n_steps": data.n_steps}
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


def calibration_for(system_record: Mapping | None, data: TrajectorySet, fractions, split_seed: int,
                    n_steps: int, source: str = "auto", seed: int = CALIBRATION_SEED,
                    n_trajectories: int = CALIBRATION_TRAJECTORIES,
                    data_name: str = "the data file") -> CalibrationData:
    """Simulated calibration where ``system_record`` (the model's data provenance) rebuilds a
    simulator, held out from ``data`` otherwise (``source="auto"``); ``"simulated"`` fails with the
    reason when it cannot, ``"heldout"`` never simulates. Simulated trajectories are ``n_steps`` long,
    drawn at the data's dt and with the data's process noise (``data.noise["process_noise"]``)."""
    from koopman_uq.systems.registry import system_from_record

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
            if (system.n_states, system.n_inputs) != (data.n_states, data.n_inputs):
                raise ConfigError(f"the recorded system has n={system.n_states}, m={system.n_inputs} but "
                                  f"the data n={data.n_states}, m={data.n_inputs}; pass --calibration FILE")
            return simulated_calibration(system, n_steps, seed=seed, n_trajectories=n_trajectories,
                                         dt=data.dt, process_noise=data.noise.get("process_noise"))
    cal = heldout_calibration(data, fractions, split_seed, name=data_name)
    cal.record["why_not_simulated"] = why_not
    logger.info("calibrating on %d held-out trajectories of %s (%s)", cal.data.n_trajectories, data_name,
                why_not)
    return cal
