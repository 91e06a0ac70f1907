"""Calibrated (probabilistic) tubes by split conformal prediction from held-out trajectories.

Both methods score the model's own multi-step errors ``e_k = ||x_k - x_hat_k||_2`` on calibration
trajectories that were not used to fit the model, and use the conformal quantile: the
``ceil((n+1) level)``-th smallest of n scores (infinite when that exceeds n).

- "conformal-step": one quantile per step. Guarantee: for every step k separately,
  ``P(e_k <= r_k) >= level`` (marginal over the new trajectory and the calibration draw).
- "conformal-path": the calibration set is split in two: the first part gives a per-step scale
  ``sigma_k`` (a quantile of its errors), the second the scores ``max_k e_k / sigma_k``. Guarantee:
  ``P(e_k <= q sigma_k for ALL k <= T_cal) >= level`` (simultaneous over the horizon).

Assumption of both: the new trajectory (initial state and input sequence, hence its errors) and the
calibration trajectories are exchangeable, e.g. drawn i.i.d. from the same distribution. This is a
probabilistic statement about a population of trajectories, not a bound for a given one; these
tubes are labelled "calibrated", never "sound". Beyond the calibration horizon the radius is inf.
"""

from __future__ import annotations

import logging
import math

import numpy as np
from scipy.ndimage import maximum_filter1d

from koopman_uq.certify.base import CALIBRATED, AbstractTubeMethod, TubeRadius
from koopman_uq.certify.tube_utils import check_level
from koopman_uq.exceptions import ConfigError, DataError, DimensionError, NotFittedError

logger = logging.getLogger(__name__)

_EXCHANGEABLE = ("the new trajectory and the calibration trajectories are exchangeable (same "
                 "distribution of initial states and input sequences, drawn independently of the fit)")


def conformal_rank(n: int, level: float) -> int:
    """1-based rank ``ceil((n+1) level)`` of the split-conformal quantile among n scores."""
    return int(math.ceil((n + 1) * check_level(level) - 1e-12))


def rollout_errors(model, data) -> np.ndarray:
    """Errors ``||x_k - x_hat_k||_2`` of ``model.predict`` from every trajectory's first state,
    ``(n_traj, T+1)``."""
    roll = model.predict(data.x[:, 0], data.u)
    return np.linalg.norm(data.x - roll.x, axis=-1)


class _ConformalBase(AbstractTubeMethod):
    guarantee = CALIBRATED

    def _check(self):
        if not hasattr(self, "n_calibration_"):
            raise NotFittedError(f"this {type(self).__name__} is not fitted yet; call "
                                 "fit(model, train, calibration) with held-out calibration trajectories")

    @staticmethod
    def _errors(model, calibration) -> np.ndarray:
        if calibration is None:
            raise DataError("conformal tubes need held-out calibration trajectories: pass "
                            "calibration=TrajectorySet (not the training data)")
        e = rollout_errors(model, calibration)
        if not np.all(np.isfinite(e)):
            raise DataError("the model's predictions on the calibration data are not finite")
        return e


class ConformalStepTube(_ConformalBase):
    """Per-step split-conformal tube (marginal coverage at every step).

    Parameters
    ----------
    level : float
        Default coverage level (``radius(..., level=...)`` can ask for another).
    """

    name = "conformal-step"

    def __init__(self, level: float = 0.95):
        self.level = level

    def fit(self, model, train, calibration=None):
        """Score the model's errors on ``calibration`` (``train`` is not used: it is not held out)."""
        check_level(self.level)
        e = self._errors(model, calibration)
        self.sorted_errors_ = np.sort(e, axis=0)  # (n_cal, T_cal+1)
        self.n_calibration_ = int(e.shape[0])
        return self

    def radius(self, model, x0, u, rollout, level: float | None = None) -> TubeRadius:
        """Per-step conformal radius ``(T+1,)``; inf beyond the calibration horizon or when the
        calibration set is too small for ``level``."""
        self._check()
        level = check_level(self.level if level is None else level)
        T = int(np.asarray(u).shape[-2])
        r = np.full(T + 1, np.inf)
        rank = conformal_rank(self.n_calibration_, level)
        warnings = []
        if rank > self.n_calibration_:
            warnings.append(f"{self.n_calibration_} calibration trajectories are too few for level "
                            f"{level}: need at least {math.ceil(level / (1 - level))}")
        else:
            k = min(T, self.sorted_errors_.shape[1] - 1)
            r[:k + 1] = self.sorted_errors_[rank - 1, :k + 1]
            if T > k:
                warnings.append(f"calibrated only up to step {k}; infinite beyond")
        return TubeRadius(radius=r, method=self.name, guarantee=CALIBRATED,
                          assumption=_EXCHANGEABLE + "; coverage is marginal, per step",
                          level=level, warnings=tuple(warnings))

    def state(self):
        self._check()
        return ({"name": self.name, "level": float(self.level), "n_calibration": self.n_calibration_},
                {"sorted_errors": self.sorted_errors_})

    @classmethod
    def from_state(cls, meta, arrays):
        obj = cls(level=meta["level"])
        obj.sorted_errors_ = np.asarray(arrays["sorted_errors"], dtype=float)
        obj.n_calibration_ = int(meta["n_calibration"])
        return obj


