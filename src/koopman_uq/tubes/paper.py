"""The paper's uncertainty sets as tube methods: "paper-box" and "paper-mrpi" (SPEC §2.1-2.5).

paper-box  (sound under its assumption): ``radius_k = r_max + L * U_k`` with ``U_k`` a sound upper
           bound on ``max ||e||_2`` over the finite-horizon tube ``R_k`` of the residual box W.
           From a box of initial states (``x0_set``), ``e_k in Phi^k E_0 (+) R_k`` with E_0 the
           lifted initial error set (`bounds.lifting`), so ``U_k`` gains ``max ||Phi^k E_0||_2``.
paper-mrpi (the paper's own set, an estimate): ``radius_k = L * U`` with ``U`` an upper bound on
           ``max ||e||_2`` over the invariant outer approximation ``R(alpha, s)``, the same for
           every k and without ``r_max``. It omits the reconstruction error, so it is not a bound on
           ``||x_k - x_hat_k||`` (it already fails at k = 0 whenever ``r_max > 0``); it exists only
           if ``R(alpha, s)`` does.
"""

from __future__ import annotations

import logging
import time

import numpy as np

from koopman_uq.bounds.setd import decoder_lipschitz, reconstruction_error, set_d_radius
from koopman_uq.certify.finite_horizon import finite_horizon_box
from koopman_uq.certify.invariant import InvariantSet, outer_mrpi
from koopman_uq.certify.residuals import ResidualSet, residual_set
from koopman_uq.exceptions import ConfigError, NotFittedError, UnstableModelError
from koopman_uq.tubes._common import initial_error_set, initial_set_assumption, initial_set_norms
from koopman_uq.tubes.base import ESTIMATE, SOUND, AbstractTubeMethod, TubeRadius

logger = logging.getLogger(__name__)


class _PaperTube(AbstractTubeMethod):
    """Shared fitting: residual box W, Lipschitz constant L, reconstruction error r_max."""

    def _fit_common(self, model, train):
        model.check_fitted()
        if self.kind not in ("inf", "box"):
            raise ConfigError(f"kind must be 'inf' (the paper's) or 'box', got {self.kind!r}")
        W = self.residual_set if self.residual_set is not None else residual_set(model, train, kind=self.kind)
        if W.kind != self.kind:
            W = residual_set(model, train, kind=self.kind)
        self.residual_set_: ResidualSet = W
        if self.lipschitz is not None:
            self.lipschitz_ = float(self.lipschitz)
            self.lipschitz_method_ = "given"
        else:
            cert = decoder_lipschitz(model, solver=self.lipschitz_solver)
            self.lipschitz_ = float(cert.value)
            self.lipschitz_method_ = f"{cert.method} ({cert.status})"
        self.r_max_ = float(self.r_max) if self.r_max is not None else reconstruction_error(model, train)
        self.w_max_ = W.w_max
        self.spectral_radius_ = model.spectral_radius

    def _check(self):
        if not hasattr(self, "lipschitz_"):
            raise NotFittedError(f"this {type(self).__name__} is not fitted yet; call fit(model, train)")


