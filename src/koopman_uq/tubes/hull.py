"""The residual-hull tube: exact support functions of the reachable Koopman error set.

Assumption (stated in every `TubeRadius`): every true one-step lifted residual
``w_k = lift(x_{k+1}) - A lift(x_k) - B u_k`` lies in the convex hull of the residuals observed on the
TRAINING pairs (all of them: subsampling would void it), and the true state's reconstruction error
``||x - decode(lift(x))||_2`` is at most ``r_max``, its maximum over the training states.

Under it the error ``e_k = lift(x_k) - z_hat_k`` lies in ``R_k = sum_{i<k} Phi^i conv(W)`` and for any
vector g, ``max_{e in R_k} g^T e = sum_{i<k} max_j (Phi^{iT} g)^T w_j`` exactly. One pass of the
directions ``g_i = Phi^T g_{i-1}`` over the residual matrix (blocked BLAS products) gives the support
of R_k in every direction needed:

- linear decoder ``x = C z + c`` (EDMD): the directions ``C^T d`` for unit d in state space; the
  support of ``C R_k`` in K directions bounds ``||C e||_2`` soundly (`_common.norm_bound_from_support`).
- nonlinear decoder: the rows of the first layer's weight W0: the exact interval of every first-layer
  pre-activation ``W0 e`` over R_k; then interval arithmetic through the remaining layers around
  ``z_hat``, and the exact support of the last (affine) layer over that box; compared with the
  certified Lipschitz bound ``L ||W0^+||_2 ||W0 e||_2``, with the decoder's output range, and with
  H4's `decoder_bounds.deviation_bound` over the same pre-activation box (zonotope relaxation of
  tanh). The tightest wins (each is sound on its own).

From a box of true initial states (``x0_set``) the error starts in the lifted initial error set
E_0 (`bounds.lifting`: zonotopes containing ``lift(x) - lift(x0)`` over the box) and lies in
``Phi^k E_0 (+) R_k``; the support of ``Phi^k E_0`` in the same directions (exact for each zonotope,
the least over them) is added to the tables before the decoder bounds, which are unchanged
(``x_k - x_hat_k = (x_k - dec(lift(x_k))) + (dec(lift(x_k)) - dec(z_hat_k))``, z_hat from the measured x0).

The radius is ``r_max`` plus that bound. Both tables are precomputed up to ``max_steps`` at fit time
(they do not depend on the prediction for a linear decoder); beyond ``max_steps`` the radius is
infinite (linear decoder) or ``r_max`` + the decoder's output range (tanh decoder).
"""

from __future__ import annotations

import logging
import time

import numpy as np

from koopman_uq.bounds.setd import reconstruction_error
from koopman_uq.exceptions import ConfigError, DimensionError, NotFittedError
from koopman_uq.models.base import _ACTIVATIONS, DecoderNetwork
from koopman_uq.tubes._common import (
    AssumptionCheck,
    directions,
    initial_error_set,
    initial_set_assumption,
    initial_set_support,
    max_products,
    norm_bound_from_support,
)
from koopman_uq.tubes.base import SOUND, AbstractTubeMethod, TubeRadius
from koopman_uq.tubes.support import cluster_points, support_max_min

logger = logging.getLogger(__name__)

ASSUMPTION = ("every true one-step lifted residual lies in the convex hull of the training residuals, "
              "and the true state's reconstruction error is at most r_max (its maximum on the "
              "training states)")


