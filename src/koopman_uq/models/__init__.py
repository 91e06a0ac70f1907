"""Koopman models behind one interface: see `AbstractKoopmanModel`."""

from koopman_uq.models.base import AbstractKoopmanModel, DecoderNetwork, Rollout

__all__ = ["AbstractKoopmanModel", "DecoderNetwork", "Rollout"]

import importlib
import json
from pathlib import Path

from koopman_uq.exceptions import ConfigError, ModelFileError

# kind -> "module:Class"; imported lazily so EDMD users never import torch.
MODEL_KINDS = {
    "edmd": "koopman_uq.models.edmd:EDMD",
    "autoencoder": "koopman_uq.models.autoencoder:AutoencoderKoopman",
}


def model_class(kind: str) -> type[AbstractKoopmanModel]:
    """The model class registered under ``kind`` (``edmd`` or ``autoencoder``)."""
    try:
        module, name = MODEL_KINDS[kind].split(":")
    except KeyError:
        raise ConfigError(f"unknown model kind {kind!r}; choose one of {sorted(MODEL_KINDS)}") from None
    return getattr(importlib.import_module(module), name)


def load_model(directory: str | Path) -> AbstractKoopmanModel:
    """Load any saved model; dispatches on the ``kind`` recorded in ``directory/model.json``."""
    meta_path = Path(directory) / "model.json"
    try:
        kind = json.loads(meta_path.read_text(encoding="utf-8"))["kind"]
    except FileNotFoundError:
        raise ModelFileError(f"{meta_path} not found: is {directory} a model folder written by "
                             "`koopman-uq fit`?") from None
    except (json.JSONDecodeError, KeyError, TypeError, UnicodeDecodeError) as exc:
        raise ModelFileError(f"{meta_path} is corrupt ({exc}); re-run `koopman-uq fit`") from exc
    return model_class(kind).load(directory)


__all__ += ["MODEL_KINDS", "load_model", "model_class"]
