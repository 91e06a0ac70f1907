"""Named exceptions. Each subclasses a builtin so callers can catch either."""


class KoopmanUQError(Exception):
    """Base class of every error raised on purpose by koopman-uq."""


class DimensionError(KoopmanUQError, ValueError):
    """An array has the wrong rank or shape, or two arrays do not match."""


class DataError(KoopmanUQError, ValueError):
    """Data are non-finite, too few, or otherwise unusable (e.g. a non-positive dt)."""


class ConfigError(KoopmanUQError, ValueError):
    """An unknown option, system, model kind or configuration key, or a bad hyperparameter."""


class NotFittedError(KoopmanUQError, ValueError):
    """A model was used before `fit` was called."""


class ModelFileError(KoopmanUQError, OSError):
    """A model or certificate file is missing, corrupt or of an unknown format version."""


class UnstableModelError(KoopmanUQError, RuntimeError):
    """The lifted matrix is not Schur stable, or no invariant-set outer approximation exists."""


class CertificationError(KoopmanUQError, RuntimeError):
    """A bound could not be certified: an SDP failed or was infeasible, or a check did not pass."""
