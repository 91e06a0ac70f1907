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

The rank (`conformal_rank`, option ``confidence``; `certify` uses `DEFAULT_CONFIDENCE` = 0.9): the level
holds marginally (over the calibration draw and the new trajectory together) and, with probability at
least ``confidence`` over the calibration draw, for the calibration set at hand (calibration-
conditional, Vovk 2012): the coverage given the calibration set is ``Beta(k, n+1-k)`` for rank k, so k
is the smallest with ``P(Binomial(n, level) >= k) <= 1 - confidence``. With 1000 scores at 95% that
is rank 960 (0.959 in expectation) instead of 951; ``confidence=None`` (the estimators' default) or
0 keeps the marginal rank ``ceil((n+1) level)``. It needs more scores: at least 45 for 95% at
confidence 0.9 (19 marginal).

Assumption of both: the new trajectory (initial state and input sequence, hence its errors) and the
calibration trajectories are exchangeable, e.g. drawn i.i.d. from the same distribution. This is a
probabilistic statement about a population of trajectories, not a bound for a given one; these
tubes are labelled "calibrated", never "sound". Beyond the calibration horizon the radius is inf.

Measurement noise (``noise``, a declared `koopman_uq.noise.MeasurementNoise`, and the calibration
data's clean states ``x_true`` where they have them). What is scored, hence what is covered:

- clean states known, noise declared: every calibration prediction starts from ``x_true[:, 0]`` plus
  a fresh draw of the declared noise (seeded by ``random_state``) and is scored against ``x_true``:
  the tube covers the *true* state of a new trajectory predicted from an x0 measured with that noise;
- clean states known, no noise declared: predictions from the recorded (measured) x0, scored against
  ``x_true``: the true state, for an x0 measured with the same noise as the calibration data's;
- only measured states, noise declared: predictions from the measured x0, scored against the
  measured states, then inflated so that the *true* state is covered at the same level: by
  ``||B||_2`` for uniform noise in ``[-B, B]`` (the largest possible measurement error); for Gaussian
  noise the measured-target quantile is taken at ``level + d`` with ``d = (1 - level) / 5`` and the
  radius grows by a bound on ``||v_k||_2`` that fails with probability at most d over the covered steps
  (chi-square tail, union bound over steps for the path-wise tube);
- neither: the recorded states (the true state only where the data are noise-free).

Measured (Van der Pol, the README's flow: EDMD fitted on 1000 x 200 noisy i.i.d.-input trajectories,
``certify --noise-std SIGMA``, ``koopman-uq evaluate`` on 10 draws of 300 fresh noisy trajectories
(seeds 101-110) against their clean states; data seeds 0 and 1; path-wise tube at 95%): calibrated on
1000 trajectories of the square-wave/i.i.d. mix with the marginal rank, the true-state path coverage
was >= 0.93 on 29 of 40 draws (mean 0.937; 0.934-0.943 per model); calibrated on 2000 trajectories
drawn like the data with confidence 0.9, on 38 of 40 (mean 0.955; 0.952-0.957 per model; the two
misses 0.927 and 0.920 on the two hardest test draws, where the earlier tube gave 0.903 and 0.897);
median tightness ratio 4.0-4.5 (sigma = 0.02) and 2.7-3.0 (0.05), about 4% above the earlier tube's.
On 3000 fresh trajectories the four certificates covered 0.954-0.958. Calibrated on exact states
instead, the same tube under-covers a noisy x0 (tests/test_conformal_noise.py).

Measured (paper run, 8 seed-0 models, 200 calibration trajectories; ``benchmarks/conformal.py``): the
distance scale lowers the median tightness ratio of the path-wise tube at 95% from 4.2-5.9 (constant
scale) to 3.1-4.7 at the same coverage. With the reproduction's 1000 calibration trajectories (seed
2024): median ratio 3.1-4.6 (constant scale: 3.6-5.2), path coverage 0.932-0.961 on 1000 fresh
trajectories (seed 778; mean 0.950 over the 8 models; standard error 0.007 per model, plus about 0.01
from the calibration draw); these were measured with the marginal rank (476 of 500 scores; `certify`'s
default confidence 0.9 takes rank 482, not re-measured on that run). Tried on development draws and
not adopted: the prediction's speed as scale (looser), the model's re-lift consistency defect or kNN
training residuals as the feature (looser than the distance), combinations of them (no gain), a
per-step smoothing window proportional to k (tighter early, looser overall), choosing ``memory`` by
cross-validation inside the scale part (tighter on average, but worse in the worst case).
"""

from __future__ import annotations

import contextlib
import contextvars
import functools
import hashlib
import logging
import math

import numpy as np
from scipy.ndimage import maximum_filter1d
from scipy.spatial import cKDTree

from koopman_uq.engine import caller_threads
from koopman_uq.exceptions import ConfigError, DataError, DimensionError, NotFittedError
from koopman_uq.noise import MeasurementNoise
from koopman_uq.tubes._common import check_level
from koopman_uq.tubes.base import CALIBRATED, AbstractTubeMethod, TubeRadius

logger = logging.getLogger(__name__)

_EXCHANGEABLE = ("the new trajectory and the calibration trajectories are exchangeable (same "
                 "distribution of initial states and input sequences, drawn independently of the fit)")

_EXCHANGEABLE_FAMILIES = ("the new trajectory is exchangeable with the trajectories of one of the "
                          "calibration families (same distribution of initial states and input sequences, "
                          "drawn independently of the fit); the radius is the largest of the families' radii "
                          "at the level, so the level holds for each family")

# the predictions on calibration data shared within a `shared_predictions` block: key -> x_hat
_SHARED: contextvars.ContextVar[dict | None] = contextvars.ContextVar("conformal_predictions", default=None)
_PREDICT_CHUNK = 250  # calibration trajectories per prediction (bounds the lifted states held at once)


@contextlib.contextmanager
def shared_predictions():
    """Within the block, conformal tubes fitted with the same model on the same calibration object
    (and initial states) compute the model's predictions once (`certify` fits two such tubes: at the
    paper's size one prediction is 1000 x 700 steps through the decoder, seconds each)."""
    token = _SHARED.set({})
    try:
        yield
    finally:
        _SHARED.reset(token)


def _predictions(model, x0: np.ndarray, u: np.ndarray, calibration) -> np.ndarray:
    """``model.predict(x0, u).x`` for a batch ``(B, T+1, n)``, in parts of `_PREDICT_CHUNK`, shared
    inside `shared_predictions` (an entry holds the model and the data it was made for: while it
    lives, no other object can take their ids)."""
    memo = _SHARED.get()
    key = (id(model), id(calibration), hashlib.sha1(np.ascontiguousarray(x0).tobytes()).hexdigest())
    hit = None if memo is None else memo.get(key)
    if hit is not None and hit[0] is model and hit[1] is calibration:
        return hit[2]
    x_hat = np.concatenate([np.asarray(model.predict(x0[a:a + _PREDICT_CHUNK], u[a:a + _PREDICT_CHUNK]).x,
                                       dtype=float) for a in range(0, x0.shape[0], _PREDICT_CHUNK)])
    if memo is not None:
        memo[key] = (model, calibration, x_hat)
    return x_hat

def calibration_draw(data) -> str:
    """How the calibration trajectories ``data`` were drawn, from their provenance record: the
    distribution a new trajectory must share for the calibrated level to hold."""
    size = f"{data.n_trajectories} trajectories of {data.n_steps} steps"
    rec = getattr(data, "system", None) or {}
    if not rec.get("name"):
        return size + " (no provenance record: measured or user-supplied data)"
    sim = rec.get("simulation") or {}
    box = " x ".join(f"[{lo:g}, {hi:g}]" for lo, hi in zip(*rec.get("x0_box", ([], [])), strict=True))
    return (f"{size} of {rec['name']}, x0 uniform in {box or 'its box'}, inputs "
            f"{sim.get('signal', 'unrecorded')}, seed {sim.get('seed', 'unrecorded')}")


def calibration_families(calibration) -> list:
    """The calibration families of ``calibration``: a TrajectorySet is one family; a tuple or list of
    them (e.g. trajectories drawn like the data, and a square-wave / i.i.d. mix) are several. A tube
    calibrated on several takes at every level the largest of the families' radii, each at that level
    (group-wise split conformal): it covers at the level a new trajectory exchangeable with any one
    family."""
    if calibration is None:
        raise DataError("conformal tubes need held-out calibration trajectories: pass "
                        "calibration=TrajectorySet (not the training data)")
    families = list(calibration) if isinstance(calibration, (list, tuple)) else [calibration]
    if not families or any(getattr(f, "x", None) is None for f in families):
        raise DataError("calibration must be a TrajectorySet or a non-empty tuple of them")
    if len({(f.n_states, f.n_inputs) for f in families}) > 1:
        raise DimensionError("the calibration families have different state or input dimensions")
    return families


# Default calibration-conditional confidence of the quantiles (`conformal_rank`): with one calibration
# draw of n scored trajectories the coverage given it spreads as sqrt(L (1 - L) / n) around L, so a
# marginal quantile lands under the level for about half the draws (measured: one certify of the
# README's flow covered 0.938 of fresh trajectories at 95%); at 0.9 it is under the level for at most
# one draw in ten.
DEFAULT_CONFIDENCE = 0.9

# what the scores measure (see the module docstring)
_MODES = ("recorded", "true-measured", "true-declared", "measured-inflated")
_FIX = ("use a sound method (hull, paper-box, reach) for a box of initial states, or certify with "
        "--noise-bound B equal to the box's half-widths and predict from the measured x0 with --x0-bound B")


def conformal_rank(n: int, level: float, confidence: float | None = None) -> int:
    """1-based rank of the split-conformal quantile among n scores (n+1 or more: none is enough).

    ``ceil((n+1) level)``: marginal coverage ``P(cover) >= level`` over the calibration draw and the
    new trajectory together. With ``confidence`` c also calibration-conditional (Vovk 2012): the
    coverage given the calibration set, ``Beta(k, n+1-k)``-distributed for rank k, is ``>= level``
    with probability ``>= c`` over the calibration draw, i.e. the smallest k with
    ``P(Binomial(n, level) >= k) <= 1 - c``; the rank is the larger of the two.
    """
    # a pure function of its arguments, asked at every step of every closed-loop episode: cached
    return _conformal_rank(int(n), check_level(level), None if confidence is None else
                           check_confidence(confidence))


@functools.lru_cache(maxsize=256)
def _conformal_rank(n: int, level: float, confidence: float | None) -> int:
    rank = int(math.ceil((n + 1) * level - 1e-12))
    if confidence is None:
        return rank
    # P(Binomial(n, level) >= k) = bdtrc(k - 1, n, level) falls with k and is 0 at k = n + 1: the
    # smallest k with it <= 1 - c, by bisection; a tail equal to 1 - c up to rounding counts as above it
    # (the larger rank). scipy.special, not scipy.stats: importing that took 2 s of a 10 s `predict`.
    from scipy.special import bdtrc

    def small_enough(k: int) -> bool:
        return bdtrc(k - 1, int(n), float(level)) <= (1.0 - confidence) * (1 - 1e-12)

    lo, hi = 0, int(n) + 1  # small_enough(hi); k >= 1
    while hi - lo > 1:
        mid = (lo + hi) // 2
        hi, lo = (mid, lo) if small_enough(mid) else (hi, mid)
    return max(rank, hi)


def check_confidence(confidence) -> float:
    """``confidence`` as a float in [0, 1) (0: the marginal guarantee only); ConfigError otherwise."""
    try:
        c = float(confidence)
    except (TypeError, ValueError):
        c = float("nan")
    if not 0.0 <= c < 1.0:
        raise ConfigError(f"confidence must be in [0, 1) (the probability over the calibration draw that "
                          f"the coverage is at least the level; e.g. 0.9), got {confidence!r}")
    return c


class _ConformalBase(AbstractTubeMethod):
    guarantee = CALIBRATED

    def _check(self):
        if not hasattr(self, "n_calibration_"):
            raise NotFittedError(f"this {type(self).__name__} is not fitted yet; call "
                                 "fit(model, train, calibration) with held-out calibration trajectories")

    def _declared_noise(self, n: int) -> MeasurementNoise | None:
        noise = self.noise
        if isinstance(noise, dict):
            noise = MeasurementNoise.from_dict(noise)
        if noise is not None and not isinstance(noise, MeasurementNoise):
            raise ConfigError(f"noise must be a MeasurementNoise (koopman_uq.noise), its dict or None, got "
                              f"{type(noise).__name__}")
        return None if noise is None else noise.check_states(n)

    def _rollouts(self, model, calibration) -> tuple[list[np.ndarray], list[np.ndarray]]:
        """The model's predictions from every calibration trajectory's (measured or noise-perturbed)
        first state and their errors ``||target_k - x_hat_k||_2``, against the clean states where known
        (see the module docstring), per calibration family (`calibration_families`): lists of
        ``(B_f, T+1, n)`` and ``(B_f, T+1)``, all cut to the shortest family's horizon; sets the
        scoring mode."""
        families = calibration_families(calibration)
        modes, draws, parts = set(), [], []
        for fam in families:
            x_hat, e, mode = self._family_rollouts(model, fam)
            modes.add(mode)
            draws.append(calibration_draw(fam))
            parts.append((x_hat, e))
        if len(modes) > 1:
            raise DataError(f"the calibration families are scored differently ({sorted(modes)}): give "
                            "every family clean states, or none")
        T = min(e.shape[1] for _, e in parts)
        self.calibration_draw_ = draws[0] if len(draws) == 1 else "; ".join(
            f"family {i + 1}: {d}" for i, d in enumerate(draws))
        self.family_sizes_ = np.array([e.shape[0] for _, e in parts], dtype=np.int64)
        return [x[:, :T] for x, _ in parts], [e[:, :T] for _, e in parts]

    def _family_rollouts(self, model, calibration) -> tuple[np.ndarray, np.ndarray, str]:
        noise = self._declared_noise(calibration.n_states)
        truth, self.truth_source_ = getattr(calibration, "x_true", None), "the clean states x_true"
        if truth is None and _simulated_clean(calibration):
            truth, self.truth_source_ = calibration.x, "the simulated (noise-free) states"
        x0, target = calibration.x[:, 0], calibration.x
        if truth is not None and noise is not None:
            rng = np.random.default_rng(np.random.SeedSequence(int(self.random_state)).spawn(2)[1])
            x0, target, mode = truth[:, 0] + noise.sample(rng, truth.shape[:1]), truth, "true-declared"
        elif truth is not None:
            target, mode = truth, "true-measured"
        elif noise is not None and not noise.is_zero:
            mode = "measured-inflated"
        else:
            mode = "recorded"
        self.calibration_mode_ = mode
        self.noise_ = None if noise is None else noise.to_dict()
        self.data_noise_ = {k: np.asarray(v, dtype=float).tolist()
                            for k, v in (getattr(calibration, "noise", None) or {}).items()}
        x_hat = _predictions(model, x0, calibration.u, calibration)
        e = np.linalg.norm(target - x_hat, axis=-1)
        if not (np.all(np.isfinite(e)) and np.all(np.isfinite(x_hat))):
            raise DataError("the model's predictions on the calibration data are not finite")
        return x_hat, e, mode

    def _family_slices(self) -> list[slice]:
        """Rows of the stored (concatenated) per-family arrays, one slice per family."""
        sizes = self.family_sizes_  # set by fit, and by from_state (one family for older certificates)
        ends = np.cumsum(sizes)
        return [slice(int(b - a), int(b)) for a, b in zip(sizes, ends, strict=True)]

    # --- what is covered -------------------------------------------------------------------------

    def _noise_model(self) -> MeasurementNoise | None:
        return MeasurementNoise.from_dict(getattr(self, "noise_", None))

    def _score_level(self, level: float) -> float:
        """The level of the scored (measured-target) quantile: ``level + (1 - level) / 5`` when a
        Gaussian inflation spends the rest of the miss probability, else ``level``."""
        noise = self._noise_model()
        if self.calibration_mode_ == "measured-inflated" and noise.kind == "gaussian":
            return level + (1.0 - level) / 5.0
        return level

    def _inflation(self, level: float, n_covered: int) -> float:
        """What is added to the measured-target radius so that it covers the true state (0 unless the
        mode is "measured-inflated"); ``n_covered`` steps are covered at once."""
        if self.calibration_mode_ != "measured-inflated":
            return 0.0
        noise = self._noise_model()
        if noise.kind == "uniform":
            return noise.norm_bound()
        return noise.norm_quantile(1.0 - (1.0 - level) / 5.0 / max(int(n_covered), 1))

    def _covered_text(self, level: float, inflation: float) -> str:
        """Exactly what the radius covers, under which noise model."""
        noise = self._noise_model()
        mode = self.calibration_mode_
        head = f"calibrated, not sound: probability >= {level:g} that "
        if mode == "recorded":
            return head + ("the tube covers the recorded state (the true state only if the data are "
                           "noise-free: no measurement noise was declared and the calibration data have "
                           "no clean states); the prediction starts from the recorded x0")
        if mode == "true-measured":
            rec = ", ".join(f"{k} = {v}" for k, v in self.data_noise_.items()) or "no noise record"
            if self.truth_source_ != "the clean states x_true":  # simulated, noise-free data
                return head + ("the tube covers the state of a trajectory predicted from its exact x0 "
                               f"(calibrated on {self.truth_source_}; no measurement noise declared)")
            return head + ("the tube covers the TRUE state (scored against the calibration data's clean "
                           "states x_true) of a trajectory predicted from an x0 measured with the same "
                           f"noise as the calibration data's ({rec}); no noise model was declared")
        if mode == "true-declared":
            return head + ("the tube covers the TRUE state of a trajectory predicted from an x0 measured "
                           f"with {noise.describe()}; calibrated on {self.truth_source_} of the "
                           "calibration trajectories, each calibration x0 perturbed by a seeded draw of "
                           "that noise")
        if noise.kind == "uniform":
            how = (f"the measured-target radius plus ||B||_2 = {inflation:.4g}, the largest possible "
                   "measurement error, so the true state is covered at the same level")
        else:
            how = (f"the measured-target radius at level {self._score_level(level):g} plus "
                   f"{inflation:.4g}, a bound on ||v_k||_2 that fails with probability <= "
                   f"{(1 - level) / 5:g} over the covered steps (chi-square tail, union bound)")
        return head + ("the tube covers the TRUE state of a trajectory predicted from its measured x0, "
                       f"under {noise.describe()}: no clean states were available, so the scores are "
                       f"against measured states and the radius is {how}")

    def _initial_set(self, x0, x0_set) -> str:
        """'' when ``x0_set`` is None; the text for a box that is the declared uniform noise box
        around the measured x0 (the situation the tube is calibrated for); ConfigError otherwise."""
        if x0_set is None:
            return ""
        noise = self._noise_model()
        if noise is None or noise.kind != "uniform" or self.calibration_mode_ not in (
                "true-declared", "measured-inflated"):
            raise ConfigError(f"the calibrated tube {self.name!r} does not take an initial set (x0_set / "
                              "--x0-bound) here: it cannot bound every trajectory from a box, its level is "
                              "a probability over trajectories and measurement noise; " + _FIX)
        c, h = np.asarray(x0_set.center, dtype=float), np.asarray(x0_set.half_widths, dtype=float)
        x0 = np.asarray(x0, dtype=float).reshape(-1)
        if c.shape != x0.shape or not (np.allclose(c, x0, rtol=0, atol=1e-9 * (1 + np.abs(x0).max()))
                                       and np.allclose(h, noise.scale, rtol=1e-9, atol=0)):
            raise ConfigError(f"the calibrated tube {self.name!r} takes an initial set only as the declared "
                              f"noise box: centred at the measured x0 with half-widths "
                              f"{noise.scale.tolist()} (certified --noise-bound), got half-widths "
                              f"{h.tolist()}; " + _FIX)
        return ("; the initial set is the declared noise box around the measured x0: the true x0 is "
                "covered in probability over that noise, not for every point of the box")

    def _confidence(self) -> float | None:
        c = getattr(self, "confidence", None)
        return None if c is None else check_confidence(c)

    def _exchangeable(self) -> str:
        draw = getattr(self, "calibration_draw_", "")
        c = self._confidence()
        several = len(self.family_sizes_) > 1
        head = _EXCHANGEABLE_FAMILIES if several else _EXCHANGEABLE
        return (head + (f"; calibrated on {draw}" if draw else "")
                + ("; the level holds marginally (over the calibration draw and the new trajectory)"
                   if not c else
                   f"; the level holds marginally and, with confidence {c:g} over the calibration draw, "
                   "for this calibration set (calibration-conditional quantile rank: "
                   "P(Binomial(n, level) >= rank) <= 1 - confidence)"))

    def _noise_state(self) -> dict:
        return {"noise": self.noise_, "calibration_mode": self.calibration_mode_,
                "data_noise": self.data_noise_, "truth_source": self.truth_source_,
                "calibration_draw": self.calibration_draw_,
                "family_sizes": [int(v) for v in self.family_sizes_]}

    def _restore_noise(self, meta: dict) -> None:
        # certificates written before the noise-aware scores: the recorded states, no noise
        self.noise_ = meta.get("noise")
        self.calibration_mode_ = meta.get("calibration_mode", "recorded")
        if self.calibration_mode_ not in _MODES:
            raise ConfigError(f"unknown conformal calibration mode {self.calibration_mode_!r}")
        self.data_noise_ = meta.get("data_noise", {})
        self.truth_source_ = meta.get("truth_source", "the clean states x_true")
        self.calibration_draw_ = meta.get("calibration_draw", "")  # not recorded before
        # one calibration family before families existed
        self.family_sizes_ = np.asarray(meta.get("family_sizes", [meta["n_calibration"]]), dtype=np.int64)


def _simulated_clean(data) -> bool:
    """Whether ``data`` are simulated states without measurement noise (a system record, no
    ``noise_std``/``noise_bound`` record): their states are then the true states."""
    rec = getattr(data, "noise", None) or {}
    return getattr(data, "system", None) is not None and not ({"noise_std", "noise_bound"} & set(rec))


class ConformalStepTube(_ConformalBase):
    """Per-step split-conformal tube (marginal coverage at every step).

    Parameters
    ----------
    level : float
        Default coverage level (``radius(..., level=...)`` can ask for another).
    noise : MeasurementNoise, its dict, or None
        The declared measurement noise (see the module docstring).
    random_state : int
        Seed of the noise drawn onto the calibration x0 (clean states known, noise declared).
    confidence : float in [0, 1) or None
        Calibration-conditional confidence of every step's quantile (`conformal_rank`); None or 0:
        the marginal guarantee only (`certify` passes `DEFAULT_CONFIDENCE`).
    """

    name = "conformal-step"

    def __init__(self, level: float = 0.95, noise=None, random_state: int = 0,
                 confidence: float | None = None):
        self.level = level
        self.noise = noise
        self.random_state = random_state
        self.confidence = confidence

    def fit(self, model, train, calibration=None):
        """Score the model's errors on ``calibration`` (``train`` is not used: it is not held out)."""
        check_level(self.level)
        self._confidence()
        _, errors = self._rollouts(model, calibration)
        # per family sorted per step, the families stacked: (n_cal, T_cal+1)
        self.sorted_errors_ = np.concatenate([np.sort(e, axis=0) for e in errors])
        self.n_calibration_ = int(self.sorted_errors_.shape[0])
        return self

    def radius(self, model, x0, u, rollout, x0_set=None, level: float | None = None) -> TubeRadius:
        """Per-step conformal radius ``(T+1,)``; inf beyond the calibration horizon or when the
        calibration set is too small for ``level``. ``x0_set``: only the declared uniform noise box
        around ``x0`` (else ConfigError)."""
        self._check()
        box_text = self._initial_set(x0, x0_set)
        level = check_level(self.level if level is None else level)
        score_level = self._score_level(level)
        T = int(np.asarray(u).shape[-2])
        r = np.full(T + 1, np.inf)
        inflation = self._inflation(level, 1)
        warnings = []
        k = min(T, self.sorted_errors_.shape[1] - 1)
        rows = []
        for part in self._family_slices():  # the largest of the families' quantiles
            n_f = part.stop - part.start
            rank = conformal_rank(n_f, score_level, self._confidence())
            if rank > n_f:
                warnings.append(f"{n_f} calibration trajectories are too few for level {score_level:g} at "
                                f"confidence {self._confidence() or 0:g}: calibrate on more trajectories "
                                "or lower the confidence (certify --confidence 0: marginal)")
                break
            rows.append(self.sorted_errors_[part.start + rank - 1, :k + 1])
        else:
            r[:k + 1] = np.max(rows, axis=0) + inflation
            if T > k:
                warnings.append(f"calibrated only up to step {k}; infinite beyond")
        return TubeRadius(radius=r, method=self.name, guarantee=CALIBRATED,
                          assumption=self._assumption(level, inflation) + box_text,
                          level=level, warnings=tuple(warnings))

    def _assumption(self, level: float, inflation: float) -> str:
        return (self._covered_text(level, inflation) + ", at each step separately (marginal); "
                + self._exchangeable())

    @property
    def assumption(self) -> str:
        self._check()
        return self._assumption(float(self.level), self._inflation(float(self.level), 1))

    def state(self):
        self._check()
        return ({"name": self.name, "level": float(self.level), "n_calibration": self.n_calibration_,
                 "random_state": self.random_state, "confidence": self._confidence(), **self._noise_state()},
                {"sorted_errors": self.sorted_errors_})

    @classmethod
    def from_state(cls, meta, arrays):
        # certificates written before the calibration-conditional rank: marginal (confidence None)
        obj = cls(level=meta["level"], noise=meta.get("noise"), random_state=meta.get("random_state", 0),
                  confidence=meta.get("confidence"))
        obj.sorted_errors_ = np.asarray(arrays["sorted_errors"], dtype=float)
        obj.n_calibration_ = int(meta["n_calibration"])
        obj._restore_noise(meta)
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

    - ``"distance"`` (default; locally weighted): ``s_k = max(c_k p_k, floor_k)`` with
      ``p_k = exp(beta (phi_k - m_k))``, ``phi_k = log(eps + sum_{j<k} memory^(k-1-j) d_j)`` and
      ``d_j`` the mean distance of ``(x_hat_j, u_j)`` to its ``n_neighbors`` nearest points of a
      reference set (the training pairs ``(x, u)``, at most ``max_reference`` of them drawn at random,
      each coordinate standardised; the scale part's own pairs when no training data is given).
      Predictions that run through regions with little training data get a wider tube. ``m_k`` is the
      mean of ``phi_k`` over the scale part, ``beta`` the least-squares slope of ``log e_k`` on
      ``phi_k`` (per-step centred, steps >= 1) over the scale part, ``c_k`` the ``scale_quantile``
      of ``e_k / p_k`` over the scale part at step k, then its running maximum over ``k +- smooth``
      steps; ``floor_k = floor * max_{j <= k} median(c_j p_j)`` (median over the scale part). It was
      one floor from the whole horizon, ``max_k``: a model's error late in it (the calibration runs
      7 s, the data 2 s) set the radius at every step. Measured in memory on `certify`'s calibration
      of eight EDMD models (3-4 states and Van der Pol; 25 tests each under `simulate`'s / a 1 s / a
      2 s square wave, 400 fresh i.i.d.-input / square-wave trajectories): HIV dynamics' radius at 0.2
      s 1320 -> 1.0 (its errors about 0.1), the bicycle's 1.04 -> 0.29, the rigid body's 0.56 ->
      0.17, coupled pendula's 0.18 -> 0.085, Van der Pol, Chua's circuit and the ship the same; tests
      inside at >= 95% of their steps 199 / 199 / 191 -> 199 / 199 / 192 of 200, fresh paths covered
      0.9875-1.0 either way.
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
    query_eps : float >= 0
        The neighbours are found approximately (`scipy.spatial.cKDTree.query`'s ``eps``): the j-th
        returned distance is at most ``1 + query_eps`` times the exact j-th. The scale is then another
        fixed function of the prediction and the inputs, the same at fit and at prediction, so the
        guarantee is unchanged. Measured on the hanging two-link arm's 140 000 queries (6 coordinates,
        5000 reference pairs, one thread): 2.31 s exact, 0.78 s at 0.5, the mean distance the same at
        the median query, at most 24% larger; conformal-path was 45 of `certify`'s 169 s there.
        Certificates written before it restore with 0 (exact).
    random_state : int
        Seed of the split, of the reference subsample and of the noise drawn onto the calibration x0.
    noise : MeasurementNoise, its dict, or None
        The declared measurement noise (see the module docstring).
    confidence : float in [0, 1) or None
        Calibration-conditional confidence of the quantile of the scores (`conformal_rank`); None or
        0: the marginal guarantee only (`certify` passes `DEFAULT_CONFIDENCE`).
    """

    name = "conformal-path"
    SCALES = ("distance", "constant")

    def __init__(self, level: float = 0.95, scale: str = "distance", scale_fraction: float = 0.5,
                 scale_quantile: float = 0.9, smooth: int = 25, floor: float = 0.2, memory: float = 0.95,
                 n_neighbors: int = 5, max_reference: int = 5000, query_eps: float = 0.5,
                 random_state: int = 0, noise=None, confidence: float | None = None):
        self.level = level
        self.scale = scale
        self.scale_fraction = scale_fraction
        self.scale_quantile = scale_quantile
        self.smooth = smooth
        self.floor = floor
        self.memory = memory
        self.n_neighbors = n_neighbors
        self.max_reference = max_reference
        self.query_eps = query_eps
        self.random_state = random_state
        self.noise = noise
        self.confidence = confidence

    # --- options --------------------------------------------------------------------------------

    def _check_options(self) -> None:
        check_level(self.level)
        self._confidence()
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
        if not (isinstance(self.query_eps, int | float) and 0.0 <= self.query_eps < math.inf):
            raise ConfigError(f"query_eps must be a finite number >= 0 (0: exact neighbours), "
                              f"got {self.query_eps!r}")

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
        # every core the caller allows (the same distances; 16 -> 11 s for 1.4 million queries on 2
        # shared cores; a sweep's single-threaded task: one)
        dist, _ = self._tree().query(q.reshape(-1, q.shape[-1]), k=k, eps=float(self.query_eps),
                                     workers=caller_threads())
        dist = dist.reshape(q.shape[0], T, k) if k > 1 else dist.reshape(q.shape[0], T, 1)
        return dist.mean(axis=-1)

    def _log_feature(self, d: np.ndarray) -> np.ndarray:
        """``phi_k = log(eps + sum_{j<k} memory^(k-1-j) d_j)``, d ``(B, T)`` -> ``(B, T+1)``."""
        return np.log(np.maximum(_leaky_sum(d, float(self.memory)), 0.0) + self.eps_)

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
        x_hats, errors = self._rollouts(model, calibration)
        families = calibration_families(calibration)
        rng = np.random.default_rng(self.random_state)
        splits = []
        for e in errors:  # every family split alike into its scale and score parts
            n = e.shape[0]
            n_scale = int(round(self.scale_fraction * n))
            if n_scale < 1 or n - n_scale < 1:
                raise DataError(f"{n} calibration trajectories cannot be split into scale and score parts; "
                                "provide more (e.g. 200)")
            order = rng.permutation(n)
            splits.append((order[:n_scale], order[n_scale:]))
        T = errors[0].shape[1] - 1
        us = [f.u[:, :T] for f in families]
        e_a = np.concatenate([e[a] for e, (a, _) in zip(errors, splits, strict=True)])
        if self.scale == "distance":
            if train is not None and train.n_states == x_hats[0].shape[-1] \
                    and train.n_inputs == families[0].n_inputs:
                pr = train.pairs()
                ref, self.reference_source_ = np.concatenate([pr.x, pr.u], axis=1), "training pairs"
            else:
                ref = np.concatenate([np.concatenate([f.x[a, :T], u[a]], axis=-1)
                                      .reshape(-1, f.n_states + f.n_inputs)
                                      for f, u, (a, _) in zip(families, us, splits, strict=True)])
                self.reference_source_ = "scale-part pairs"
            self._set_reference(ref, rng)
            ds = [self._distances(x, u) for x, u in zip(x_hats, us, strict=True)]
            med = float(np.median(np.concatenate([d[a] for d, (a, _) in zip(ds, splits, strict=True)])))
            # eps: 1e-3 of the typical accumulated distance, so that log stays finite at k = 0
            self.eps_ = max(1e-3 * med / (1.0 - float(self.memory)), 1e-12)
            phis = [self._log_feature(d) for d in ds]
            phi_a = np.concatenate([phi[a] for phi, (a, _) in zip(phis, splits, strict=True)])
            self.feature_mean_ = phi_a.mean(axis=0)
            self.beta_ = _log_slope(e_a[:, 1:], phi_a[:, 1:] - self.feature_mean_[1:])
            ps = [self._relative_scale(phi) for phi in phis]
        else:
            self.beta_, self.eps_ = 0.0, 1.0
            self.feature_mean_ = np.zeros(T + 1)
            ps = [np.ones_like(e) for e in errors]
        p_a = np.concatenate([p[a] for p, (a, _) in zip(ps, splits, strict=True)])
        c = np.quantile(e_a / p_a, self.scale_quantile, axis=0)
        if int(self.smooth) > 0:
            c = maximum_filter1d(c, 2 * int(self.smooth) + 1, mode="nearest")
        self.scale_ = c  # (T_cal+1,)
        # per step, from the steps up to it (causal, as the scale: a prefix's score is at most the path's)
        self.floor_ = np.maximum(float(self.floor) * np.maximum.accumulate(np.median(c * p_a, axis=0)),
                                 1e-12)
        scores = [np.sort(np.max(e[b] / np.maximum(c * p[b], self.floor_), axis=1))
                  for e, p, (_, b) in zip(errors, ps, splits, strict=True)]
        self.sorted_scores_ = np.concatenate(scores)  # per family sorted, the families stacked
        self.family_sizes_ = np.array([v.size for v in scores], dtype=np.int64)
        self.n_calibration_ = int(self.sorted_scores_.size)
        self.n_scale_ = int(e_a.shape[0])
        return self

    def quantile(self, level: float | None = None) -> float:
        """The conformal multiplier q at ``level``: the largest of the calibration families' (inf if a
        family's score set is too small)."""
        self._check()
        level = self.level if level is None else level
        q = 0.0
        for part in self._family_slices():  # the largest of the families' quantiles
            n_f = part.stop - part.start
            rank = conformal_rank(n_f, level, self._confidence())
            if rank > n_f:
                return float("inf")
            q = max(q, float(self.sorted_scores_[part.start + rank - 1]))
        return q

    def scale_along(self, model, x0, u, rollout=None) -> np.ndarray:
        """The scale ``s_k`` (k = 0..min(T, T_cal)) of one prediction, from ``x0 (n,)``, ``u (T, m)``
        and the model's prediction (``rollout``, or ``model.predict(x0, u)`` when None) only."""
        self._check()
        u = np.asarray(u, dtype=float)
        T = int(u.shape[-2])
        K = min(T, self.scale_.size - 1) + 1
        if self.scale == "constant":
            return np.maximum(self.scale_[:K], self.floor_[:K])
        x_hat = np.asarray((model.predict(x0, u) if rollout is None else rollout).x, dtype=float)
        if x_hat.shape != (T + 1, self.reference_.shape[1] - u.shape[-1]):
            raise DimensionError(f"the prediction must be (T+1, n) = ({T + 1}, "
                                 f"{self.reference_.shape[1] - u.shape[-1]}), got {x_hat.shape}")
        if not np.all(np.isfinite(x_hat)):
            raise DataError("the prediction is not finite; no calibrated radius along it")
        phi = self._log_feature(self._distances(x_hat[None, :K], u[None, :K - 1]))[0]
        return np.maximum(self.scale_[:K] * self._relative_scale(phi), self.floor_[:K])

    def _assumption(self, level: float, inflation: float, steps: str) -> str:
        scale = ("a per-step scale" if self.scale == "constant" else
                 "a scale that depends only on the model's prediction, the inputs, the training data and "
                 "a scale part of the calibration set disjoint from the scored part")
        return (self._covered_text(level, inflation) + f", at {steps} at once ({scale}); "
                + self._exchangeable())

    @property
    def assumption(self) -> str:
        self._check()
        K = self.scale_.size
        return self._assumption(float(self.level), self._inflation(float(self.level), K),
                                "all calibrated steps")

    def radius(self, model, x0, u, rollout, x0_set=None, level: float | None = None) -> TubeRadius:
        """``q s_k`` for k = 0..T, ``(T+1,)`` (inf beyond the calibration horizon). ``x0_set`` is not
        supported as the declared uniform noise box around ``x0`` only (else ConfigError)."""
        self._check()
        box_text = self._initial_set(x0, x0_set)
        level = check_level(self.level if level is None else level)
        score_level = self._score_level(level)
        T = int(np.asarray(u).shape[-2])
        q = self.quantile(score_level)
        s = self.scale_along(model, x0, u, rollout)
        r = np.full(T + 1, np.inf)
        k = s.size - 1
        inflation = self._inflation(level, k + 1)
        r[:k + 1] = q * s + inflation
        warnings = []
        if not np.isfinite(q):
            warnings.append(f"{int(np.min(self.family_sizes_))} scoring trajectories (per calibration "
                            "family) are too few for level "
                            f"{score_level:g} at confidence {self._confidence() or 0:g}: calibrate on more "
                            "trajectories or lower the confidence (certify --confidence 0: marginal)")
        if T > k:
            warnings.append(f"calibrated only up to step {k}; infinite beyond")
        return TubeRadius(radius=r, method=self.name, guarantee=CALIBRATED,
                          assumption=self._assumption(level, inflation, f"all steps <= {k}") + box_text,
                          level=level, warnings=tuple(warnings))

    def state(self):
        self._check()
        meta = {"name": self.name, "level": float(self.level), "scale": self.scale,
                "scale_fraction": self.scale_fraction, "scale_quantile": self.scale_quantile,
                "smooth": int(self.smooth), "floor": self.floor, "memory": float(self.memory),
                "n_neighbors": int(self.n_neighbors), "max_reference": int(self.max_reference),
                "query_eps": float(self.query_eps), "random_state": self.random_state,
                "n_calibration": self.n_calibration_, "n_scale": self.n_scale_,
                "beta": float(self.beta_), "eps": float(self.eps_),
                "confidence": self._confidence(), **self._noise_state()}
        arrays = {"scale": self.scale_, "floor": self.floor_, "sorted_scores": self.sorted_scores_}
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
                  max_reference=meta.get("max_reference", 5000),
                  query_eps=meta.get("query_eps", 0.0),  # before: exact neighbours
                  random_state=meta["random_state"],
                  noise=meta.get("noise"), confidence=meta.get("confidence"))  # before: marginal
        obj._check_options()
        obj._restore_noise(meta)
        obj.scale_ = np.asarray(arrays["scale"], dtype=float)
        obj.sorted_scores_ = np.asarray(arrays["sorted_scores"], dtype=float)
        obj.n_calibration_ = int(meta["n_calibration"])
        obj.n_scale_ = int(meta["n_scale"])
        # the floor per step; certificates written before it: one value for all steps
        obj.floor_ = (np.asarray(arrays["floor"], dtype=float) if "floor" in arrays
                      else np.full(obj.scale_.shape, float(meta.get("floor_value", 0.0))))
        obj.beta_ = float(meta.get("beta", 0.0))
        obj.eps_ = float(meta.get("eps", 1.0))
        if obj.scale_.ndim != 1 or obj.floor_.shape != obj.scale_.shape:
            raise DimensionError("conformal-path scale must be a 1-D array and its floor like it")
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


def _leaky_sum(d: np.ndarray, memory: float) -> np.ndarray:
    """``a_k = sum_{j<k} memory^(k-1-j) d_j`` along the last axis, d ``(..., T)`` -> ``(..., T+1)``
    (``a_0 = 0``): scipy.signal.lfilter's one-pole filter to the bit, by its recursion
    ``a_{k+1} = d_k + memory a_k``; importing scipy.signal for it took 0.6 s of a 4 s `predict`."""
    acc = np.zeros(d.shape[:-1] + (d.shape[-1] + 1,))
    for k in range(d.shape[-1]):
        acc[..., k + 1] = d[..., k] + memory * acc[..., k]
    return acc
