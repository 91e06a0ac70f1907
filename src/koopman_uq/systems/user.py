"""A user's own system ``f(t, x, u, params)`` named as ``package.module:function``.

`load_function_system` imports the function, checks it on one sample point of the domain and on a
small batch, and returns a `FunctionSystem`. A function written for batches only (``x[:, 0]``) is
called on a single state as a batch of one. The state and input dimensions come from the boxes of the
domain. A function written for one state at a time (``x[0]``, ``np.sin(x[1])``, a list of entries: the
style of ``scipy.integrate.solve_ivp``) is called on a whole batch at once with the coordinates as its
rows (``x.T``, ``u.T``), where that gives the rows of one-by-one calls (a batch-aware one that returns
its coordinates as rows, ``(n, B)``, is transposed back); else it is looped over, row by row. Why:
`certify` steps a user's system some 3.5 million times (its calibration and the tube's samples);
looped, at about 7 us a call, that is minutes of a 4-state certify's budget.
"""

from __future__ import annotations

import importlib
import inspect
import traceback
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

from koopman_uq.exceptions import ConfigError, DimensionError
from koopman_uq.systems.base import FunctionSystem, as_box

# state evaluations of a 4-state, 2-input user system in `certify` (counted on a platoon's: 65% reach-kd's
# samples beyond the training box, 27% the simulated calibration)
CERTIFY_EVALUATIONS = 1e8


def looped_note(system, per_call: float | None = None) -> str:
    """Why ``system`` (a `load_function_system` with ``batching == "looped"``) is called once per
    state, what that costs `certify` (at ``per_call`` seconds a call where measured) and how to write
    it instead."""
    cost = "" if per_call is None else f", {per_call * 1e6:.0f} us a call (batched: well under 1 us)"
    minutes = (f"{per_call * CERTIFY_EVALUATIONS / 60:.0f} min at this speed" if per_call is not None
               else f"{30e-6 * CERTIFY_EVALUATIONS / 60:.0f} min at 30 us a call, a two-link arm's")
    return (f"{system.name} takes no batch of states ({system.unbatched_because}), so it is called once "
            f"per state{cost}; certify evaluates a 4-state system some {int(CERTIFY_EVALUATIONS):,} times "
            f"({minutes}): write it with numpy functions of x[..., i] or x[i] (np.sin, not math.sin; "
            "np.where, not if; a matrix solve in closed form)")


def is_function_spec(name: str) -> bool:
    """Whether ``name`` has the form ``package.module:function`` (rather than a built-in's name)."""
    return ":" in str(name)


def import_function(spec: str) -> Callable:
    """The callable named by ``package.module:function`` (the function may be a dotted attribute)."""
    module_name, _, attr = str(spec).partition(":")
    if not module_name or not attr:
        raise ConfigError(f"--system {spec!r} must have the form package.module:function")
    try:
        obj = importlib.import_module(module_name)
    except ImportError as exc:
        raise ConfigError(f"--system {spec!r}: cannot import module {module_name!r} ({exc}); check the "
                          "name and that its folder is on PYTHONPATH") from None
    except Exception as exc:  # the user's module failed while importing: say so in one line
        raise ConfigError(f"--system {spec!r}: importing {module_name!r} raised "
                          f"{type(exc).__name__}: {exc}") from None
    for part in attr.split("."):
        try:
            obj = getattr(obj, part)
        except AttributeError:
            raise ConfigError(f"--system {spec!r}: {module_name!r} has no attribute {attr!r}; "
                              "check the function's name") from None
    if not callable(obj):
        raise ConfigError(f"--system {spec!r}: {attr} is a {type(obj).__name__}, not a function "
                          "f(t, x, u, params)")
    return obj


