"""A planar quadrotor (6 states, 2 inputs: the thrust of each rotor about hover)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from koopman_uq.systems._params import checked_params
from koopman_uq.systems.base import ControlSystem


class PlanarQuadrotor(ControlSystem):
    """A rigid body of mass ``mass`` and inertia ``inertia`` in the vertical plane, two rotors at
    distance ``arm`` from the centre, rotor thrusts ``T_i = mass g / 2 (1 + thrust u_i)`` (``u = 0``
    hovers), linear drag ``drag`` on the velocities and ``rot_drag`` on the rate:

        px'' = -(T1 + T2) sin(theta) / mass - drag px'
        pz'' =  (T1 + T2) cos(theta) / mass - g - drag pz'
        theta'' = arm (T1 - T2) / inertia - rot_drag theta'

    States ``(px, pz, theta, vx, vz, omega)`` (positions about the hover point, m; tilt, rad;
    velocities and rate), inputs ``(u1, u2)``.

    Parameters (``params``)
    -----------------------
    mass : 1.0 kg   inertia : 0.05 kg m^2   arm : 0.15 m   g : 9.81 m/s^2   thrust : 0.1
    drag : 2.0 1/s   rot_drag : 3.0 1/s

    Data domain: x0 uniform in positions ``[-1, 1]`` m, tilt ``[-0.2, 0.2]`` rad, velocities
    ``[-1, 1]`` m/s, rate ``[-0.5, 0.5]`` rad/s; inputs in ``[-1, 1]`` (thrust +-10% of hover). Measured
    over 1000 trajectories x 200 steps of 0.01 s under i.i.d. uniform inputs (seed 0): px in
    [-3.43, 3.59], pz in [-1.62, 1.37], theta in [-0.40, 0.41], vx in [-1.80, 1.77], vz in
    [-0.99, 1.00], omega in [-0.50, 0.50].
    """

    name = "quadrotor"
    state_names = ("px", "pz", "theta", "vx", "vz", "omega")
    input_names = ("u1", "u2")
    default_x0_box = (np.array([-1.0, -1.0, -0.2, -1.0, -1.0, -0.5]),
                      np.array([1.0, 1.0, 0.2, 1.0, 1.0, 0.5]))
    default_input_box = (np.full(2, -1.0), np.full(2, 1.0))
    _defaults = {"mass": 1.0, "inertia": 0.05, "arm": 0.15, "g": 9.81, "thrust": 0.1, "drag": 2.0,
                 "rot_drag": 3.0}

    def __init__(self, **params: float):
        self._params = checked_params("quadrotor", self._defaults, params,
                                      positive=("mass", "inertia", "arm"))

    @property
    def params(self) -> Mapping[str, Any]:
        return self._params

    def f(self, t, x, u, params=None):
        """``x (..., 6)``, ``u (..., 2)`` -> ``(..., 6)``."""
        p = self._params if params is None else params
        theta, vx, vz, omega = x[..., 2], x[..., 3], x[..., 4], x[..., 5]
        hover = 0.5 * p["mass"] * p["g"]
        t1 = hover * (1.0 + p["thrust"] * u[..., 0])
        t2 = hover * (1.0 + p["thrust"] * u[..., 1])
        total = (t1 + t2) / p["mass"]
        ax = -total * np.sin(theta) - p["drag"] * vx
        az = total * np.cos(theta) - p["g"] - p["drag"] * vz
        alpha = p["arm"] * (t1 - t2) / p["inertia"] - p["rot_drag"] * omega
        return np.stack([vx, vz, omega, ax, az, alpha], axis=-1)