def hull_support_table(Phi: np.ndarray, G0: np.ndarray, W: np.ndarray, n_steps: int, *,
                       block: int = 64, fast: bool = True, want_min: bool = False, prune: bool = True):
    """Exact support of ``R_k = sum_{i<k} Phi^i conv(W)`` in the directions ``G0 (q, N)``.

    Returns ``hi (n_steps+1, q)`` with ``hi[k, r] = max_{e in R_k} G0[r] @ e`` (and ``lo``, the min,
    if ``want_min``; else None). ``hi[0] = 0`` (e_0 = 0). With ``prune`` the maxima come from the
    branch and bound of `tubes.support` (float64, rounded outward: an upper bound within ~1e-15
    relative, 10-20x faster on a model's residuals); else by enumerating every residual, with ``fast``
    in float32 rounded outward (see `max_products`: within ~1e-6 relative) or in plain float64.
    """
    Phi = np.asarray(Phi, dtype=float)
    G = np.asarray(G0, dtype=float)
    q, N = G.shape
    if Phi.shape != (N, N) or W.ndim != 2 or W.shape[1] != N:
        raise DimensionError(f"Phi {Phi.shape}, directions {G.shape} and residuals {W.shape} do not match")
    hi = np.zeros((n_steps + 1, q))
    lo = np.zeros((n_steps + 1, q)) if want_min else None
    clusters = cluster_points(W) if prune else None
    active = None
    i = 0
    while i < n_steps:
        b = min(block, n_steps - i)
        rows = np.empty((b, q, N))
        for s in range(b):  # g_{i+s} = g_{i+s-1} Phi (rows are directions)
            rows[s] = G
            with np.errstate(over="ignore", invalid="ignore"):
                G = G @ Phi
        rows = rows.reshape(b * q, N)
        if clusters is None:
            mx, mn = max_products(rows, W, fast=fast, want_min=want_min)
        else:
            mx, mn, active = support_max_min(clusters, rows, want_min=want_min, active=active)
            bad = ~np.all(np.isfinite(rows), axis=1)  # overflowed powers of Phi: as the enumeration does
            if bad.any():
                bmx, bmn = max_products(rows[bad], W, fast=fast, want_min=want_min)
                mx[bad] = bmx
                if want_min:
                    mn[bad] = bmn
        hi[i + 1:i + b + 1] = mx.reshape(b, q)
        if want_min:
            lo[i + 1:i + b + 1] = mn.reshape(b, q)
        i += b
    np.cumsum(hi, axis=0, out=hi)
    if want_min:
        np.cumsum(lo, axis=0, out=lo)
    return hi, lo


def interval_through_decoder(dec: DecoderNetwork, a_hat: np.ndarray, a_lo: np.ndarray, a_hi: np.ndarray,
                             out_dirs: np.ndarray) -> np.ndarray:
    """Support of ``dec(z) - dec(z_hat)`` in ``out_dirs (K, n)`` given first-layer pre-activations.

    ``a_hat (T, n1)`` are the pre-activations at ``z_hat``; the true ones lie in ``[a_lo, a_hi]``.
    Interval arithmetic through the hidden layers (activations are monotone), then the exact support
    of the last affine layer over the box of hidden differences. Returns ``(T, K)``.
    """
    act = _ACTIVATIONS[dec.activation]
    s_hat, s_lo, s_hi = act(a_hat), act(a_lo), act(a_hi)
    for Wl, bl in zip(dec.weights[1:-1], dec.biases[1:-1], strict=True):
        c, r = (s_lo + s_hi) / 2, (s_hi - s_lo) / 2
        pre_hat = s_hat @ Wl.T + bl
        pre_c = c @ Wl.T + bl
        pre_r = r @ np.abs(Wl).T
        s_hat, s_lo, s_hi = act(pre_hat), act(pre_c - pre_r), act(pre_c + pre_r)
    dl, du = s_lo - s_hat, s_hi - s_hat  # (T, n_last)
    cdir = out_dirs @ dec.weights[-1]  # (K, n_last)
    # max over delta in [dl, du] of c^T delta = sum_j max(c_j dl_j, c_j du_j); 0 * inf counts 0.
    with np.errstate(invalid="ignore"):
        terms = np.maximum(dl[:, None, :] * cdir[None], du[:, None, :] * cdir[None])
    return np.where(cdir[None] == 0, 0.0, terms).sum(axis=-1)