def load_function_system(spec: str, x0_box, input_box, params: Mapping[str, Any] | None = None,
                         state_names=None, input_names=None) -> FunctionSystem:
    """Import ``spec`` and check it as the right-hand side of a system on the given domain.

    Parameters
    ----------
    spec : str
        ``package.module:function``; the function is ``f(t, x, u, params) -> dx``.
    x0_box, input_box : (low, high) pairs of arrays (n,) / (m,)
        The data domain; they fix n and m.
    params : mapping, optional
        Passed to ``f`` as ``params``.

    The function is called once at the centre of the domain (``x (n,)``, ``u (m,)``: the output must
    be ``(n,)`` and finite) and on a batch ``(B, n)``: a function that does not return the same rows as
    one-by-one calls is transposed (`_transposed`) or called with the batch's coordinates as rows
    (`_by_coordinates`) where that does, else wrapped in a loop (correct, slower).
    """
    x0_box = _box(x0_box, "--x0-box")
    input_box = _box(input_box, "--input-box")
    n, m = x0_box[0].size, input_box[0].size
    f = import_function(spec)
    params = dict(params or {})
    try:
        inspect.signature(f).bind(0.0, None, None, params)
    except TypeError:
        raise ConfigError(f"--system {spec!r}: the function must take four arguments "
                          "(t, x, u, params)") from None
    except ValueError:
        pass  # no signature to inspect (some builtins): the sample call below decides
    x_c = 0.5 * (x0_box[0] + x0_box[1])
    u_c = 0.5 * (input_box[0] + input_box[1])
    try:
        out = _call(spec, f, x_c, u_c, params)
    except ConfigError as single:  # perhaps written for batches only (``x[:, 0]``)
        one = _one_as_batch(f)
        try:
            out = _call(spec, one, x_c, u_c, params)
        except ConfigError:
            raise single from None
        f, batches_only = one, True
    else:
        batches_only = False
    if out.shape != (n,):
        raise DimensionError(f"--system {spec!r} returned shape {out.shape} for x of shape ({n},) (n from "
                             f"--x0-box) and u of shape ({m},) (m from --input-box); it must return ({n},): "
                             "give one l:h per state in --x0-box and per input in --input-box")
    batching, g, why = _batch_form(f, x0_box, input_box, params, batches_only)
    if batches_only and batching != "looped":
        batching = batching.replace("vectorised", "vectorised (batches only: one state as a batch of one)", 1)
    system = FunctionSystem(g, [f"x{i + 1}" for i in range(n)] if state_names is None else state_names,
                            [f"u{j + 1}" for j in range(m)] if input_names is None else input_names,
                            params, x0_box=x0_box, input_box=input_box, name=str(spec))
    system.batching, system.unbatched_because = batching, why
    return system


def _box(box, option: str):
    if box is None:
        raise ConfigError(f"a --system package.module:function needs {option} l1:h1,l2:h2,... (one low:high "
                          "per coordinate: it gives the dimension)")
    low = np.atleast_1d(np.asarray(box[0], dtype=float))
    return as_box(box, low.size, option)


def _call(spec, f, x, u, params) -> np.ndarray:
    try:
        with np.errstate(all="ignore"):
            out = np.asarray(f(0.0, x, u, params), dtype=float)
    except Exception as exc:  # the user's code: report it in one line
        raise ConfigError(f"--system {spec!r}: calling it with x of shape {np.shape(x)} (from --x0-box) and "
                          f"u of shape {np.shape(u)} (from --input-box) raised {type(exc).__name__}: "
                          f"{exc}") from None
    if not np.all(np.isfinite(out)):
        raise ConfigError(f"--system {spec!r} returned non-finite values {out.tolist()} at "
                          f"x={np.asarray(x).tolist()}, u={np.asarray(u).tolist()}; check its formula and "
                          "the boxes")
    return out


