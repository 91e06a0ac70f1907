"""Continuous-time controlled systems ``x' = f(t, x, u, params)`` and their RK4 discretisation.

Every function here is vectorised over a leading batch axis: states ``x`` are ``(B, n)`` (or ``(n,)``),
inputs ``u`` are ``(B, m)`` (or ``(m,)``). The input is held constant over each sampling step
(zero-order hold), which is how the data of the paper are generated.
"""

from __future__ import annotations

import abc
import copy
from collections.abc import Callable, Mapping
from types import MappingProxyType
from typing import Any

import numpy as np

from koopman_uq.data import TrajectorySet
from koopman_uq.exceptions import ConfigError, DataError, DimensionError


class ControlSystem(abc.ABC):
    """A continuous-time system ``x' = f(t, x, u, params)`` with named states and inputs.

    Subclasses set ``state_names`` and ``input_names`` (tuples of str) and implement ``f``; ``params``
    is a read-only mapping of the system's parameters (used when ``f`` is called with
    ``params=None``). ``name`` is how the system is named on the command line and in data files (a
    key of ``SYSTEMS`` or ``package.module:function``; None for a function given as an object).

    The domain its data are drawn from is part of the system: ``default_x0_box`` (initial states) and
    ``default_input_box`` (inputs), each a ``(low, high)`` pair of arrays ``(n,)`` / ``(m,)``
    (`with_domain` returns a copy with other boxes).

    ``batching`` says how ``f`` is evaluated on a batch: "vectorised" (as it is: every built-in), or for
    an imported function (`load_function_system`) "vectorised, its result transposed", "by
    coordinates" (one call with the coordinates as rows) or "looped" (one call per row: correct, tens
    of times slower), and ``unbatched_because`` why it is looped (the error of the coordinates' form).
    """

    batching: str = "vectorised"
    unbatched_because: str = ""
    state_names: tuple[str, ...] = ()
    input_names: tuple[str, ...] = ()
    name: str | None = None
    default_x0_box: tuple[np.ndarray, np.ndarray] | None = None
    default_input_box: tuple[np.ndarray, np.ndarray] | None = None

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

    @property
    def x0_box(self) -> tuple[np.ndarray, np.ndarray]:
        """The initial-state box ``(low (n,), high (n,))`` (validated ``default_x0_box``)."""
        if self.default_x0_box is None:
            raise ConfigError(f"{self!r} has no initial-state box; give one (--x0-box l1:h1,l2:h2,...)")
        return as_box(self.default_x0_box, self.n_states, "x0_box")

    @property
    def input_box(self) -> tuple[np.ndarray, np.ndarray]:
        """The input box ``(low (m,), high (m,))`` (validated ``default_input_box``)."""
        if self.default_input_box is None:
            raise ConfigError(f"{self!r} has no input box; give one (--input-box l1:h1,...)")
        return as_box(self.default_input_box, self.n_inputs, "input_box")

    def with_domain(self, x0_box=None, input_box=None) -> ControlSystem:
        """A copy of the system whose data domain is ``x0_box`` / ``input_box`` (each ``(low, high)``;
        None keeps the current one)."""
        out = copy.copy(self)
        if x0_box is not None:
            out.default_x0_box = as_box(x0_box, self.n_states, "x0_box")
        if input_box is not None:
            out.default_input_box = as_box(input_box, self.n_inputs, "input_box")
        return out


def as_box(box, dim: int, name: str) -> tuple[np.ndarray, np.ndarray]:
    """A validated box ``(low (dim,), high (dim,))`` from a ``(low, high)`` pair of scalars or arrays
    (scalars apply to every coordinate); read-only float arrays."""
    try:
        low, high = box
    except (TypeError, ValueError):
        raise ConfigError(f"{name} must be a (low, high) pair, got {box!r}") from None
    low, high = (np.full(dim, float(b)) if np.ndim(b) == 0 else np.asarray(b, dtype=float)
                 for b in (low, high))
    if low.shape != (dim,) or high.shape != (dim,):
        raise DimensionError(f"{name} has {low.size} lower and {high.size} upper bounds for dimension "
                             f"{dim}; give one low:high per coordinate")
    if not (np.all(np.isfinite(low)) and np.all(np.isfinite(high))):
        raise ConfigError(f"{name} bounds must be finite, got low={low.tolist()}, high={high.tolist()}")
    if not np.all(low < high):
        i = int(np.argmax(~(low < high)))
        raise ConfigError(f"{name} needs low < high in every coordinate; coordinate {i + 1} has "
                          f"low={low[i]:g}, high={high[i]:g}")
    low, high = np.array(low), np.array(high)
    low.setflags(write=False)
    high.setflags(write=False)
    return low, high