class HullTube(AbstractTubeMethod):
    """Residual-hull tube with exact support functions (sound under `ASSUMPTION`).

    Parameters
    ----------
    max_steps : int
        Horizon of the precomputed tables (steps).
    n_directions : int
        Directions on the circle for 2-D states (the 2-norm factor is ``1/cos(pi/K)``); other state
        dimensions use the coordinate box.
    fast : bool
        Without ``prune``: float32 products with outward rounding (4x faster, sound) instead of float64.
    prune : bool
        Branch and bound over groups of residuals (`tubes.support`; the same maxima, 10-20x faster on
        a model's residuals) instead of enumerating every residual in every direction.
    r_max : float or None
        The reconstruction error on the training states when the caller has it (`certify` does);
        None: computed here.
    lipschitz : float or None
        The decoder's certified Lipschitz constant when the caller has it (`certify` does); None:
        H4's LipSDP here.
    lipschitz_solver : str
        Passed to `lipschitz_certificate` for the Lipschitz alternative of a nonlinear decoder.
    block : int
        Steps per BLAS product.
    """

    name = "hull"
    guarantee = SOUND

    def __init__(self, max_steps: int = 1000, n_directions: int = 16, fast: bool = True,
                 lipschitz_solver: str = "auto", block: int = 64, prune: bool = True,
                 r_max: float | None = None, lipschitz: float | None = None):
        self.max_steps = max_steps
        self.n_directions = n_directions
        self.fast = fast
        self.lipschitz_solver = lipschitz_solver
        self.block = block
        self.prune = prune
        self.r_max = r_max
        self.lipschitz = lipschitz

    # --- fitting -----------------------------------------------------------------------------------

    def fit(self, model, train, calibration=None):
        """Compute the support tables from ALL training residuals. ``calibration`` is unused."""
        if int(self.max_steps) < 1:
            raise ConfigError(f"max_steps must be >= 1, got {self.max_steps}")
        t0 = time.perf_counter()
        model.check_fitted()
        W = model.residuals(train)
        dec = model.decoder_network()
        n = model.n_states_
        self.n_states_ = n
        self.linear_ = dec.n_hidden_layers == 0
        self.r_max_ = float(self.r_max) if self.r_max is not None else reconstruction_error(model, train)
        self.n_residuals_ = int(W.shape[0])
        self.out_dirs_, _ = directions(n, self.n_directions)
        Phi = model.A_
        if self.linear_:
            G0 = self.out_dirs_ @ dec.weights[0]  # d^T C e
            self.hi_, _ = hull_support_table(Phi, G0, W, int(self.max_steps), block=self.block,
                                             fast=self.fast, prune=bool(self.prune))
            self.lo_ = None
            self.lipschitz_ = float(np.linalg.norm(dec.weights[0], 2))
            self.w0_pinv_norm_ = float("nan")
        else:
            W0 = dec.weights[0]
            self.hi_, self.lo_ = hull_support_table(Phi, W0, W, int(self.max_steps), block=self.block,
                                                    fast=self.fast, want_min=True, prune=bool(self.prune))
            self.lipschitz_ = _lipschitz(dec, self.lipschitz_solver, self.lipschitz)
            sv = np.linalg.svd(W0, compute_uv=False)
            full_rank = W0.shape[0] >= W0.shape[1] and sv[-1] > 1e-12 * sv[0]
            # ||e||_2 <= ||W0^+||_2 ||W0 e||_2 needs W0 of full column rank; else no Lipschitz path.
            self.w0_pinv_norm_ = float(1.0 / sv[-1]) if full_rank else float("inf")
        # A necessary check of the hull assumption: the residual must satisfy every stored
        # support inequality of conv(W) (first-step directions and the coordinate box).
        Gc = np.concatenate([G0 if self.linear_ else dec.weights[0], np.eye(W.shape[1])])
        self.check_dirs_ = Gc
        self.check_hi_, self.check_lo_ = max_products(Gc, W, fast=False, want_min=True)
        self.fit_time_s_ = time.perf_counter() - t0
        logger.info("hull tube: %d residuals, %d steps, %.2f s", W.shape[0], self.max_steps,
                    self.fit_time_s_)
        return self

    def _check(self):
        if not hasattr(self, "hi_"):
            raise NotFittedError("this HullTube is not fitted yet; call fit(model, train) first")

    # --- radius --------------------------------------------------------------------------------------

    def radius(self, model, x0, u, rollout, x0_set=None) -> TubeRadius:
        """Sound radius along ``rollout`` (``(T+1,)``); needs ``rollout.z`` for nonlinear decoders.

        With ``x0_set`` (a Box of true initial states) the error set is ``Phi^k E_0 (+) R_k``: the
        exact support of ``Phi^k E_0`` in the same directions is added to the tables.
        """
        self._check()
        T = int(np.asarray(u).shape[-2])
        n_tab = min(T, self.hi_.shape[0] - 1)
        E0 = initial_error_set(model, x0, x0_set)
        assumption = ASSUMPTION if E0 is None else ASSUMPTION + "; " + initial_set_assumption(E0)
        hi_tab = self.hi_[:n_tab + 1]
        lo_tab = None if self.lo_ is None else self.lo_[:n_tab + 1]
        if E0 is not None:
            dec = model.decoder_network()
            G0 = self.out_dirs_ @ dec.weights[0] if self.linear_ else dec.weights[0]
            e_hi, e_lo = initial_set_support(E0, np.asarray(model.A_, dtype=float), G0, n_tab)
            hi_tab = hi_tab + e_hi
            lo_tab = None if lo_tab is None else lo_tab + e_lo
        warnings: list[str] = []
        if T > n_tab:
            warnings.append(f"tables stop at {n_tab} steps (max_steps); beyond, the bound is the "
                            "decoder's output range or infinite")
        radius = np.full(T + 1, np.inf)
        lower = np.full(T + 1, np.nan)
        if self.linear_:
            h = hi_tab
            radius[:n_tab + 1] = self.r_max_ + norm_bound_from_support(h, self.n_states_)
            lower[:n_tab + 1] = np.maximum(h.max(axis=1), 0.0)
        else:
            dec = model.decoder_network()
            z = np.asarray(rollout.z)
            if z.ndim != 2 or z.shape[0] != T + 1:
                raise DimensionError(f"rollout.z must be (T+1, N) = ({T + 1}, N), got {z.shape}")
            a_hat = z @ dec.weights[0].T + dec.biases[0]
            k = np.arange(T + 1)
            kt = np.minimum(k, n_tab)
            a_lo = a_hat + lo_tab[kt]
            a_hi = a_hat + hi_tab[kt]
            local = norm_bound_from_support(
                interval_through_decoder(dec, a_hat, a_lo, a_hi, self.out_dirs_), self.n_states_)
            big = np.full_like(a_hat, np.inf)
            rng_bound = norm_bound_from_support(
                interval_through_decoder(dec, a_hat, -big, big, self.out_dirs_), self.n_states_)
            pre = np.sqrt(np.sum(np.maximum(np.abs(lo_tab[kt]), np.abs(hi_tab[kt])) ** 2, axis=1))
            lip = self.lipschitz_ * self.w0_pinv_norm_ * pre
            local[k > n_tab] = np.inf
            lip[k > n_tab] = np.inf
            bound = np.minimum(np.minimum(local, lip), rng_bound)
            h4 = _h4_bound(dec, z[:n_tab + 1], lo_tab, hi_tab, self.lipschitz_)
            if h4 is not None:  # H4's zonotope/linear relaxations: sound too, often tighter
                bound[:n_tab + 1] = np.minimum(bound[:n_tab + 1], h4)
            radius = self.r_max_ + bound
            sat = np.flatnonzero((bound >= 0.99 * rng_bound) & (k > 0))
            if sat.size:
                warnings.append(f"saturates at the decoder's output range from step {sat[0]} "
                                f"(t = {sat[0] * model.dt_:.3g} s): the bound there is the size of "
                                "the decoder's range, not of the error")
        return TubeRadius(radius=radius, method=self.name, guarantee=SOUND, assumption=assumption,
                          lower=lower if self.linear_ else None, warnings=tuple(warnings))

    # --- assumption check ---------------------------------------------------------------------------

    def check_assumption(self, model, x_true: np.ndarray, u: np.ndarray) -> AssumptionCheck:
        """Necessary check on an observed trajectory ``x_true (T+1, n)``, ``u (T, m)``.

        Every true lifted residual must satisfy the stored support inequalities of the training
        hull (first-step directions and the coordinate box). Passing does not prove hull membership
        (an LP per residual in dimension N would); failing disproves it.
        """
        self._check()
        z = model.lift(np.asarray(x_true, dtype=float))
        w = z[1:] - z[:-1] @ model.A_.T - np.asarray(u, dtype=float) @ model.B_.T
        p = w @ self.check_dirs_.T
        tol = 1e-9 * (1 + np.abs(self.check_hi_) + np.abs(self.check_lo_))
        bad = np.any((p > self.check_hi_ + tol) | (p < self.check_lo_ - tol), axis=1)
        first = int(np.flatnonzero(bad)[0]) if bad.any() else None
        return AssumptionCheck(self.name, int(w.shape[0]), int(bad.sum()), first, 0, False,
                               "residual within the training hull's support in the first-step "
                               "directions and the coordinate box (necessary condition)")

    # --- serialisation --------------------------------------------------------------------------------

    def state(self):
        self._check()
        meta = {"name": self.name, "max_steps": int(self.max_steps), "n_directions": int(self.n_directions),
                "fast": bool(self.fast), "lipschitz_solver": self.lipschitz_solver, "block": int(self.block),
                "prune": bool(self.prune),
                "n_states": int(self.n_states_), "linear": bool(self.linear_), "r_max": self.r_max_,
                "n_residuals": self.n_residuals_, "lipschitz": self.lipschitz_,
                "w0_pinv_norm": self.w0_pinv_norm_, "fit_time_s": self.fit_time_s_,
                "assumption": ASSUMPTION}
        arrays = {"hi": self.hi_, "out_dirs": self.out_dirs_, "check_dirs": self.check_dirs_,
                  "check_hi": self.check_hi_, "check_lo": self.check_lo_}
        if self.lo_ is not None:
            arrays["lo"] = self.lo_
        return meta, arrays

    @classmethod
    def from_state(cls, meta, arrays):
        obj = cls(max_steps=meta["max_steps"], n_directions=meta["n_directions"], fast=meta["fast"],
                  lipschitz_solver=meta["lipschitz_solver"], block=meta["block"],
                  prune=bool(meta.get("prune", False)))
        obj.n_states_ = int(meta["n_states"])
        obj.linear_ = bool(meta["linear"])
        obj.r_max_ = float(meta["r_max"])
        obj.n_residuals_ = int(meta["n_residuals"])
        obj.lipschitz_ = float(meta["lipschitz"])
        obj.w0_pinv_norm_ = float(meta["w0_pinv_norm"])
        obj.fit_time_s_ = float(meta["fit_time_s"])
        obj.hi_ = np.asarray(arrays["hi"], dtype=float)
        obj.lo_ = np.asarray(arrays["lo"], dtype=float) if "lo" in arrays else None
        obj.out_dirs_ = np.asarray(arrays["out_dirs"], dtype=float)
        obj.check_dirs_ = np.asarray(arrays["check_dirs"], dtype=float)
        obj.check_hi_ = np.asarray(arrays["check_hi"], dtype=float)
        obj.check_lo_ = np.asarray(arrays["check_lo"], dtype=float)
        return obj


