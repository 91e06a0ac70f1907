"""The forced Van der Pol oscillator of the paper (eq. for the numerical example)."""

from __future__ import annotations

from collections.abc import Mapping
from types import MappingProxyType
from typing import Any

import numpy as np

from koopman_uq.exceptions import ConfigError
from koopman_uq.systems.base import ControlSystem


class VanDerPol(ControlSystem):
    """``x1' = 2 x2``,  ``x2' = -0.8 x1 - 10 x1^2 x2 + 2 x2 + input_sign * u``.

    Parameters
    ----------
    input_sign : float
        Sign (gain) of the input: ``-1.0`` is the paper's ``- u`` (default); Korda & Mezic's code uses
        ``+1.0``.

    Data domain (the paper's): x0 uniform in ``[-1, 1]^2``, inputs in ``[-1, 1]``. Measured over 1000
    trajectories x 200 steps of 0.01 s under i.i.d. uniform inputs (seed 0): x1 in [-1.13, 1.12],
    x2 in [-1.59, 1.65].
    """

    name = "vanderpol"
    state_names = ("x1", "x2")
    input_names = ("u",)
    default_x0_box = (np.full(2, -1.0), np.full(2, 1.0))
    default_input_box = (np.array([-1.0]), np.array([1.0]))

    def __init__(self, input_sign: float = -1.0):
        self.input_sign = input_sign

    @property
    def params(self) -> Mapping[str, Any]:
        sign = float(self.input_sign)
        if not np.isfinite(sign):
            raise ConfigError(f"input_sign must be a finite number (the paper uses -1.0), "
                              f"got {self.input_sign!r}")
        return MappingProxyType({"input_sign": sign})

    def f(self, t, x, u, params=None):
        """``x (..., 2)``, ``u (..., 1)`` -> ``(..., 2)``."""
        sign = (self.params if params is None else params)["input_sign"]
        x1 = x[..., 0]
        x2 = x[..., 1]
        dx1 = 2.0 * x2
        dx2 = -0.8 * x1 - 10.0 * x1 * x1 * x2 + 2.0 * x2 + sign * u[..., 0]
        return np.stack([dx1, dx2], axis=-1)
