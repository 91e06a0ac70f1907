"""A controlled Lorenz system (3 states, 1 input), in its bistable regime."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from koopman_uq.systems._params import checked_params
from koopman_uq.systems.base import ControlSystem


class Lorenz(ControlSystem):
    """``x' = sigma (y - x)``,  ``y' = x (rho - z) - y + gain * u``,  ``z' = x y - beta z``.

    Parameters (``params``)
    -----------------------
    sigma : 10.0   rho : 1.5   beta : 8/3   gain : 1.0 (the input acts on ``y``)

    With ``rho = 1.5`` (not the chaotic 28) the origin is a saddle and ``(+-sqrt(beta (rho - 1)),
    +-sqrt(beta (rho - 1)), rho - 1) = (+-1.155, +-1.155, 0.5)`` are stable foci: the input pushes the
    state between two basins, a strongly nonlinear but bounded behaviour.

    Data domain: x0 uniform in ``[-1, 1]^3``, inputs in ``[-1, 1]``. Measured over 1000 trajectories x
    200 steps of 0.01 s under i.i.d. uniform inputs (seed 0): x in [-1.36, 1.41], y in [-1.38, 1.43],
    z in [-1.00, 0.99].
    """

    name = "lorenz"
    state_names = ("x", "y", "z")
    input_names = ("u",)
    default_x0_box = (np.full(3, -1.0), np.full(3, 1.0))
    default_input_box = (np.array([-1.0]), np.array([1.0]))
    _defaults = {"sigma": 10.0, "rho": 1.5, "beta": 8.0 / 3.0, "gain": 1.0}

    def __init__(self, **params: float):
        self._params = checked_params("lorenz", self._defaults, params, positive=("sigma", "beta"))

    @property
    def params(self) -> Mapping[str, Any]:
        return self._params

    def f(self, t, x, u, params=None):
        """``x (..., 3)``, ``u (..., 1)`` -> ``(..., 3)``."""
        p = self._params if params is None else params
        a, b, c = x[..., 0], x[..., 1], x[..., 2]
        da = p["sigma"] * (b - a)
        db = a * (p["rho"] - c) - b + p["gain"] * u[..., 0]
        dc = a * b - p["beta"] * c
        return np.stack([da, db, dc], axis=-1)
