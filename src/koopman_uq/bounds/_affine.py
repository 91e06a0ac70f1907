"""The common result of the lifting bounds: an affine form over an input box.

`AffineBound` over the box ``x = c + h * eps_in`` (``||eps_in||_inf <= 1``) says: for every x in the
box there is ``eps_new`` with ``||eps_new||_inf <= 1`` and

    f(x) = center + G_in @ eps_in + G_new @ eps_new.

The ``G_in`` columns keep the dependence on x (what makes a zonotope tighter than a box after a
linear map); the ``G_new`` columns are the relaxation errors. As a set (forgetting which eps_in
belongs to which x) it is the zonotope ``center + [G_in G_new] [-1, 1]^(n+q)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from koopman_uq.sets import Zonotope

_EPS = 2.0**-53  # unit roundoff of float64


@dataclass(frozen=True)
class AffineBound:
    """``f(x) = center + G_in (x - c) / h + G_new eps_new`` over a box (see the module docstring).

    center : (N,); G_in : (N, n); G_new : (N, q).
    """

    center: np.ndarray
    G_in: np.ndarray
    G_new: np.ndarray

    @property
    def radius(self) -> np.ndarray:
        """Half-widths ``(N,)`` of the box hull."""
        return np.abs(self.G_in).sum(axis=1) + np.abs(self.G_new).sum(axis=1)

    @property
    def lower(self) -> np.ndarray:
        return self.center - self.radius

    @property
    def upper(self) -> np.ndarray:
        return self.center + self.radius

    def zonotope(self, shift: np.ndarray | None = None) -> Zonotope:
        """The set as a Zonotope, translated by ``shift`` (N,) if given."""
        c = self.center if shift is None else self.center + shift
        return Zonotope(c, np.hstack([self.G_in, self.G_new]))


def box_form(lower: np.ndarray, upper: np.ndarray, n_in: int) -> AffineBound:
    """The affine form of a plain interval bound ``lower <= f(x) <= upper`` (no dependence on x)."""
    lower, upper = np.asarray(lower, dtype=float), np.asarray(upper, dtype=float)
    return AffineBound((lower + upper) / 2, np.zeros((lower.size, n_in)), np.diag((upper - lower) / 2))


def affine_slack(W: np.ndarray, magnitude: np.ndarray, bias: np.ndarray | None = None) -> np.ndarray:
    """A bound on the float64 rounding error of ``W @ x + b`` for ``|x| <= magnitude``.

    The a-priori bound ``gamma_{k+1} (|W| |x| + |b|)`` (k = fan-in), doubled for the rounding of
    the bound itself. Used to widen every computed interval outward.
    """
    k = W.shape[-1]
    gamma = 2.0 * (k + 2) * _EPS
    out = np.abs(W) @ magnitude
    if bias is not None:
        out = out + np.abs(bias)
    return gamma * out + 1e-300
