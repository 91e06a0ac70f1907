"""The interface every Koopman model implements (EDMD and autoencoders alike).

A fitted model holds the lifted linear model ``z+ = A_ z + B_ u`` (the paper's Phi, Gamma for an
autoencoder), a lifting ``lift: x -> z`` and a reconstruction ``decode: z -> x``. Prediction lifts
the initial state once and iterates the linear model; it never re-lifts.
"""

from __future__ import annotations

import abc
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from koopman_uq import linalg
from koopman_uq.data import TrajectorySet
from koopman_uq.exceptions import DimensionError, ModelFileError, NotFittedError
from koopman_uq.io import atomic_write, write_json


@dataclass(frozen=True)
class Rollout:
    """A multi-step prediction.

    ``x`` is ``(..., T+1, n)`` (predicted states, ``x[..., 0]`` the reconstruction of ``x0``),
    ``z`` is ``(..., T+1, N)`` (predicted lifted states), ``t`` is ``(T+1,)`` in seconds.
    """

    t: np.ndarray
    x: np.ndarray
    z: np.ndarray


@dataclass(frozen=True)
class DecoderNetwork:
    """The reconstruction map in physical units, for certification.

    ``x = W_L s_L + b_L`` with ``s_{i+1} = act(W_i s_i + b_i)``, ``s_0 = z``; ``weights`` and
    ``biases`` list all L+1 affine layers (any input/output normalisation folded in). A linear
    decoder (EDMD's C) has a single layer. ``slope`` bounds the activation's slope: (0, 1) for tanh.
    """

    weights: tuple[np.ndarray, ...]
    biases: tuple[np.ndarray, ...]
    activation: str = "tanh"
    slope: tuple[float, float] = (0.0, 1.0)

    @property
    def n_hidden_layers(self) -> int:
        return len(self.weights) - 1

    def __call__(self, z: np.ndarray) -> np.ndarray:
        """Evaluate on ``z`` of shape ``(..., N)`` in float64."""
        s = np.asarray(z, dtype=float)
        for W, b in zip(self.weights[:-1], self.biases[:-1], strict=True):
            s = _ACTIVATIONS[self.activation](s @ W.T + b)
        return s @ self.weights[-1].T + self.biases[-1]


_ACTIVATIONS = {"tanh": np.tanh, "identity": lambda s: s}


