"""Measurement noise on recorded states and the seed streams of all noise.

Every kind of noise draws from its own child of ``SeedSequence(seed)`` (children 0 and 1 are the
initial states and the inputs of `random_dataset`), so adding noise never changes x0 or u.
"""

from __future__ import annotations

import numpy as np

from koopman_uq.data import TrajectorySet
from koopman_uq.exceptions import ConfigError
from koopman_uq.systems.base import noise_vector

# children of SeedSequence(seed): 0 initial states, 1 inputs (random_dataset), then the noise streams
_MEASUREMENT_CHILD, _PROCESS_CHILD = 2, 3


def noise_rng(seed: int, kind: str) -> np.random.Generator:
    """The generator of ``kind`` ("measurement" or "process") noise for data seeded by ``seed``."""
    child = {"measurement": _MEASUREMENT_CHILD, "process": _PROCESS_CHILD}[kind]
    return np.random.default_rng(np.random.SeedSequence(int(seed)).spawn(child + 1)[child])


def add_measurement_noise(data: TrajectorySet, rng: np.random.Generator, std=None,
                          bound=None) -> TrajectorySet:
    """``data`` with measurement noise on every recorded state: Gaussian with standard deviation
    ``std`` or uniform in ``[-bound, bound]`` (each a scalar or one value per state; give one).

    The result has ``x`` = the noisy measurements, ``x_true`` = the clean states of ``data`` and the
    noise record (``noise_std`` or ``noise_bound``) beside any it had. x ``(n_traj, T+1, n)``.
    """
    if (std is None) == (bound is None):
        raise ConfigError("give exactly one of noise std (--noise-std) and noise bound (--noise-bound)")
    if data.x_true is not None:
        raise ConfigError("the data already carry measurement noise (x_true is set); add noise to clean data")
    from koopman_uq.noise import measurement_noise  # the one noise model (it imports this package)

    n = data.n_states
    key = "noise_std" if std is not None else "noise_bound"
    level = noise_vector(std if std is not None else bound, n, key)
    noise = measurement_noise(std=std, bound=bound, n_states=n).sample(rng, data.x.shape[:-1])
    return data._replace(x=data.x + noise, x_true=data.x, noise={**data.noise, key: level})
