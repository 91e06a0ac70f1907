"""Helpers shared by the subcommands."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager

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

def parse_box(text: str, name: str, dim: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """A box ``l1:h1,l2:h2,...`` (one ``low:high`` per coordinate) as ``(low, high)`` arrays; a single
    ``low:high`` applies to every coordinate when the dimension ``dim`` is known."""
    try:
        pairs = [part.split(":") for part in text.split(",")]
        if any(len(p) != 2 for p in pairs):
            raise ValueError
        low, high = (np.array(v, dtype=float) for v in zip(*[(float(a), float(b)) for a, b in pairs],
                                                            strict=True))
    except ValueError:
        raise click.BadParameter(f"{text!r} is not a box; give one low:high per coordinate, e.g. "
                                 "-1:1,-0.5:0.5", param_hint=name) from None
    if dim is not None and low.size == 1 and dim > 1:
        low, high = np.full(dim, low[0]), np.full(dim, high[0])
    return low, high


def parse_levels(text: str | None, name: str) -> float | np.ndarray | None:
    """A noise level: one number (every state alike) or a comma-separated list (one per state)."""
    if text is None:
        return None
    values = parse_vector(text, name)
    return float(values[0]) if values.size == 1 else values


def parse_params(items: tuple[str, ...]) -> dict[str, float]:
    """``--param NAME=VALUE`` options as a dict of floats."""
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        try:
            if not sep or not key.strip():
                raise ValueError
            out[key.strip()] = float(value)
        except ValueError:
            raise click.BadParameter(f"{item!r} is not NAME=NUMBER (e.g. rho=1.5)",
                                     param_hint="--param") from None
    return out


def parse_x0_bound(text: str, n: int) -> np.ndarray:
    """``--x0-bound``: one half-width for every state or one per state (comma list) -> ``(n,)``."""
    from koopman_uq.exceptions import ConfigError, DimensionError

    values = parse_vector(text, "--x0-bound")
    if values.size not in (1, n):
        raise DimensionError(f"--x0-bound {text!r} has {values.size} entries; give one (every state) or "
                             f"{n} (one per state)")
    if np.any(values < 0):
        raise ConfigError(f"--x0-bound {text!r}: half-widths must be >= 0 (e.g. 0.02)")
    return np.broadcast_to(values, (n,)).copy()


@contextmanager
def progress_bar(enabled: bool, desc: str, unit: str) -> Iterator[Callable[[int, int, str], None] | None]:
    """A ``progress(n_done, n_total, message)`` callback drawing a tqdm bar on stderr (None when not
    ``enabled``); the bar is closed on leaving, also on error."""
    if not enabled:
        yield None
        return
    from tqdm import tqdm

    bar = None

    def callback(n_done: int, n_total: int, message: str) -> None:
        nonlocal bar
        if bar is None:
            bar = tqdm(total=n_total, desc=desc, unit=unit, leave=False)
        bar.total = n_total
        bar.set_postfix_str(message, refresh=False)
        bar.update(n_done - bar.n)

    try:
        yield callback
    finally:
        if bar is not None:
            bar.close()