class PaperBoxTube(_PaperTube):
    """The paper's box W with the finite-horizon tube R_k and the reconstruction term (sound).

    Parameters
    ----------
    kind : "inf" (the paper's ``||w||_inf <= w_max``) or "box" (per-coordinate half-widths).
    max_steps : steps precomputed at fit (longer predictions are computed on demand).
    lipschitz, r_max, residual_set : precomputed L, r_max, W (the certificate passes its own);
        computed from ``train`` when None.
    lipschitz_solver : for H4's `lipschitz_certificate` when ``lipschitz`` is None.
    """

    name = "paper-box"
    guarantee = SOUND

    def __init__(self, kind: str = "inf", max_steps: int = 1000, lipschitz: float | None = None,
                 r_max: float | None = None, residual_set: ResidualSet | None = None,
                 lipschitz_solver: str = "auto"):
        self.kind = kind
        self.max_steps = max_steps
        self.lipschitz = lipschitz
        self.r_max = r_max
        self.residual_set = residual_set
        self.lipschitz_solver = lipschitz_solver

    @property
    def assumption(self) -> str:
        self._check()
        return (f"(1) every lifted one-step residual along the trajectory lies in the {self.kind!r} box W "
                f"(w_max = {self.w_max_:.6g}, taken on the training split); (2) the reconstruction "
                f"error ||x - dec(enc(x))||_2 of every true state is <= r_max = {self.r_max_:.6g} "
                f"(max on the training split); (3) L = {self.lipschitz_:.6g} bounds the decoder's "
                "Lipschitz constant (certified). Floating-point rounding in the powers of Phi is not "
                "bounded.")

    def fit(self, model, train, calibration=None):
        """``calibration`` is unused."""
        t0 = time.perf_counter()
        if int(self.max_steps) != self.max_steps or self.max_steps < 1:
            raise ConfigError(f"max_steps must be a positive integer, got {self.max_steps!r}")
        self._fit_common(model, train)
        self.Phi_ = np.array(model.A_, dtype=float)
        tube = finite_horizon_box(self.Phi_, self.residual_set_.half_widths, int(self.max_steps))
        self.norm2_upper_ = tube.norm2_upper
        self.norm2_lower_ = tube.norm2_lower
        self.fit_time_s_ = time.perf_counter() - t0
        return self

    def _norms(self, T: int) -> tuple[np.ndarray, np.ndarray]:
        if T + 1 > self.norm2_upper_.size:
            tube = finite_horizon_box(self.Phi_, self.residual_set_.half_widths, T)
            self.norm2_upper_, self.norm2_lower_ = tube.norm2_upper, tube.norm2_lower
        return self.norm2_upper_[:T + 1], self.norm2_lower_[:T + 1]

    def radius(self, model, x0, u, rollout, x0_set=None) -> TubeRadius:
        self._check()
        T = int(np.asarray(u).shape[-2])
        up, lo = self._norms(T)
        assumption = self.assumption
        E0 = initial_error_set(model, x0, x0_set)
        if E0 is not None:  # ||e|| <= max ||Phi^k E_0|| + max ||R_k|| (triangle inequality)
            up = up + initial_set_norms(E0, self.Phi_, T)
            assumption += "; " + initial_set_assumption(E0)
        radius = set_d_radius(self.lipschitz_, self.r_max_, up)
        # R_k lies in Phi^k E_0 (+) R_k when 0 is in E_0, i.e. when x0 is in the box
        keep_lower = x0_set is None or bool(x0_set.contains(np.asarray(x0, dtype=float).reshape(-1)))
        lower = set_d_radius(self.lipschitz_, self.r_max_, lo) if keep_lower else None
        warnings = []
        big = np.flatnonzero(radius > 1.0)
        if big.size:
            warnings.append(f"radius exceeds 1.0 from step {big[0]}: the box W contains far larger "
                            "residuals than the data, and Phi's powers do not contract")
        return TubeRadius(radius=radius, method=self.name, guarantee=SOUND, assumption=assumption,
                          lower=lower, warnings=tuple(warnings))

    def state(self):
        self._check()
        meta = {"name": self.name, "kind": self.kind, "max_steps": int(self.max_steps),
                "lipschitz": self.lipschitz_, "lipschitz_method": self.lipschitz_method_,
                "r_max": self.r_max_, "w_max": self.w_max_, "spectral_radius": self.spectral_radius_,
                "residual_set": self.residual_set_.to_dict(), "fit_time_s": self.fit_time_s_,
                "guarantee": SOUND, "assumption": self.assumption}
        arrays = {"Phi": self.Phi_, "norm2_upper": self.norm2_upper_, "norm2_lower": self.norm2_lower_}
        arrays.update({f"W_{k}": v for k, v in self.residual_set_.arrays().items()})
        return meta, arrays

    @classmethod
    def from_state(cls, meta, arrays):
        obj = cls(kind=meta["kind"], max_steps=meta["max_steps"])
        obj.residual_set_ = ResidualSet.from_state(
            meta["residual_set"], {k[2:]: v for k, v in arrays.items() if k.startswith("W_")})
        obj.lipschitz_ = float(meta["lipschitz"])
        obj.lipschitz_method_ = meta["lipschitz_method"]
        obj.r_max_ = float(meta["r_max"])
        obj.w_max_ = float(meta["w_max"])
        obj.spectral_radius_ = float(meta["spectral_radius"])
        obj.fit_time_s_ = float(meta["fit_time_s"])
        obj.Phi_ = np.asarray(arrays["Phi"], dtype=float)
        obj.norm2_upper_ = np.asarray(arrays["norm2_upper"], dtype=float)
        obj.norm2_lower_ = np.asarray(arrays["norm2_lower"], dtype=float)
        return obj


