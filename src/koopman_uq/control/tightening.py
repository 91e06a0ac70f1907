"""Constraint tightening from a tube of the model's certificate (any method, sound or calibrated).

A tube bounds the prediction error, ``||x_j - x_hat_j||_2 <= r_j``; then
``a^T x_j <= a^T x_hat_j + ||a||_2 r_j`` (the support of the ball in direction a), so imposing
``a^T x_hat_j <= b - ||a||_2 r_j`` on the prediction keeps the true state inside ``a^T x <= b``
wherever the tube holds. The loop measures the state at every step, so the tube restarts there: the
radii are evaluated at every step from the measured state, along the previous plan shifted by one
step (the new plan is unknown before the QP is solved; the radii depend on the inputs only through
the method's input features, e.g. conformal-path's distance scale).

Long horizons. An open-loop tube grows along the horizon (conformal-path, 95%: 0.09 at step 1,
0.17 at step 30, 0.51 at step 100 on Van der Pol), and tightening every step of a 100-step plan by it
makes the controller far too conservative. Only the realised steps are ever checked, and the plan is
re-solved from a fresh measurement before its later steps are executed, so the risk is allocated to
the first ``steps`` (K) steps of the horizon: steps j <= K are tightened by ``||a|| r_j`` (the tube's
statement covers them), steps j > K keep the margin of step K (they are re-planned at least
``j - K`` more times before they are executed and only keep the plan consistent with the margin it
will have then). The guarantee that matters in the loop is the tube at step 1: whenever the QP is
solved with zero slack and ``||x_{k+1} - x_hat_{1|k}|| <= r_1``, the realised state satisfies every
constraint.

Calibration on closed-loop data. The calibrated tubes are fitted on open-loop calibration
trajectories (random inputs, no process noise); the controller's inputs and the true system's noise
are not exchangeable with them. `closed_loop_scores` measures the tube on closed-loop episodes
(windows of K steps from every measured state, under the inputs the controller actually applied),
and `closed_loop_scale` turns those episodes' worst ratios ``max_{k, j<=K} e_{k,j} / r_{k,j}`` into a
split-conformal multiplier gamma: with probability >= level, an episode exchangeable with the
calibration episodes has every window inside gamma times the tube (a statement about episodes of the
controller that produced the calibration episodes; the controller then deployed with gamma r differs
from it, which is why its coverage is measured again on its own episodes and reported).

Measured (Van der Pol, EDMD, x2 >= -0.4, process noise +-0.005 on x2, conformal-path at 95%; the
first 4 or 8 episodes of seed 0, while choosing K): with the tube of a certificate calibrated on the
validation split (step-1 radius 0.087) and Np = 100, K = 100 / 30 / 10 gave a tracking RMSE 3.5 /
1.29 / 1.19 times the plain controller's, none of 4 episodes violating in each; closed-loop
calibration on 20 episodes then gave gamma = 0.54 and 1.09 times, 0 of 8 violating, every window
covered. The default certificate (1000 x 700-step simulated calibration, half square waves) has a
step-1 radius of 0.16-0.24: the open-loop tube's scale is set by long open-loop horizons the loop
never runs, which is what the closed-loop factor corrects.
"""

from __future__ import annotations

import inspect
import math
from dataclasses import dataclass

import numpy as np

from koopman_uq.exceptions import ConfigError, DataError
from koopman_uq.sets import Box
from koopman_uq.tubes.base import CALIBRATED, SOUND
from koopman_uq.tubes.conformal import conformal_rank


@dataclass(frozen=True)
class Margins:
    """Tightening of one MPC step: ``margins (Np, nc)`` at steps 1..Np and the tube's radii
    ``radius (K+1,)`` at steps 0..K from the measured state."""

    margins: np.ndarray
    radius: np.ndarray


