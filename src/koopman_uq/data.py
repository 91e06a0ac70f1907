"""Trajectory data: the container every model and certificate consumes, and its `.npz` format.

Shapes: ``x`` is ``(n_traj, T+1, n)``, ``u`` is ``(n_traj, T, m)``. One-step pairs
``(x_k, u_k, x_{k+1})`` are formed within each trajectory, never across the seam of two.
"""

from __future__ import annotations

import json
import os
import zipfile
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from koopman_uq.exceptions import DataError, DimensionError, ModelFileError
from koopman_uq.io import atomic_write

# the optional noise records of a data file, one value per state
NOISE_KEYS = ("noise_std", "noise_bound", "process_noise")


@dataclass(frozen=True)
class Pairs:
    """One-step pairs, flattened over trajectories: ``x (P, n)``, ``u (P, m)``, ``x_next (P, n)``.

    ``trajectory`` and ``step`` give the origin of every pair.
    """

    x: np.ndarray
    u: np.ndarray
    x_next: np.ndarray
    trajectory: np.ndarray
    step: np.ndarray

    def __len__(self) -> int:
        return self.x.shape[0]

    def subset(self, index) -> Pairs:
        """The pairs at ``index`` (an index array, a mask or a slice)."""
        return Pairs(**{k: getattr(self, k)[index] for k in ("x", "u", "x_next", "trajectory", "step")})

    def joined(self, other: Pairs) -> Pairs:
        """These pairs, then ``other``'s, whose trajectories are numbered after these."""
        start = int(self.trajectory.max()) + 1 if len(self) else 0
        return Pairs(**{k: np.concatenate([getattr(self, k), getattr(other, k)])
                        for k in ("x", "u", "x_next", "step")},
                     trajectory=np.concatenate([self.trajectory, other.trajectory + start]))


