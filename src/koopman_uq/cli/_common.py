"""Helpers shared by the subcommands."""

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


def engine_options(fn):
    """``--workers N`` and ``--scheduler ADDRESS`` (`koopman_uq.engine.session`)."""
    fn = click.option("--scheduler", default=None, metavar="tcp://HOST:PORT",
                      help="Run the stages on this running Dask scheduler (its workers) instead of "
                           "an embedded cluster.")(fn)
    fn = click.option("--workers", type=int, default=None,
                      help="Tasks at once: an embedded Dask LocalCluster of N single-threaded worker "
                           "processes; 1 runs everything in this process. Default: the cores "
                           "available.")(fn)
    return fn
