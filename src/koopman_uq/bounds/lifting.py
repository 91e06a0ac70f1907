"""The lifted initial error set: a zonotope E_0 containing ``lift(x) - lift(x0)`` for every x in a box.

`lifted_initial_set(model, x0, box)` bounds the model's lifting over the box of possible true
initial states: the autoencoder's tanh encoder by `bounds.encoder` (interval / zonotope / CROWN),
EDMD's thin-plate RBFs by `bounds.rbf` (exact ranges / mean-value form). With ``splits > 1`` the
box is cut into ``splits^n`` equal pieces, each bounded on its own, and the pieces' bounds are
joined into one affine form ``lift(x) in A x + D`` with a common slope A (least squares through the
lift at the pieces' corners; any A is sound) and D the hull of the pieces' offset boxes, and into
the hull of the pieces' boxes. Every enclosure contains E_0, so the result keeps several and the
tubes use the least support over them (E_0 lies in their intersection).

The result is sound up to floating-point rounding, which every step bounds by a-priori estimates
and rounds outward (it is not interval arithmetic with directed rounding).
"""

from __future__ import annotations

import itertools
import time
from dataclasses import dataclass

import numpy as np

from koopman_uq.bounds._affine import AffineBound, box_form
from koopman_uq.exceptions import ConfigError, DataError, DimensionError
from koopman_uq.sets import Box, Zonotope

# Pieces of the split box at most for splits="auto": 8 x 8 for 2 states, 4^3, 2^n up to n = 6.
AUTO_PIECES = 64


@dataclass(frozen=True)
class LiftedInitialSet:
    """``E_0``: zonotopes in the lifted space, EACH containing ``lift(x) - lift(x0)`` for x in ``box``.

    E_0 lies in their intersection, so any support value or norm bound may take the least over
    them (`support`). zonotopes : one or more enclosures; labels : how each was computed (method,
    pieces); time_s : the total time.
    """

    zonotopes: tuple[Zonotope, ...]
    labels: tuple[str, ...]
    box: Box
    time_s: float

    def support(self, D: np.ndarray) -> np.ndarray:
        """Upper bound ``(K,)`` on ``max_{e in E_0} d . e`` for directions ``D (K, N)``."""
        return np.min([Z.support(D) for Z in self.zonotopes], axis=0)

    @property
    def lower(self) -> np.ndarray:
        return np.max([Z.box_hull().lower for Z in self.zonotopes], axis=0)

    @property
    def upper(self) -> np.ndarray:
        return np.min([Z.box_hull().upper for Z in self.zonotopes], axis=0)

    @property
    def width(self) -> float:
        """Total width ``sum_j (upper_j - lower_j)`` of the box hull (the intersection of all)."""
        return float(np.sum(self.upper - self.lower))

    def describe(self) -> str:
        return (f"lifted initial error set E_0 = the intersection of {len(self.zonotopes)} "
                f"enclosure(s) ({', '.join(self.labels)}; total width {self.width:.4g}, "
                f"{self.time_s * 1e3:.3g} ms)")


def lifting_methods(model) -> tuple[str, ...]:
    """The bound methods available for this model's lifting."""
    from koopman_uq.bounds.encoder import NETWORK_METHODS
    from koopman_uq.bounds.rbf import RBF_METHODS

    if hasattr(model, "encoder_network"):
        return NETWORK_METHODS
    if hasattr(model, "lift_") and hasattr(model.lift_, "centers_"):
        return RBF_METHODS
    return ()


def _auto_plan(model, n: int) -> list[tuple[str, int]]:
    """``method="auto"``: the cheap enclosures that were tightest in `benchmarks/initial_sets.py`."""
    s = auto_splits(n)
    if hasattr(model, "encoder_network"):
        return [("zonotope", 1), ("crown", 1)] + ([("zonotope", s)] if s > 1 else [])
    return [("interval", 1), ("mean-value", 1)] + ([("mean-value", s)] if s > 1 else [])


def _piece_bounder(model, method: str):
    from koopman_uq.bounds.encoder import network_bound
    from koopman_uq.bounds.rbf import rbf_bound

    choices = lifting_methods(model)
    if not choices:
        raise ConfigError(f"no sound bound of the lifting of a {type(model).__name__} model is "
                          "implemented (autoencoder tanh encoders and EDMD thin-plate RBFs are); "
                          "predict without an initial set")
    if method not in choices:
        raise ConfigError(f"lifting bound method {method!r} does not apply to a {type(model).__name__} "
                          f"model; choose 'auto' or one of {list(choices)}")
    if hasattr(model, "encoder_network"):
        net = model.encoder_network()
        return lambda c, h: network_bound(net, c, h, method)
    return lambda c, h: rbf_bound(model.lift_, c, h, method)


def check_box(box, n: int, name: str = "x0_set") -> Box:
    """``box`` as a `Box` of dimension n (DimensionError / ConfigError otherwise)."""
    if not isinstance(box, Box):
        raise ConfigError(f"{name} must be a koopman_uq.sets.Box of possible initial states, got "
                          f"{type(box).__name__}")
    if box.dim != n:
        raise DimensionError(f"{name} has {box.dim} states; the model has {n}")
    return box


