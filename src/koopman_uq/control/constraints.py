"""Linear state constraints ``a^T x <= b`` and tracking references for the controller.

A constraint is written as text over the system's state names, e.g. ``"x2>=-0.4"``,
``"x1 + 0.5*x2 <= 1"``; `parse_constraint` turns it into a `StateConstraint` and
`check_constraint_set` rejects a set that no state satisfies. A reference is a square wave
(``"square:AMPLITUDE,PERIOD"``) or a CSV file with one column per tracked state.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from koopman_uq.exceptions import ConfigError, DataError, DimensionError

_TERM = re.compile(r"\s*([+-])?\s*(?:(\d+(?:\.\d*)?(?:[eE][+-]?\d+)?|\.\d+(?:[eE][+-]?\d+)?)\s*\*?\s*)?"
                   r"([A-Za-z_][A-Za-z0-9_]*)\s*")


@dataclass(frozen=True)
class StateConstraint:
    """``a^T x <= b`` on the (decoded) state; ``a`` is ``(n,)``, ``text`` the constraint as given."""

    a: np.ndarray
    b: float
    text: str

    def value(self, x: np.ndarray) -> np.ndarray:
        """``a^T x - b`` for states ``(..., n)`` (positive = violated)."""
        return np.asarray(x, dtype=float) @ self.a - self.b

    def to_dict(self, state_names=None) -> dict:
        return {"text": self.text, "a": self.a.tolist(), "b": float(self.b)}


def parse_constraint(text: str, state_names) -> StateConstraint:
    """Parse ``"x2>=-0.4"`` or ``"x1 + 0.5*x2 <= 1"`` over ``state_names`` into ``a^T x <= b``."""
    names = list(state_names)
    m = re.fullmatch(r"\s*(.+?)\s*(<=|>=)\s*([-+]?(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][-+]?\d+)?)\s*", str(text))
    if m is None:
        raise ConfigError(f"constraint {text!r} is not of the form 'STATE>=NUMBER' or "
                          f"'c1*STATE1 + c2*STATE2 <= NUMBER' over the states {names}")
    lhs, op, rhs = m.groups()
    a = np.zeros(len(names))
    pos = 0
    first = True
    while pos < len(lhs):
        t = _TERM.match(lhs, pos)
        if t is None or t.end() == pos or (not first and t.group(1) is None):
            raise ConfigError(f"constraint {text!r}: cannot read the left-hand side {lhs!r} as a sum of "
                              f"(coefficient *) state names from {names}")
        sign, coef, name = t.groups()
        if name not in names:
            raise ConfigError(f"constraint {text!r} names an unknown state {name!r}; the system's states "
                              f"are {names}")
        a[names.index(name)] += (-1.0 if sign == "-" else 1.0) * (1.0 if coef is None else float(coef))
        pos, first = t.end(), False
    if not np.any(a != 0):
        raise ConfigError(f"constraint {text!r} has all coefficients zero; it does not constrain the state")
    b = float(rhs)
    if op == ">=":
        a, b = -a, -b
    return StateConstraint(a=a, b=b, text=str(text).strip())


def check_constraint_set(constraints, n_states: int) -> None:
    """Raise ConfigError if no state satisfies every constraint (a linear feasibility problem)."""
    if not constraints:
        return
    from scipy.optimize import linprog

    A = np.array([c.a for c in constraints])
    b = np.array([c.b for c in constraints])
    if A.shape[1] != n_states:
        raise DimensionError(f"constraints are over {A.shape[1]} states, the model has {n_states}")
    res = linprog(np.zeros(n_states), A_ub=A, b_ub=b, bounds=[(None, None)] * n_states, method="highs")
    if res.status == 2:
        texts = [c.text for c in constraints]
        raise ConfigError(f"the constraint set {texts} is infeasible: no state satisfies all of them; "
                          "drop or loosen one of them")


# --- references ---------------------------------------------------------------------------------

def square_reference(n_steps: int, dt: float, amplitude: float, period: float) -> np.ndarray:
    """``+amplitude`` on the first half of each ``period`` seconds, ``-amplitude`` on the second;
    ``(n_steps, 1)`` samples at ``k dt``, k = 0..n_steps-1."""
    from koopman_uq.systems.signals import square_wave

    return square_wave(n_steps, dt, kind="period", amplitude=amplitude, period=period)


def parse_reference(text: str, n_steps: int, dt: float, n_tracked: int) -> np.ndarray:
    """The reference ``(n_steps, n_tracked)`` at steps k = 0..n_steps-1 from ``"square:A,P"`` or a CSV
    file (optional header, one row per step, one column per tracked state, at least ``n_steps`` rows;
    extra rows are ignored)."""
    text = str(text)
    if text.startswith("square:"):
        try:
            amplitude, period = (float(v) for v in text[len("square:"):].split(","))
        except ValueError:
            raise ConfigError(f"reference {text!r} must be 'square:AMPLITUDE,PERIOD' (e.g. square:0.5,6)") \
                from None
        if not (np.isfinite(amplitude) and np.isfinite(period) and period > 0):
            raise ConfigError(f"reference {text!r}: need a finite amplitude and a period > 0 s")
        return np.repeat(square_reference(n_steps, dt, amplitude, period), n_tracked, axis=1)
    path = Path(text)
    if not path.is_file():
        raise ConfigError(f"reference {text!r} is neither 'square:AMPLITUDE,PERIOD' nor an existing CSV file")
    try:
        lines = [ln for ln in path.read_text(encoding="utf-8").splitlines() if ln.strip()]
        if lines and not _numeric_row(lines[0]):
            lines = lines[1:]  # header
        ref = np.array([[float(v) for v in ln.split(",")] for ln in lines], dtype=float)
    except (ValueError, UnicodeDecodeError) as exc:
        raise DataError(f"reference file {path} is not a numeric CSV ({exc})") from None
    if ref.ndim != 2 or ref.shape[1] != n_tracked:
        raise DimensionError(f"reference file {path} has {ref.shape[1] if ref.ndim == 2 else 0} columns; "
                             f"it needs one per tracked state ({n_tracked})")
    if ref.shape[0] < n_steps:
        raise DimensionError(f"reference file {path} has {ref.shape[0]} rows; the episode needs {n_steps} "
                             "(one per step, --seconds / dt + 1): extend the file or shorten --seconds")
    if not np.all(np.isfinite(ref)):
        raise DataError(f"reference file {path} contains NaN or Inf")
    return ref[:n_steps]


def _numeric_row(line: str) -> bool:
    try:
        [float(v) for v in line.split(",")]
    except ValueError:
        return False
    return True
