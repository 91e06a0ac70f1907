"""Trajectory data: the container every model and certificate consumes, and its `.npz` format.

Shapes: ``x`` is ``(n_traj, T+1, n)``, ``u`` is ``(n_traj, T, m)``. One-step pairs
``(x_k, u_k, x_{k+1})`` are formed within each trajectory, never across the seam of two.
"""

from __future__ import annotations

import os
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from koopman_uq.exceptions import DataError, DimensionError, ModelFileError
from koopman_uq.io import atomic_write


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
    """

    x: np.ndarray
    u: np.ndarray
    dt: float
    state_names: tuple[str, ...] = field(default=())
    input_names: tuple[str, ...] = field(default=())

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
        x.setflags(write=False)
        u.setflags(write=False)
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
        return TrajectorySet(self.x[idx], self.u[idx], self.dt, self.state_names, self.input_names)

    def split(
        self, fractions: tuple[float, ...] = (0.7, 0.2, 0.1), seed: int = 0
    ) -> tuple[TrajectorySet, ...]:
        """Split by trajectory into parts of the given fractions (shuffled with ``seed``).

        Returns one TrajectorySet per fraction, e.g. ``train, val, test = data.split()``.
        """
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
        return tuple(self.subset(np.sort(order[a:b])) for a, b in zip(bounds[:-1], bounds[1:], strict=True))

    # --- the .npz format (SPEC §3) ---------------------------------------------------------------

    def save(self, path: str | os.PathLike) -> Path:
        """Write ``x``, ``u``, ``dt``, ``state_names``, ``input_names`` atomically to ``path``."""

        def write(tmp: Path) -> None:
            with open(tmp, "wb") as fh:
                np.savez(
                    fh,
                    x=self.x,
                    u=self.u,
                    dt=np.float64(self.dt),
                    state_names=np.array(self.state_names, dtype=str),
                    input_names=np.array(self.input_names, dtype=str),
                )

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
        except (zipfile.BadZipFile, ValueError, OSError, EOFError) as exc:
            if isinstance(exc, DataError):
                raise
            raise ModelFileError(f"{path} is not a readable .npz data file ({exc})") from exc
        if np.ndim(dt) != 0:
            raise DataError(f"dt in {path} must be a scalar, got shape {np.shape(dt)}")
        if not (np.issubdtype(x.dtype, np.number) and np.issubdtype(u.dtype, np.number)):
            raise DataError(f"x and u in {path} must be numeric arrays")
        return cls(x, u, float(dt), names.get("state_names", ()), names.get("input_names", ()))
