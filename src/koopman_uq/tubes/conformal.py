"""Calibrated (probabilistic) tubes by split conformal prediction from held-out trajectories.

Both methods score the model's own multi-step errors ``e_k = ||x_k - x_hat_k||_2`` on calibration
trajectories that were not used to fit the model, and use the conformal quantile: the
``ceil((n+1) level)``-th smallest of n scores (infinite when that exceeds n).

- "conformal-step": one quantile per step. Guarantee: for every step k separately,
  ``P(e_k <= r_k) >= level`` (marginal over the new trajectory and the calibration draw).
- "conformal-path": the calibration set is split in two: the first part fits a scale ``s_k`` that
  depends only on what is known before the trajectory is observed (by default it grows where the
  model's prediction and the inputs run far from the training data), the second gives the scores
  ``max_k e_k / s_k``. Guarantee: ``P(e_k <= q s_k for ALL k <= T_cal) >= level`` (simultaneous over
  the horizon). ``scale="constant"`` keeps the earlier per-step scale.

Assumption of both: the new trajectory (initial state and input sequence, hence its errors) and the
calibration trajectories are exchangeable, e.g. drawn i.i.d. from the same distribution. This is a
probabilistic statement about a population of trajectories, not a bound for a given one; these
tubes are labelled "calibrated", never "sound". Beyond the calibration horizon the radius is inf.

Measured (paper run, 8 seed-0 models, 200 calibration trajectories; ``benchmarks/conformal.py``): the
distance scale lowers the median tightness ratio of the path-wise tube at 95% from 4.2-5.9 (constant
scale) to 3.1-4.7 at the same coverage. With the reproduction's 1000 calibration trajectories (seed
2024): median ratio 3.1-4.6 (constant scale: 3.6-5.2), path coverage 0.932-0.961 on 1000 fresh
trajectories (seed 778; mean 0.950 over the 8 models; standard error 0.007 per model, plus about 0.01
from the calibration draw). Tried on development draws and not adopted: the prediction's speed as scale
(looser), the model's re-lift consistency defect or kNN training residuals as the feature (looser than
the distance), combinations of them (no gain), a per-step smoothing window proportional to k (tighter
early, looser overall), choosing ``memory`` by cross-validation inside the scale part (tighter on
average, but worse in the worst case).
"""

from __future__ import annotations

import logging
import math

import numpy as np
from scipy.ndimage import maximum_filter1d
from scipy.signal import lfilter
from scipy.spatial import cKDTree

from koopman_uq.exceptions import ConfigError, DataError, DimensionError, NotFittedError
from koopman_uq.tubes._common import check_level
from koopman_uq.tubes.base import CALIBRATED, AbstractTubeMethod, TubeRadius

logger = logging.getLogger(__name__)

_EXCHANGEABLE = ("the new trajectory and the calibration trajectories are exchangeable (same "
                 "distribution of initial states and input sequences, drawn independently of the fit)")


def _no_initial_set(name: str, x0_set) -> None:
    if x0_set is not None:
        raise ConfigError(f"the calibrated tube {name!r} does not take an initial set (x0_set / --x0-bound): "
                          "it is calibrated on exact initial states, so its level says nothing about "
                          "trajectories from a box; use a sound method (hull, paper-box, reach) or drop "
                          "the initial set")


def conformal_rank(n: int, level: float) -> int:
    """1-based rank ``ceil((n+1) level)`` of the split-conformal quantile among n scores."""
    return int(math.ceil((n + 1) * check_level(level) - 1e-12))