def _batch_form(f, x0_box, input_box, params, batches_only: bool = False):
    """``(batching, g, why)``: the first of ``f`` as it is, `_transposed` and `_by_coordinates` (not for
    a function of batches only) that maps a batch ``(B, n)`` as ``f`` maps each of its rows (checked on
    B = n + 2 points of the domain), else `_looped`, with ``why`` the last form failed ("" where one
    was taken)."""
    n = x0_box[0].size
    frac = np.linspace(0.1, 0.9, n + 2)[:, None]
    x = x0_box[0] + frac * (x0_box[1] - x0_box[0])
    u = input_box[0] + frac[::-1] * (input_box[1] - input_box[0])
    with np.errstate(all="ignore"):
        try:
            rows = np.array([np.asarray(f(0.0, xi, ui, params), dtype=float)
                             for xi, ui in zip(x, u, strict=True)])
        except Exception as exc:  # not even row-wise on the domain: the loop is the safe choice
            return "looped", _looped(f), f"one state at a time it raised {_where(exc, f)}"
        forms = [("vectorised", f, "on a batch (B, n)"),
                 ("vectorised, its result transposed", _transposed(f), "on a batch (B, n)")]
        if not batches_only:
            forms.append(("by coordinates", _by_coordinates(f),
                          "with the coordinates as rows (x[i] a batch)"))
        for batching, g, called in forms:
            try:
                batch = np.asarray(g(0.0, x, u, params), dtype=float)
            except Exception as exc:  # this form does not take a batch
                why = f"{called} it raised {_where(exc, f)}"
                continue
            if batch.shape == (x.shape[0], n) and np.allclose(batch, rows, rtol=1e-12, atol=1e-12):
                return batching, g, ""
            why = f"{called} it gave other values than one state at a time"
    return "looped", _looped(f), why


def _where(exc: Exception, f) -> str:
    """``exc`` in one line, at the deepest line of ``f``'s source file in its traceback."""
    try:
        source = inspect.getsourcefile(inspect.unwrap(f))
    except TypeError:
        source = None
    lines = [fr for fr in traceback.extract_tb(exc.__traceback__) if source and fr.filename == source]
    at = f" at line {lines[-1].lineno} of {lines[-1].filename}" if lines else ""
    message = str(exc).splitlines()[0] if str(exc) else ""
    return f"{type(exc).__name__}({message}){at}"


def _transposed(f):
    """``f`` that takes a batch ``x (B, n)`` but returns its coordinates as rows ``(n, B)`` (e.g.
    ``np.array([x[..., 1], -x[..., 0]])``), its result transposed back."""
    def f_batch(t, x, u, params):
        out = np.asarray(f(t, x, u, params), dtype=float)
        return out.T if np.ndim(x) == 2 else out

    return _named_after(f_batch, f)


def _by_coordinates(f):
    """``f`` of one state, called once on a batch ``x (B, n)``, ``u (B, m)`` as ``f(t, x.T, u.T)``: each
    ``x[i]`` is then the batch's coordinate i, and the ``(n, B)`` result (entries that do not depend on
    the state, e.g. a constant 0.0, broadcast to B) is transposed back."""
    def f_batch(t, x, u, params):
        if np.ndim(x) == 1:
            return np.asarray(f(t, x, u, params), dtype=float)
        x, u = np.asarray(x), np.asarray(u)
        out = f(t, x.T, u.T, params)
        B = x.shape[0]
        return np.stack([np.broadcast_to(np.asarray(e, dtype=float), (B,)) for e in out], axis=1)

    return _named_after(f_batch, f)


def _one_as_batch(f):
    """``f`` that takes only batches ``x (B, n)`` (written with ``x[:, 0]``), called on a single state
    ``(n,)`` as a batch of one (its ``(1, n)`` rows or ``(n, 1)`` coordinates as rows flattened)."""
    def f_one(t, x, u, params):
        if np.ndim(x) != 1:
            return f(t, x, u, params)
        out = f(t, np.asarray(x)[None], np.asarray(u)[None], params)
        return np.asarray(out, dtype=float).reshape(-1)

    return _named_after(f_one, f)


def _looped(f):
    def f_rows(t, x, u, params):
        if np.ndim(x) == 1:
            return np.asarray(f(t, x, u, params), dtype=float)
        return np.array([np.asarray(f(t, xi, ui, params), dtype=float)
                         for xi, ui in zip(x, u, strict=True)])

    return _named_after(f_rows, f)


def _named_after(wrapper, f):
    """``wrapper`` with ``f``'s name and ``__wrapped__`` (only: ``functools.wraps`` would give it ``f``'s
    module and qualified name too, and pickling by reference would then find ``f`` itself)."""
    wrapper.__name__ = getattr(f, "__name__", "f")
    wrapper.__wrapped__ = f
    return wrapper