def _h4_bound(dec: DecoderNetwork, z_hat: np.ndarray, lo: np.ndarray, hi: np.ndarray, lipschitz: float):
    """H4's `decoder_bounds.deviation_bound` over the exact pre-activation box (None if unavailable)."""
    try:
        from koopman_uq.bounds.decoder import PreactivationBox, deviation_bound
    except ImportError:
        return None
    try:
        res = deviation_bound(dec, z_hat, PreactivationBox(lower=lo, upper=hi), lipschitz=lipschitz,
                              n_directions=64)
    except Exception as exc:  # noqa: BLE001 - an optional tightening must not break the tube
        logger.warning("decoder_bounds failed (%s); using the interval bound", exc)
        return None
    return np.asarray(res.norm, dtype=float)


def _lipschitz(dec: DecoderNetwork, solver: str, certified: float | None = None) -> float:
    """Certified Lipschitz constant of the decoder (H4's LipSDP, or ``certified``: its value computed
    by the caller), else the product of spectral norms times the activation's slope bound (always
    sound); the lesser of the two."""
    trivial = float(np.prod([np.linalg.norm(W, 2) for W in dec.weights]) *
                    max(abs(dec.slope[1]), abs(dec.slope[0])) ** dec.n_hidden_layers)
    if certified is not None:
        return float(min(float(certified), trivial))
    try:
        from koopman_uq.bounds.lipschitz import lipschitz_certificate
    except ImportError:
        return trivial
    try:
        cert = lipschitz_certificate(dec, solver=solver)
    except Exception as exc:  # an uncertified SDP must not break the tube: fall back, say so
        logger.warning("LipSDP failed (%s); using the trivial Lipschitz bound %.4g", exc, trivial)
        return trivial
    return float(min(cert.value, trivial)) if cert.certified else trivial