class AbstractKoopmanModel(abc.ABC):
    """Base of all Koopman models; scikit-learn conventions (``__init__`` only stores arguments).

    Learned attributes after ``fit``: ``A_ (N, N)``, ``B_ (N, m)``, ``n_states_``, ``n_inputs_``,
    ``n_lifted_``, ``dt_``, ``state_names_``, ``input_names_``, ``fit_info_`` (a dict: condition
    numbers, timings, losses).
    """

    kind: str = "abstract"  # the name written into model.json and accepted by `--model`

    @abc.abstractmethod
    def fit(self, data: TrajectorySet, validation: TrajectorySet | None = None):
        """Fit on the pairs of ``data`` (validation, if given, drives early stopping). Returns self."""

    @abc.abstractmethod
    def lift(self, x: np.ndarray) -> np.ndarray:
        """Lifted states ``(..., N)`` of states ``(..., n)``."""

    @abc.abstractmethod
    def decode(self, z: np.ndarray) -> np.ndarray:
        """Reconstructed states ``(..., n)`` of lifted states ``(..., N)``."""

    @abc.abstractmethod
    def decoder_network(self) -> DecoderNetwork:
        """The decoder as affine layers in physical units (for Lipschitz certification)."""

    @abc.abstractmethod
    def save(self, directory: str | Path) -> Path:
        """Write the model into ``directory`` (model.json + arrays; no pickle), atomically."""

    @classmethod
    @abc.abstractmethod
    def load(cls, directory: str | Path):
        """Read a model written by ``save``; raises ModelFileError on missing/corrupt files."""

    # --- shared behaviour --------------------------------------------------------------------

    def check_fitted(self) -> None:
        if not hasattr(self, "A_"):
            raise NotFittedError(f"this {type(self).__name__} is not fitted yet; call fit() first")

    def predict(self, x0: np.ndarray, u: np.ndarray) -> Rollout:
        """Multi-step prediction from ``x0 (n,)`` or ``(B, n)`` under inputs ``u (T, m)`` or
        ``(B, T, m)``: lift once, iterate ``z+ = A z + B u``, decode every step."""
        self.check_fitted()
        x0 = np.asarray(x0, dtype=float)
        u = np.asarray(u, dtype=float)
        if x0.shape[-1] != self.n_states_ or x0.ndim not in (1, 2):
            raise DimensionError(f"x0 must be ({self.n_states_},) or (B, {self.n_states_}), "
                                 f"got {x0.shape}")
        if u.ndim != x0.ndim + 1 or u.shape[-1] != self.n_inputs_:
            raise DimensionError(f"u must be (T, {self.n_inputs_}) for x0 {x0.shape}, "
                                 f"or (B, T, {self.n_inputs_}) for batched x0; got {u.shape}")
        if x0.ndim == 2 and u.shape[0] != x0.shape[0]:
            raise DimensionError(f"{x0.shape[0]} initial states but {u.shape[0]} input sequences")
        z = self.rollout_lifted(self.lift(x0), u)
        t = np.arange(u.shape[-2] + 1) * self.dt_
        return Rollout(t=t, x=self.decode(z), z=z)

    def rollout_lifted(self, z0: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Iterate the linear model from ``z0 (..., N)``; returns ``(..., T+1, N)``."""
        T = u.shape[-2]
        z = np.empty(z0.shape[:-1] + (T + 1, self.n_lifted_))
        z[..., 0, :] = z0
        Bu = u @ self.B_.T
        At = self.A_.T
        for k in range(T):
            z[..., k + 1, :] = z[..., k, :] @ At + Bu[..., k, :]
        return z

    def residuals(self, data: TrajectorySet) -> np.ndarray:
        """One-step lifted residuals ``w = lift(x+) - A lift(x) - B u`` over the pairs, ``(P, N)``."""
        self.check_fitted()
        zx = self.lift(data.x)  # (n_traj, T+1, N): lift every state once
        w = zx[:, 1:] - zx[:, :-1] @ self.A_.T - data.u @ self.B_.T
        return w.reshape(-1, self.n_lifted_)

    # --- model folders: the parts every model kind shares --------------------------------------

    def _write_folder(self, directory: str | Path, format_version: int, arrays: dict[str, dict],
                      **extra) -> Path:
        """Write each ``arrays[file] = {name: array}`` as an atomic .npz, then ``model.json`` (kind,
        format version, hyperparameters, shapes, names, fit_info, ``extra``) last, so a folder with
        a model.json is complete."""
        self.check_fitted()
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        for file, named in arrays.items():
            def write(p: Path, named=named) -> None:
                with open(p, "wb") as fh:
                    np.savez(fh, **named)

            atomic_write(directory / file, write)
        meta = {
            "kind": self.kind,
            "format_version": format_version,
            "hyperparameters": self.get_params(),
            "n_states": self.n_states_,
            "n_inputs": self.n_inputs_,
            "n_lifted": self.n_lifted_,
            "dt": self.dt_,
            "state_names": list(self.state_names_),
            "input_names": list(self.input_names_),
            **extra,
            "fit_info": self.fit_info_,
        }
        write_json(directory / "model.json", meta)
        return directory

    @classmethod
    def _read_meta(cls, directory: str | Path, format_version: int) -> dict:
        """``model.json`` of a folder written for this kind and format version (ModelFileError else)."""
        meta_path = Path(directory) / "model.json"
        try:
            meta = json.loads(meta_path.read_text(encoding="utf-8"))
            kind, version = meta["kind"], meta["format_version"]
        except FileNotFoundError:
            raise ModelFileError(f"{meta_path} not found: is {directory} a model folder written by "
                                 "`koopman-uq fit`?") from None
        except (json.JSONDecodeError, UnicodeDecodeError, OSError, KeyError, TypeError) as exc:
            raise ModelFileError(f"{meta_path} is corrupt ({type(exc).__name__}: {exc}); "
                                 "re-run `koopman-uq fit`") from exc
        if kind != cls.kind:
            raise ModelFileError(f"{meta_path} holds a {kind!r} model, not {cls.kind!r}; "
                                 "use koopman_uq.models.load_model")
        if version != format_version:
            raise ModelFileError(f"{meta_path} has format_version {version!r}; this koopman-uq reads "
                                 f"version {format_version}: re-run `koopman-uq fit`")
        return meta

    def _restore_common(self, meta: dict, directory: str | Path) -> None:
        """Set the shape, name, dt and fit_info attributes from ``model.json`` (validated)."""
        try:
            n, m, N = int(meta["n_states"]), int(meta["n_inputs"]), int(meta["n_lifted"])
            dt = float(meta["dt"])
            state_names = tuple(str(s) for s in meta["state_names"])
            input_names = tuple(str(s) for s in meta["input_names"])
            fit_info = dict(meta["fit_info"])
        except (KeyError, TypeError, ValueError) as exc:
            raise ModelFileError(f"{Path(directory) / 'model.json'} lacks or garbles a field "
                                 f"({type(exc).__name__}: {exc}); re-run `koopman-uq fit`") from exc
        if not (np.isfinite(dt) and dt > 0) or len(state_names) != n or len(input_names) != m:
            raise ModelFileError(f"{Path(directory) / 'model.json'}: dt or the state/input names do not "
                                 "fit the model's shapes")
        self.n_states_, self.n_inputs_, self.n_lifted_ = n, m, N
        self.dt_ = dt
        self.state_names_, self.input_names_ = state_names, input_names
        self.fit_info_ = fit_info

    @staticmethod
    def _read_arrays(path: Path, shapes: dict[str, tuple[int, ...]]) -> dict[str, np.ndarray]:
        """Arrays of the given names and shapes from an .npz (no pickle), all finite."""
        try:
            with np.load(path, allow_pickle=False) as f:
                arrays = {k: np.asarray(f[k], dtype=float) for k in shapes}
        except FileNotFoundError:
            raise ModelFileError(f"{path} not found; the model folder is incomplete") from None
        except (KeyError, ValueError, OSError, EOFError) as exc:
            raise ModelFileError(f"{path} is not a readable .npz with arrays {sorted(shapes)} "
                                 f"({exc})") from exc
        for name, shape in shapes.items():
            if arrays[name].shape != shape:
                raise ModelFileError(f"{path}: {name} should have shape {shape}, "
                                     f"got {arrays[name].shape}")
            if not np.all(np.isfinite(arrays[name])):
                raise ModelFileError(f"{path}: the stored array {name} contains NaN or Inf")
        return arrays

    @property
    def spectral_radius(self) -> float:
        self.check_fitted()
        return linalg.spectral_radius(self.A_)
