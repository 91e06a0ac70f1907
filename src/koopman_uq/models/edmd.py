"""Extended dynamic mode decomposition with control (Korda & Mezic 2018), the paper's baseline.

Lifting ``z = [x; pi_1(x) .. pi_K(x)]`` with thin-plate RBFs; ``[A B]`` by least squares on the lifted
pairs ``[z_k; u_k] -> z_{k+1}`` and ``C`` by least squares ``z_k -> x_k`` over the same pairs' states
(k < T; one QR factorisation serves both); prediction lifts ``x0`` once and iterates
``z+ = A z + B u``, ``x_hat = C z``.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from koopman_uq.data import TrajectorySet
from koopman_uq.exceptions import ConfigError, DataError, DimensionError, ModelFileError
from koopman_uq.lifting.rbf import KERNELS, RBFLift
from koopman_uq.linalg import LSTSQ_METHODS, check_regression, qr_factor, regress
from koopman_uq.models.base import AbstractKoopmanModel, DecoderNetwork

FORMAT_VERSION = 1
ARRAYS_FILE = "edmd.npz"


def _project_shifted(basis: np.ndarray, Z: np.ndarray, z_last: np.ndarray, T: int) -> np.ndarray:
    """``basis' @ Y`` for the targets ``Y[r] = Z[r + 1]`` within each trajectory of ``T`` pairs and
    ``Y[r] = z_last[i]`` at the last pair ``r = i T + T - 1`` of trajectory ``i``, without forming
    ``Y`` (``basis (P, p)``, ``Z (P, N)``, ``z_last (n_traj, N)``; returns ``(p, N)``)."""
    P = Z.shape[0]
    out = basis[:-1].T @ Z[1:]
    last = np.arange(T - 1, P, T)  # the seams: there the shifted row belongs to the next trajectory
    wrong = np.zeros_like(z_last)
    wrong[:-1] = Z[last[:-1] + 1]
    out += basis[last].T @ (z_last - wrong)
    return out


class EDMD(AbstractKoopmanModel):
    """EDMD with a thin-plate RBF dictionary (N = n + n_centers lifted states).

    Parameters
    ----------
    n_centers : int
        Number of RBFs (the paper: 100, so N = 102 for Van der Pol).
    kernel : {"r2logr", "rlogr"}
        ``r^2 log r`` (canonical, default) or ``r log r`` (as printed in the paper).
    ridge : float
        Tikhonov weight (>= 0) of the least-squares fits (on the column-scaled features; it applies
        to ``[A B]`` and ``C`` alike). 0 is plain least squares, as in the paper.
    random_state : int
        Seed of the RBF centers.
    domain : {"unit", "data"} or (low, high)
        Box of the RBF centers (see `RBFLift`): "unit" ``[-1, 1]^n`` is the paper's; use "data" (the
        training states' bounding box) for data in other units.
    lstsq_method : {"auto", "householder", "cholqr2"}
        QR factorisation of the least-squares problem (see `koopman_uq.linalg`); every choice is
        numerically sound, "auto" is the fastest one that is.
    regression : {"lstsq", "tls", "fb"}
        How ``[A B]`` is fitted: plain least squares (the paper's), total least squares with the
        inputs exact (`koopman_uq.linalg.tls`), or forward-backward least squares
        (`koopman_uq.linalg.forward_backward`): for measured, noisy states, whose errors bias least
        squares toward a too-damped A. ``C`` is least squares either way (the state is lifted first,
        so it is ``[I 0]``).
    n_threads : int or None
        Cap on the BLAS threads during ``fit`` (threadpoolctl; restored afterwards). None (default)
        leaves the setting alone. On a machine shared with other busy processes, 1 avoids the
        threads' spin-waiting and is often several times faster.

    Learned attributes: ``A_ (N, N)``, ``B_ (N, m)``, ``C_ (n, N)``, ``lift_`` (the fitted `RBFLift`),
    ``n_states_``, ``n_inputs_``, ``n_lifted_``, ``dt_``, ``state_names_``, ``input_names_`` and
    ``fit_info_`` (timings in s, condition number and rank of the scaled data matrix, the QR method,
    ``C_identity_error = max |C - [I 0]|``, the one-step lifted residual RMS on the validation data).
    """

    kind = "edmd"

    def __init__(self, n_centers: int = 100, kernel: str = "r2logr", ridge: float = 0.0,
                 random_state: int = 0, domain="unit", lstsq_method: str = "auto",
                 n_threads: int | None = None, regression: str = "lstsq"):
        self.n_centers = n_centers
        self.kernel = kernel
        self.ridge = ridge
        self.random_state = random_state
        self.domain = domain
        self.lstsq_method = lstsq_method
        self.n_threads = n_threads
        self.regression = regression

    def get_params(self) -> dict:
        domain = self.domain
        if not isinstance(domain, str):
            domain = [np.asarray(b, dtype=float).tolist() for b in domain]
        return {"n_centers": self.n_centers, "kernel": self.kernel, "ridge": self.ridge,
                "random_state": self.random_state, "domain": domain, "lstsq_method": self.lstsq_method,
                "n_threads": self.n_threads, "regression": self.regression}

    def _check_params(self) -> None:
        if self.kernel not in KERNELS:
            raise ConfigError(f"unknown kernel {self.kernel!r}; choose one of {KERNELS}")
        if self.lstsq_method not in LSTSQ_METHODS:
            raise ConfigError(f"unknown lstsq_method {self.lstsq_method!r}; choose one of {LSTSQ_METHODS}")
        ridge = self.ridge
        if isinstance(ridge, bool) or not isinstance(ridge, int | float) or not (0 <= ridge < np.inf):
            raise ConfigError(f"ridge must be a finite number >= 0, got {self.ridge!r}")
        check_regression(self.regression, ridge)
        K = self.n_centers
        if isinstance(K, bool) or not isinstance(K, int | np.integer) or K < 1:
            raise ConfigError(f"n_centers must be a positive integer, got {K!r}")
        t = self.n_threads
        if t is not None and (isinstance(t, bool) or not isinstance(t, int | np.integer) or t < 1):
            raise ConfigError(f"n_threads must be None or a positive integer, got {t!r}")

    def fit(self, data: TrajectorySet, validation: TrajectorySet | None = None) -> EDMD:
        """Fit on the one-step pairs of ``data`` (pairs within trajectories only).

        ``validation``, if given, is only evaluated (one-step residual RMS in ``fit_info_``): EDMD has
        no iterative training to stop early.
        """
        self._check_params()
        if self.n_threads is None:
            return self._fit(data, validation)
        from threadpoolctl import threadpool_limits

        with threadpool_limits(limits=int(self.n_threads), user_api="blas"):
            return self._fit(data, validation)

    def _fit(self, data: TrajectorySet, validation: TrajectorySet | None) -> EDMD:
        t_start = time.perf_counter()
        c_start = time.process_time()
        if not isinstance(data, TrajectorySet):
            raise DataError(f"data must be a TrajectorySet, got {type(data).__name__}")
        n, m = data.n_states, data.n_inputs
        N = n + int(self.n_centers)
        if data.n_pairs < N + m:
            raise DataError(f"{data.n_pairs} one-step pairs are fewer than the {N + m} lifted features "
                            f"plus inputs to fit (n_centers={self.n_centers}); provide more data or "
                            "use fewer centers")
        if validation is not None:
            self._check_compatible(validation, n, m, "validation")
        lift = RBFLift(n_centers=int(self.n_centers), kernel=self.kernel, domain=self.domain,
                       include_state=True, random_state=self.random_state).fit(data.x)
        t0 = time.perf_counter()
        T = data.n_steps
        # every state is lifted once, straight into the feature matrix [z_k, u_k] (P, N+m); the
        # targets z_{k+1} are the next rows of that matrix, except at the last step of each
        # trajectory, whose target is the lift of the trajectory's final state (z_last)
        features = np.empty((data.n_pairs, N + m), order="F")  # Fortran order: faster Cholesky-QR2
        lift.transform(data.x[:, :-1].reshape(-1, n), out=features[:, :N])
        features[:, N:] = data.u.reshape(-1, m)
        z_last = lift.transform(data.x[:, -1])  # (n_traj, N)
        t_lift = time.perf_counter() - t0
        t0 = time.perf_counter()
        factor = qr_factor(features, ridge=float(self.ridge), method=self.lstsq_method)
        t_factor = time.perf_counter() - t0
        t0 = time.perf_counter()
        if self.regression != "lstsq":  # noisy states: errors in the lifted regressors too
            targets = np.empty((data.n_pairs, N))
            targets[:-1] = features[1:, :N]
            targets[T - 1::T] = z_last
            AB = regress(features, targets, regression=self.regression, exact_columns=range(N, N + m),
                         method=self.lstsq_method).coef
        else:
            AB = factor.solve_projected(_project_shifted(factor.basis, features[:, :N], z_last, T)).coef
        # C on the leading N columns (z_k alone) of the same factorisation; the state is lifted
        # first, so the targets are those columns and the solution is [I 0] up to rounding
        C = factor.solve(features[:, :n], n_leading=N).coef.T
        t_solve = time.perf_counter() - t0
        self.lift_ = lift
        self.A_ = np.ascontiguousarray(AB[:N].T)
        self.B_ = np.ascontiguousarray(AB[N:].T)
        self.C_ = np.ascontiguousarray(C)
        self.n_states_, self.n_inputs_, self.n_lifted_ = n, m, N
        self.dt_ = data.dt
        self.state_names_, self.input_names_ = data.state_names, data.input_names
        info = {
            "n_pairs": data.n_pairs,
            "n_trajectories": data.n_trajectories,
            "n_features": N + m,
            "condition": factor.condition,
            "rank": factor.rank,
            "lstsq_method": factor.method,
            "regression": self.regression,
            "ridge": float(self.ridge),
            "C_identity_error": float(np.max(np.abs(C - np.eye(n, N)))),
            "spectral_radius": self.spectral_radius,
            "lift_time_s": t_lift,
            "factor_time_s": t_factor,
            "solve_time_s": t_solve,
        }
        if validation is not None:
            Wv = self.residuals(validation)
            info["residual_rms_validation"] = float(np.sqrt(np.mean(Wv * Wv)))
        info["fit_time_s"] = time.perf_counter() - t_start
        info["fit_cpu_time_s"] = time.process_time() - c_start
        info["blas_threads"] = self.n_threads
        self.fit_info_ = info
        return self

    def _check_compatible(self, data: TrajectorySet, n: int, m: int, what: str) -> None:
        if not isinstance(data, TrajectorySet):
            raise DataError(f"{what} must be a TrajectorySet, got {type(data).__name__}")
        if (data.n_states, data.n_inputs) != (n, m):
            raise DimensionError(f"{what} has n={data.n_states}, m={data.n_inputs}; the training data "
                                 f"have n={n}, m={m}")

    def lift(self, x: np.ndarray) -> np.ndarray:
        """Lifted states ``(..., N)`` of ``x (..., n)``."""
        self.check_fitted()
        return self.lift_.transform(x)

    def decode(self, z: np.ndarray) -> np.ndarray:
        """``x_hat = C z``: ``(..., N)`` -> ``(..., n)``."""
        self.check_fitted()
        z = np.asarray(z, dtype=float)
        if z.shape[-1:] != (self.n_lifted_,):
            raise DimensionError(f"z must have shape (..., {self.n_lifted_}), got {z.shape}")
        return z @ self.C_.T

    def decoder_network(self) -> DecoderNetwork:
        """The linear decoder as a single affine layer ``x = C z`` (Lipschitz constant ``||C||_2``)."""
        self.check_fitted()
        return DecoderNetwork(weights=(self.C_.copy(),), biases=(np.zeros(self.n_states_),),
                              activation="identity", slope=(1.0, 1.0))

    # --- files -------------------------------------------------------------------------------

    def save(self, directory: str | Path) -> Path:
        """Write ``edmd.npz`` (A, B, C, centers) and ``model.json`` (kind, format version,
        hyperparameters, shapes, names, fit_info), each atomically, ``model.json`` last."""
        self.check_fitted()
        arrays = {"A": self.A_, "B": self.B_, "C": self.C_, "centers": self.lift_.centers_}
        lifting = {"type": "thin-plate RBF", "kernel": self.kernel, "include_state": True,
                   "n_centers": int(self.lift_.centers_.shape[0])}
        return self._write_folder(directory, FORMAT_VERSION, {ARRAYS_FILE: arrays}, lifting=lifting,
                                  files={"arrays": ARRAYS_FILE})

    @classmethod
    def load(cls, directory: str | Path) -> EDMD:
        """Read a model folder written by `save` (no pickle). Missing/corrupt files -> ModelFileError."""
        directory = Path(directory)
        meta = cls._read_meta(directory, FORMAT_VERSION)
        try:
            hp = dict(meta["hyperparameters"])
            if not isinstance(hp["domain"], str):
                hp["domain"] = tuple(hp["domain"])
            model = cls(**hp)
            model._check_params()
            arrays_file = meta["files"]["arrays"]
        except (KeyError, TypeError, ValueError, ConfigError) as exc:
            raise ModelFileError(f"{directory / 'model.json'} lacks or garbles a field "
                                 f"({type(exc).__name__}: {exc}); re-run `koopman-uq fit`") from exc
        model._restore_common(meta, directory)
        n, m, N = model.n_states_, model.n_inputs_, model.n_lifted_
        f = cls._read_arrays(directory / arrays_file,
                             {"A": (N, N), "B": (N, m), "C": (n, N), "centers": (N - n, n)})
        model.lift_ = RBFLift(kernel=model.kernel, centers=f["centers"], include_state=True).fit(
            np.zeros((1, n)))
        model.A_, model.B_, model.C_ = f["A"], f["B"], f["C"]
        return model