class ConformalPathTube(_ConformalBase):
    """Path-wise split-conformal tube: simultaneous coverage over the whole horizon.

    Parameters
    ----------
    level : float
        Default coverage level.
    scale_fraction : float
        Fraction of the calibration trajectories used for the per-step scale (the rest score).
    scale_quantile : float
        The per-step scale ``sigma_k`` is this quantile of the scale part's errors at step k ...
    smooth : int
        ... then its running maximum over ``k +- smooth`` steps (a smoother scale: fewer spikes that
        a max-score would pick up) ...
    floor : float
        ... and at least ``floor * max_k sigma_k`` (keeps near-zero early errors from dominating the
        score). Defaults (0.9, 25, 0.2) were chosen by comparing variants for EDMD (calibration:
        fresh trajectories seed 1, compared on fresh seed 3); report coverage on other seeds.
    random_state : int
        Seed of the split.
    """

    name = "conformal-path"

    def __init__(self, level: float = 0.95, scale_fraction: float = 0.5, scale_quantile: float = 0.9,
                 smooth: int = 25, floor: float = 0.2, random_state: int = 0):
        self.level = level
        self.scale_fraction = scale_fraction
        self.scale_quantile = scale_quantile
        self.smooth = smooth
        self.floor = floor
        self.random_state = random_state

    def fit(self, model, train, calibration=None):
        """Split ``calibration`` into scale and score parts and compute the scores."""
        check_level(self.level)
        if not 0.0 < self.scale_fraction < 1.0:
            raise ConfigError(f"scale_fraction must be in (0, 1), got {self.scale_fraction}")
        e = self._errors(model, calibration)
        n = e.shape[0]
        n_scale = int(round(self.scale_fraction * n))
        if n_scale < 1 or n - n_scale < 1:
            raise DataError(f"{n} calibration trajectories cannot be split into scale and score parts; "
                            "provide more (e.g. 200)")
        order = np.random.default_rng(self.random_state).permutation(n)
        sig = np.quantile(e[order[:n_scale]], self.scale_quantile, axis=0)
        if int(self.smooth) > 0:
            sig = maximum_filter1d(sig, 2 * int(self.smooth) + 1, mode="nearest")
        sig = np.maximum(sig, max(float(self.floor) * float(sig.max()), 1e-12))
        self.scale_ = sig  # (T_cal+1,)
        self.sorted_scores_ = np.sort(np.max(e[order[n_scale:]] / sig, axis=1))
        self.n_calibration_ = int(n - n_scale)
        self.n_scale_ = int(n_scale)
        return self

    def quantile(self, level: float | None = None) -> float:
        """The conformal multiplier q at ``level`` (inf if the score set is too small)."""
        self._check()
        rank = conformal_rank(self.n_calibration_, self.level if level is None else level)
        return float(self.sorted_scores_[rank - 1]) if rank <= self.n_calibration_ else float("inf")

    def radius(self, model, x0, u, rollout, level: float | None = None) -> TubeRadius:
        """``q sigma_k`` for k = 0..T, ``(T+1,)`` (inf beyond the calibration horizon)."""
        self._check()
        level = check_level(self.level if level is None else level)
        T = int(np.asarray(u).shape[-2])
        q = self.quantile(level)
        r = np.full(T + 1, np.inf)
        k = min(T, self.scale_.size - 1)
        r[:k + 1] = q * self.scale_[:k + 1]
        warnings = []
        if not np.isfinite(q):
            warnings.append(f"{self.n_calibration_} scoring trajectories are too few for level {level}")
        if T > k:
            warnings.append(f"calibrated only up to step {k}; infinite beyond")
        return TubeRadius(radius=r, method=self.name, guarantee=CALIBRATED,
                          assumption=_EXCHANGEABLE + f"; coverage holds for all steps <= {k} at once",
                          level=level, warnings=tuple(warnings))

    def state(self):
        self._check()
        return ({"name": self.name, "level": float(self.level), "scale_fraction": self.scale_fraction,
                 "scale_quantile": self.scale_quantile, "smooth": int(self.smooth), "floor": self.floor,
                 "random_state": self.random_state, "n_calibration": self.n_calibration_,
                 "n_scale": self.n_scale_},
                {"scale": self.scale_, "sorted_scores": self.sorted_scores_})

    @classmethod
    def from_state(cls, meta, arrays):
        obj = cls(level=meta["level"], scale_fraction=meta["scale_fraction"],
                  scale_quantile=meta["scale_quantile"], smooth=meta["smooth"], floor=meta["floor"],
                  random_state=meta["random_state"])
        obj.scale_ = np.asarray(arrays["scale"], dtype=float)
        obj.sorted_scores_ = np.asarray(arrays["sorted_scores"], dtype=float)
        obj.n_calibration_ = int(meta["n_calibration"])
        obj.n_scale_ = int(meta["n_scale"])
        if obj.scale_.ndim != 1:
            raise DimensionError("conformal-path scale must be a 1-D array")
        return obj
