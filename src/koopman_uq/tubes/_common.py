"""Helpers shared by the sound and calibrated tubes (hull, reach, conformal).

Support functions are the workhorse: a convex set ``S`` in R^n is summarised by its support
``h_S(d) = max_{y in S} d^T y`` in a fixed set of unit directions; from those numbers a sound upper
bound on ``max_{y in S} ||y||_2`` follows (`norm_bound_from_support`).
"""

from __future__ import annotations

import hashlib
import inspect
import time
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np

from koopman_uq.exceptions import ConfigError

# Unit roundoff of float32 and float64.
_U32 = 2.0**-24


@dataclass(frozen=True)
class AssumptionCheck:
    """Result of checking a tube's assumption along one observed trajectory.

    ``n_checked`` steps were tested, ``n_violations`` failed (``first_violation`` is the first failing
    step or None); ``n_unchecked`` steps could not be tested (e.g. a state outside every modelled
    cell; the first is ``first_unchecked``). ``exact`` says whether the test is the assumption itself
    (True) or only a necessary condition of it (False: passing does not prove the assumption).
    """

    method: str
    n_checked: int
    n_violations: int
    first_violation: int | None
    n_unchecked: int
    exact: bool
    description: str
    first_unchecked: int | None = None

    @property
    def clean(self) -> bool:
        return self.n_violations == 0

    @property
    def first_failure(self) -> int | None:
        """The first step (index of ``x_k`` in ``x_{k+1} - f(x_k, u_k)``) that failed or could not be
        checked, or None: a sound radius holds up to step ``first_failure`` at most."""
        steps = [k for k in (self.first_violation, self.first_unchecked) if k is not None]
        return min(steps) if steps else None

    def to_dict(self) -> dict:
        return {"method": self.method, "n_checked": self.n_checked, "n_violations": self.n_violations,
                "first_violation": self.first_violation, "n_unchecked": self.n_unchecked,
                "exact": self.exact, "description": self.description,
                "first_unchecked": self.first_unchecked}


class StateCache:
    """A per-process LRU of fitted states ``(meta, arrays)`` of tube methods that describe the true
    system and ignore the model (the reach tubes): every model of a reproduction fitted on the same
    data reuses one fit. Keys from `fit_key`."""

    def __init__(self, size: int = 8):
        self.size = int(size)
        self._store: OrderedDict = OrderedDict()

    def get(self, key: str):
        state = self._store.get(key)
        if state is not None:
            self._store.move_to_end(key)
        return state

    def put(self, key: str, state) -> None:
        meta, arrays = state
        self._store[key] = (meta, {k: np.array(v, copy=True) for k, v in arrays.items()})
        while len(self._store) > self.size:
            self._store.popitem(last=False)

    def clear(self) -> None:
        self._store.clear()


FITTED_STATES = StateCache()


class PropagationCache:
    """A per-process LRU of the reach-set propagations ``(steps, message)`` of a model-free tube (they
    ignore the model: every model evaluated along the same inputs reuses one), ``max_steps`` steps in
    all; keys from the tube's ``_propagation_key``."""

    def __init__(self, max_steps: int = 200_000):
        self.max_steps = int(max_steps)
        self._store: OrderedDict = OrderedDict()

    def get(self, key):
        hit = self._store.get(key)
        if hit is not None:
            self._store.move_to_end(key)
        return hit

    def put(self, key, result) -> None:
        self._store[key] = result
        total = sum(len(v[0]) for v in self._store.values())
        while total > self.max_steps and len(self._store) > 1:
            total -= len(self._store.popitem(last=False)[1][0])

    def clear(self) -> None:
        self._store.clear()

    def __len__(self) -> int:
        return len(self._store)


def remember_fit(method, train, calibration) -> None:
    """Make a model-free ``method`` fitted elsewhere on ``train`` and ``calibration`` what `cached_fit`
    restores in this process (a reproduction fits it once and sends it to every model's certificate)."""
    FITTED_STATES.put(fit_key(method, train, calibration), method.state())


def cached_fit(method, train, calibration, fit) -> None:
    """Fit ``method`` by ``fit(train, calibration)``, or restore its state from `FITTED_STATES` when a
    fit with the same class, options and data was made in this process (a model-free tube does not
    depend on the model), and set ``fit_time_s_``. ``method`` needs ``state``/``from_state``."""
    t0 = time.perf_counter()
    key = fit_key(method, train, calibration)
    state = FITTED_STATES.get(key)
    if state is not None:
        method.__dict__.update(type(method).from_state(*state).__dict__)
        method.fit_time_s_ = time.perf_counter() - t0
        return
    fit(train, calibration)
    method.fit_time_s_ = time.perf_counter() - t0
    FITTED_STATES.put(key, method.state())