class FunctionSystem(ControlSystem):
    """A system given by a plain function ``f(t, x, u, params) -> (..., n)`` (for user systems).

    Parameters
    ----------
    f : callable
        Vectorised right-hand side: ``x (..., n)``, ``u (..., m)`` -> ``(..., n)``.
    state_names, input_names : sequence of str
    params : mapping, optional
    x0_box, input_box : (low, high) pairs, optional
        The data domain (see `ControlSystem`).
    name : str, optional
        ``package.module:function`` when ``f`` was imported by name (`load_function_system`), so a
        data file can record where its system came from.
    """

    def __init__(self, f: Callable, state_names, input_names, params: Mapping[str, Any] | None = None,
                 x0_box=None, input_box=None, name: str | None = None):
        self._f = f
        self.state_names = tuple(state_names)
        self.input_names = tuple(input_names)
        self._params = MappingProxyType(dict(params or {}))
        self.name = name
        self.default_x0_box = None if x0_box is None else as_box(x0_box, len(self.state_names), "x0_box")
        self.default_input_box = (None if input_box is None
                                  else as_box(input_box, len(self.input_names), "input_box"))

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
             t0: float = 0.0, process_noise=None, rng: np.random.Generator | None = None) -> TrajectorySet:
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
    process_noise : float or array (n,), optional
        Half-widths ``W``: after every RK4 step each state gets an independent additive disturbance
        uniform in ``[-W_i, W_i]`` (drawn from ``rng``, which is then required).
    rng : numpy.random.Generator, optional
        The stream of the process noise.

    Returns
    -------
    TrajectorySet with ``x (B, T+1, n)``, ``u (B, T, m)``, the system's state/input names and, with
    process noise, the record ``noise = {"process_noise": W}``.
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
    w = None if process_noise is None else noise_vector(process_noise, n, "process_noise")
    if w is not None and not isinstance(rng, np.random.Generator):
        raise ConfigError("process_noise needs rng, a numpy.random.Generator "
                          "(numpy.random.default_rng(seed))")
    T = u.shape[1]
    x = np.empty((x0.shape[0], T + 1, n))
    x[:, 0] = x0
    f, params = system.f, system.params
    with np.errstate(over="ignore", invalid="ignore"):  # divergence is reported below
        for k in range(T):
            x[:, k + 1] = _rk4(f, params, t0 + k * dt, x[:, k], u[:, k], dt)
            if w is not None:
                x[:, k + 1] += rng.uniform(-w, w, size=(x0.shape[0], n))
    if not np.all(np.isfinite(x)):
        traj, step = np.argwhere(~np.isfinite(x))[0][:2]
        raise DataError(f"simulation of {system!r} diverged (trajectory {traj} is non-finite at step "
                        f"{step}); use a smaller dt, smaller inputs or initial states nearer the origin")
    noise = {} if w is None else {"process_noise": w}
    return TrajectorySet(x, np.array(u), dt, system.state_names, system.input_names, noise=noise)


def noise_vector(value, n: int, name: str) -> np.ndarray:
    """A non-negative finite noise level per state, ``(n,)``, from a scalar or a length-``n`` list."""
    arr = np.asarray(value, dtype=float)
    if arr.ndim == 0:
        arr = np.full(n, float(arr))
    if arr.shape != (n,):
        raise DimensionError(f"{name} has {arr.size} entries for {n} states; give one value or one "
                             "per state")
    if not np.all(np.isfinite(arr)) or np.any(arr < 0):
        raise ConfigError(f"{name} must be finite and >= 0 in every state, got {arr.tolist()}")
    return arr


class OneStep:
    """The true system's sampled step ``x_{k+1} = F(x_k, u_k)`` from any states: one RK4 step of
    ``dt`` with the input held, plus process noise uniform in ``[-W, W]`` as `simulate` adds it.
    reach-kd fits its leaf models on such pairs drawn anywhere in a leaf (``true_step``); ``input_box``
    is where their inputs are drawn."""

    def __init__(self, system: ControlSystem, dt: float, process_noise=None):
        self.system, self.dt = system, float(dt)
        self.process_noise = None if process_noise is None else noise_vector(
            process_noise, system.n_states, "process_noise")

    @property
    def input_box(self) -> tuple[np.ndarray, np.ndarray]:
        return self.system.input_box

    def __call__(self, x: np.ndarray, u: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """``x_next (B, n)`` from ``x (B, n)``, ``u (B, m)``; non-finite rows where the step diverges."""
        with np.errstate(over="ignore", invalid="ignore"):
            x_next = rk4_step(self.system, 0.0, x, u, self.dt)
        if self.process_noise is not None:
            x_next += rng.uniform(-self.process_noise, self.process_noise, size=x_next.shape)
        return x_next

    def __repr__(self) -> str:  # part of the fit cache's key (`koopman_uq.tubes._common.fit_key`)
        w = None if self.process_noise is None else self.process_noise.tolist()
        box = [b.tolist() for b in self.input_box]
        return (f"OneStep({self.system.name!r}, {self.system!r}, dt={self.dt!r}, input_box={box!r}, "
                f"process_noise={w!r})")
