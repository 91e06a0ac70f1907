"""Continuous-time controlled systems ``x' = f(t, x, u, params)`` and their RK4 discretisation.

Every function here is vectorised over a leading batch axis: states ``x`` are ``(B, n)`` (or ``(n,)``),
inputs ``u`` are ``(B, m)`` (or ``(m,)``). The input is held constant over each sampling step
(zero-order hold), which is how the data of the paper are generated.
"""

from __future__ import annotations

import abc
from collections.abc import Callable, Mapping
from types import MappingProxyType
from typing import Any

import numpy as np

from koopman_uq.data import TrajectorySet
from koopman_uq.exceptions import DataError, DimensionError


class ControlSystem(abc.ABC):
    """A continuous-time system ``x' = f(t, x, u, params)`` with named states and inputs.

    Subclasses set ``state_names`` and ``input_names`` (tuples of str) and implement ``f``; ``params``
    is a read-only mapping of the system's parameters (used when ``f`` is called with
    ``params=None``).
    """

    state_names: tuple[str, ...] = ()
    input_names: tuple[str, ...] = ()

    @property
    @abc.abstractmethod
    def params(self) -> Mapping[str, Any]:
        """The system's parameters (read-only)."""

    @abc.abstractmethod
    def f(self, t: float, x: np.ndarray, u: np.ndarray,
          params: Mapping[str, Any] | None = None) -> np.ndarray:
        """Time derivative ``(..., n)`` at states ``x (..., n)`` under inputs ``u (..., m)``."""

    @property
    def n_states(self) -> int:
        return len(self.state_names)

    @property
    def n_inputs(self) -> int:
        return len(self.input_names)

    def __repr__(self) -> str:
        args = ", ".join(f"{k}={v!r}" for k, v in self.params.items())
        return f"{type(self).__name__}({args})"


class FunctionSystem(ControlSystem):
    """A system given by a plain function ``f(t, x, u, params) -> (..., n)`` (for user systems).

    Parameters
    ----------
    f : callable
        Vectorised right-hand side: ``x (..., n)``, ``u (..., m)`` -> ``(..., n)``.
    state_names, input_names : sequence of str
    params : mapping, optional
    """

    def __init__(self, f: Callable, state_names, input_names, params: Mapping[str, Any] | None = None):
        self._f = f
        self.state_names = tuple(state_names)
        self.input_names = tuple(input_names)
        self._params = MappingProxyType(dict(params or {}))

    @property
    def params(self) -> Mapping[str, Any]:
        return self._params

    def f(self, t, x, u, params=None):
        return self._f(t, x, u, self._params if params is None else params)


def _check_state_input(system: ControlSystem, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    x = np.asarray(x, dtype=float)
    u = np.asarray(u, dtype=float)
    n, m = system.n_states, system.n_inputs
    if x.shape[-1:] != (n,) or x.ndim not in (1, 2):
        raise DimensionError(f"x must be ({n},) or (B, {n}) for {system!r}, got shape {x.shape}")
    if u.shape[-1:] != (m,) or u.ndim != x.ndim or (x.ndim == 2 and u.shape[0] != x.shape[0]):
        raise DimensionError(f"u must be ({m},) or (B, {m}) matching x {x.shape}, got shape {u.shape}")
    return x, u


def rk4_step(system: ControlSystem, t: float, x: np.ndarray, u: np.ndarray, dt: float) -> np.ndarray:
    """One classical Runge-Kutta-4 step of length ``dt`` with ``u`` held over the step.

    ``x`` is ``(n,)`` or ``(B, n)``, ``u`` is ``(m,)`` or ``(B, m)``; returns the state at ``t + dt``
    with the shape of ``x``.
    """
    x, u = _check_state_input(system, x, u)
    return _rk4(system.f, system.params, t, x, u, float(dt))


def _rk4(f, params, t, x, u, dt):
    k1 = f(t, x, u, params)
    k2 = f(t + 0.5 * dt, x + (0.5 * dt) * k1, u, params)
    k3 = f(t + 0.5 * dt, x + (0.5 * dt) * k2, u, params)
    k4 = f(t + dt, x + dt * k3, u, params)
    return x + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def simulate(system: ControlSystem, x0: np.ndarray, u: np.ndarray, dt: float,
             t0: float = 0.0) -> TrajectorySet:
    """Simulate ``B`` trajectories with RK4 and zero-order-hold inputs.

    Parameters
    ----------
    system : ControlSystem
    x0 : array (B, n) or (n,)
        Initial states.
    u : array (B, T, m) or (T, m)
        Inputs; ``u[:, k]`` acts on ``[t0 + k dt, t0 + (k+1) dt)``.
    dt : float
        Sampling period (> 0), also the RK4 step.

    Returns
    -------
    TrajectorySet with ``x (B, T+1, n)``, ``u (B, T, m)`` and the system's state/input names.
    """
    x0 = np.asarray(x0, dtype=float)
    u = np.asarray(u, dtype=float)
    if x0.ndim == 1:
        x0 = x0[None]
    if u.ndim == 2:
        u = u[None]
    n, m = system.n_states, system.n_inputs
    if x0.ndim != 2 or x0.shape[1] != n:
        raise DimensionError(f"x0 must be (B, {n}) or ({n},) for {system!r}, got shape {x0.shape}")
    if u.ndim != 3 or u.shape[2] != m:
        raise DimensionError(f"u must be (B, T, {m}) or (T, {m}) for {system!r}, got shape {u.shape}")
    if u.shape[0] != x0.shape[0]:
        if u.shape[0] == 1:  # one input sequence for every initial state
            u = np.broadcast_to(u, (x0.shape[0],) + u.shape[1:])
        else:
            raise DimensionError(f"{x0.shape[0]} initial states but {u.shape[0]} input sequences")
    if u.shape[1] < 1:
        raise DataError("need at least one input step to simulate (u has T = 0)")
    dt = float(dt)
    if not np.isfinite(dt) or dt <= 0:
        raise DataError(f"dt must be a positive finite number of seconds, got {dt!r}")
    for name, arr in (("x0", x0), ("u", u)):
        if not np.all(np.isfinite(arr)):
            raise DataError(f"{name} contains NaN or Inf; simulate needs finite initial states and inputs")
    T = u.shape[1]
    x = np.empty((x0.shape[0], T + 1, n))
    x[:, 0] = x0
    f, params = system.f, system.params
    with np.errstate(over="ignore", invalid="ignore"):  # divergence is reported below
        for k in range(T):
            x[:, k + 1] = _rk4(f, params, t0 + k * dt, x[:, k], u[:, k], dt)
    if not np.all(np.isfinite(x)):
        traj, step = np.argwhere(~np.isfinite(x))[0][:2]
        raise DataError(f"simulation of {system!r} diverged (trajectory {traj} is non-finite at step "
                        f"{step}); use a smaller dt, smaller inputs or initial states nearer the origin")
    return TrajectorySet(x, np.array(u), dt, system.state_names, system.input_names)