def fit_key(method, *datasets) -> str:
    """Digest of a method's class, its ``__init__`` options and the TrajectorySets (or None) it is
    fitted on (their content and recorded x0 box); an option that is a TrajectorySet (reach-kd's
    ``tube_data``) is digested alike."""
    from koopman_uq.data import TrajectorySet

    options = {k: getattr(method, k) for k in inspect.signature(type(method).__init__).parameters
               if k != "self"}
    data_options = sorted(k for k, v in options.items() if isinstance(v, TrajectorySet))
    plain = sorted((k, v) for k, v in options.items() if k not in data_options)
    h = hashlib.sha1(f"{type(method).__qualname__}{plain!r}{data_options!r}".encode())
    for data in (*datasets, *(options[k] for k in data_options)):
        if data is None:
            h.update(b"none")
            continue
        h.update(np.float64(data.dt).tobytes())
        h.update(repr((data.system or {}).get("x0_box")).encode())  # reach-kd's root covers it
        for a in (data.x, data.u):
            h.update(repr(a.shape).encode())
            h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


def directions(n: int, n_directions: int = 16) -> tuple[np.ndarray, float]:
    """Unit directions ``(K, n)`` and the factor that turns their support into a 2-norm bound.

    n = 1: ``{+1, -1}``, factor 1. n = 2: ``K`` equally spaced directions on the circle, factor
    ``1 / cos(pi / K)`` (see `norm_bound_from_support`). n > 2: the ``2n`` coordinate directions
    ``+-e_i``; the bound is then the farthest corner of the bounding box (factor None: handled by
    `norm_bound_from_support`).
    """
    if n < 1:
        raise ConfigError(f"state dimension must be >= 1, got {n}")
    if n == 1:
        return np.array([[1.0], [-1.0]]), 1.0
    if n == 2:
        if n_directions < 4 or n_directions % 2:
            raise ConfigError(f"n_directions must be an even number >= 4, got {n_directions}")
        ang = 2 * np.pi * np.arange(n_directions) / n_directions
        return np.stack([np.cos(ang), np.sin(ang)], axis=1), float(1.0 / np.cos(np.pi / n_directions))
    eye = np.eye(n)
    return np.concatenate([eye, -eye]), float("nan")


def norm_bound_from_support(h: np.ndarray, n: int) -> np.ndarray:
    """Sound upper bound on ``max_{y in S} ||y||_2`` from supports ``h (..., K)`` in `directions(n)`.

    n = 2: any unit d lies between two adjacent directions d_i, d_{i+1} (angle theta = 2 pi / K),
    d = a d_i + b d_{i+1} with a, b >= 0 and a + b <= 1 / cos(theta / 2); by sublinearity of the
    support, ``h(d) <= a h_i + b h_{i+1} <= max(h_i, h_{i+1}, 0) / cos(pi / K)``, and
    ``max ||y|| = max_{|d|=1} h(d)``. n > 2 (or 1): the set lies in the box
    ``[-h(-e_i), h(e_i)]``, whose farthest corner bounds the norm.
    """
    h = np.asarray(h, dtype=float)
    if n == 2:
        K = h.shape[-1]
        return np.maximum(h.max(axis=-1), 0.0) / np.cos(np.pi / K)
    hi, lo = h[..., :n], h[..., n:]
    return np.sqrt(np.sum(np.maximum(np.maximum(hi, lo), 0.0) ** 2, axis=-1))


def max_products(G: np.ndarray, W: np.ndarray, *, chunk: int = 16384, fast: bool = True,
                 want_min: bool = False) -> tuple[np.ndarray, np.ndarray | None]:
    """``max_j G @ W[j]`` (and optionally ``min_j``) for rows of ``G (q, N)`` over ``W (P, N)``.

    With ``fast`` the products run in float32 and the result is rounded outward by the standard
    a-priori error bound of a float32 dot product of length N (``gamma_{N+2} * |g|^T |w|``, bounded by
    ``gamma_{N+2} ||g||_1 max_j ||w_j||_inf``), so the returned max is never below the exact one
    (and the min never above). Without ``fast`` it is plain float64.
    """
    G = np.asarray(G, dtype=float)
    q, N = G.shape
    hi = np.full(q, -np.inf)
    lo = np.full(q, np.inf) if want_min else None
    if fast:
        G32 = G.astype(np.float32)
        gamma = (N + 2) * _U32 / (1 - (N + 2) * _U32)
        wmax = float(np.max(np.abs(W))) if W.size else 0.0
        slack = gamma * np.sum(np.abs(G), axis=1) * wmax * (1 + 1e-6)
    for a in range(0, W.shape[0], chunk):
        Wc = W[a:a + chunk]
        prod = (G32 @ Wc.astype(np.float32).T) if fast else G @ Wc.T
        np.maximum(hi, prod.max(axis=1), out=hi)
        if want_min:
            np.minimum(lo, prod.min(axis=1), out=lo)
    if fast:
        hi = hi.astype(float) + slack
        if want_min:
            lo = lo.astype(float) - slack
    return hi, lo


