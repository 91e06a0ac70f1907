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
    """

    state_names = ("x1", "x2")
    input_names = ("u",)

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
