"""Input signals: i.i.d. uniform random inputs for data, square waves for the test."""

from __future__ import annotations

import numpy as np

from koopman_uq.exceptions import ConfigError

SQUARE_KINDS = ("korda", "period")


def square_wave(n_steps: int, dt: float = 0.01, kind: str = "korda", amplitude: float = 1.0,
                period: float = 0.3) -> np.ndarray:
    """A square wave of ``n_steps`` samples, shape ``(n_steps, 1)``.

    kind="korda" (default): Korda & Mezic's ``u_k = amplitude * (-1)^round(k dt / period)`` with MATLAB's
        rounding (halves away from zero); for ``dt = 0.01`` and ``period = 0.3`` this is
        ``(-1)^round(k/30)``: +1 for k < 15, then switching every 0.3 s (``period`` is the time between
        switches).
    kind="period": a square wave of period ``period`` seconds: ``+amplitude`` on the first half of each
        period, ``-amplitude`` on the second (switching every ``period / 2``).
    """
    n_steps = int(n_steps)
    if n_steps < 1:
        raise ConfigError(f"n_steps must be >= 1, got {n_steps}")
    if not (np.isfinite(dt) and dt > 0 and np.isfinite(period) and period > 0):
        raise ConfigError(f"dt and period must be positive, got dt={dt!r}, period={period!r}")
    # Phases in units of `period`; rounding to 1e-9 removes float noise such as 15 * 0.01 / 0.3 < 0.5.
    phase = np.round(np.arange(n_steps) * float(dt) / float(period), 9)
    if kind == "korda":
        sign = np.where(np.floor(phase + 0.5) % 2 == 0, 1.0, -1.0)
    elif kind == "period":
        sign = np.where((phase % 1.0) < 0.5, 1.0, -1.0)
    else:
        raise ConfigError(f"unknown square-wave kind {kind!r}; choose one of {SQUARE_KINDS}")
    return (float(amplitude) * sign)[:, None]


def box_square_wave(n_steps: int, dt: float, input_box, kind: str = "korda",
                    period: float = 0.3) -> np.ndarray:
    """`square_wave` on every input alike, scaled to the input box: ``high`` where the unit wave is +1,
    ``low`` where it is -1 (the unit wave itself for the box ``[-1, 1]``). Shape ``(n_steps, m)``."""
    low, high = (np.asarray(b, dtype=float) for b in input_box)
    unit = square_wave(n_steps, dt, kind=kind, period=period)
    return 0.5 * (low + high) + 0.5 * (high - low) * unit


def uniform_random(rng: np.random.Generator, n_traj: int, n_steps: int, n_inputs: int = 1,
                   low=-1.0, high=1.0) -> np.ndarray:
    """I.i.d. inputs uniform in ``[low, high)`` (scalars or arrays ``(n_inputs,)``), shape
    ``(n_traj, n_steps, n_inputs)``."""
    if not isinstance(rng, np.random.Generator):
        raise ConfigError(f"rng must be a numpy.random.Generator (numpy.random.default_rng(seed)), "
                          f"got {type(rng).__name__}")
    if not np.all(np.asarray(low) < np.asarray(high)):
        raise ConfigError(f"need low < high for uniform inputs, got low={low}, high={high}")
    return rng.uniform(low, high, size=(int(n_traj), int(n_steps), int(n_inputs)))
