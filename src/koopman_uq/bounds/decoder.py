"""Sound bounds on how far a decoder's output moves when its latent input moves within a set.

For a decoder ``dec`` (a `DecoderNetwork`: affine layers, slope-restricted monotone activations),
nominal latent points ``z_hat_t`` (``t = 1..T``) and latent error sets ``E_t``, every function here
returns, per t, SOUND upper bounds on

    max_{e in E_t} ||dec(z_hat_t + e) - dec(z_hat_t)||_2   and on   max_{e in E_t} |dec_j(...) - dec_j(...)|.

The error sets (all offsets relative to ``z_hat``, batched over t):

- `LatentBox` ``lower <= e <= upper`` (per coordinate, e.g. from support values in +-e_i);
- `LatentZonotope` ``e = c + G xi, ||xi||_inf <= 1``;
- `PreactivationBox`: only the support of the set in the directions of the first layer's rows is
  known, i.e. the interval ``lo <= W_0 e <= hi`` of every first-layer pre-activation (what the
  residual-hull tube computes exactly), optionally with a bound on ``||e||_2`` and with a
  `LinearSupport`: the set's support in the fixed directions ``W_0' diag(s_j) W_L' d_k`` of
  `linear_support_directions` for a few slope vectors ``s_j`` (`slope_library`).

The bounds, each sound on its own (`deviation_bound` reports all and their minimum):

- ``interval``: interval bound propagation. The first layer's pre-activation intervals are exact for
  a box or zonotope; activations are monotone, so the image interval is exact per neuron; later
  layers in centre-radius interval arithmetic; the last (affine) layer's support over the box of
  hidden differences is exact.
- ``linear``: a zonotope (DeepZ-style) relaxation. For tanh on the pre-activation interval
  ``a + [l, u]`` take the chord slope ``s``; ``g(d) = tanh(a + d) - tanh(a) - s d`` has its extremes
  at the ends or where ``tanh' = s`` (closed form, ``a + d = +-atanh(sqrt(1 - s))``), so
  ``g in [c_lo, c_hi]`` exactly. The deviation is then the zonotope ``W_L diag(s) W_0 E + W_L box``;
  unlike intervals it keeps the correlation between neurons that share the latent error.
- ``linear-fixed`` (PreactivationBox with a LinearSupport, one hidden layer): for any fixed slope
  vector s, ``d' dx = (W_L' d)' (s * W_0 e) + sum_i (W_L' d)_i g_i`` with ``g_i`` the exact range of
  ``tanh(a_i + d_i) - tanh(a_i) - s_i d_i`` over the neuron's interval; the first term's maximum is
  the given support value. The minimum over the slope vectors (a zero row reproduces intervals).
- ``lipschitz``: ``L * max ||e||_2`` for a given certified Lipschitz constant ``L``.
- ``saturation``: the activation's range: ``s_L in [-1, 1]`` for tanh, so the deviation lies in
  ``W_L ([-1, 1] - s_L(z_hat))``, whatever the error set (finite even for unbounded sets).
- ``combined``: the deviation lies in the intersection of all the sets above, so the minimum of
  their support functions in each direction is a valid support bound of it.

The 2-norm comes from support values in unit directions: for 2-D outputs ``K`` equally spaced
directions and the factor ``1 / cos(pi / K)`` (every vector is within angle ``pi/K`` of one of
them); otherwise the farthest corner of the box ``[-h(-e_j), h(e_j)]``. Every result is rounded
outward by a relative ``1e-9`` plus ``1e-12`` times the output scale (far above the float64 error
of these O(width) sums).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from koopman_uq.engine import limited_threads
from koopman_uq.exceptions import ConfigError, DataError, DimensionError
from koopman_uq.models.base import DecoderNetwork

__all__ = [
    "DeviationBound",
    "LatentBox",
    "LinearSupport",
    "LatentZonotope",
    "PreactivationBox",
    "deviation_bound",
    "linear_support_directions",
    "output_directions",
    "preactivation_box_from_support",
    "preactivation_intervals",
    "sampled_deviation",
    "saturation_bound",
    "slope_library",
    "support_directions",
    "tanh_offsets",
    "tanh_relaxation",
]

_REL = 1e-9
_ABS = 1e-12

# Activations this module can bound: value, derivative, and range (lo, hi).
_RANGES = {"tanh": (-1.0, 1.0), "sigmoid": (0.0, 1.0), "relu": (0.0, np.inf), "identity": (-np.inf, np.inf)}


def _act(name: str, s):
    if name == "tanh":
        return np.tanh(s)
    if name == "sigmoid":
        with np.errstate(over="ignore"):
            return 1.0 / (1.0 + np.exp(-s))
    if name == "relu":
        return np.maximum(s, 0.0)
    if name == "identity":
        return s
    raise ConfigError(f"decoder activation {name!r} is not supported by decoder_bounds; "
                      f"use one of {sorted(_RANGES)}")


# --------------------------------------------------------------------------------------------------
# error sets


def _batch(arr, name: str, width: int | None = None) -> np.ndarray:
    a = np.asarray(arr, dtype=float)
    if a.ndim == 1:
        a = a[None]
    if a.ndim != 2 or (width is not None and a.shape[1] != width):
        raise DimensionError(f"{name} must be ({width or 'N'},) or (T, {width or 'N'}), got {np.shape(arr)}")
    if np.any(np.isnan(a)):
        raise DataError(f"{name} contains NaN")
    return a


@dataclass(frozen=True)
class LatentBox:
    """Latent errors ``lower <= e <= upper``; arrays ``(T, N)`` (or ``(N,)`` for one point).

    Entries may be infinite (an unbounded direction).
    """

    lower: np.ndarray
    upper: np.ndarray

    def __post_init__(self):
        lo, hi = _batch(self.lower, "lower"), _batch(self.upper, "upper")
        if lo.shape != hi.shape:
            raise DimensionError(f"lower {lo.shape} and upper {hi.shape} must have the same shape")
        if np.any(hi < lo):
            raise DataError("LatentBox: upper must be >= lower in every coordinate")
        object.__setattr__(self, "lower", lo)
        object.__setattr__(self, "upper", hi)

    @classmethod
    def symmetric(cls, half_widths) -> LatentBox:
        h = np.asarray(half_widths, dtype=float)
        if np.any(h < 0):
            raise DataError("half_widths must be >= 0")
        return cls(-h, h)

    @classmethod
    def from_set(cls, box) -> LatentBox:
        """From a `koopman_uq.sets.Box` (one step): offsets ``center +- half_widths``."""
        return cls(np.asarray(box.center) - box.half_widths, np.asarray(box.center) + box.half_widths)

    @property
    def n_points(self) -> int:
        return self.lower.shape[0]


@dataclass(frozen=True)
class LatentZonotope:
    """Latent errors ``e = center + generators @ xi`` with ``||xi||_inf <= 1``.

    generators : ``(T, N, g)`` (or ``(N, g)`` for one point); center : ``(T, N)`` or None (0).
    """

    generators: np.ndarray
    center: np.ndarray | None = None

    def __post_init__(self):
        G = np.asarray(self.generators, dtype=float)
        if G.ndim == 2:
            G = G[None]
        if G.ndim != 3 or not np.all(np.isfinite(G)):
            raise DimensionError(f"generators must be finite (N, g) or (T, N, g), got shape "
                                 f"{np.shape(self.generators)}")
        c = np.zeros(G.shape[:2]) if self.center is None else _batch(self.center, "center", G.shape[1])
        if c.shape[0] != G.shape[0]:
            c = np.broadcast_to(c, G.shape[:2]).copy()
        object.__setattr__(self, "generators", G)
        object.__setattr__(self, "center", c)

    @classmethod
    def from_set(cls, zonotope) -> LatentZonotope:
        """From a `koopman_uq.sets.Zonotope` (one step)."""
        return cls(np.asarray(zonotope.generators), np.asarray(zonotope.center))

    @property
    def n_points(self) -> int:
        return self.generators.shape[0]


@dataclass(frozen=True)
class LinearSupport:
    """Support of the latent error set in fixed-slope relaxation directions (one hidden layer).

    slopes : ``(m, n_1)`` slope vectors (any values are sound; include a zero row to never lose to
        intervals; see `slope_library`). values : ``(T, m, K)`` with
        ``values[t, j, k] = max_{e in E_t} g_jk . e`` for the directions
        ``g_jk = W_0' diag(slopes_j) W_L' d_k`` of `linear_support_directions` (same n_directions).
    """

    slopes: np.ndarray
    values: np.ndarray
    n_directions: int = 16

    def __post_init__(self):
        sl = np.atleast_2d(np.asarray(self.slopes, dtype=float))
        v = np.asarray(self.values, dtype=float)
        if v.ndim == 2:
            v = v[None]
        if v.ndim != 3 or v.shape[1] != sl.shape[0] or np.any(np.isnan(v)) or not np.all(np.isfinite(sl)):
            raise DimensionError(f"values must be (T, m, K) with m = {sl.shape[0]} slope rows, got "
                                 f"{np.shape(self.values)} (NaN not allowed)")
        object.__setattr__(self, "slopes", sl)
        object.__setattr__(self, "values", v)


def _relaxation_dirs(n: int, n_directions: int) -> np.ndarray:
    """Output directions of the fixed-slope bound: `output_directions` plus the axes for n = 2."""
    dirs, factor = output_directions(n, n_directions)
    return np.concatenate([dirs, np.eye(n), -np.eye(n)]) if factor is not None else dirs


def linear_support_directions(decoder: DecoderNetwork, slopes: np.ndarray,
                              n_directions: int = 16) -> np.ndarray:
    """Latent directions ``(m, K, N)``: ``W_0' diag(slopes_j) W_L' d_k`` (one hidden layer).

    A caller that can evaluate the support of its latent error sets (e.g. the residual-hull tube's
    exact support tables) evaluates it in these directions and passes the values as `LinearSupport`.
    """
    ws, _ = _check_decoder(decoder)
    if len(ws) != 2:
        raise ConfigError("fixed-slope linear supports need a decoder with exactly one hidden layer")
    sl = np.atleast_2d(np.asarray(slopes, dtype=float))
    dirs = _relaxation_dirs(ws[1].shape[0], n_directions)
    gam = dirs @ ws[1]  # (K, n1)
    return np.einsum("kj,mj,jn->mkn", gam, sl, ws[0])


def support_directions(decoder: DecoderNetwork, slopes: np.ndarray | None = None,
                       n_directions: int = 16) -> np.ndarray:
    """Latent directions ``(q, N)`` in which a caller evaluates its error sets' support (max and min)
    for `preactivation_box_from_support`: the first layer's ``n_1`` rows, then (with ``slopes``, one
    hidden layer) the ``m * K`` directions of `linear_support_directions`."""
    ws, _ = _check_decoder(decoder)
    if slopes is None:
        return np.array(ws[0], dtype=float)
    D = linear_support_directions(decoder, slopes, n_directions)
    return np.concatenate([ws[0], D.reshape(-1, D.shape[-1])])


def preactivation_box_from_support(decoder: DecoderNetwork, hi: np.ndarray, lo: np.ndarray,
                                   slopes: np.ndarray | None = None, n_directions: int = 16,
                                   latent_norm: np.ndarray | None = None) -> PreactivationBox:
    """A PreactivationBox from support tables in `support_directions` (same slopes, n_directions).

    hi, lo : ``(T, q)`` max and min of ``g . e`` over the error set for each direction g.
    """
    ws, _ = _check_decoder(decoder)
    n1 = ws[0].shape[0]
    hi, lo = _batch(hi, "hi"), _batch(lo, "lo")
    q = support_directions(decoder, slopes, n_directions).shape[0]
    if hi.shape[1] != q or lo.shape != hi.shape:
        raise DimensionError(f"hi and lo must be (T, {q}) for these directions, got {hi.shape}, {lo.shape}")
    linear = None
    if slopes is not None:
        sl = np.atleast_2d(np.asarray(slopes, dtype=float))
        linear = LinearSupport(sl, hi[:, n1:].reshape(hi.shape[0], sl.shape[0], -1), n_directions)
    return PreactivationBox(lo[:, :n1], hi[:, :n1], latent_norm=latent_norm, linear=linear)


def slope_library(decoder: DecoderNetwork, z: np.ndarray, n_slopes: int = 4, random_state=0,
                  n_iter: int = 20) -> np.ndarray:
    """Representative first-layer slope vectors ``(n_slopes + 1, n_1)``: a zero row (intervals) and
    k-means centres of ``tanh'(W_0 z + b_0)`` over sample latent points ``z (P, N)`` (e.g. the lifted
    training states). Seeded; any slopes are sound, these only make the bound tight."""
    ws, bs = _check_decoder(decoder)
    zz = _batch(z, "z", ws[0].shape[1])
    S = 1.0 - np.tanh(zz @ ws[0].T + bs[0]) ** 2
    rng = np.random.default_rng(random_state)
    k = int(min(max(n_slopes, 0), S.shape[0]))
    if k == 0:
        return np.zeros((1, ws[0].shape[0]))
    cen = S[rng.choice(S.shape[0], size=k, replace=False)]
    for _ in range(n_iter):
        lab = np.argmin(((S[:, None, :] - cen[None]) ** 2).sum(axis=2), axis=1)
        for j in range(k):
            if np.any(lab == j):
                cen[j] = S[lab == j].mean(axis=0)
    return np.vstack([np.zeros((1, S.shape[1])), cen])


@dataclass(frozen=True)
class PreactivationBox:
    """The support of the latent error set in the first layer's rows: ``lower <= W_0 e <= upper``.

    lower, upper : ``(T, n_1)``; latent_norm : optional ``(T,)`` bound on ``max ||e||_2`` (enables
    the Lipschitz bound); linear : optional `LinearSupport`, the set's support in the directions of
    `linear_support_directions` (enables the fixed-slope linear bound, one hidden layer).
    """

    lower: np.ndarray
    upper: np.ndarray
    latent_norm: np.ndarray | None = None
    linear: LinearSupport | None = None

    def __post_init__(self):
        lo, hi = _batch(self.lower, "lower"), _batch(self.upper, "upper")
        if lo.shape != hi.shape or np.any(hi < lo):
            raise DataError("PreactivationBox: lower and upper must have one shape and lower <= upper")
        object.__setattr__(self, "lower", lo)
        object.__setattr__(self, "upper", hi)
        if self.linear is not None and self.linear.values.shape[0] not in (1, lo.shape[0]):
            raise DimensionError(f"linear.values has {self.linear.values.shape[0]} points, the box "
                                 f"{lo.shape[0]}")
        if self.latent_norm is not None:
            object.__setattr__(self, "latent_norm", np.broadcast_to(
                np.asarray(self.latent_norm, dtype=float), (lo.shape[0],)).copy())

    @property
    def n_points(self) -> int:
        return self.lower.shape[0]


def _as_error_set(error_set):
    if isinstance(error_set, LatentBox | LatentZonotope | PreactivationBox):
        return error_set
    if hasattr(error_set, "generators") and hasattr(error_set, "center"):
        return LatentZonotope.from_set(error_set)
    if hasattr(error_set, "half_widths") and hasattr(error_set, "center"):
        return LatentBox.from_set(error_set)
    raise ConfigError(f"error_set must be a LatentBox, LatentZonotope, PreactivationBox, or a "
                      f"koopman_uq.sets Box/Zonotope; got {type(error_set).__name__}")


# --------------------------------------------------------------------------------------------------
# building blocks


def output_directions(n: int, n_directions: int = 64) -> tuple[np.ndarray, float | None]:
    """Unit directions ``(K, n)`` used for the 2-norm, and the polygon factor (n = 2) or None.

    n = 2: ``n_directions`` equally spaced directions, factor ``1 / cos(pi / K)``; otherwise the
    ``2n`` signed axes (the norm is then the box hull's farthest corner).
    """
    if n == 2:
        if n_directions < 4:
            raise ConfigError(f"n_directions must be >= 4, got {n_directions}")
        ang = 2.0 * np.pi * np.arange(n_directions) / n_directions
        return np.stack([np.cos(ang), np.sin(ang)], axis=1), float(1.0 / np.cos(np.pi / n_directions))
    eye = np.eye(n)
    return np.concatenate([eye, -eye]), None


def _norm_from_support(h: np.ndarray, n: int, factor: float | None) -> np.ndarray:
    """Sound bound on max ||y||_2 from supports ``h (T, K)`` in `output_directions`."""
    if factor is not None:
        return np.maximum(np.max(h, axis=1), 0.0) * factor
    hi, lo = np.maximum(h[:, :n], 0.0), np.maximum(h[:, n:], 0.0)
    return np.sqrt(np.sum(np.maximum(hi, lo) ** 2, axis=1))


def _per_output(h: np.ndarray, n: int, dirs: np.ndarray) -> np.ndarray:
    """``max |y_j|`` bounds ``(T, n)`` from supports in the signed axes (computed separately)."""
    return np.maximum(np.maximum(h[:, :n], h[:, n:]), 0.0)


def _outward(x: np.ndarray, scale: float) -> np.ndarray:
    return x + _REL * np.abs(x) + _ABS * scale


def preactivation_intervals(decoder: DecoderNetwork, error_set) -> tuple[np.ndarray, np.ndarray]:
    """Exact range ``[lo, hi]`` (``(T, n_1)``) of the first-layer pre-activation change ``W_0 e``."""
    es = _as_error_set(error_set)
    W0 = np.asarray(decoder.weights[0], dtype=float)
    if isinstance(es, PreactivationBox):
        return es.lower, es.upper
    if isinstance(es, LatentBox):
        c, r = _box_center_radius(es.lower, es.upper)
        with np.errstate(invalid="ignore"):
            mid = c @ W0.T
            rad = r @ np.abs(W0).T
        mid = np.where(np.isfinite(rad), mid, 0.0)
        return mid - rad, mid + rad
    mid = es.center @ W0.T
    rad = np.abs(W0 @ es.generators).sum(axis=2)
    return mid - rad, mid + rad


def _box_center_radius(lo, hi):
    with np.errstate(invalid="ignore"):
        c = np.where(np.isfinite(lo) & np.isfinite(hi), (lo + hi) / 2, 0.0)
        r = np.where(np.isfinite(lo) & np.isfinite(hi), (hi - lo) / 2, np.inf)
    return c, r


def tanh_offsets(a, lo, hi, s):
    """Exact range ``[c_lo, c_hi]`` of ``tanh(a+d) - tanh(a) - s d`` over ``d in [lo, hi]`` (any slope s).

    The extremes lie at the interval ends or where ``tanh'(a+d) = s``, i.e. ``a + d = +-atanh(sqrt(1-s))``
    (for ``0 < s < 1``; for other slopes the function is monotone). Arrays broadcast; ``lo <= hi``
    finite. Rounded outward by a few ulps of the quantities involved.
    """
    a, lo, hi, s = np.broadcast_arrays(*(np.asarray(v, dtype=float) for v in (a, lo, hi, s)))
    ta = np.tanh(a)
    cands = [np.tanh(a + lo) - ta - s * lo, np.tanh(a + hi) - ta - s * hi]
    root = np.arctanh(np.sqrt(np.clip(1.0 - s, 0.0, 1.0 - 1e-16)))
    has_root = (s > 0.0) & (s < 1.0)
    for y in (root, -root):
        d = y - a
        inside = has_root & (d > lo) & (d < hi)
        cands.append(np.where(inside, np.tanh(y) - ta - s * d, cands[0]))
    c = np.stack(cands)
    err = 8.0 * 2.0**-53 * (1.0 + np.abs(s * lo) + np.abs(s * hi) + np.abs(a))
    return c.min(axis=0) - err, c.max(axis=0) + err


def tanh_relaxation(a: np.ndarray, lo: np.ndarray, hi: np.ndarray):
    """Slope ``s`` and offsets with ``tanh(a+d) - tanh(a) - s d in [c_lo, c_hi]`` for d in [lo, hi].

    All arrays broadcast; ``lo <= hi`` finite. ``s`` is the chord slope (the derivative at the
    midpoint for intervals too narrow to difference); the offsets are exact (`tanh_offsets`).
    """
    a, lo, hi = np.broadcast_arrays(*(np.asarray(v, dtype=float) for v in (a, lo, hi)))
    ta = np.tanh(a)
    glo, ghi = np.tanh(a + lo) - ta, np.tanh(a + hi) - ta
    width = hi - lo
    narrow = width <= 1e-7 * (1.0 + np.abs(a))
    with np.errstate(invalid="ignore", divide="ignore"):
        chord = (ghi - glo) / np.where(narrow, 1.0, width)
    mid = 1.0 - np.tanh(a + (lo + hi) / 2) ** 2
    s = np.clip(np.where(narrow, mid, chord), 1e-300, 1.0)
    c_lo, c_hi = tanh_offsets(a, lo, hi, s)
    return s, c_lo, c_hi


# --------------------------------------------------------------------------------------------------
# the bounds


@dataclass(frozen=True)
class DeviationBound:
    """Sound bounds on ``max_{e in E_t} ||dec(z_hat_t + e) - dec(z_hat_t)||_2`` for t = 1..T.

    norm : ``(T,)`` the smallest sound bound.
    per_output : ``(T, n)`` sound bounds on each output coordinate's deviation.
    bounds : name -> ``(T,)``: "interval", "linear", "linear-fixed" (PreactivationBox with a
        LinearSupport), "lipschitz", "saturation", "combined" (the ones
        that apply; ``inf`` where a bound does not exist, e.g. "linear" over an unbounded set).
    best : ``(T,)`` the name of the smallest single bound ("combined" may be smaller still).
    saturated : ``(T,)`` True where ``norm`` is within 1% of the saturation bound (the bound then
        measures the decoder's range, not the error).
    lower : ``(T,)`` sampled deviations (attained, so a lower bound on the maximum) or None.
    """

    norm: np.ndarray
    per_output: np.ndarray
    bounds: dict[str, np.ndarray]
    best: np.ndarray
    saturated: np.ndarray
    lower: np.ndarray | None = None
    info: dict = field(default_factory=dict)


def _check_decoder(decoder: DecoderNetwork):
    ws = [np.asarray(w, dtype=float) for w in decoder.weights]
    bs = [np.asarray(b, dtype=float) for b in decoder.biases]
    if len(ws) != len(bs) or not ws:
        raise DimensionError("decoder.weights and decoder.biases must be non-empty and of one length")
    if len(ws) > 1 and decoder.activation not in _RANGES:
        raise ConfigError(f"decoder activation {decoder.activation!r} is not supported by "
                          f"decoder_bounds; use one of {sorted(_RANGES)}")
    return ws, bs


def saturation_bound(decoder: DecoderNetwork, z_hat: np.ndarray, n_directions: int = 64):
    """Support ``(T, K)`` of ``W_L ([range] - s_L(z_hat))`` and its 2-norm bound ``(T,)``."""
    ws, bs = _check_decoder(decoder)
    z = _batch(z_hat, "z_hat", ws[0].shape[1])
    n = ws[-1].shape[0]
    dirs, factor = output_directions(n, n_directions)
    if len(ws) == 1:
        h = np.full((z.shape[0], dirs.shape[0]), np.inf)
        return h, np.full(z.shape[0], np.inf)
    s = z
    for W, b in zip(ws[:-1], bs[:-1], strict=True):
        s = _act(decoder.activation, s @ W.T + b)
    rlo, rhi = _RANGES[decoder.activation]
    h = _box_support(dirs @ ws[-1], rlo - s, rhi - s)
    return h, _norm_from_support(h, n, factor)


def _box_support(cdir: np.ndarray, dl: np.ndarray, du: np.ndarray) -> np.ndarray:
    """``max_{dl <= v <= du} c^T v`` for directions ``cdir (K, m)`` and boxes ``(T, m)`` -> ``(T, K)``.

    ``0 * inf`` counts as 0 (a zero coefficient ignores an unbounded coordinate).
    """
    if np.all(np.isfinite(dl)) and np.all(np.isfinite(du)):  # max(c dl, c du) = c+ du + c- dl (du >= dl)
        return du @ np.maximum(cdir, 0.0).T + dl @ np.minimum(cdir, 0.0).T
    with np.errstate(invalid="ignore"):
        terms = np.maximum(dl[:, None, :] * cdir[None], du[:, None, :] * cdir[None])
    return np.where(cdir[None] == 0, 0.0, terms).sum(axis=-1)


def _interval(decoder, ws, bs, a_hat, lo, hi, cdir):
    """IBP: support ``(T, K)`` of the output deviation in directions with last-layer rows ``cdir``."""
    act = decoder.activation
    s_hat, s_lo, s_hi = _act(act, a_hat), _act(act, a_hat + lo), _act(act, a_hat + hi)
    for W, b in zip(ws[1:-1], bs[1:-1], strict=True):
        c, r = _box_center_radius(s_lo, s_hi)
        pre_hat = s_hat @ W.T + b
        with np.errstate(invalid="ignore"):
            pre_c = c @ W.T + b
            pre_r = r @ np.abs(W).T
        pre_r = np.where(np.isnan(pre_r), np.inf, pre_r)
        s_hat, s_lo, s_hi = _act(act, pre_hat), _act(act, pre_c - pre_r), _act(act, pre_c + pre_r)
    return _box_support(cdir, s_lo - s_hat, s_hi - s_hat)


def _relax(act: str, a_hat, lo, hi):
    if act == "tanh":
        return tanh_relaxation(a_hat, lo, hi)
    if act == "identity":
        z = np.zeros_like(a_hat)
        return np.ones_like(a_hat), z, z
    # any other monotone activation: slope 0, offsets from the exact interval image (= IBP)
    base = _act(act, a_hat)
    return np.zeros_like(a_hat), _act(act, a_hat + lo) - base, _act(act, a_hat + hi) - base


def _linear(decoder, ws, bs, z, es, a_hat, lo, hi, dirs):
    """Zonotope relaxation: support ``(T, K)`` in output directions ``dirs``; inf where unbounded."""
    T = z.shape[0]
    finite = np.all(np.isfinite(lo) & np.isfinite(hi), axis=1)
    out = np.full((T, dirs.shape[0]), np.inf)
    if not finite.any():
        return out
    idx = np.flatnonzero(finite)
    W0 = ws[0]
    if len(ws) == 2:  # one hidden layer: fold W_L diag(s) W_0 first; single BLAS calls, no (T, n1, N)
        a_hat, l_lo, l_hi = a_hat[idx], lo[idx], hi[idx]
        slope, c_lo, c_hi = _relax(decoder.activation, a_hat, l_lo, l_hi)
        T1, n1 = slope.shape
        WLs = ws[1][None] * slope[:, None, :]  # (T1, n, n1)
        n = WLs.shape[1]
        off = np.abs(dirs @ ws[1]) @ ((c_hi - c_lo) / 2).T  # (K, T1)
        mid = ((c_lo + c_hi) / 2) @ ws[1].T @ dirs.T  # (T1, K)
        gl = (WLs.reshape(T1 * n, n1) @ W0).reshape(T1, n, -1)  # W_L diag(s) W_0, (T1, n, N)
        if isinstance(es, LatentZonotope):
            gen = gl @ es.generators[idx]
            cen = np.einsum("tnj,tj->tn", gl, es.center[idx])
        elif isinstance(es, LatentBox):
            c, r = _box_center_radius(es.lower[idx], es.upper[idx])
            gen = gl * r[:, None, :]
            cen = np.einsum("tnj,tj->tn", gl, c)
        else:  # a box in pre-activation space
            gen = WLs * ((hi[idx] - lo[idx]) / 2)[:, None, :]
            cen = np.einsum("tnj,tj->tn", WLs, (hi[idx] + lo[idx]) / 2)
        lat = np.abs(np.tensordot(dirs, gen, axes=([1], [1]))).sum(axis=2)  # (K, T1)
        out[idx] = cen @ dirs.T + mid + (off + lat).T
        return out
    # deviation zonotope in layer-1 pre-activation space: centre (T, n1), generators (T, n1, g)
    if isinstance(es, LatentZonotope):
        cen = es.center[idx] @ W0.T
        gens = W0 @ es.generators[idx]
    elif isinstance(es, LatentBox):
        c, r = _box_center_radius(es.lower[idx], es.upper[idx])
        cen = c @ W0.T
        gens = W0[None] * r[:, None, :]
    else:  # only the pre-activation box is known
        cen = (lo[idx] + hi[idx]) / 2
        gens = np.zeros((idx.size, W0.shape[0], W0.shape[0]))  # the box itself
        ii = np.arange(W0.shape[0])
        gens[:, ii, ii] = (hi[idx] - lo[idx]) / 2
    a_hat = a_hat[idx]
    s_hat = _act(decoder.activation, a_hat)
    l_lo, l_hi = lo[idx], hi[idx]
    for layer in range(1, len(ws)):
        slope, c_lo, c_hi = _relax(decoder.activation, a_hat, l_lo, l_hi)
        cen = slope * cen + (c_lo + c_hi) / 2
        rad = (c_hi - c_lo) / 2
        m = rad.shape[1]
        new = np.zeros((idx.size, m, m))
        new[:, np.arange(m), np.arange(m)] = rad
        gens = np.concatenate([slope[:, :, None] * gens, new], axis=2)
        W = ws[layer]
        cen = cen @ W.T
        gens = W @ gens
        if layer < len(ws) - 1:  # next hidden layer: its pre-activation deviation interval
            r = np.abs(gens).sum(axis=2)
            l_lo, l_hi = cen - r, cen + r
            a_hat = s_hat @ W.T + bs[layer]
            s_hat = _act(decoder.activation, a_hat)
    # support of the output zonotope: d^T cen + sum |d^T gens|
    out[idx] = cen @ dirs.T + np.abs(dirs @ gens).sum(axis=2)
    return out


def _fixed_slope(decoder, ws, a_hat, lo, hi, lin: LinearSupport, dirs_all: np.ndarray) -> np.ndarray:
    """``(T, K)``: ``min_j [h_E(g_jk) + sum_i max(gamma_ik c_lo, gamma_ik c_hi)]`` (see LinearSupport)."""
    T = a_hat.shape[0]
    vals = np.broadcast_to(lin.values, (T,) + lin.values.shape[1:])
    out = np.full((T, dirs_all.shape[0]), np.inf)
    finite = np.all(np.isfinite(lo) & np.isfinite(hi), axis=1)
    idx = np.flatnonzero(finite)
    if idx.size == 0 or decoder.activation != "tanh":
        return out
    gam = dirs_all @ ws[1]  # (K, n1)
    best = np.full((idx.size, gam.shape[0]), np.inf)
    for j in range(lin.slopes.shape[0]):
        c_lo, c_hi = tanh_offsets(a_hat[idx], lo[idx], hi[idx], lin.slopes[j][None])  # (T1, n1)
        off = np.maximum(c_lo[:, None, :] * gam[None], c_hi[:, None, :] * gam[None]).sum(axis=2)
        best = np.minimum(best, vals[idx, j, :] + off)
    out[idx] = best
    return out


def _latent_norm(es) -> np.ndarray | None:
    if isinstance(es, LatentBox):
        return np.sqrt(np.sum(np.maximum(np.abs(es.lower), np.abs(es.upper)) ** 2, axis=1))
    if isinstance(es, LatentZonotope):
        box = np.sqrt(np.sum((np.abs(es.center) + np.abs(es.generators).sum(axis=2)) ** 2, axis=1))
        g = es.generators.shape[2]
        spec = np.linalg.norm(es.center, axis=1) + np.sqrt(g) * np.linalg.norm(es.generators, ord=2,
                                                                                  axis=(1, 2))
        return np.minimum(box, spec * (1 + 1e-12))
    return es.latent_norm


def deviation_bound(decoder: DecoderNetwork, z_hat: np.ndarray, error_set, *, lipschitz: float | None = None,
                    n_directions: int = 64, n_samples: int = 0, random_state=0) -> DeviationBound:
    """Sound bounds on ``max_{e in E_t} ||dec(z_hat_t + e) - dec(z_hat_t)||_2`` (see module docstring).

    Parameters
    ----------
    decoder : DecoderNetwork (physical units).
    z_hat : ``(N,)`` or ``(T, N)`` nominal latent points.
    error_set : LatentBox, LatentZonotope, PreactivationBox (batched over the same T, or with one
        entry for all points), or a `koopman_uq.sets` Box/Zonotope.
    lipschitz : a certified Lipschitz constant of the decoder (e.g. ``lipschitz_certificate(...).value``)
        for the Lipschitz bound; None skips it.
    n_directions : output directions for 2-D outputs (factor ``1/cos(pi/K)``); a PreactivationBox
        with a LinearSupport uses the support's own ``n_directions``.
    n_samples : if > 0, sample that many errors per point (box corners / zonotope vertices and
        uniform points) for an attained lower bound; not available for a PreactivationBox.

    Returns a DeviationBound with arrays of length T.
    """
    with limited_threads(1, blas_only=True):  # many small products: threads only contend (bounds.lipschitz)
        return _deviation_bound(decoder, z_hat, error_set, lipschitz, n_directions, n_samples, random_state)


def _deviation_bound(decoder, z_hat, error_set, lipschitz, n_directions, n_samples, random_state):
    ws, bs = _check_decoder(decoder)
    es = _as_error_set(error_set)
    N = ws[0].shape[1]
    z = _batch(z_hat, "z_hat", N)
    T = max(z.shape[0], es.n_points)
    if z.shape[0] == 1 and T > 1:
        z = np.broadcast_to(z, (T, N))
    if es.n_points not in (1, T):
        raise DimensionError(f"error_set has {es.n_points} points but z_hat has {z.shape[0]}")
    es = _broadcast_set(es, T)
    if isinstance(es, PreactivationBox) and es.lower.shape[1] != ws[0].shape[0]:
        raise DimensionError(f"PreactivationBox has {es.lower.shape[1]} pre-activations; the decoder's "
                             f"first layer has {ws[0].shape[0]}")
    if isinstance(es, LatentBox | LatentZonotope) and (es.lower.shape[1] if isinstance(es, LatentBox)
                                                        else es.generators.shape[1]) != N:
        raise DimensionError(f"the error set must live in the latent space of dimension {N}")
    n = ws[-1].shape[0]
    if isinstance(es, PreactivationBox) and es.linear is not None:
        n_directions = es.linear.n_directions  # the supports were evaluated in its directions
    dirs, factor = output_directions(n, n_directions)
    axes = np.concatenate([np.eye(n), -np.eye(n)])
    scale = float(np.abs(ws[-1]).sum())
    K = dirs.shape[0]
    alld = np.concatenate([dirs, axes]) if factor is not None else dirs
    supports: dict[str, np.ndarray] = {}
    lo, hi = preactivation_intervals(decoder, es)
    if len(ws) == 1:  # linear decoder: the deviation is exactly C e
        supports["linear"] = _linear_exact(ws[0], es, lo, hi, alld)
    else:
        a_hat = z @ ws[0].T + bs[0]
        supports["interval"] = _interval(decoder, ws, bs, a_hat, lo, hi, alld @ ws[-1])
        if not (isinstance(es, PreactivationBox) and len(ws) == 2):
            # (over a pre-activation box with one hidden layer, intervals are already exact)
            supports["linear"] = _linear(decoder, ws, bs, z, es, a_hat, lo, hi, alld)
        if isinstance(es, PreactivationBox) and es.linear is not None:
            if len(ws) != 2:
                raise ConfigError("a LinearSupport needs a decoder with exactly one hidden layer")
            if es.linear.values.shape[2] != alld.shape[0]:
                raise DimensionError(f"LinearSupport has {es.linear.values.shape[2]} directions; "
                                     f"n_directions={es.linear.n_directions} gives {alld.shape[0]}")
            supports["linear-fixed"] = _fixed_slope(decoder, ws, a_hat, lo, hi, es.linear, alld)
        supports["saturation"] = _interval(decoder, ws, bs, a_hat, np.full_like(lo, -np.inf),
                                           np.full_like(hi, np.inf), alld @ ws[-1])
    rnorm = _latent_norm(es)
    if rnorm is None and isinstance(es, PreactivationBox) and len(ws) > 1:
        # ||e||_2 <= ||W_0^+||_2 ||W_0 e||_2 when W_0 has full column rank
        sv = np.linalg.svd(ws[0], compute_uv=False)
        if ws[0].shape[0] >= N and sv[-1] > 1e-12 * sv[0]:
            pre = np.sqrt(np.sum(np.maximum(np.abs(lo), np.abs(hi)) ** 2, axis=1))
            rnorm = pre / sv[-1] * (1.0 + 1e-10)
    if lipschitz is not None and rnorm is not None:
        supports["lipschitz"] = np.repeat((float(lipschitz) * rnorm)[:, None], alld.shape[0], axis=1)
    combined = np.minimum.reduce([np.where(np.isnan(h), np.inf, h) for h in supports.values()])
    supports["combined"] = combined
    bounds, per = {}, {}
    for name, h in supports.items():
        h = np.where(np.isnan(h), np.inf, h)
        hs = _outward(h, scale)
        bounds[name] = _norm_from_support(hs[:, :K], n, factor)
        per[name] = _per_output(hs[:, K:] if factor is not None else hs, n, axes)
    names = [k for k in bounds if k != "combined"]
    stack = np.stack([bounds[k] for k in names])
    best = np.array(names, dtype=object)[stack.argmin(axis=0)]
    norm = np.minimum(stack.min(axis=0), bounds["combined"])
    per_output = np.minimum.reduce(list(per.values()))
    norm = np.minimum(norm, np.sqrt(np.sum(per_output**2, axis=1)))
    sat = bounds.get("saturation", np.full(T, np.inf))
    saturated = np.isfinite(sat) & (norm >= 0.99 * sat)
    lower = None
    if n_samples > 0 and not isinstance(es, PreactivationBox):
        lower = sampled_deviation(decoder, z, es, n_samples, random_state)
    return DeviationBound(norm=norm, per_output=per_output, bounds=bounds, best=best, saturated=saturated,
                          lower=lower, info={"n_directions": int(K), "polygon_factor": factor})


def _linear_exact(C, es, lo, hi, dirs):
    """Support of ``C e`` over the set (exact for a box / zonotope)."""
    cdir = dirs @ C
    if isinstance(es, LatentBox):
        return _box_support(cdir, es.lower, es.upper)
    if isinstance(es, LatentZonotope):
        return es.center @ cdir.T + np.abs(cdir @ es.generators).sum(axis=2)
    raise ConfigError("a linear decoder's deviation needs a LatentBox or LatentZonotope (for a "
                      "PreactivationBox the pre-activations are the output: use its bounds directly)")


def _broadcast_set(es, T):
    if es.n_points == T:
        return es
    if isinstance(es, LatentBox):
        return LatentBox(np.repeat(es.lower, T, 0), np.repeat(es.upper, T, 0))
    if isinstance(es, LatentZonotope):
        return LatentZonotope(np.repeat(es.generators, T, 0), np.repeat(es.center, T, 0))
    return PreactivationBox(np.repeat(es.lower, T, 0), np.repeat(es.upper, T, 0),
                            None if es.latent_norm is None else np.repeat(es.latent_norm, T))


def sampled_deviation(decoder: DecoderNetwork, z_hat: np.ndarray, error_set, n_samples: int = 256,
                      random_state=0) -> np.ndarray:
    """Largest attained ``||dec(z_hat_t + e) - dec(z_hat_t)||_2`` over sampled e in the set, ``(T,)``.

    Half the samples are vertices (random box corners / zonotope vertices ``xi in {-1, 1}^g``), half
    uniform; infinite box sides are sampled at +-1e6. A lower bound on the true maximum.
    """
    es = _as_error_set(error_set)
    if isinstance(es, PreactivationBox):
        raise ConfigError("a PreactivationBox does not describe the latent set; cannot sample it")
    rng = np.random.default_rng(random_state)
    z = _batch(z_hat, "z_hat")
    T = max(z.shape[0], es.n_points)
    z = np.broadcast_to(z, (T, z.shape[1]))
    es = _broadcast_set(es, T)
    base = decoder(z)
    best = np.zeros(T)
    nv = n_samples // 2
    if isinstance(es, LatentBox):
        lo, hi = np.clip(es.lower, -1e6, 1e6), np.clip(es.upper, -1e6, 1e6)
        u = rng.uniform(size=(n_samples,) + lo.shape)
        u[:nv] = np.round(u[:nv])
        e = lo + u * (hi - lo)
    else:
        g = es.generators.shape[2]
        xi = rng.uniform(-1.0, 1.0, size=(n_samples, T, g))
        xi[:nv] = np.sign(xi[:nv])
        e = es.center + np.einsum("tng,stg->stn", es.generators, xi)
    for s in range(n_samples):
        best = np.maximum(best, np.linalg.norm(decoder(z + e[s]) - base, axis=1))
    return best
