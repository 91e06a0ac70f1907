"""Helpers shared by the H1 subcommands (simulate, fit, predict)."""

from __future__ import annotations

import click
import numpy as np


def parse_vector(text: str, name: str, length: int | None = None) -> np.ndarray:
    """A comma-separated list of finite floats, e.g. ``-0.1,-0.5``."""
    try:
        values = np.array([float(v) for v in text.split(",")], dtype=float)
    except ValueError:
        raise click.BadParameter(f"{text!r} is not a comma-separated list of numbers "
                                 "(e.g. -0.1,-0.5)", param_hint=name) from None
    if not np.all(np.isfinite(values)):
        raise click.BadParameter(f"{text!r} contains NaN or Inf", param_hint=name)
    if length is not None and values.size != length:
        raise click.BadParameter(f"{text!r} has {values.size} entries; this needs {length}",
                                 param_hint=name)
    return values


def parse_x0_bound(text: str, n: int) -> np.ndarray:
    """``--x0-bound``: one half-width for every state or one per state (comma list) -> ``(n,)``."""
    from koopman_uq.exceptions import ConfigError, DimensionError

    try:
        values = np.array([float(v) for v in text.split(",")], dtype=float)
    except ValueError:
        raise ConfigError(f"--x0-bound {text!r} is not a number or a comma-separated list of numbers "
                          "(e.g. 0.02 or 0.02,0.05)") from None
    if values.size not in (1, n):
        raise DimensionError(f"--x0-bound {text!r} has {values.size} entries; give one (every state) or "
                             f"{n} (one per state)")
    if not np.all(np.isfinite(values)) or np.any(values < 0):
        raise ConfigError(f"--x0-bound {text!r}: half-widths must be finite and >= 0 (e.g. 0.02)")
    return np.broadcast_to(values, (n,)).copy()