class PaperMRPITube(_PaperTube):
    """The paper's set D = L * R(alpha, s): constant radius, no reconstruction term (an estimate).

    ``fit`` raises UnstableModelError (with the spectral radius and best alpha) when R(alpha, s)
    does not exist. Parameters as `PaperBoxTube`, plus ``eps`` and ``s_max`` of `outer_mrpi`.
    """

    name = "paper-mrpi"
    guarantee = ESTIMATE

    def __init__(self, kind: str = "inf", eps: float | None = None, s_max: int = 1000,
                 lipschitz: float | None = None, r_max: float | None = None,
                 residual_set: ResidualSet | None = None, invariant: InvariantSet | None = None,
                 lipschitz_solver: str = "auto"):
        self.kind = kind
        self.eps = eps
        self.s_max = s_max
        self.lipschitz = lipschitz
        self.r_max = r_max
        self.residual_set = residual_set
        self.invariant = invariant
        self.lipschitz_solver = lipschitz_solver

    @property
    def assumption(self) -> str:
        self._check()
        return (f"the paper's set: every lifted residual lies in the {self.kind!r} box W "
                f"(w_max = {self.w_max_:.6g}, training split), e_k lies in R(alpha={self.alpha_:.4g}, "
                f"s={self.s_}), L = {self.lipschitz_:.6g}; the reconstruction error (r_max = "
                f"{self.r_max_:.6g} on the training split) is omitted, so this is NOT a bound on "
                "||x_k - x_hat_k||_2: an estimate, reported for comparison with the paper")

    def fit(self, model, train, calibration=None):
        t0 = time.perf_counter()
        self._fit_common(model, train)
        inv = self.invariant
        d = self.residual_set_.half_widths
        if inv is None or inv.W_half_widths.shape != d.shape or not np.array_equal(inv.W_half_widths, d):
            inv = outer_mrpi(model.A_, d, eps=self.eps, s_max=self.s_max,
                             throw=False)
        if not inv.exists:
            raise UnstableModelError(f"paper-mrpi does not exist for this model: {inv.message}")
        self.s_, self.alpha_ = int(inv.s), float(inv.alpha)
        self.eps_met_ = bool(inv.eps_met)
        self.latent_upper_ = float(inv.norm2_upper)
        self.latent_lower_ = float(inv.norm2_lower)
        self.fit_time_s_ = time.perf_counter() - t0
        return self

    def radius(self, model, x0, u, rollout, x0_set=None) -> TubeRadius:
        """With ``x0_set``: ``e_k in Phi^k E_0 (+) R(alpha, s)``, radius ``L (U + max ||Phi^k E_0||)``
        (still an estimate: no reconstruction term)."""
        self._check()
        T = int(np.asarray(u).shape[-2])
        radius = np.full(T + 1, self.lipschitz_ * self.latent_upper_)
        lower = np.full(T + 1, self.lipschitz_ * self.latent_lower_)
        assumption = self.assumption
        E0 = initial_error_set(model, x0, x0_set)
        if E0 is not None:
            Phi = np.asarray(model.A_, dtype=float)
            radius = radius + self.lipschitz_ * initial_set_norms(E0, Phi, T)
            assumption += "; " + initial_set_assumption(E0)
        warnings = ["the paper's mRPI-based set omits the reconstruction error r_max: not sound "
                    "(fails at k = 0 whenever the reconstruction is not exact)"]
        if not self.eps_met_:
            warnings.append("R(alpha, s) did not meet the epsilon-criterion (valid but not eps-close)")
        return TubeRadius(radius=radius, method=self.name, guarantee=ESTIMATE, assumption=assumption,
                          lower=lower, warnings=tuple(warnings))

    def state(self):
        self._check()
        meta = {"name": self.name, "kind": self.kind, "eps": self.eps, "s_max": int(self.s_max),
                "lipschitz": self.lipschitz_, "lipschitz_method": self.lipschitz_method_,
                "r_max": self.r_max_, "w_max": self.w_max_, "spectral_radius": self.spectral_radius_,
                "s": self.s_, "alpha": self.alpha_, "eps_met": self.eps_met_,
                "latent_norm2_upper": self.latent_upper_, "latent_norm2_lower": self.latent_lower_,
                "fit_time_s": self.fit_time_s_, "guarantee": ESTIMATE, "assumption": self.assumption}
        return meta, {}

    @classmethod
    def from_state(cls, meta, arrays):
        obj = cls(kind=meta["kind"], eps=meta["eps"], s_max=meta["s_max"])
        for attr, key in (("lipschitz_", "lipschitz"), ("r_max_", "r_max"), ("w_max_", "w_max"),
                          ("spectral_radius_", "spectral_radius"), ("alpha_", "alpha"),
                          ("latent_upper_", "latent_norm2_upper"), ("latent_lower_", "latent_norm2_lower"),
                          ("fit_time_s_", "fit_time_s")):
            setattr(obj, attr, float(meta[key]))
        obj.s_ = int(meta["s"])
        obj.eps_met_ = bool(meta["eps_met"])
        obj.lipschitz_method_ = meta["lipschitz_method"]
        return obj