def check_level(level: float) -> float:
    level = float(level)
    if not 0.0 < level < 1.0:
        raise ConfigError(f"level must be in (0, 1), e.g. 0.95; got {level}")
    return level


# --- initial sets (x0_set) -------------------------------------------------------------------------

def initial_error_set(model, x0: np.ndarray, x0_set):
    """E_0 (`bounds.lifting.LiftedInitialSet`) for a box ``x0_set`` of true initial states, or None.

    The prediction starts from the measured ``x0``; the truth anywhere in the box, so the lifted
    error starts in ``E_0 = {lift(x) - lift(x0) : x in box}`` (bounded soundly) instead of at 0.
    """
    if x0_set is None:
        return None
    from koopman_uq.bounds.lifting import lifted_initial_set

    return lifted_initial_set(model, np.asarray(x0, dtype=float).reshape(-1), x0_set)


def initial_set_support(E0, Phi: np.ndarray, G0: np.ndarray, n_steps: int) -> tuple[np.ndarray, np.ndarray]:
    """Support of ``Phi^k E_0`` in the directions ``G0 (q, N)``, k = 0..n_steps.

    ``E_0`` is a `LiftedInitialSet` (several enclosures, each containing it): the exact support of
    each (a zonotope, or a union of zonotopes), and the least over them. Returns ``hi, lo`` of shape
    ``(n_steps+1, q)``, bounds on the max and min of ``G0[r] @ e`` over it. The directions are carried
    as ``g_k = Phi^T g_{k-1}`` like `tubes.hull.hull_support_table`, so the sum with the residual
    tube's table bounds the support of ``Phi^k E_0 (+) R_k``.
    """
    from koopman_uq.sets import Zonotope

    G = np.asarray(G0, dtype=float)
    hi = np.full((n_steps + 1, G.shape[0]), np.inf)
    lo = np.full_like(hi, -np.inf)
    for k in range(n_steps + 1):
        for enc in E0.enclosures:
            if isinstance(enc, Zonotope):
                mid = G @ enc.center
                rad = np.abs(G @ enc.generators).sum(axis=1)
                e_hi, e_lo = mid + rad, mid - rad
            else:
                e_hi, e_lo = enc.support_pair(G)
            np.minimum(hi[k], e_hi, out=hi[k])
            np.maximum(lo[k], e_lo, out=lo[k])
        G = G @ Phi
    return hi, lo


def initial_set_norms(E0, Phi: np.ndarray, n_steps: int) -> np.ndarray:
    """Sound upper bounds ``(n_steps+1,)`` on ``max ||e||_2`` over ``Phi^k E_0``: per zonotope
    ``c + G xi`` the lesser of the box-hull corner ``|| |c| + |G| 1 ||`` and ``||c|| + sum_j ||g_j||``
    (O(N p) per step; these sets have more generators than an exact vertex search allows), per union
    of zonotopes the same per piece (`ZonotopeUnion.norm_bounds`), and the least over the enclosures."""
    from koopman_uq.sets import Zonotope

    out = np.full(n_steps + 1, np.inf)
    for enc in E0.enclosures:
        if not isinstance(enc, Zonotope):
            np.minimum(out, enc.norm_bounds(Phi, n_steps), out=out)
            continue
        c, G = np.array(enc.center), np.array(enc.generators)
        for k in range(n_steps + 1):
            if not (np.all(np.isfinite(c)) and np.all(np.isfinite(G))):
                break  # Phi's powers overflowed: no bound from here on
            box = np.linalg.norm(np.abs(c) + np.abs(G).sum(axis=1))
            cols = np.linalg.norm(c) + np.linalg.norm(G, axis=0).sum()
            out[k] = min(out[k], min(box, cols) * (1 + 1e-12))
            with np.errstate(over="ignore", invalid="ignore"):
                c, G = Phi @ c, Phi @ G
    return out


def initial_set_assumption(E0) -> str:
    """The assumption an initial set adds to a tube's own (text for `TubeRadius.assumption`)."""
    box = E0.box
    return (f"the true initial state lies in the box {np.round(box.lower, 6).tolist()} .. "
            f"{np.round(box.upper, 6).tolist()} (the prediction starts from the measured x0); "
            f"lift(x) - lift(x0) over the box is enclosed by the {E0.describe()}")
