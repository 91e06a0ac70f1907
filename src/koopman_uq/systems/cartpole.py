"""A cart with a hanging pendulum (4 states, 1 input: the force on the cart)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from koopman_uq.systems._params import checked_params
from koopman_uq.systems.base import ControlSystem


class CartPole(ControlSystem):
    """Cart (mass ``M``, position ``p``) on a rail with a point-mass pendulum (mass ``m``, length ``l``,
    angle ``theta`` from the downward vertical), viscous friction ``b`` on the cart and ``c`` at the
    pivot, force ``F = force * u`` on the cart. Lagrange's equations

        (M + m) p'' + m l cos(theta) theta'' - m l sin(theta) theta'^2 = F - b p'
        m l cos(theta) p'' + m l^2 theta'' + m g l sin(theta)          = -c theta'

    solved for ``p''`` and ``theta''`` (the mass matrix has determinant ``m l^2 (M + m sin^2 theta)
    > 0``). States ``(p, theta, v = p', omega = theta')``.

    Parameters (``params``)
    -----------------------
    M : 1.0 kg   m : 0.3 kg   l : 0.5 m   g : 9.81 m/s^2   b : 1.0 N s/m   c : 0.02 N m s   force : 2.0 N

    Data domain: x0 uniform in ``p, theta, v, omega`` in ``[-1, 1]`` each (theta in rad: swings up to
    57 degrees), inputs in ``[-1, 1]``. Measured over 1000 trajectories x 200 steps of 0.01 s under
    i.i.d. uniform inputs (seed 0): p in [-1.91, 1.98], theta in [-1.01, 1.02], v in [-1.15, 1.22],
    omega in [-4.75, 4.65].
    """

    name = "cartpole"
    state_names = ("p", "theta", "v", "omega")
    input_names = ("u",)
    default_x0_box = (np.full(4, -1.0), np.full(4, 1.0))
    default_input_box = (np.array([-1.0]), np.array([1.0]))
    _defaults = {"M": 1.0, "m": 0.3, "l": 0.5, "g": 9.81, "b": 1.0, "c": 0.02, "force": 2.0}

    def __init__(self, **params: float):
        self._params = checked_params("cartpole", self._defaults, params, positive=("M", "m", "l"))

    @property
    def params(self) -> Mapping[str, Any]:
        return self._params

    def f(self, t, x, u, params=None):
        """``x (..., 4)``, ``u (..., 1)`` -> ``(..., 4)``."""
        p = self._params if params is None else params
        M, m, length, g = p["M"], p["m"], p["l"], p["g"]
        theta, v, omega = x[..., 1], x[..., 2], x[..., 3]
        s, c = np.sin(theta), np.cos(theta)
        # right-hand sides of the two Lagrange equations
        r1 = p["force"] * u[..., 0] - p["b"] * v + m * length * s * omega**2
        r2 = -m * g * length * s - p["c"] * omega
        det = m * length**2 * (M + m * s**2)
        acc = (m * length**2 * r1 - m * length * c * r2) / det
        alpha = ((M + m) * r2 - m * length * c * r1) / det
        return np.stack([v, omega, acc, alpha], axis=-1)
