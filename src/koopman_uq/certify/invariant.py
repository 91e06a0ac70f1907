"""Outer approximation of the minimal robust positively invariant (mRPI) set (SPEC §2.2).

For the error dynamics ``e+ = Phi e + w``, ``w in W = {|w| <= d}`` (a symmetric box, ``D = diag(d)``),
Rakovic, Kerrigan, Kouramas and Mayne (2005) show: if ``Phi^s W ⊆ alpha W`` with ``alpha in [0, 1)``,
then ``R(alpha, s) = (1 - alpha)^-1 R_s``, ``R_s = (+)_{i<s} Phi^i W``, is an RPI outer approximation
of the mRPI set ``R_inf``. For a box, the smallest such alpha is ``alpha(s) = ||D^-1 Phi^s D||_inf``
(row sums of ``|Phi^s|`` weighted by d). alpha(s) is not monotone in s, so s is chosen by their
epsilon-criterion (Algorithm 1 of the paper): the smallest ``s >= 1`` with

    alpha(s) / (1 - alpha(s)) * M(s) <= eps,   M(s) = ||box hull of R_s||_inf = max_j (sum_{i<s} |Phi^i| d)_j,

which guarantees ``R(alpha, s) ⊆ R_inf (+) {||e||_inf <= eps}``. If no s up to ``s_max`` meets it
but some alpha(s) < 1 was found, the set still exists (it is RPI and contains R_inf, just not
eps-close); then the s minimising the box-hull size ``M(s) / (1 - alpha(s))`` is used and the
result says so. If Phi is not Schur stable, alpha(s) >= rho(Phi)^s >= 1 for every s and no set exists.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from koopman_uq.exceptions import ConfigError, DataError, DimensionError, UnstableModelError
from koopman_uq.linalg import spectral_radius
from koopman_uq.sets import Box, PowerSumZonotope

EXISTS = "exists"
EXISTS_EPS_NOT_MET = "exists_eps_not_met"
NOT_SCHUR_STABLE = "not_schur_stable"
NO_ALPHA_BELOW_ONE = "no_alpha_below_one"


@dataclass(frozen=True)
class InvariantSet:
    """Result of `outer_mrpi`; ``exists`` is False (with ``status`` and ``message``) when no set exists.

    alphas : (s_checked,) alpha(s) for s = 1..s_checked.
    half_widths : (N,) box hull of R(alpha, s), or None.
    norm2_upper / norm2_lower : bounds on ``max ||e||_2`` over R(alpha, s) (None if no set).
    """

    exists: bool
    status: str
    message: str
    spectral_radius: float
    s: int | None
    alpha: float | None
    eps: float
    eps_met: bool
    best_s: int
    best_alpha: float
    s_max: int
    alphas: np.ndarray
    Phi: np.ndarray = field(repr=False)
    W_half_widths: np.ndarray = field(repr=False)
    half_widths: np.ndarray | None = field(default=None, repr=False)
    norm2_upper: float | None = None
    norm2_lower: float | None = None
    time_s: float = 0.0

    def zonotope(self) -> PowerSumZonotope:
        """R(alpha, s) as a streamed zonotope (raises UnstableModelError if it does not exist)."""
        if not self.exists:
            raise UnstableModelError(self.message)
        return PowerSumZonotope(self.Phi, Box(np.zeros_like(self.W_half_widths), self.W_half_widths),
                                self.s, scale=1.0 / (1.0 - self.alpha))

    def to_dict(self) -> dict:
        return {"exists": self.exists, "status": self.status, "message": self.message,
                "spectral_radius": self.spectral_radius, "s": self.s, "alpha": self.alpha,
                "eps": self.eps, "eps_met": self.eps_met, "best_s": self.best_s,
                "best_alpha": self.best_alpha, "s_max": self.s_max, "s_checked": int(self.alphas.size),
                "norm2_upper": self.norm2_upper, "norm2_lower": self.norm2_lower,
                "box_hull_inf": None if self.half_widths is None else float(self.half_widths.max()),
                "time_s": self.time_s}

    def arrays(self) -> dict[str, np.ndarray]:
        out = {"alphas": self.alphas}
        if self.half_widths is not None:
            out["half_widths"] = self.half_widths
        return out

    @classmethod
    def from_state(cls, meta: dict, arrays: dict, Phi: np.ndarray, W_half_widths: np.ndarray) -> InvariantSet:
        return cls(exists=meta["exists"], status=meta["status"], message=meta["message"],
                   spectral_radius=meta["spectral_radius"], s=meta["s"], alpha=meta["alpha"],
                   eps=meta["eps"], eps_met=meta["eps_met"], best_s=meta["best_s"],
                   best_alpha=meta["best_alpha"], s_max=meta["s_max"],
                   alphas=np.asarray(arrays["alphas"], dtype=float), Phi=Phi, W_half_widths=W_half_widths,
                   half_widths=arrays.get("half_widths"), norm2_upper=meta["norm2_upper"],
                   norm2_lower=meta["norm2_lower"], time_s=meta.get("time_s", 0.0))


def check_square(A, name: str = "Phi") -> np.ndarray:
    """A finite square float matrix, or a named DimensionError/DataError."""
    A = np.asarray(A, dtype=float)
    if A.ndim != 2 or A.shape[0] != A.shape[1] or A.shape[0] == 0:
        raise DimensionError(f"{name} must be a non-empty square matrix (N, N), got shape {A.shape}")
    if not np.all(np.isfinite(A)):
        raise DataError(f"{name} contains NaN or Inf; refit the model (its least-squares solve failed)")
    return A


def check_half_widths(d, N: int) -> np.ndarray:
    d = np.asarray(d, dtype=float)
    if d.ndim == 0:
        d = np.full(N, float(d))
    if d.shape != (N,):
        raise DimensionError(f"half_widths must be a scalar or have shape ({N},), got {d.shape}")
    if not np.all(np.isfinite(d)) or np.any(d < 0):
        raise DataError("half_widths must be finite and >= 0 (they are the residual box's half-widths)")
    return d


def stability_text(rho: float) -> str:
    """'Schur stable (spectral radius ...)', flagging radii within 1e-6 of 1 as marginal."""
    if rho >= 1:
        return f"not Schur stable (spectral radius {rho:.12g} >= 1)"
    if 1 - rho < 1e-6:
        return f"Schur stable only marginally (spectral radius {rho:.12g}, 1 - rho = {1 - rho:.2g})"
    return f"Schur stable (spectral radius {rho:.6g})"


def alpha_of(P: np.ndarray, d: np.ndarray) -> float:
    """``||D^-1 P D||_inf``: the least alpha with ``P W ⊆ alpha W`` for the box W = {|w| <= d}.

    Coordinates with ``d_j = 0`` need row j of ``|P| d`` to vanish (else alpha = inf).
    """
    rows = np.abs(P) @ d
    pos = d > 0
    a = float(np.max(rows[pos] / d[pos])) if np.any(pos) else 0.0
    if np.any(rows[~pos] > 0):
        return float("inf")
    return a


def outer_mrpi(A, half_widths, eps: float | None = None, s_max: int = 1000, throw: bool = True,
               rel_eps: float = 1e-2) -> InvariantSet:
    """Outer approximation R(alpha, s) of the mRPI set of ``e+ = A e + w``, ``|w| <= half_widths``.

    Parameters
    ----------
    A : (N, N) the lifted state matrix Phi.
    half_widths : (N,) or scalar, the residual box W (e.g. ``ResidualSet.half_widths``).
    eps : absolute tolerance (latent inf-norm) of the epsilon-criterion; default
        ``rel_eps * max(half_widths)``.
    s_max : the largest s tried.
    throw : raise UnstableModelError when no set exists (its ``result`` attribute holds the
        InvariantSet); with ``throw=False`` return the result with ``exists=False``.
    """
    t0 = time.perf_counter()
    A = check_square(A, "Phi")
    N = A.shape[0]
    d = check_half_widths(half_widths, N)
    if int(s_max) != s_max or s_max < 1:
        raise ConfigError(f"s_max must be a positive integer, got {s_max!r}")
    s_max = int(s_max)
    if eps is None:
        eps = rel_eps * float(d.max()) if d.max() > 0 else rel_eps
    if not (np.isfinite(eps) and eps > 0):
        raise ConfigError(f"eps must be a positive number, got {eps!r}")
    rho = spectral_radius(A)
    alphas = []
    box = np.zeros(N)  # sum_{i<s} |Phi^i| d
    P = np.eye(N)  # Phi^s
    chosen = None
    best = (np.inf, None, np.inf)  # (box size M/(1-alpha), s, alpha)
    best_alpha, best_alpha_s = np.inf, 1
    for s in range(1, s_max + 1):
        box = box + np.abs(P) @ d
        P = A @ P
        if not np.all(np.isfinite(P)):
            break  # the powers overflow: Phi is far from stable
        a = alpha_of(P, d)
        alphas.append(a)
        if a < best_alpha:
            best_alpha, best_alpha_s = a, s
        if a < 1:
            M = float(box.max())
            if M / (1 - a) < best[0]:
                best = (M / (1 - a), s, a)
            if a * M <= eps * (1 - a):  # alpha/(1-alpha) M(s) <= eps, without dividing
                chosen = (s, a)
                break
        if rho >= 1 and s >= 50 and best_alpha >= 1:
            break  # alpha(s) >= rho^s >= 1 for all s: no point in going on
    alphas = np.asarray(alphas)
    if chosen is None and best[1] is not None:
        chosen = (best[1], best[2])
        status = EXISTS_EPS_NOT_MET
    elif chosen is not None:
        status = EXISTS
    else:
        status = NOT_SCHUR_STABLE if rho >= 1 else NO_ALPHA_BELOW_ONE
    base = dict(spectral_radius=rho, eps=float(eps), best_s=int(best_alpha_s), best_alpha=float(best_alpha),
                s_max=s_max, alphas=alphas, Phi=A, W_half_widths=d)
    if chosen is None:
        if status == NOT_SCHUR_STABLE:
            msg = (f"no invariant set: Phi is not Schur stable (spectral radius {rho:.12g} >= 1), so "
                   f"alpha(s) >= rho^s >= 1 for every s (best alpha {best_alpha:.6g} at s={best_alpha_s}); "
                   "use the finite-horizon tube R_k, which needs no stability")
        else:
            msg = (f"no invariant set found: Phi is {stability_text(rho)} but no "
                   f"alpha(s) < 1 for s <= {s_max} (best alpha {best_alpha:.6g} at s={best_alpha_s}); "
                   "increase s_max or use the finite-horizon tube R_k")
        result = InvariantSet(exists=False, status=status, message=msg, s=None, alpha=None, eps_met=False,
                              time_s=time.perf_counter() - t0, **base)
        if throw:
            err = UnstableModelError(msg)
            err.result = result
            raise err
        return result
    s, a = chosen
    Z = PowerSumZonotope(A, Box(np.zeros(N), d), s, scale=1.0 / (1.0 - a))
    hull = Z.box_hull().half_widths
    eps_met = status == EXISTS
    msg = (f"R(alpha, s) exists: s={s}, alpha={a:.6g}, spectral radius {rho:.12g}; "
           + ("epsilon-criterion met" if eps_met else
              f"epsilon-criterion (eps={eps:.3g}) not met for s <= {s_max}: the set is a valid RPI outer "
              "approximation chosen by least box-hull size, but not eps-close to the mRPI set"))
    return InvariantSet(exists=True, status=status, message=msg, s=int(s), alpha=float(a), eps_met=eps_met,
                        half_widths=hull, norm2_upper=Z.norm2_upper(), norm2_lower=Z.norm2_lower(),
                        time_s=time.perf_counter() - t0, **base)
