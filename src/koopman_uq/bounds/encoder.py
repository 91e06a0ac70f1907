"""Sound bounds of a tanh encoder's image of an input box (the autoencoder's lifting).

The encoder ``z = tanh(W_L ... tanh(W_0 x + b_0) ... + b_L)`` (every layer followed by tanh, the
input normalisation folded into ``W_0``, ``b_0``: `AutoencoderKoopman.encoder_network`) maps the box
``x = c + h * eps`` into a set that each method encloses by an `AffineBound`:

- ``interval``: interval bound propagation; tanh is monotone, so each neuron's image interval is
  exact given its input interval; the dependence between neurons is lost (typically 5-8x the
  sampled hull).
- ``zonotope`` (DeepZ-style): the layer's input is a zonotope in the box's own generators; a tanh
  on the pre-activation interval ``[l, u]`` is replaced by its chord slope s and the exact range of
  ``tanh(a) - s a`` over ``[l, u]`` (`bounds.decoder.tanh_relaxation`), which becomes one new
  generator per neuron.
- ``crown`` (CROWN-style back-substitution): every neuron gets a lower and an upper line
  ``s_l a + c_l <= tanh(a) <= s_u a + c_u`` on its interval (tangent / chord choices of CROWN,
  offsets computed exactly by `bounds.decoder.tanh_offsets`, so any slope is sound); each layer's
  pre-activations are bounded by substituting the relaxations back to the input, where the linear
  functions are maximised over the box exactly. Intervals from ``interval`` are intersected in.

Why not a library: ``bound-propagation`` 0.4.7 (PyPI) installs with torch 2.13 and covers tanh, but
it works in torch float32 with no outward rounding, cannot take the EDMD lifting (thin-plate RBFs),
and returns per-output intervals, not the affine dependence on the input that the tubes carry
through Phi; auto_LiRPA does not install with torch 2.13. Measured on an AE60 encoder
(``benchmarks/initial_sets.py``, half-widths 0.01-0.3): its CROWN gave the same widths as this one
(1.001-1.026x the sampled hull) in 9-14 ms against 5-7 ms here (0.3 ms for the zonotope, within
0.2% of it). These relaxations are ~200 lines of numpy in float64; every computed interval is
widened by a-priori bounds of the float64 rounding (`_affine.affine_slack`; the back-substitution's
by a generous multiple of it): outward rounding by estimate, not directed-rounding interval
arithmetic.
"""

from __future__ import annotations

import numpy as np

from koopman_uq.bounds._affine import AffineBound, affine_slack, box_form
from koopman_uq.bounds.decoder import tanh_offsets, tanh_relaxation
from koopman_uq.exceptions import ConfigError, DimensionError
from koopman_uq.models.base import DecoderNetwork

NETWORK_METHODS = ("interval", "zonotope", "crown")
_TANH_ULP = 4.0 * 2.0**-53  # np.tanh is accurate to a few ulps; |tanh| <= 1


def _layers(net: DecoderNetwork, n: int):
    ws = [np.asarray(w, dtype=float) for w in net.weights]
    bs = [np.asarray(b, dtype=float) for b in net.biases]
    if net.activation != "tanh":
        raise ConfigError(f"encoder bounds support tanh networks; this one uses {net.activation!r}")
    if ws[0].shape[1] != n:
        raise DimensionError(f"the box has {n} states but the encoder takes {ws[0].shape[1]}")
    return ws, bs


def network_bound(net: DecoderNetwork, center: np.ndarray, half_widths: np.ndarray,
                  method: str = "crown") -> AffineBound:
    """`AffineBound` of ``tanh(net(x))`` (tanh after every layer) over the box ``center +- half_widths``.

    net : the encoder as affine layers (`encoder_network()`), each followed by tanh.
    method : "interval", "zonotope" or "crown" (see the module docstring).
    """
    c = np.asarray(center, dtype=float)
    h = np.asarray(half_widths, dtype=float)
    ws, bs = _layers(net, c.size)
    if method == "interval":
        lo, hi = _interval(ws, bs, c, h)
        return box_form(lo, hi, c.size)
    if method == "zonotope":
        return _zonotope(ws, bs, c, h)
    if method == "crown":
        return _crown(ws, bs, c, h)
    raise ConfigError(f"unknown encoder bound method {method!r}; choose one of {NETWORK_METHODS}")


