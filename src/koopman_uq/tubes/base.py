"""The interface of every uncertainty-set method ("tube") around a multi-step prediction.

A tube method is an estimator: ``fit`` learns what it needs from data (residuals, constants,
calibration scores); ``radius`` returns, for one prediction, a bound on ``||x_k - x_hat_k||_2`` at
every step. Sound methods state the assumption under which the bound is a guarantee; calibrated
methods state their level and exchangeability assumption.

Initial sets: ``radius(..., x0_set=None)``. With ``x0_set`` None the true trajectory starts at
``x0`` exactly; with a `koopman_uq.sets.Box` of possible true initial states (normally centred at
the measured ``x0``; the prediction ``rollout`` still starts from ``x0``), a sound method bounds
``||x_k - x_hat_k||_2`` for every true trajectory that starts anywhere in the box (under its stated
assumption), and a method that cannot raises ConfigError saying so. Fitted methods serialise to a JSON-able
dict plus named float arrays (written by the certificate into ``certificate.json`` / ``.npz``).
"""

from __future__ import annotations

import abc
import importlib
from dataclasses import dataclass, field

import numpy as np

from koopman_uq.exceptions import ConfigError

SOUND = "sound"
CALIBRATED = "calibrated"
# Neither sound nor calibrated: reported for comparison only (e.g. the paper's own mRPI set, which
# omits the reconstruction error).
ESTIMATE = "estimate"


@dataclass(frozen=True)
class TubeRadius:
    """Radii of the uncertainty set D along one prediction.

    radius : (T+1,) upper bound on ``||x_k - x_hat_k||_2``; ``inf`` where the method gives none.
    lower : (T+1,) or None, a lower bound on the same maximum over the set (how loose the
        upper bound can be), where the method computes one.
    """

    radius: np.ndarray
    method: str
    guarantee: str  # SOUND, CALIBRATED or ESTIMATE
    assumption: str
    lower: np.ndarray | None = None
    level: float | None = None  # coverage level of a calibrated tube
    warnings: tuple[str, ...] = field(default=())

    def horizon(self, dt: float, threshold: float = 1.0) -> float:
        """Time (s) before the radius first exceeds ``threshold`` (the "certified horizon")."""
        above = np.flatnonzero(~(self.radius <= threshold))
        k = above[0] if above.size else self.radius.size
        return float(max(k - 1, 0) * dt) if above.size else float((self.radius.size - 1) * dt)


class AbstractTubeMethod(abc.ABC):
    """Base of all tube methods. ``__init__`` only stores options (scikit-learn style)."""

    name: str = "abstract"
    guarantee: str = SOUND
    model_free: bool = False  # see AbstractModelFreeTube

    @abc.abstractmethod
    def fit(self, model, train, calibration=None):
        """Learn from ``train`` (TrajectorySet; residual sets are taken on it) and optionally a
        held-out ``calibration`` TrajectorySet. Returns self."""

    @abc.abstractmethod
    def radius(self, model, x0: np.ndarray, u: np.ndarray, rollout, x0_set=None) -> TubeRadius:
        """Radii along the prediction ``rollout = model.predict(x0, u)`` (u is (T, m)); with
        ``x0_set`` (a Box) for every true initial state in it (see the module docstring)."""

    @abc.abstractmethod
    def state(self) -> tuple[dict, dict[str, np.ndarray]]:
        """The fitted state as (JSON-able metadata, named float arrays)."""

    @classmethod
    @abc.abstractmethod
    def from_state(cls, meta: dict, arrays: dict[str, np.ndarray]):
        """Rebuild a fitted method from ``state()``'s output."""


class AbstractModelFreeTube(AbstractTubeMethod):
    """A tube of the true state that ignores the model (the reach tubes): its fit and its reach sets
    along given inputs are the same for every model, so they are computed once and shared.

    ``propagate(x0, u, x0_set=None)`` returns the reach sets ``(steps, message)`` that ``radius`` turns
    into radii around a prediction (cached per process, ``_propagations``); ``remember`` puts one
    computed elsewhere (another process, another machine) into that cache.
    """

    model_free = True
    _propagations = None  # the subclass's `koopman_uq.tubes._common.PropagationCache`

    @abc.abstractmethod
    def propagate(self, x0: np.ndarray, u: np.ndarray, x0_set=None) -> tuple[list, str | None]:
        """The reach sets from ``x0`` (or the Box ``x0_set``) under ``u (T, m)``, and why they stop."""

    @abc.abstractmethod
    def _propagation_key(self, x0: np.ndarray, u: np.ndarray, x0_set=None) -> tuple:
        """The cache key of a propagation (the fitted state, x0 or the box, u)."""

    def remember(self, x0: np.ndarray, u: np.ndarray, result: tuple[list, str | None], x0_set=None) -> None:
        """Use ``result`` (`propagate`'s output for the same arguments) instead of propagating here."""
        self._propagations.put(self._propagation_key(x0, u, x0_set), result)


# name -> "module:Class", imported lazily. Add a line here for every new method.
TUBE_METHODS: dict[str, str] = {}
TUBE_METHODS["paper-box"] = "koopman_uq.tubes.paper:PaperBoxTube"
TUBE_METHODS["paper-mrpi"] = "koopman_uq.tubes.paper:PaperMRPITube"
TUBE_METHODS["hull"] = "koopman_uq.tubes.hull:HullTube"
TUBE_METHODS["reach"] = "koopman_uq.tubes.reach:ReachTube"
TUBE_METHODS["reach-kd"] = "koopman_uq.tubes.reach_kd:KDReachTube"
TUBE_METHODS["conformal-step"] = "koopman_uq.tubes.conformal:ConformalStepTube"
TUBE_METHODS["conformal-path"] = "koopman_uq.tubes.conformal:ConformalPathTube"


def tube_method_class(name: str) -> type[AbstractTubeMethod]:
    try:
        module, cls = TUBE_METHODS[name].split(":")
    except KeyError:
        raise ConfigError(f"unknown tube method {name!r}; choose one of {sorted(TUBE_METHODS)}") from None
    return getattr(importlib.import_module(module), cls)