def auto_splits(n: int) -> int:
    return max(1, int(np.floor(AUTO_PIECES ** (1.0 / n) + 1e-9)))


def lifted_initial_set(model, x0: np.ndarray, box: Box, method: str = "auto",
                       splits: int | str = "auto") -> LiftedInitialSet:
    """E_0 containing ``lift(x) - lift(x0)`` for every x in ``box`` (see the module docstring).

    model : a fitted autoencoder or EDMD model; x0 : (n,) the state the prediction starts from
    (normally the box centre); method : one of `lifting_methods(model)`, or "auto" (several
    enclosures, intersected: `_auto_plan`); splits : pieces per state for a named method (1: no
    splitting; "auto": `AUTO_PIECES` pieces at most). A split box gives two enclosures: the joint
    affine form and the hull of the pieces' boxes.
    """
    t0 = time.perf_counter()
    model.check_fitted()
    n = int(model.n_states_)
    box = check_box(box, n)
    x0 = np.asarray(x0, dtype=float)
    if x0.shape != (n,) or not np.all(np.isfinite(x0)):
        raise DimensionError(f"x0 must be a finite ({n},) state, got shape {x0.shape}")
    if method == "auto":
        plan = _auto_plan(model, n)
    else:
        if splits == "auto":
            splits = auto_splits(n)
        if isinstance(splits, bool) or not isinstance(splits, int | np.integer) or splits < 1:
            raise ConfigError(f"splits must be a positive integer or 'auto', got {splits!r}")
        if int(splits) ** n > 100_000:
            raise ConfigError(f"splits={splits} gives {int(splits) ** n} pieces for {n} states; use fewer")
        plan = [(method, int(splits))]
    c, h = box.center, box.half_widths
    z0 = np.asarray(model.lift(x0), dtype=float)
    zonotopes, labels = [], []
    for name, s in plan:
        bound = _piece_bounder(model, name)
        if s == 1 or not np.any(h > 0):
            forms = [bound(c, h)]
            labels.append(name)
        else:
            forms = _split_forms(model, bound, c, h, s)
            labels += [f"{name} split {s}^{n} (affine)", f"{name} split {s}^{n} (boxes)"]
        for form in forms:
            if not np.all(np.isfinite(form.center)) or not np.all(np.isfinite(form.radius)):
                raise DataError("the lifting bound is not finite over this box (is the box inside the "
                                "lifting's domain?)")
            zonotopes.append(form.zonotope(shift=-z0))
    return LiftedInitialSet(zonotopes=tuple(zonotopes), labels=tuple(labels), box=box,
                            time_s=time.perf_counter() - t0)


def _split_forms(model, bound, c: np.ndarray, h: np.ndarray, s: int) -> list[AffineBound]:
    """Two enclosures from ``s^n`` pieces: ``lift(x) in A (x - c) + D`` (common slope A, D the hull of
    the pieces' offsets) and the hull of the pieces' boxes."""
    n = c.size
    lo = c - h
    step = 2 * h / s
    # the common slope: least squares of the lift at the grid of piece corners
    grid = np.stack(np.meshgrid(*[lo[j] + step[j] * np.arange(s + 1) for j in range(n)],
                                indexing="ij"), axis=-1).reshape(-1, n)
    Zg = np.asarray(model.lift(grid), dtype=float)
    X = np.hstack([grid - c, np.ones((grid.shape[0], 1))])
    coef, *_ = np.linalg.lstsq(X, Zg, rcond=None)
    A = coef[:n].T  # (N, n)
    N = Zg.shape[1]
    d_lo, d_hi = np.full(N, np.inf), np.full(N, -np.inf)  # offsets of lift(x) - A (x - c)
    z_lo, z_hi = np.full(N, np.inf), np.full(N, -np.inf)  # the hull of the pieces' boxes
    hp = step / 2
    for idx in itertools.product(range(s), repeat=n):
        cp = lo + step * (np.asarray(idx) + 0.5)
        f = bound(cp, hp)
        # f(x) - A (x - c) = f.center - A (cp - c) + (G_in - A diag(hp)) eps_in + G_new eps_new
        off = f.center - A @ (cp - c)
        r = np.abs(f.G_in - A * hp[None, :]).sum(axis=1) + np.abs(f.G_new).sum(axis=1)
        r = r + 4.0 * (n + 2) * 2.0**-53 * (np.abs(f.center) + np.abs(A) @ (np.abs(cp - c) + hp) + r)
        np.minimum(d_lo, off - r, out=d_lo)
        np.maximum(d_hi, off + r, out=d_hi)
        np.minimum(z_lo, f.lower, out=z_lo)
        np.maximum(z_hi, f.upper, out=z_hi)
    affine = AffineBound((d_lo + d_hi) / 2, A * h[None, :], np.diag((d_hi - d_lo) / 2))
    return [affine, box_form(z_lo, z_hi, n)]