def _interval_layers(ws, bs, c, h):
    """Pre-activation intervals ``[(l_i, u_i)]`` of every layer by interval arithmetic."""
    out = []
    mid, rad = c, h
    for W, b in zip(ws, bs, strict=True):
        a_mid = W @ mid + b
        a_rad = np.abs(W) @ rad + affine_slack(W, np.abs(mid) + rad, b)
        out.append((a_mid - a_rad, a_mid + a_rad))
        lo = np.tanh(a_mid - a_rad) - _TANH_ULP
        hi = np.tanh(a_mid + a_rad) + _TANH_ULP
        mid, rad = (lo + hi) / 2, (hi - lo) / 2
    return out


def _interval(ws, bs, c, h):
    lo, hi = _interval_layers(ws, bs, c, h)[-1]
    return np.tanh(lo) - _TANH_ULP, np.tanh(hi) + _TANH_ULP


def _zonotope(ws, bs, c, h) -> AffineBound:
    C = c.copy()
    G = np.diag(h)  # columns: the box's own generators (eps_in)
    E = np.zeros((c.size, 0))  # columns: relaxation errors (eps_new)
    for W, b in zip(ws, bs, strict=True):
        mag = np.abs(C) + np.abs(G).sum(axis=1) + np.abs(E).sum(axis=1)
        C, G, E = W @ C + b, W @ G, W @ E
        slack = affine_slack(W, mag, b) + 2.0 * (W.shape[1] + 2) * 2.0**-53 * (np.abs(G).sum(axis=1)
                                                                              + np.abs(E).sum(axis=1))
        rad = np.abs(G).sum(axis=1) + np.abs(E).sum(axis=1) + slack
        # tanh(C + d) = tanh(C) + s d + [c_lo, c_hi] for d in [-rad, rad]
        s, c_lo, c_hi = tanh_relaxation(C, -rad, rad)
        err = (c_hi - c_lo) / 2 + slack * s + _TANH_ULP
        C = np.tanh(C) + (c_lo + c_hi) / 2
        G = s[:, None] * G
        E = np.hstack([s[:, None] * E, np.diag(err)])
    return AffineBound(C, G, E)


def _tangent_point(l, u, upper: bool, n_iter: int = 60):
    """CROWN's tangent point for a crossing interval ``l < 0 < u``: the d (in [l, 0] for the lower
    line, [0, u] for the upper) whose tangent passes through the other end point; NaN if it lies
    outside the interval (then the chord is used)."""
    end = l if upper else u
    # F(d) = tanh(d) + tanh'(d) (end - d) - tanh(end): F(0) has the sign of end, F(-+inf) the other
    a = np.zeros_like(l)
    b = np.where(upper, 1.0, -1.0) * np.maximum(np.abs(end), 1.0) * 20.0
    for _ in range(n_iter):
        m = (a + b) / 2
        f = np.tanh(m) + (1 - np.tanh(m) ** 2) * (end - m) - np.tanh(end)
        same = np.sign(f) == np.sign(end)  # same sign as at d = 0
        a = np.where(same, m, a)
        b = np.where(same, b, m)
    d = (a + b) / 2
    inside = (d <= u) if upper else (d >= l)
    return np.where(inside, d, np.nan)


def tanh_lines(l: np.ndarray, u: np.ndarray):
    """Lines ``s_l a + c_l <= tanh(a) <= s_u a + c_u`` for a in ``[l, u]`` (CROWN's slopes, exact
    offsets). Returns ``(s_l, c_l, s_u, c_u)``, arrays like ``l``."""
    l, u = np.asarray(l, dtype=float), np.asarray(u, dtype=float)
    width = u - l
    narrow = width <= 1e-9 * (1 + np.abs(l))
    with np.errstate(invalid="ignore", divide="ignore"):
        chord = (np.tanh(u) - np.tanh(l)) / np.where(narrow, 1.0, width)
    mid = (l + u) / 2
    tangent = 1 - np.tanh(mid) ** 2
    chord = np.where(narrow, tangent, chord)
    convex, concave = u <= 0, l >= 0
    cross = ~(convex | concave)
    s_l = np.where(convex, tangent, chord)
    s_u = np.where(concave, tangent, chord)
    if np.any(cross):
        dl = _tangent_point(l[cross], u[cross], upper=False)
        du = _tangent_point(l[cross], u[cross], upper=True)
        s_l[cross] = np.where(np.isnan(dl), chord[cross], 1 - np.tanh(np.nan_to_num(dl)) ** 2)
        s_u[cross] = np.where(np.isnan(du), chord[cross], 1 - np.tanh(np.nan_to_num(du)) ** 2)
    s_l, s_u = np.clip(s_l, 0.0, 1.0), np.clip(s_u, 0.0, 1.0)
    zero = np.zeros_like(l)
    c_l, _ = tanh_offsets(zero, l, u, s_l)  # min over [l, u] of tanh(a) - s_l a
    _, c_u = tanh_offsets(zero, l, u, s_u)
    return s_l, c_l - _TANH_ULP, s_u, c_u + _TANH_ULP


