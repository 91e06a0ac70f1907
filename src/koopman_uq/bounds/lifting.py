"""The lifted initial error set: a zonotope E_0 containing ``lift(x) - lift(x0)`` for every x in a box.

`lifted_initial_set(model, x0, box)` bounds the model's lifting over the box of possible true
initial states: the autoencoder's tanh encoder by `bounds.encoder` (interval / zonotope / CROWN),
EDMD's thin-plate RBFs by `bounds.rbf` (exact ranges / mean-value form). With ``splits > 1`` the
box is cut into ``splits^n`` equal pieces, each bounded on its own, and the pieces' bounds are
joined into one affine form ``lift(x) in A x + D`` with a common slope A (least squares through the
lift at the pieces' corners; any A is sound) and D the hull of the pieces' offset boxes, and kept
as the union of the pieces' own forms (`ZonotopeUnion`: its support is the largest of the pieces',
so each piece's local slope survives Phi^k: on EDMD from a 0.3 box this cut the hull tube's radius
at step 1 from 23x to 2.4x the sampled error). Every enclosure contains E_0, so the result keeps
several and the tubes use the least support over them (E_0 lies in their intersection).

The result is sound up to floating-point rounding, which every step bounds by a-priori estimates
and rounds outward (it is not interval arithmetic with directed rounding).
"""

from __future__ import annotations

import itertools
import time
from dataclasses import dataclass

import numpy as np

from koopman_uq.bounds._affine import AffineBound
from koopman_uq.exceptions import ConfigError, DataError, DimensionError
from koopman_uq.sets import Box, Zonotope

# Pieces of the split box at most for splits="auto": 8 x 8 for 2 states, 4^3, 2^n up to n = 6.
AUTO_PIECES = 64


