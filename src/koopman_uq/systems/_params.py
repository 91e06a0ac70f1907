"""Named, validated parameters of the built-in systems."""

from __future__ import annotations

from collections.abc import Mapping
from types import MappingProxyType
from typing import Any

import numpy as np

from koopman_uq.exceptions import ConfigError


def checked_params(system_name: str, defaults: Mapping[str, float], given: Mapping[str, Any],
                   positive: tuple[str, ...] = ()) -> Mapping[str, float]:
    """``defaults`` updated by ``given`` (unknown names rejected), every value a finite float, those
    named in ``positive`` > 0; a read-only mapping."""
    unknown = sorted(set(given) - set(defaults))
    if unknown:
        raise ConfigError(f"{system_name} has no parameter(s) {unknown}; its parameters are "
                          f"{sorted(defaults)}")
    out = {}
    for key, default in defaults.items():
        value = given.get(key, default)
        try:
            value = float(value)
        except (TypeError, ValueError):
            raise ConfigError(f"{system_name} parameter {key} must be a number, got {value!r}") from None
        if not np.isfinite(value) or (key in positive and value <= 0):
            need = "a positive finite number" if key in positive else "a finite number"
            raise ConfigError(f"{system_name} parameter {key} must be {need}, got {value!r} "
                              f"(default {default})")
        out[key] = value
    return MappingProxyType(out)