def _crown(ws, bs, c, h) -> AffineBound:
    ibp = _interval_layers(ws, bs, c, h)
    lines = []  # per finished layer: (s_l, c_l, s_u, c_u)
    for i, (W, b) in enumerate(zip(ws, bs, strict=True)):
        Lu, du = W.copy(), b.copy()
        Ll, dl = W.copy(), b.copy()
        for j in range(i - 1, -1, -1):
            s_l, c_l, s_u, c_u = lines[j]
            P, M = np.maximum(Lu, 0), np.minimum(Lu, 0)
            du = du + P @ c_u + M @ c_l
            Lu = P * s_u + M * s_l
            P, M = np.maximum(Ll, 0), np.minimum(Ll, 0)
            dl = dl + P @ c_l + M @ c_u
            Ll = P * s_l + M * s_u
            du, Lu = du + Lu @ bs[j], Lu @ ws[j]
            dl, Ll = dl + Ll @ bs[j], Ll @ ws[j]
        # a_i in [Ll x + dl, Lu x + du]; the rounding of the substitution is bounded coarsely by
        # the slack of a product with the magnitudes of every term
        mag = np.abs(c) + h
        sl_u = affine_slack(Lu, mag, du) * (i + 1) * max(W.shape[1], 1)
        sl_l = affine_slack(Ll, mag, dl) * (i + 1) * max(W.shape[1], 1)
        up = np.minimum(Lu @ c + du + np.abs(Lu) @ h + sl_u, ibp[i][1])
        lo = np.maximum(Ll @ c + dl - np.abs(Ll) @ h - sl_l, ibp[i][0])
        lo = np.minimum(lo, up)
        lines.append(tanh_lines(lo, up))
    # the output z = tanh(a_L) with slopes >= 0: z >= s_l (Ll x + dl) + c_l, z <= s_u (Lu x + du) + c_u
    s_l, c_l, s_u, c_u = lines[-1]
    Al, bl = s_l[:, None] * Ll, s_l * dl + c_l - s_l * sl_l
    Au, bu = s_u[:, None] * Lu, s_u * du + c_u + s_u * sl_u
    return linear_bounds_form(Al, bl, Au, bu, c, h)


def linear_bounds_form(Al, bl, Au, bu, c, h) -> AffineBound:
    """`AffineBound` from linear bounds ``Al x + bl <= f(x) <= Au x + bu`` over the box ``c +- h``.

    Per output the slope ``a`` of the form is the lower, the upper or the mean slope, whichever
    gives the narrowest box hull; ``f(x) - a x`` then lies in ``[min (Al - a) x + bl, max (Au - a) x + bu]``.
    """
    n = c.size
    best = None
    for A in (Al, Au, (Al + Au) / 2):
        d_lo = (Al - A) @ c + bl - np.abs(Al - A) @ h
        d_hi = (Au - A) @ c + bu + np.abs(Au - A) @ h
        mag = np.abs(A) @ (np.abs(c) + h) + np.abs(bl) + np.abs(bu)
        slack = 4.0 * (n + 2) * 2.0**-53 * (mag + np.abs(Al) @ (np.abs(c) + h) + np.abs(Au) @ (np.abs(c) + h))
        d_lo, d_hi = d_lo - slack, d_hi + slack
        width = np.abs(A) @ h + (d_hi - d_lo) / 2
        cand = (width, A, d_lo, d_hi)
        if best is None:
            best = cand
        else:
            take = cand[0] < best[0]
            best = (np.where(take, cand[0], best[0]), np.where(take[:, None], A, best[1]),
                    np.where(take, d_lo, best[2]), np.where(take, d_hi, best[3]))
    width, A, d_lo, d_hi = best
    return AffineBound(A @ c + (d_lo + d_hi) / 2, A * h[None, :], np.diag((d_hi - d_lo) / 2))
