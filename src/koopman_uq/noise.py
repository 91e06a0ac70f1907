"""A declared measurement-noise model: what the calibrated tubes and the evaluation assume of the sensors.

``y_k = x_k + v_k`` with ``v_k`` independent across steps and trajectories and independent of the
state and the inputs:

- ``"gaussian"``: ``v_k ~ N(0, diag(std^2))``, ``std (n,)`` per state;
- ``"uniform"``: ``v_k`` uniform in the box ``[-bound, bound]``, ``bound (n,)`` per state (every
  measurement then lies within ``bound`` of the true state: the guarantee that the sound tubes use).

`measurement_noise` builds one from the command-line options (a scalar or one value per state),
rejecting a negative or non-finite value and a vector of the wrong length with one-line errors
(`koopman_uq.systems.base.noise_vector`, the check of `simulate`'s noise options);
`noise_from_data` reads the noise record of a data file written by `simulate --noise-std/--noise-bound`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from koopman_uq.exceptions import ConfigError
from koopman_uq.systems.base import noise_vector

KINDS = ("gaussian", "uniform")
_PARAM = {"gaussian": "noise_std", "uniform": "noise_bound"}


@dataclass(frozen=True)
class MeasurementNoise:
    """Additive measurement noise on every recorded state (see the module docstring).

    kind : "gaussian" (``scale`` = standard deviation) or "uniform" (``scale`` = bound).
    scale : (n,) per state, >= 0.
    """

    kind: str
    scale: np.ndarray

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ConfigError(f"noise kind must be one of {KINDS}, got {self.kind!r}")
        s = np.atleast_1d(np.asarray(self.scale, dtype=float))
        s = noise_vector(s, s.size, _PARAM[self.kind]).copy()
        s.setflags(write=False)
        object.__setattr__(self, "scale", s)

    @property
    def n_states(self) -> int:
        return int(self.scale.size)

    @property
    def is_zero(self) -> bool:
        return bool(np.all(self.scale == 0))

    def check_states(self, n: int) -> MeasurementNoise:
        """This noise for ``n`` states (a single value is broadcast); DimensionError otherwise."""
        scale = self.scale[0] if self.scale.size == 1 else self.scale
        return MeasurementNoise(self.kind, noise_vector(scale, int(n), _PARAM[self.kind]))

    def sample(self, rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
        """Noise ``shape + (n,)`` drawn with ``rng``."""
        size = tuple(shape) + (self.n_states,)
        if self.kind == "gaussian":
            return rng.standard_normal(size) * self.scale
        return rng.uniform(-1.0, 1.0, size) * self.scale

    def norm_bound(self) -> float:
        """A sure bound on ``||v||_2``: ``||bound||_2`` (uniform) or inf (Gaussian)."""
        return float(np.linalg.norm(self.scale)) if self.kind == "uniform" else float("inf")

    def norm_quantile(self, p: float) -> float:
        """A number c with ``P(||v||_2 <= c) >= p``.

        Uniform: the sure bound. Gaussian: ``||v||^2 <= max(std)^2 chi2_n``, so
        ``c = max(std) sqrt(chi2_n^-1(p))`` (exact for equal standard deviations, conservative
        otherwise).
        """
        if self.kind == "uniform" or self.is_zero:
            return self.norm_bound() if self.kind == "uniform" else 0.0
        from scipy.stats import chi2

        return float(self.scale.max() * np.sqrt(chi2.ppf(p, self.n_states)))

    def describe(self) -> str:
        vals = ",".join(f"{v:g}" for v in self.scale)
        if self.kind == "gaussian":
            return (f"Gaussian measurement noise N(0, diag(std^2)) with std = [{vals}], independent "
                    "across steps and trajectories and of the state")
        return (f"uniform measurement noise in [-b, b] with b = [{vals}], independent across steps "
                "and trajectories and of the state")

    def to_dict(self) -> dict:
        return {"kind": self.kind, "scale": [float(v) for v in self.scale], "model": self.describe()}

    @classmethod
    def from_dict(cls, d: dict | None) -> MeasurementNoise | None:
        return None if d is None else cls(d["kind"], d["scale"])


def measurement_noise(std=None, bound=None, n_states: int | None = None) -> MeasurementNoise | None:
    """The declared noise from ``std`` (Gaussian) or ``bound`` (uniform), each a scalar or ``(n,)``;
    None when neither is given. ``n_states`` broadcasts a scalar and checks the length."""
    if std is not None and bound is not None:
        raise ConfigError("declare either noise_std (Gaussian) or noise_bound (uniform), not both")
    if std is None and bound is None:
        return None
    noise = MeasurementNoise("gaussian", std) if std is not None else MeasurementNoise("uniform", bound)
    return noise if n_states is None else noise.check_states(int(n_states))


def noise_from_data(data) -> MeasurementNoise | None:
    """The measurement noise a TrajectorySet records (``noise_std`` or ``noise_bound``), or None."""
    rec = getattr(data, "noise", None) or {}
    std, bound = rec.get("noise_std"), rec.get("noise_bound")
    if std is None and bound is None:
        return None
    return measurement_noise(std=std, bound=bound, n_states=data.n_states)
