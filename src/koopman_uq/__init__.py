"""koopman-uq: Koopman-operator models with certified uncertainty sets."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("koopman-uq")
except PackageNotFoundError:  # running from a source tree without installation
    __version__ = "0.0.0"

__all__ = ["__version__"]