@dataclass(frozen=True)
class ZonotopeUnion:
    """The union of P zonotopes ``c_p + G_p eps + diag(r_p) eps'`` (the pieces of a split box).

    centers : (P, N); G_in : (P, N, n) (each piece's dependence on x); rad : (P, N) (its relaxation
    errors, one per coordinate). The support of a union is the largest of the pieces' supports.
    """

    centers: np.ndarray
    G_in: np.ndarray
    rad: np.ndarray

    def support_pair(self, D: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(max, min)`` of ``d . e`` over the union for directions ``D (K, N)``, each ``(K,)``."""
        P, N, n = self.G_in.shape
        mid = D @ self.centers.T  # (K, P)
        lin = (D @ self._G_flat()).reshape(D.shape[0], P, n)  # one BLAS product for all pieces
        r = np.abs(lin).sum(axis=2) + np.abs(D) @ self.rad.T
        return (mid + r).max(axis=1), (mid - r).min(axis=1)

    def support(self, D: np.ndarray) -> np.ndarray:
        return self.support_pair(D)[0]

    def _G_flat(self) -> np.ndarray:
        """``G_in`` as one ``(N, P n)`` matrix (pieces side by side)."""
        P, N, n = self.G_in.shape
        return self.G_in.transpose(1, 0, 2).reshape(N, P * n)

    def norm_bounds(self, Phi: np.ndarray, n_steps: int) -> np.ndarray:
        """Upper bounds ``(n_steps+1,)`` on ``max ||Phi^k e||_2`` over the union: per piece the lesser
        of its box-hull corner and ``||c|| + sum_j ||g_j||``, the largest over the pieces."""
        n_p, N, n = self.G_in.shape
        Gf = self._G_flat()
        P = np.eye(N)
        out = np.full(n_steps + 1, np.inf)
        for k in range(n_steps + 1):
            if not np.all(np.isfinite(P)):
                break  # Phi's powers overflowed: no bound from here on
            c = self.centers @ P.T  # (pieces, N)
            G = (P @ Gf).reshape(N, n_p, n)
            box = np.linalg.norm(np.abs(c) + np.abs(G).sum(axis=2).T + self.rad @ np.abs(P).T, axis=1)
            cols = (np.linalg.norm(c, axis=1) + np.linalg.norm(G, axis=0).sum(axis=1)
                    + self.rad @ np.linalg.norm(P, axis=0))
            out[k] = float(np.minimum(box, cols).max()) * (1 + 1e-12)
            with np.errstate(over="ignore", invalid="ignore"):
                P = Phi @ P
        return out

    @property
    def lower(self) -> np.ndarray:
        return (self.centers - np.abs(self.G_in).sum(axis=2) - self.rad).min(axis=0)

    @property
    def upper(self) -> np.ndarray:
        return (self.centers + np.abs(self.G_in).sum(axis=2) + self.rad).max(axis=0)


@dataclass(frozen=True)
class LiftedInitialSet:
    """``E_0``: enclosures in the lifted space, EACH containing ``lift(x) - lift(x0)`` for x in ``box``.

    E_0 lies in their intersection, so any support value or norm bound may take the least over
    them (`support`). enclosures : Zonotopes and ZonotopeUnions; labels : how each was computed
    (method, pieces); time_s : the total time.
    """

    enclosures: tuple[Zonotope | ZonotopeUnion, ...]
    labels: tuple[str, ...]
    box: Box
    time_s: float

    @property
    def zonotopes(self) -> tuple[Zonotope, ...]:
        return tuple(e for e in self.enclosures if isinstance(e, Zonotope))

    @property
    def zonotope(self) -> Zonotope:
        """The single zonotope with the narrowest box hull (the intersection is tighter still)."""
        widths = [float(np.abs(Z.generators).sum()) for Z in self.zonotopes]
        return self.zonotopes[int(np.argmin(widths))]

    def support(self, D: np.ndarray) -> np.ndarray:
        """Upper bound ``(K,)`` on ``max_{e in E_0} d . e`` for directions ``D (K, N)``."""
        return np.min([e.support(D) for e in self.enclosures], axis=0)

    @property
    def lower(self) -> np.ndarray:
        return np.max([_lower(e) for e in self.enclosures], axis=0)

    @property
    def upper(self) -> np.ndarray:
        return np.min([_upper(e) for e in self.enclosures], axis=0)

    @property
    def width(self) -> float:
        """Total width ``sum_j (upper_j - lower_j)`` of the box hull (the intersection of all)."""
        return float(np.sum(self.upper - self.lower))

    def describe(self) -> str:
        return (f"lifted initial error set E_0 = the intersection of {len(self.enclosures)} "
                f"enclosure(s) ({', '.join(self.labels)}; total width {self.width:.4g}, "
                f"{self.time_s * 1e3:.3g} ms)")


def _lower(e) -> np.ndarray:
    return e.box_hull().lower if isinstance(e, Zonotope) else e.lower


def _upper(e) -> np.ndarray:
    return e.box_hull().upper if isinstance(e, Zonotope) else e.upper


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
    enclosures, labels = [], []
    for name, s in plan:
        bound = _piece_bounder(model, name)
        if s == 1 or not np.any(h > 0):
            form = bound(c, h)
            _check_finite(form.center, form.radius)
            enclosures.append(form.zonotope(shift=-z0))
            labels.append(name)
        else:
            affine, union = _split_forms(model, bound, c, h, s)
            _check_finite(affine.center, affine.radius)
            _check_finite(union.centers, union.rad)
            enclosures += [affine.zonotope(shift=-z0),
                           ZonotopeUnion(union.centers - z0, union.G_in, union.rad)]
            labels += [f"{name} split {s}^{n} (joint affine form)", f"{name} split {s}^{n} (union of pieces)"]
    return LiftedInitialSet(enclosures=tuple(enclosures), labels=tuple(labels), box=box,
                            time_s=time.perf_counter() - t0)


def _check_finite(*arrays) -> None:
    if not all(np.all(np.isfinite(a)) for a in arrays):
        raise DataError("the lifting bound is not finite over this box (is the box inside the "
                        "lifting's domain?)")


def _split_forms(model, bound, c: np.ndarray, h: np.ndarray, s: int) -> tuple[AffineBound, ZonotopeUnion]:
    """Two enclosures from ``s^n`` pieces: ``lift(x) in A (x - c) + D`` (common slope A, D the hull of
    the pieces' offsets) and the union of the pieces' own forms (relaxation errors per coordinate)."""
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
    hp = step / 2
    centers, slopes, rads = [], [], []
    for idx in itertools.product(range(s), repeat=n):
        cp = lo + step * (np.asarray(idx) + 0.5)
        f = bound(cp, hp)
        # f(x) - A (x - c) = f.center - A (cp - c) + (G_in - A diag(hp)) eps_in + G_new eps_new
        off = f.center - A @ (cp - c)
        r = np.abs(f.G_in - A * hp[None, :]).sum(axis=1) + np.abs(f.G_new).sum(axis=1)
        r = r + 4.0 * (n + 2) * 2.0**-53 * (np.abs(f.center) + np.abs(A) @ (np.abs(cp - c) + hp) + r)
        np.minimum(d_lo, off - r, out=d_lo)
        np.maximum(d_hi, off + r, out=d_hi)
        centers.append(f.center)
        slopes.append(f.G_in)
        rads.append(np.abs(f.G_new).sum(axis=1))
    affine = AffineBound((d_lo + d_hi) / 2, A * h[None, :], np.diag((d_hi - d_lo) / 2))
    return affine, ZonotopeUnion(np.array(centers), np.array(slopes), np.array(rads))