@dataclass(frozen=True)
class TrajectorySet:
    """Trajectories sampled at a fixed ``dt`` with the input held over each step.

    Parameters
    ----------
    x : array (n_traj, T+1, n)
        States; ``x[i, k]`` is the state of trajectory ``i`` at time ``k * dt``.
    u : array (n_traj, T, m)
        Inputs; ``u[i, k]`` acts from ``k * dt`` to ``(k+1) * dt``.
    dt : float
        Sampling period in seconds (> 0).
    state_names, input_names : tuple of str, optional
        Defaults ``x1..xn`` and ``u1..um``.
    x_true : array (n_traj, T+1, n), optional
        The clean states when ``x`` holds noisy measurements of them. Models are fitted on ``x``
        (what a sensor gives), never on ``x_true``; it serves to check coverage of the true state.
    noise : mapping, optional
        What noise the data carry, per state ``(n,)``: any of ``noise_std`` (Gaussian measurement
        noise), ``noise_bound`` (uniform measurement noise in ``[-B, B]``), ``process_noise``
        (uniform additive disturbance per step in ``[-W, W]``).
    system : mapping, optional
        Provenance: the JSON-able record of the system the data were simulated from (see
        `koopman_uq.systems.system_record`); None for measured data.
    """

    x: np.ndarray
    u: np.ndarray
    dt: float
    state_names: tuple[str, ...] = field(default=())
    input_names: tuple[str, ...] = field(default=())
    x_true: np.ndarray | None = None
    noise: Mapping[str, np.ndarray] = field(default_factory=dict)
    system: Mapping | None = None

    def __post_init__(self) -> None:
        x = np.asarray(self.x, dtype=float)
        u = np.asarray(self.u, dtype=float)
        if x.ndim != 3:
            raise DimensionError(f"x must have shape (n_traj, T+1, n), got rank {x.ndim} {x.shape}")
        if u.ndim != 3:
            raise DimensionError(f"u must have shape (n_traj, T, m), got rank {u.ndim} {u.shape}")
        if u.shape[0] != x.shape[0]:
            raise DimensionError(
                f"x has {x.shape[0]} trajectories but u has {u.shape[0]}: they must match"
            )
        if u.shape[1] != x.shape[1] - 1:
            raise DimensionError(
                f"x has {x.shape[1]} samples per trajectory, so u needs {x.shape[1] - 1} steps; "
                f"got {u.shape[1]}"
            )
        if x.shape[1] < 2:
            raise DataError("each trajectory needs at least 2 samples to form a one-step pair")
        if x.shape[2] < 1 or u.shape[2] < 1:
            raise DimensionError(f"need at least one state and one input, got n={x.shape[2]}, "
                                 f"m={u.shape[2]}")
        for name, arr in (("x", x), ("u", u)):
            if not np.all(np.isfinite(arr)):
                bad = np.argwhere(~np.isfinite(arr))[0]
                raise DataError(f"{name} contains NaN or Inf (first at index {tuple(bad)}); "
                                "remove or repair those samples")
        dt = float(self.dt)
        if not np.isfinite(dt) or dt <= 0:
            raise DataError(f"dt must be a positive finite number of seconds, got {self.dt!r}")
        n, m = x.shape[2], u.shape[2]
        state_names = tuple(self.state_names) or tuple(f"x{i + 1}" for i in range(n))
        input_names = tuple(self.input_names) or tuple(f"u{j + 1}" for j in range(m))
        if len(state_names) != n:
            raise DimensionError(f"{len(state_names)} state_names for {n} states")
        if len(input_names) != m:
            raise DimensionError(f"{len(input_names)} input_names for {m} inputs")
        x_true = None
        if self.x_true is not None:
            x_true = np.array(self.x_true, dtype=float)
            if x_true.shape != x.shape:
                raise DimensionError(f"x_true has shape {x_true.shape} but x has shape {x.shape}: the clean "
                                     "states must match the measurements one for one")
            if not np.all(np.isfinite(x_true)):
                raise DataError("x_true contains NaN or Inf; remove or repair those samples")
            x_true.setflags(write=False)
        noise = {}
        for key, value in dict(self.noise or {}).items():
            if key not in NOISE_KEYS:
                raise DataError(f"unknown noise record {key!r}; the known ones are {list(NOISE_KEYS)}")
            arr = np.array(value, dtype=float)
            if arr.shape != (n,) or not np.all(np.isfinite(arr)) or np.any(arr < 0):
                raise DataError(f"{key} must be {n} finite non-negative values (one per state), got "
                                f"{arr.tolist()}")
            arr.setflags(write=False)
            noise[key] = arr
        system = None
        if self.system is not None:
            try:
                system = json.loads(json.dumps(dict(self.system)))
            except (TypeError, ValueError) as exc:
                raise DataError(f"the system record must be a JSON-able mapping ({exc})") from None
        x.setflags(write=False)
        u.setflags(write=False)
        object.__setattr__(self, "x_true", x_true)
        object.__setattr__(self, "noise", noise)
        object.__setattr__(self, "system", system)
        object.__setattr__(self, "x", x)
        object.__setattr__(self, "u", u)
        object.__setattr__(self, "dt", dt)
        object.__setattr__(self, "state_names", state_names)
        object.__setattr__(self, "input_names", input_names)

    @property
    def n_trajectories(self) -> int:
        return self.x.shape[0]

    @property
    def n_steps(self) -> int:
        """T, the number of input steps per trajectory."""
        return self.u.shape[1]

    @property
    def n_states(self) -> int:
        return self.x.shape[2]

    @property
    def n_inputs(self) -> int:
        return self.u.shape[2]

    @property
    def n_pairs(self) -> int:
        return self.n_trajectories * self.n_steps

    @property
    def states(self) -> np.ndarray:
        """Every state sample, ``(n_traj * (T+1), n)``."""
        return self.x.reshape(-1, self.n_states)

    def pairs(self) -> Pairs:
        """One-step pairs formed within trajectories, ordered trajectory-major."""
        nt, T, n, m = self.n_trajectories, self.n_steps, self.n_states, self.n_inputs
        traj, step = np.divmod(np.arange(nt * T), T)
        return Pairs(
            x=self.x[:, :-1].reshape(-1, n),
            u=self.u.reshape(-1, m),
            x_next=self.x[:, 1:].reshape(-1, n),
            trajectory=traj,
            step=step,
        )

    def subset(self, index) -> TrajectorySet:
        """The trajectories selected by ``index`` (an integer array, slice or boolean mask)."""
        idx = np.arange(self.n_trajectories)[index]
        if idx.size == 0:
            raise DataError("the selected subset holds no trajectory")
        return self._replace(x=self.x[idx], u=self.u[idx],
                             x_true=None if self.x_true is None else self.x_true[idx])

    def joined(self, other: TrajectorySet) -> TrajectorySet:
        """These trajectories followed by those of ``other`` (the same dt, dimensions and length), with
        this set's names, noise and provenance; ``x_true`` where both have it."""
        if (other.dt, other.n_states, other.n_inputs, other.n_steps) != (self.dt, self.n_states,
                                                                        self.n_inputs, self.n_steps):
            raise DimensionError(f"cannot join trajectories of dt={other.dt:g}, n={other.n_states}, "
                                 f"m={other.n_inputs}, T={other.n_steps} to dt={self.dt:g}, "
                                 f"n={self.n_states}, m={self.n_inputs}, T={self.n_steps}")
        both = self.x_true is not None and other.x_true is not None
        return self._replace(x=np.concatenate([self.x, other.x]), u=np.concatenate([self.u, other.u]),
                             x_true=np.concatenate([self.x_true, other.x_true]) if both else None)

    def _replace(self, **changes) -> TrajectorySet:
        """A copy with some fields changed (the rest, noise and provenance included, carried over)."""
        fields = {"x": self.x, "u": self.u, "dt": self.dt, "state_names": self.state_names,
                  "input_names": self.input_names, "x_true": self.x_true, "noise": self.noise,
                  "system": self.system}
        fields.update(changes)
        return TrajectorySet(**fields)

    def split(
        self, fractions: tuple[float, ...] = (0.7, 0.2, 0.1), seed: int = 0
    ) -> tuple[TrajectorySet, ...]:
        """Split by trajectory into parts of the given fractions (shuffled with ``seed``).

        Returns one TrajectorySet per fraction, e.g. ``train, val, test = data.split()``.
        """
        return tuple(self.subset(idx) for idx in self.split_indices(fractions, seed))

    def split_indices(self, fractions: tuple[float, ...] = (0.7, 0.2, 0.1),
                      seed: int = 0) -> tuple[np.ndarray, ...]:
        """The sorted trajectory indices of each part of `split` (same fractions and seed)."""
        fr = np.asarray(fractions, dtype=float)
        if fr.ndim != 1 or fr.size < 1 or np.any(fr <= 0) or not np.isclose(fr.sum(), 1.0):
            raise DataError(f"split fractions must be positive and sum to 1, got {fractions}")
        nt = self.n_trajectories
        counts = np.floor(fr * nt).astype(int)
        counts[0] += nt - counts.sum()
        if np.any(counts < 1):
            raise DataError(f"{nt} trajectories are too few for a split into {fractions}")
        order = np.random.default_rng(seed).permutation(nt)
        bounds = np.concatenate([[0], np.cumsum(counts)])
        return tuple(np.sort(order[a:b]) for a, b in zip(bounds[:-1], bounds[1:], strict=True))

    # --- the .npz format (SPEC §3) ---------------------------------------------------------------

    def save(self, path: str | os.PathLike) -> Path:
        """Write ``x``, ``u``, ``dt``, ``state_names``, ``input_names`` and, when present, ``x_true``,
        the noise records and ``system`` (provenance, as a JSON string) atomically to ``path``."""
        arrays = {"x": self.x, "u": self.u, "dt": np.float64(self.dt),
                  "state_names": np.array(self.state_names, dtype=str),
                  "input_names": np.array(self.input_names, dtype=str)}
        if self.x_true is not None:
            arrays["x_true"] = self.x_true
        arrays.update(self.noise)
        if self.system is not None:
            arrays["system"] = np.array(json.dumps(self.system, sort_keys=True))

        def write(tmp: Path) -> None:
            with open(tmp, "wb") as fh:
                np.savez(fh, **arrays)

        return atomic_write(path, write)

    @classmethod
    def load(cls, path: str | os.PathLike) -> TrajectorySet:
        """Read a data file, validating shapes, finiteness and dt (no pickle)."""
        path = Path(path)
        if not path.is_file():
            raise ModelFileError(f"data file {path} does not exist")
        try:
            with np.load(path, allow_pickle=False) as f:
                missing = [k for k in ("x", "u", "dt") if k not in f.files]
                if missing:
                    raise DataError(f"{path} lacks the array(s) {missing}; a data file needs "
                                    "x (n_traj, T+1, n), u (n_traj, T, m) and dt")
                x, u, dt = f["x"], f["u"], f["dt"]
                names = {k: tuple(str(s) for s in f[k]) for k in ("state_names", "input_names")
                         if k in f.files}
                x_true = f["x_true"] if "x_true" in f.files else None
                noise = {k: f[k] for k in NOISE_KEYS if k in f.files}
                system_text = str(f["system"][()]) if "system" in f.files else None
        except (zipfile.BadZipFile, ValueError, OSError, EOFError) as exc:
            if isinstance(exc, DataError):
                raise
            raise ModelFileError(f"{path} is not a readable .npz data file ({exc})") from exc
        if np.ndim(dt) != 0:
            raise DataError(f"dt in {path} must be a scalar, got shape {np.shape(dt)}")
        if not (np.issubdtype(x.dtype, np.number) and np.issubdtype(u.dtype, np.number)):
            raise DataError(f"x and u in {path} must be numeric arrays")
        system = None
        if system_text is not None:
            try:
                system = json.loads(system_text)
            except ValueError:
                raise DataError(f"the system record in {path} is not valid JSON; drop the key 'system' "
                                "or rewrite the file with `koopman-uq simulate`") from None
            if not isinstance(system, dict):
                raise DataError(f"the system record in {path} must be a JSON object")
        return cls(x, u, float(dt), names.get("state_names", ()), names.get("input_names", ()),
                   x_true=x_true, noise=noise, system=system)