class _ConformalBase(AbstractTubeMethod):
    guarantee = CALIBRATED

    def _check(self):
        if not hasattr(self, "n_calibration_"):
            raise NotFittedError(f"this {type(self).__name__} is not fitted yet; call "
                                 "fit(model, train, calibration) with held-out calibration trajectories")

    @staticmethod
    def _rollouts(model, calibration) -> tuple[np.ndarray, np.ndarray]:
        """The model's predictions from every calibration trajectory's first state, ``(B, T+1, n)``,
        and their errors ``||x_k - x_hat_k||_2``, ``(B, T+1)``."""
        if calibration is None:
            raise DataError("conformal tubes need held-out calibration trajectories: pass "
                            "calibration=TrajectorySet (not the training data)")
        roll = model.predict(calibration.x[:, 0], calibration.u)
        x_hat = np.asarray(roll.x, dtype=float)
        e = np.linalg.norm(calibration.x - x_hat, axis=-1)
        if not (np.all(np.isfinite(e)) and np.all(np.isfinite(x_hat))):
            raise DataError("the model's predictions on the calibration data are not finite")
        return x_hat, e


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
        _, e = self._rollouts(model, calibration)
        self.sorted_errors_ = np.sort(e, axis=0)  # (n_cal, T_cal+1)
        self.n_calibration_ = int(e.shape[0])
        return self

    def radius(self, model, x0, u, rollout, x0_set=None, level: float | None = None) -> TubeRadius:
        """Per-step conformal radius ``(T+1,)``; inf beyond the calibration horizon or when the
        calibration set is too small for ``level``. ``x0_set`` is not supported (ConfigError)."""
        self._check()
        _no_initial_set(self.name, x0_set)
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

    The calibration trajectories are split once: the *scale part* fits a scale
    ``s_k(x0, u)`` (k = 0..T_cal), the *score part* gives the scores ``max_k e_k / s_k`` and the
    radius is ``q s_k`` with q their conformal quantile. The scale reads only what is known before the
    trajectory is observed: the model's prediction ``x_hat`` and the inputs u (through the
    distance feature below), the scale part, and the training data; never the true states of the
    trajectory it is applied to. That is what keeps the construction a valid split-conformal one.

    Scales (``scale``):

    - ``"distance"`` (default; locally weighted): ``s_k = max(c_k p_k, floor)`` with
      ``p_k = exp(beta (phi_k - m_k))``, ``phi_k = log(eps + sum_{j<k} memory^(k-1-j) d_j)`` and
      ``d_j`` the mean distance of ``(x_hat_j, u_j)`` to its ``n_neighbors`` nearest points of a
      reference set (the training pairs ``(x, u)``, at most ``max_reference`` of them drawn at random,
      each coordinate standardised; the scale part's own pairs when no training data is given).
      Predictions that run through regions with little training data get a wider tube. ``m_k`` is the
      mean of ``phi_k`` over the scale part, ``beta`` the least-squares slope of ``log e_k`` on
      ``phi_k`` (per-step centred, steps >= 1) over the scale part, ``c_k`` the ``scale_quantile``
      of ``e_k / p_k`` over the scale part at step k, then its running maximum over ``k +- smooth``
      steps; ``floor = floor * max_k median(c_k p_k)`` (median over the scale part).
    - ``"constant"`` (the earlier tube): ``p_k = 1``; the same ``c_k`` and floor.

    Parameters
    ----------
    level : float
        Default coverage level.
    scale : {"distance", "constant"}
    scale_fraction : float
        Fraction of the calibration trajectories used for the scale (the rest score).
    scale_quantile, smooth, floor : float, int, float
        Per-step profile ``c_k`` (see above). Defaults (0.9, 25, 0.2) and ``memory``,
        ``n_neighbors``, ``max_reference`` were chosen by comparing variants on development
        trajectories (calibration and test draws with seeds 31 and 32, 8 models of the paper's run),
        never on the trajectories the benchmark reports.
    memory : float in [0, 1)
        Forgetting factor of the accumulated distance (0.95: about 20 steps).
    n_neighbors : int
        Neighbours averaged in the distance.
    max_reference : int
        At most this many reference pairs (drawn with ``random_state``).
    random_state : int
        Seed of the split and of the reference subsample.
    """

    name = "conformal-path"
    SCALES = ("distance", "constant")

    def __init__(self, level: float = 0.95, scale: str = "distance", scale_fraction: float = 0.5,
                 scale_quantile: float = 0.9, smooth: int = 25, floor: float = 0.2, memory: float = 0.95,
                 n_neighbors: int = 5, max_reference: int = 5000, random_state: int = 0):
        self.level = level
        self.scale = scale
        self.scale_fraction = scale_fraction
        self.scale_quantile = scale_quantile
        self.smooth = smooth
        self.floor = floor
        self.memory = memory
        self.n_neighbors = n_neighbors
        self.max_reference = max_reference
        self.random_state = random_state

    # --- options --------------------------------------------------------------------------------

    def _check_options(self) -> None:
        check_level(self.level)
        if self.scale not in self.SCALES:
            raise ConfigError(f"scale must be one of {self.SCALES}, got {self.scale!r}")
        if not 0.0 < self.scale_fraction < 1.0:
            raise ConfigError(f"scale_fraction must be in (0, 1), got {self.scale_fraction}")
        if not 0.0 < self.scale_quantile <= 1.0:
            raise ConfigError(f"scale_quantile must be in (0, 1], got {self.scale_quantile}")
        if int(self.smooth) != self.smooth or self.smooth < 0:
            raise ConfigError(f"smooth must be an integer >= 0 (steps), got {self.smooth}")
        if not 0.0 <= self.floor < 1.0:
            raise ConfigError(f"floor must be in [0, 1), got {self.floor}")
        if not 0.0 <= self.memory < 1.0:
            raise ConfigError(f"memory must be in [0, 1) (forgetting factor), got {self.memory}")
        if int(self.n_neighbors) != self.n_neighbors or self.n_neighbors < 1:
            raise ConfigError(f"n_neighbors must be an integer >= 1, got {self.n_neighbors}")
        if int(self.max_reference) != self.max_reference or self.max_reference < self.n_neighbors:
            raise ConfigError(f"max_reference must be an integer >= n_neighbors ({self.n_neighbors}), "
                              f"got {self.max_reference}")

    # --- the distance feature -------------------------------------------------------------------

    def _set_reference(self, points: np.ndarray, rng) -> None:
        if points.shape[0] > int(self.max_reference):
            points = points[np.sort(rng.choice(points.shape[0], int(self.max_reference), replace=False))]
        if points.shape[0] < int(self.n_neighbors):
            raise DataError(f"the distance scale needs at least n_neighbors={self.n_neighbors} reference "
                            f"pairs, got {points.shape[0]}; pass training data or lower n_neighbors")
        self._use_reference(points)

    def _use_reference(self, points: np.ndarray) -> None:
        """Keep the reference pairs ``(R, n+m)`` (raw units) and their per-coordinate standardisation."""
        self.reference_ = np.asarray(points, dtype=float)
        self.reference_center_ = self.reference_.mean(axis=0)
        sd = self.reference_.std(axis=0)
        self.reference_scale_ = np.where(sd > 0, sd, 1.0)
        self._kdtree = None

    def _tree(self):
        tree = getattr(self, "_kdtree", None)
        if tree is None:
            tree = cKDTree((self.reference_ - self.reference_center_) / self.reference_scale_)
            self._kdtree = tree
        return tree

    def _distances(self, x_hat: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Mean distance of ``(x_hat_k, u_k)``, k < T, to the nearest reference pairs: x_hat
        ``(B, T+1, n)``, u ``(B, T, m)`` -> ``(B, T)``."""
        T = u.shape[-2]
        q = np.concatenate([x_hat[:, :T], u], axis=-1)
        q = (q - self.reference_center_) / self.reference_scale_
        k = int(self.n_neighbors)
        dist, _ = self._tree().query(q.reshape(-1, q.shape[-1]), k=k)
        dist = dist.reshape(q.shape[0], T, k) if k > 1 else dist.reshape(q.shape[0], T, 1)
        return dist.mean(axis=-1)

    def _log_feature(self, d: np.ndarray) -> np.ndarray:
        """``phi_k = log(eps + sum_{j<k} memory^(k-1-j) d_j)``, d ``(B, T)`` -> ``(B, T+1)``."""
        acc = lfilter([1.0], [1.0, -float(self.memory)], d, axis=-1)
        acc = np.concatenate([np.zeros(d.shape[:-1] + (1,)), acc], axis=-1)
        return np.log(np.maximum(acc, 0.0) + self.eps_)

    def _relative_scale(self, phi: np.ndarray) -> np.ndarray:
        """``p_k`` for phi ``(B, K)`` with K <= T_cal+1."""
        K = phi.shape[-1]
        return np.exp(self.beta_ * (phi - self.feature_mean_[:K]))

    # --- estimator ------------------------------------------------------------------------------

    def fit(self, model, train, calibration=None):
        """Split ``calibration`` into scale and score parts, fit the scale, compute the scores.

        ``train`` (the model's training TrajectorySet, or None) supplies the reference pairs of the
        distance scale; it is never scored.
        """
        self._check_options()
        x_hat, e = self._rollouts(model, calibration)
        n = e.shape[0]
        n_scale = int(round(self.scale_fraction * n))
        if n_scale < 1 or n - n_scale < 1:
            raise DataError(f"{n} calibration trajectories cannot be split into scale and score parts; "
                            "provide more (e.g. 200)")
        rng = np.random.default_rng(self.random_state)
        order = rng.permutation(n)
        a, b = order[:n_scale], order[n_scale:]
        if self.scale == "distance":
            if train is not None and train.n_states == x_hat.shape[-1] \
                    and train.n_inputs == calibration.n_inputs:
                pr = train.pairs()
                ref, self.reference_source_ = np.concatenate([pr.x, pr.u], axis=1), "training pairs"
            else:
                xs, us = calibration.x[a, :-1], calibration.u[a]
                ref = np.concatenate([xs, us], axis=-1).reshape(-1, xs.shape[-1] + us.shape[-1])
                self.reference_source_ = "scale-part pairs"
            self._set_reference(ref, rng)
            d = self._distances(x_hat, calibration.u)
            med = float(np.median(d[a]))
            # eps: 1e-3 of the typical accumulated distance, so that log stays finite at k = 0
            self.eps_ = max(1e-3 * med / (1.0 - float(self.memory)), 1e-12)
            phi = self._log_feature(d)
            self.feature_mean_ = phi[a].mean(axis=0)
            self.beta_ = _log_slope(e[a, 1:], phi[a, 1:] - self.feature_mean_[1:])
            p = self._relative_scale(phi)
        else:
            self.beta_, self.eps_ = 0.0, 1.0
            self.feature_mean_ = np.zeros(e.shape[1])
            p = np.ones_like(e)
        c = np.quantile(e[a] / p[a], self.scale_quantile, axis=0)
        if int(self.smooth) > 0:
            c = maximum_filter1d(c, 2 * int(self.smooth) + 1, mode="nearest")
        self.scale_ = c  # (T_cal+1,)
        self.floor_value_ = max(float(self.floor) * float(np.max(np.median(c * p[a], axis=0))), 1e-12)
        s = np.maximum(c * p[b], self.floor_value_)
        self.sorted_scores_ = np.sort(np.max(e[b] / s, axis=1))
        self.n_calibration_ = int(n - n_scale)
        self.n_scale_ = int(n_scale)
        return self

    def quantile(self, level: float | None = None) -> float:
        """The conformal multiplier q at ``level`` (inf if the score set is too small)."""
        self._check()
        rank = conformal_rank(self.n_calibration_, self.level if level is None else level)
        return float(self.sorted_scores_[rank - 1]) if rank <= self.n_calibration_ else float("inf")

    def scale_along(self, model, x0, u, rollout=None) -> np.ndarray:
        """The scale ``s_k`` (k = 0..min(T, T_cal)) of one prediction, from ``x0 (n,)``, ``u (T, m)``
        and the model's prediction (``rollout``, or ``model.predict(x0, u)`` when None) only."""
        self._check()
        u = np.asarray(u, dtype=float)
        T = int(u.shape[-2])
        K = min(T, self.scale_.size - 1) + 1
        if self.scale == "constant":
            return np.maximum(self.scale_[:K], self.floor_value_)
        x_hat = np.asarray((model.predict(x0, u) if rollout is None else rollout).x, dtype=float)
        if x_hat.shape != (T + 1, self.reference_.shape[1] - u.shape[-1]):
            raise DimensionError(f"the prediction must be (T+1, n) = ({T + 1}, "
                                 f"{self.reference_.shape[1] - u.shape[-1]}), got {x_hat.shape}")
        if not np.all(np.isfinite(x_hat)):
            raise DataError("the prediction is not finite; no calibrated radius along it")
        phi = self._log_feature(self._distances(x_hat[None, :K], u[None, :K - 1]))[0]
        return np.maximum(self.scale_[:K] * self._relative_scale(phi), self.floor_value_)

    @property
    def assumption(self) -> str:
        scale = ("a per-step scale" if self.scale == "constant" else
                 "a scale that depends only on the model's prediction, the inputs, the training data and "
                 "a scale part of the calibration set disjoint from the scored part")
        return _EXCHANGEABLE + f"; coverage holds for all calibrated steps at once ({scale})"

    def radius(self, model, x0, u, rollout, x0_set=None, level: float | None = None) -> TubeRadius:
        """``q s_k`` for k = 0..T, ``(T+1,)`` (inf beyond the calibration horizon). ``x0_set`` is not
        supported (ConfigError)."""
        self._check()
        _no_initial_set(self.name, x0_set)
        level = check_level(self.level if level is None else level)
        T = int(np.asarray(u).shape[-2])
        q = self.quantile(level)
        s = self.scale_along(model, x0, u, rollout)
        r = np.full(T + 1, np.inf)
        k = s.size - 1
        r[:k + 1] = q * s
        warnings = []
        if not np.isfinite(q):
            warnings.append(f"{self.n_calibration_} scoring trajectories are too few for level {level}")
        if T > k:
            warnings.append(f"calibrated only up to step {k}; infinite beyond")
        return TubeRadius(radius=r, method=self.name, guarantee=CALIBRATED,
                          assumption=self.assumption.replace("all calibrated steps", f"all steps <= {k}"),
                          level=level, warnings=tuple(warnings))

    def state(self):
        self._check()
        meta = {"name": self.name, "level": float(self.level), "scale": self.scale,
                "scale_fraction": self.scale_fraction, "scale_quantile": self.scale_quantile,
                "smooth": int(self.smooth), "floor": self.floor, "memory": float(self.memory),
                "n_neighbors": int(self.n_neighbors), "max_reference": int(self.max_reference),
                "random_state": self.random_state, "n_calibration": self.n_calibration_,
                "n_scale": self.n_scale_, "floor_value": float(self.floor_value_), "beta": float(self.beta_),
                "eps": float(self.eps_)}
        arrays = {"scale": self.scale_, "sorted_scores": self.sorted_scores_}
        if self.scale == "distance":
            meta["reference_source"] = self.reference_source_
            arrays.update(feature_mean=self.feature_mean_, reference=self.reference_)
        return meta, arrays

    @classmethod
    def from_state(cls, meta, arrays):
        # certificates written before the distance scale: constant scale, floor folded into "scale"
        scale = meta.get("scale", "constant")
        obj = cls(level=meta["level"], scale=scale, scale_fraction=meta["scale_fraction"],
                  scale_quantile=meta["scale_quantile"], smooth=meta["smooth"], floor=meta["floor"],
                  memory=meta.get("memory", 0.95), n_neighbors=meta.get("n_neighbors", 5),
                  max_reference=meta.get("max_reference", 5000), random_state=meta["random_state"])
        obj._check_options()
        obj.scale_ = np.asarray(arrays["scale"], dtype=float)
        obj.sorted_scores_ = np.asarray(arrays["sorted_scores"], dtype=float)
        obj.n_calibration_ = int(meta["n_calibration"])
        obj.n_scale_ = int(meta["n_scale"])
        obj.floor_value_ = float(meta.get("floor_value", 0.0))
        obj.beta_ = float(meta.get("beta", 0.0))
        obj.eps_ = float(meta.get("eps", 1.0))
        if obj.scale_.ndim != 1:
            raise DimensionError("conformal-path scale must be a 1-D array")
        if scale == "distance":
            obj.feature_mean_ = np.asarray(arrays["feature_mean"], dtype=float)
            ref = np.asarray(arrays["reference"], dtype=float)
            if ref.ndim != 2 or obj.feature_mean_.shape != obj.scale_.shape:
                raise DimensionError("conformal-path: reference must be (R, n+m) and feature_mean like scale")
            obj.reference_source_ = meta.get("reference_source", "")
            obj._use_reference(ref)
        else:
            obj.feature_mean_ = np.zeros(obj.scale_.shape)
        return obj


def _log_slope(e: np.ndarray, phi_centred: np.ndarray) -> float:
    """Least-squares slope of per-step centred ``log e`` on per-step centred phi (both ``(B, K)``);
    0 when phi does not vary."""
    pos = e[e > 0]
    tiny = 1e-12 * (float(pos.max()) if pos.size else 1.0)
    le = np.log(np.maximum(e, tiny))
    le = le - le.mean(axis=0)
    den = float(np.sum(phi_centred ** 2))
    return float(np.sum(phi_centred * le) / den) if den > 0 else 0.0