class TubeTightening:
    """Margins ``||a_i|| gamma r_min(j, K)`` from one tube method of a certificate.

    Parameters
    ----------
    method : str
        A tube method fitted in the certificate (``paper-box``, ``hull``, ``reach``,
        ``conformal-step``, ``conformal-path``, ...).
    level : float
        Coverage level asked of a calibrated method.
    steps : int or None
        K, the number of horizon steps the tube covers (None: the whole horizon); beyond K the margin
        of step K is held.
    scale : float
        gamma, a multiplier on the radii (1: the tube as certified; `closed_loop_scale` gives a
        closed-loop calibrated one).
    x0_bound : (n,) array or None
        Bounded measurement noise: a sound method gets the box ``y +- x0_bound`` around the measured
        state as its initial set (``radius(..., x0_set=Box)``), so its tube covers the true state;
        a calibrated method covers the true state only if its certificate was calibrated with that
        noise (``certify --noise-bound``), which the label says.

    Learned attributes (``fit``): ``tube_`` (the fitted method), ``guarantee_`` (sound / calibrated /
    estimate), ``assumption_``, ``norms_ (nc,)`` = ``||a_i||_2``, ``steps_`` (K), ``horizon_``.
    """

    def __init__(self, method: str = "conformal-path", level: float = 0.95, steps: int | None = None,
                 scale: float = 1.0, x0_bound=None):
        self.method = method
        self.level = level
        self.steps = steps
        self.scale = scale
        self.x0_bound = x0_bound

    def fit(self, model, certificate, constraints, horizon: int):
        """Take the method from ``certificate`` (a `Certificate`, or None: ConfigError). Returns self."""
        if certificate is None:
            raise ConfigError(f"--tube {self.method} needs the model's certificate; run `koopman-uq certify "
                              "--model DIR --data DATA` first, or pass --tube none")
        if self.method not in certificate.methods:
            why = certificate.method_errors.get(self.method, "not fitted at certification")
            raise ConfigError(f"tube method {self.method!r} is not in the certificate ({why}); fitted: "
                              f"{sorted(certificate.methods)}")
        certificate.check_model(model)
        K = int(horizon) if self.steps is None else int(self.steps)
        if K < 1 or K != (self.steps if self.steps is not None else int(horizon)):
            raise ConfigError(f"steps must be a positive integer (horizon steps covered by the tube), got "
                              f"{self.steps!r}")
        if not (np.isfinite(self.scale) and self.scale > 0):
            raise ConfigError(f"scale must be a finite number > 0, got {self.scale!r}")
        self.tube_ = certificate.methods[self.method]
        info = certificate.method_info.get(self.method, {})
        self.guarantee_ = info.get("guarantee", getattr(self.tube_, "guarantee", SOUND))
        self.assumption_ = info.get("assumption", "")
        self._takes_level = "level" in inspect.signature(self.tube_.radius).parameters
        self.x0_bound_ = None
        if self.x0_bound is not None and np.any(np.asarray(self.x0_bound, dtype=float) > 0):
            bound = np.asarray(self.x0_bound, dtype=float)
            self.x0_bound_ = np.broadcast_to(bound, (model.n_states_,)).copy()
        self.norms_ = np.array([np.linalg.norm(c.a) for c in constraints], dtype=float)
        self.steps_ = min(K, int(horizon))
        self.horizon_ = int(horizon)
        self.model_ = model
        return self

    def radius(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """The tube's radii ``(T+1,)`` times gamma from the state ``x (n,)`` under inputs ``u (T, m)``."""
        roll = self.model_.predict(x, u)
        kw = {"level": self.level} if self._takes_level else {}
        if self.x0_bound_ is not None and self.guarantee_ == SOUND:
            kw["x0_set"] = Box(np.asarray(x, dtype=float), self.x0_bound_)
        tr = self.tube_.radius(self.model_, x, u, roll, **kw)
        return float(self.scale) * np.asarray(tr.radius, dtype=float)

    def margins(self, x: np.ndarray, plan: np.ndarray) -> Margins:
        """Margins ``(Np, nc)`` for the MPC step from the measured ``x (n,)`` along ``plan (Np, m)``."""
        K = self.steps_
        r = self.radius(x, np.asarray(plan, dtype=float)[:K])  # (K+1,)
        r_eff = np.concatenate([r[1:], np.full(self.horizon_ - K, r[K])])
        return Margins(margins=r_eff[:, None] * self.norms_[None, :], radius=r)

    def label(self) -> str:
        """What the tightening guarantees, in words."""
        what = {SOUND: "sound", CALIBRATED: f"calibrated at level {self.level:g}"}.get(self.guarantee_,
                                                                                    self.guarantee_)
        scale = ("" if self.scale == 1.0 else
                 f", radii scaled by gamma = {self.scale:.4g} (closed-loop calibration)")
        noise = ""
        if self.x0_bound_ is not None:
            noise = ("; from the box of the bounded measurement noise around every measurement" if
                     self.guarantee_ == SOUND else "; bounded measurement noise is covered only if the "
                     "certificate was calibrated with it (certify --noise-bound)")
        return (f"{self.method} tube ({what}: {self.assumption_}){scale}{noise}; restarted from every "
                f"measured state; steps 1..{self.steps_} of the {self.horizon_}-step horizon tightened by "
                f"||a|| r_j, later steps hold the step-{self.steps_} margin")


def closed_loop_scores(tightening: TubeTightening, x_measured: np.ndarray, x_true: np.ndarray,
                       u: np.ndarray, stride: int = 1) -> np.ndarray:
    """Ratios ``max_{j<=K} ||x_{k+j} - x_hat_{j|k}|| / r_{j|k}`` of the tube on one closed-loop
    episode: from the measured state at every ``stride``-th step k (with k + K <= T) under the inputs
    that were applied. x_measured, x_true ``(T+1, n)``, u ``(T, m)``; returns ``(n_windows,)``
    (inf where the radius is 0 or infinite and the error is not 0)."""
    K = tightening.steps_
    T = u.shape[0]
    starts = np.arange(0, T - K + 1, max(int(stride), 1))
    if starts.size == 0:
        raise DataError(f"the episode has {T} steps, fewer than the tube window K = {K}")
    model = tightening.model_
    u_win = np.stack([u[k:k + K] for k in starts])
    roll = model.predict(x_measured[starts], u_win)  # batched: x (W, K+1, n)
    out = np.empty(starts.size)
    for w, k in enumerate(starts):
        r = tightening.radius(x_measured[k], u_win[w])[1:]
        e = np.linalg.norm(x_true[k + 1:k + K + 1] - roll.x[w, 1:], axis=-1)
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio = np.where(e == 0, 0.0, e / r)
        out[w] = float(np.max(np.where(np.isnan(ratio), np.inf, ratio)))
    return out


def closed_loop_scale(episode_scores, level: float) -> float:
    """Split-conformal multiplier gamma from per-episode worst ratios (one float per calibration
    episode): the ``ceil((n+1) level)``-th smallest (inf when n is too small for ``level``)."""
    s = np.sort(np.asarray(episode_scores, dtype=float))
    n = s.size
    rank = conformal_rank(n, level)
    if n == 0 or rank > n:
        raise DataError(f"{n} closed-loop calibration episodes are too few for level {level}: need at least "
                        f"{math.ceil(level / (1 - level))}")
    return float(s[rank - 1])
