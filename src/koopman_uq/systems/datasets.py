"""The paper's data set and test trajectory (SPEC §1)."""

from __future__ import annotations

import numpy as np

from koopman_uq.data import TrajectorySet
from koopman_uq.exceptions import ConfigError
from koopman_uq.systems.base import ControlSystem, simulate
from koopman_uq.systems.noise import noise_rng
from koopman_uq.systems.signals import box_square_wave, square_wave, uniform_random
from koopman_uq.systems.vanderpol import VanDerPol

PAPER_DT = 0.01
PAPER_TEST_X0 = (-0.1, -0.5)
# accepted names of the test signal -> square_wave kind ("square"/"square-period" are the CLI's names)
TEST_SIGNALS = {"korda": "korda", "square": "korda", "period": "period", "square-period": "period"}
# input signals of `koopman-uq simulate`'s data sets (x0 uniform in the box): the record's "signal"
DATA_SIGNALS = ("random", "square", "square-period")


def random_dataset(system: ControlSystem, seed: int = 0, n_trajectories: int = 1000, n_steps: int = 200,
                   dt: float = PAPER_DT, x0_box=None, input_box=None, process_noise=None) -> TrajectorySet:
    """Trajectories of ``system`` from initial states uniform in ``x0_box`` under inputs i.i.d. uniform
    in ``input_box``, ``n_steps`` RK4 steps of ``dt``.

    The boxes (``(low, high)`` pairs of scalars or arrays ``(n,)`` / ``(m,)``) default to the system's
    domain (``system.x0_box``, ``system.input_box``). The initial states and the inputs draw from
    independent streams ``SeedSequence(seed).spawn(2)``, so changing ``n_steps`` does not change the
    initial states; ``process_noise`` (half-widths W, scalar or ``(n,)``: uniform in ``[-W, W]`` added
    after every step) has its own stream (`noise_rng`). The result records its provenance
    (`system_record`). Returns x ``(n_traj, n_steps+1, n)``, u ``(n_traj, n_steps, m)``.
    """
    if int(n_trajectories) < 1 or int(n_steps) < 1:
        raise ConfigError(f"need n_trajectories >= 1 and n_steps >= 1, got {n_trajectories}, {n_steps}")
    system = system.with_domain(x0_box, input_box)
    (low, high), (u_low, u_high) = system.x0_box, system.input_box
    seq_x, seq_u = np.random.SeedSequence(int(seed)).spawn(2)
    x0 = np.random.default_rng(seq_x).uniform(low, high, size=(int(n_trajectories), system.n_states))
    u = uniform_random(np.random.default_rng(seq_u), n_trajectories, n_steps, system.n_inputs, u_low, u_high)
    rng_w = None if process_noise is None else noise_rng(seed, "process")
    data = simulate(system, x0, u, dt, process_noise=process_noise, rng=rng_w)
    return data._replace(system=_record(system, dt, signal="random", seed=int(seed)))


def signal_dataset(system: ControlSystem, signal: str = "random", seed: int = 0, n_trajectories: int = 1000,
                   n_steps: int = 200, dt: float = PAPER_DT, process_noise=None) -> TrajectorySet:
    """A data set as `koopman-uq simulate` draws it: initial states uniform in ``system.x0_box``,
    inputs by ``signal`` (`DATA_SIGNALS`): "random" (`random_dataset`), or Korda's square wave
    switching every 0.3 s ("square") / a 0.3 s-period square wave ("square-period") between the
    corners of the input box, the same for every trajectory. Seeded as `random_dataset` (the initial
    states of a given seed do not depend on the signal). Returns x ``(n_traj, n_steps+1, n)``, u
    ``(n_traj, n_steps, m)`` with the provenance record (``signal``, ``seed``)."""
    if signal not in DATA_SIGNALS:
        raise ConfigError(f"signal must be one of {DATA_SIGNALS}, got {signal!r}")
    if signal == "random":
        return random_dataset(system, seed, n_trajectories, n_steps, dt, process_noise=process_noise)
    if int(n_trajectories) < 1 or int(n_steps) < 1:
        raise ConfigError(f"need n_trajectories >= 1 and n_steps >= 1, got {n_trajectories}, {n_steps}")
    seq_x = np.random.SeedSequence(int(seed)).spawn(2)[0]
    x0 = np.random.default_rng(seq_x).uniform(*system.x0_box, size=(int(n_trajectories), system.n_states))
    u = box_square_wave(int(n_steps), dt, system.input_box, kind="korda" if signal == "square" else "period")
    rng_w = None if process_noise is None else noise_rng(seed, "process")
    data = simulate(system, x0, np.broadcast_to(u, (x0.shape[0],) + u.shape), dt, process_noise=process_noise,
                    rng=rng_w)
    return data._replace(system=_record(system, dt, signal=signal, seed=int(seed)))


def _record(system: ControlSystem, dt: float, **simulation) -> dict | None:
    """The provenance record, or None for a system that has no name (a function object)."""
    from koopman_uq.systems.registry import system_record

    return None if system.name is None else system_record(system, dt, **simulation)


def paper_dataset(seed: int = 0, n_trajectories: int = 1000, n_steps: int = 200,
                  input_sign: float = -1.0) -> TrajectorySet:
    """The training data of the paper: Van der Pol, ``n_trajectories`` initial states uniform in
    ``[-1, 1]^2``, ``n_steps`` RK4 steps of 0.01 s, inputs i.i.d. uniform in ``[-1, 1]``
    (`random_dataset` with the paper's settings). Returns x ``(n_traj, n_steps+1, 2)``,
    u ``(n_traj, n_steps, 1)``.
    """
    return random_dataset(VanDerPol(input_sign=input_sign), seed, n_trajectories, n_steps, PAPER_DT)


def paper_test(signal: str = "korda", n_steps: int = 700, input_sign: float = -1.0) -> TrajectorySet:
    """The paper's test trajectory: one trajectory from ``x0 = [-0.1, -0.5]`` under a unit square wave
    (``signal`` "korda"/"square": Korda & Mezic's switching every 0.3 s; "period"/"square-period": a
    0.3 s period), ``n_steps`` steps of 0.01 s (700 = the 7 s horizon). x ``(1, n_steps+1, 2)``."""
    try:
        kind = TEST_SIGNALS[signal]
    except KeyError:
        raise ConfigError(f"unknown test signal {signal!r}; choose one of {sorted(TEST_SIGNALS)}") from None
    u = square_wave(n_steps, PAPER_DT, kind=kind)
    return simulate(VanDerPol(input_sign=input_sign), np.array([PAPER_TEST_X0]), u[None], PAPER_DT)
