"""Autoencoder Koopman models: the paper's reconstruction autoencoder and a prediction-trained variant.

Architecture (the paper's, SPEC §1): with the state min-max normalised to ``[-1, 1]`` on the training
data, ``xn = (x - c) / s``,

    encoder  z = tanh(E1 tanh(E0 xn + e0) + e1)           (n -> n1 -> N)
    decoder  x = s * (D1 tanh(D0 z + d0)) + c             (N -> n1 -> n, last layer linear, no bias)

and the lifted linear model ``z+ = Phi z + Gamma u`` (``A_``, ``B_``) by least squares on the encoded
pairs of the training trajectories (QR on the data matrix, `koopman_uq.linalg.lstsq`).

``training="reconstruction"`` is the paper: the network minimises the mean squared reconstruction error
(normalised units) plus ``rho * sum(W**2)`` over the weight matrices (not the biases), with full-batch
L-BFGS (strong Wolfe line search) and early stopping on the validation split. The paper used MATLAB's
scaled conjugate gradient, another full-batch second-order-flavoured method; L-BFGS is its closest
analogue in PyTorch.

``training="koopman"`` first trains the reconstruction network (``pretrain_iter`` L-BFGS iterations; by
default exactly the paper's model of the same seed), then trains encoder and decoder for linear
predictability over long horizons in the style of Lusch, Kutz & Brunton (2018) and Otto & Rowley (2019):
Adam (seeded, deterministic on CPU; the network in ``dtype``, the linear part in float64) on mini-batches of
prediction windows cut from the training trajectories, in a curriculum of growing horizons (default ``(T/2,
T)`` for trajectories of T steps: (100, 200) on the paper's data, windows starting every T/4 steps), for up
to ``max_iter`` epochs with a geometrically decaying learning rate, on reconstruction + one-step latent
linearity + multi-step prediction in state space through the decoder. Inside the loss (Phi, Gamma) are the
regularised least squares on the batch's encoded pairs, differentiable in the encoder
(``joint_linear="lstsq"``; free trained matrices, ``"free"``, diverged: see `AutoencoderKoopman`). After
every epoch the model that `fit` would return (Phi, Gamma by the final least squares on every training pair)
is validated by the error of its rollouts over the full validation trajectories (``validation_horizon``,
default their length: 200 steps on the paper's data, from each encoded x0) and by its spectral radius. The
kept epoch (epoch 0 = the pretrained network included) is the one with the lowest validation error among
those whose refitted Phi has spectral radius <= 1 + ``STABILITY_TOL`` (1e-3), if any: a model that validates
slightly better over 200 steps but grows over the 700-step test and the certificates' horizons is the wrong
choice, and the tolerance leaves admissible the radii 1 to 1 + 3e-4 that the least squares of these tanh
features gives routinely (every fit of the table below, both modes). Passing over a better unstable epoch,
or returning an unstable model because no epoch was stable, is logged as a warning; the radii are in
``fit_info_`` (``spectral_radius``, ``stable``, ``joint.spectral_radius_best``, per epoch in ``history``).
``joint_patience`` epochs without improvement end a stage. Afterwards Phi and Gamma are re-fitted by least
squares on the final encoder (``koopman_matrices="lstsq"``, default), so that ``A_``/``B_`` are the
least-squares model of the lifted data exactly as for the paper's model (the residual analysis of the
certificates assumes that); the matrices of the joint loss (on all windows of the last stage) are kept as
``Phi_trained_``/``Gamma_trained_`` and the difference is recorded in ``fit_info_["koopman_vs_lstsq"]``.
``joint_optimizer="lbfgs"`` keeps the earlier full-batch L-BFGS joint phase with free (Phi, Gamma).

Measured (the network then in float64 during the Adam phase; `benchmarks/autoencoder_table.py`:
paper's data, split (0.7, 0.2, 0.1) seed 0, the full 700-trajectory training split, seeds 0, 1, 2,
defaults; one thread per fit, two fits at a time on 2 cores
that also ran other work, load 3-4: fit times about 3x those at load 1-2 with 2 threads, below). Paper's
7 s test, mean ± std over seeds; val = MSE of the 200-step rollouts of the 200 validation trajectories
from their x0 (in units of the training min-max half-range), the long-horizon figure that does not hinge
on one test:

    model           ME x1          ME x2          MSE x1  MSE x2  val      fit s  peak MiB
    EDMD r2logr     0.201 ± 0.073  0.452 ± 0.078  0.006   0.019   4.29e-3    2     567
    EDMD rlogr      0.600 ± 0.091  0.638 ± 0.063  0.076   0.045   1.40e-2    2     567
    AE20 recon      0.341 ± 0.043  0.616 ± 0.012  0.022   0.040   1.56e-2   18     468
    AE20 koopman    0.302 ± 0.079  0.568 ± 0.050  0.016   0.032   1.08e-2  102     545
    AE60 recon      0.246 ± 0.023  0.474 ± 0.029  0.014   0.035   8.04e-3   98     759
    AE60 koopman    0.244 ± 0.018  0.513 ± 0.045  0.012   0.034   6.36e-3  254     846
    AE100 recon     0.289 ± 0.045  0.477 ± 0.056  0.018   0.038   8.58e-3  133    1108
    AE100 koopman   0.237 ± 0.023  0.543 ± 0.036  0.013   0.037   7.77e-3  300    1187
    paper: EDMD 0.350 / 0.497 (MSE 0.013 / 0.028), AE20 0.753 / 0.698 (0.108 / 0.081),
           AE60 0.203 / 0.460 (0.009 / 0.026), AE100 0.255 / 0.465 (0.010 / 0.025)

The prediction training lowers the validation rollout error at every size and seed (mean -31 %, -21 %,
-9 % for n1 = 20, 60, 100; spectral radii 1 to 1 + 1.2e-4), but it does not beat EDMD (r^2 log r, val
4.3e-3) and, on the single 7 s test, neither EDMD nor the paper's AE60 / AE100 on x2; the 7 s test is
fragile: the same seed trained with 2 instead of 1 torch thread (float32 reductions in another order)
gave AE60 koopman ME 0.192 / 0.452, val 5.2e-3 (`benchmarks/autoencoder_train.py`) against 0.262 / 0.565,
val 6.4e-3 here. Idle-ish (load 1-2), 2 threads: n1 = N = 60 koopman fit 93 s (pretraining 25 s, joint
phase 64 s), peak RSS 846 MiB; reconstruction 28 s, 752 MiB.

What made the difference (n1 = N = 60, seed 0, joint phase from the seed's reconstruction model, val
7.75e-3 to 7.77e-3 before it; single-threaded on the loaded machine): 50-step windows (the former
defaults, batch 512, lr 3e-4) validated on 50-step windows improved those (7.0e-5 -> 6.4e-5) but not the
test, and on the former 150-trajectory subsample its AE60 model's 200-step validation error was within
the spread of the reconstruction models'. Full-length 200-step windows (one per trajectory, from its x0):
val 7.3e-3 (batch 64, lr 1e-3, 30 epochs), 6.6e-3 (batch 16, lr 3e-3, 10 epochs), 6.9e-3 (the same, 30
epochs). Curricula with windows starting mid-trajectory: (50, 100, 200) with stride 50, 30 epochs: 5.0e-3
(273 s); (100, 200): 5.3e-3 (batch 16, 20 epochs, 147 s), 5.6e-3 (batch 32, same cost per epoch). The
gain appears in the 100-step stage (windows from steps 0, 50, 100: presumably because more of them start
near the limit cycle, where the test lives); the 200-step stage helps some runs (kept epochs in the
table: 15-18 of 20 for n1 = 20, 7-17 for 60, 2-15 for 100), and validation errors jump by 10-20 % between
epochs, which the epoch selection absorbs. Reconstruction iterations: 300 instead of 100 lower the
reconstruction validation MSE 5-11x but not the rollout error (n1 = 20, 3 seeds: val 1.59e-2 vs 1.56e-2;
n1 = 60 seed 0: 9.3e-3 vs 7.75e-3), so 100 stays the default although it is not convergence (the loss
still falls at 300).

Numerics (earlier measurements, still the reason for the design): the final truncated least squares on
the tanh features (cond ~1e12, numerical rank 44-58) predicts 50-step validation windows ~6x better than
a ridge-regularised fit (relative ridge 1e-12): its accuracy lives in barely excited directions, and any
Adam step on free matrices (or a float32 rounding of Phi, which moved its spectral radius from 1.0000 to
1.46) destroys it; hence float64 and the in-loop least squares.

Training runs in torch (``dtype`` float32 by default: see `AutoencoderKoopman`); the fitted model is
stored and evaluated in numpy float64, so `lift`, `decode`, `decoder_network` and saved files do not need
torch and agree to rounding.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from koopman_uq.data import TrajectorySet
from koopman_uq.exceptions import ConfigError, DataError, DimensionError, ModelFileError, NotFittedError
from koopman_uq.io import atomic_write
from koopman_uq.linalg import check_regression, lstsq, regress, spectral_radius
from koopman_uq.models.base import AbstractKoopmanModel, DecoderNetwork

logger = logging.getLogger(__name__)

FORMAT_VERSION = 1
TRAINING_MODES = ("reconstruction", "koopman")
KOOPMAN_MATRICES = ("lstsq", "trained")
JOINT_OPTIMIZERS = ("adam", "lbfgs")
STABILITY_TOL = 1e-3  # koopman training prefers epochs whose refitted Phi has spectral radius <= 1 + this
DTYPES = ("float32", "float64")

# Network parameter names (also the safetensors keys); weights are (out, in), as in torch.
_NET_KEYS = ("encoder.0.weight", "encoder.0.bias", "encoder.1.weight", "encoder.1.bias",
             "decoder.0.weight", "decoder.0.bias", "decoder.1.weight")
_WEIGHT_KEYS = ("encoder.0.weight", "encoder.1.weight", "decoder.0.weight", "decoder.1.weight")
_KOOPMAN_KEYS = ("koopman.Phi", "koopman.Gamma")

ProgressFn = Callable[[int, int, str], None]
_BAD_LOSS = 1e30  # returned to L-BFGS for trial points whose loss overflowed


class AutoencoderKoopman(AbstractKoopmanModel):
    """Autoencoder lifting + least-squares linear model in the lifted space (an estimator).

    Parameters
    ----------
    hidden : int
        n1, the width of the encoder's and the decoder's hidden tanh layer (paper: 20, 60, 100).
    lifted : int or None
        N, the lifted dimension (the encoder's tanh output); None means ``N = hidden`` (SPEC §1).
    training : {"reconstruction", "koopman"}
        The paper's reconstruction-only training, or joint training for linear predictability.
    random_state : int
        Seed of the weight initialisation (and of ``subsample``). Same seed, same weights on CPU.
    device : str
        Torch device for training ("cpu", "cuda", "cuda:1", ...); checked for availability.
    progress : callable or None
        ``progress(n_done, n_total, message)`` after every validation check (iterations of L-BFGS);
        None (default) reports nothing.
    rho : float
        Weight of the L2 penalty ``rho * sum(W**2)`` over all weight matrices of the network.
    max_iter : int or None
        Maximum number of L-BFGS iterations (koopman training: Adam epochs of the joint phase, or its
        L-BFGS iterations with ``joint_optimizer="lbfgs"``). None: 100 for reconstruction, 20 for the
        joint phase. The reconstruction loss still falls at 100 iterations, but the multi-step
        prediction of the least-squares model does not improve with it (measured in the module
        docstring): 100 is not convergence of the reconstruction, and is kept on that measurement.
        Training to convergence (``max_iter=1000``: early stopping after 570 iterations for n1 = N =
        60, seed 0, full split) took 91 s on 2 idle cores (100 iterations: 29 s; 300: 49 s), with
        validation reconstruction loss 2.4e-7 (3.6e-6 at 100) and 7 s test ME 0.279 / 0.437
        (0.275 / 0.535 at 100, 0.216 / 0.443 at 300): one seed and one test; the 200-step validation
        rollouts did not improve with 300 iterations (module docstring).
    patience : int
        Early stopping: stop after this many validation checks without improvement (needs validation).
    check_every : int
        L-BFGS iterations between validation checks.
    min_delta : float
        Relative decrease of the validation loss that counts as an improvement.
    history_size : int
        L-BFGS memory.
    dtype : {"float32", "float64"}
        Training precision. float32 is the default: on CPU it is ~1.5x faster per full-batch pass, and the
        L-BFGS line search works on loss decreases far above float32 rounding at the iteration counts
        used here (the loss is a mean of O(1e5) terms, summed blockwise by torch). The trained weights
        are then frozen in float64, which defines the model (least squares, lift, decode, certificates).
        The koopman mode's Adam phase runs the network in ``dtype`` and (Phi, Gamma), their in-loop
        least squares and the latent rollouts always in float64: n1 = N = 60, seed 0, 20 epochs from
        the same pretrained network, 200-step validation MSE 6.9e-3 against 6.3e-3 all in float64
        (within the 10-20 % jitter between epochs), CPU time 79 s against 109 s (1.4x; load 4-6).
    pretrain_iter : int
        Koopman training: L-BFGS iterations of reconstruction-only pretraining (early-stopped like the
        paper's model) before the joint training of up to ``max_iter`` epochs. The default, 100, is the
        reconstruction default: the pretrained network is then exactly the paper's model of the same
        seed, which the joint phase can only replace by one that validates better (epoch 0).
    init_ridge : float or None
        Koopman training: Tikhonov weight of the least-squares fit (on every training pair) that
        initialises (Phi, Gamma) for the joint phase; None (default): ``ridge``, i.e. the same fit as the
        final refit.
    horizon : int, sequence of int, or None
        Koopman training: prediction window length in steps. A non-decreasing sequence such as
        ``(50, 100, 200)`` is a curriculum: the Adam epochs are split into equal stages, one per horizon
        (each stage restarts the early-stopping count). None (default): ``(T // 2, T)`` for training
        trajectories of T steps, (100, 200) on the paper's data: the half-length windows (starts every
        T/4 steps) give the measured gain, the full-length stage fine-tunes (module docstring). The
        L-BFGS joint phase uses the last horizon.
    validation_horizon : int or None
        Koopman training: length of the validation rollouts (back-to-back windows of the validation
        trajectories, each started from the encoded true state) whose error selects the epoch; None
        (default): the full length of the validation trajectories, i.e. one rollout per trajectory.
    loss_weights : (float, float, float)
        Koopman training: weights of (reconstruction, one-step latent linearity, multi-step prediction).
    koopman_matrices : {"lstsq", "trained"}
        Koopman training: whether ``A_, B_`` are the least-squares fit on the final encoder (default,
        consistent with the paper's model and the residual analysis) or the jointly trained Phi, Gamma.
        Both are evaluated and recorded in ``fit_info_["koopman_vs_lstsq"]``.
    ridge : float
        Tikhonov weight of the least-squares fit of ``[Phi Gamma]`` (0 = plain least squares).
    regression : {"lstsq", "tls", "fb"}
        The final fit of ``[Phi Gamma]`` on the encoded pairs: least squares, total least squares
        with the inputs exact (`koopman_uq.linalg.tls`), or forward-backward least squares
        (`koopman_uq.linalg.forward_backward`); the last two for noisy measured states, ridge 0.
    subsample : int or None
        Optional, explicit: train the network on this many training trajectories (seeded choice); the
        least-squares fit still uses every training pair. None (default) uses all of them.
    state_stride : int
        The reconstruction training (the paper's model, and the koopman mode's pretraining) takes its
        full-batch loss over every ``state_stride``-th state of every training trajectory (all
        trajectories, a regular subset of their states); validation and every least squares use all
        states. 1 (default) = every state. Stride 4 (35 000 of the paper's 140 700 training states):
        3.7x faster at n1 = 100, 200-step validation MSE over 3 seeds 8.4e-3 vs 8.5e-3 with every
        state (n1 = 100), 8.5e-3 vs 8.0e-3 (60), 1.48e-2 vs 1.55e-2 (20); the reproduction uses 8
        (another 1.6x, 3 % higher: paper.toml).
    chunk_size : int or None
        The full-batch loss and gradient are accumulated over groups of whole trajectories of about
        this many states (exact, not mini-batching: intermediate arrays stay in cache, ~1.5-2x faster on
        CPU); None evaluates all data at once.
    n_threads : int or None
        Torch intra-op threads during ``fit`` (restored afterwards); None chooses by the network's width
        (`training_threads`: one for widths below 256, else torch's setting).
    joint_optimizer : {"adam", "lbfgs"}
        Koopman training: the joint phase by Adam on seeded mini-batches of prediction windows (default)
        or by full-batch L-BFGS (the earlier method; it stopped after 2-4 iterations on the paper's data).
    learning_rate, lr_decay : float
        Adam: initial learning rate, decayed geometrically to ``lr_decay * learning_rate`` at the last
        epoch.
    batch_size : int
        Adam: prediction windows per step (default 16: measured better than 32 at the same cost per
        epoch on the paper's data; the cost is the arithmetic, not the number of steps).
    window_stride : int or None
        Adam: training windows of ``horizon`` steps start every ``window_stride`` steps of every training
        trajectory; None: ``horizon // 2``.
    joint_linear : {"lstsq", "free"}
        Adam: (Phi, Gamma) inside the joint loss are the regularised least-squares fit on the batch's
        encoded pairs, differentiable in the encoder (Otto & Rowley 2019; default), or free parameters
        trained by Adam at ``koopman_lr_factor * learning_rate``. Measured: free matrices started from
        the least-squares fit diverge after one epoch even at ``learning_rate=1e-5`` (the truncated
        least-squares Phi of tanh features is extremely sensitive to the encoder).
    joint_patience : int
        Adam: early stopping after this many epochs without improvement of the validation error (the
        first epochs often raise it before it falls below the pretrained network's).
    joint_ridge : float
        Adam, ``joint_linear="lstsq"``: Tikhonov weight relative to the mean squared feature column norm.
    koopman_lr_factor : float
        Adam, ``joint_linear="free"``: learning-rate factor of (Phi, Gamma).

    Learned attributes: ``A_ (N, N)``, ``B_ (N, m)``, ``weights_`` (dict of float64 arrays, keys as in
    the safetensors file), ``x_min_``, ``x_max_`` (n,) (the normalisation), ``Phi_trained_``,
    ``Gamma_trained_`` (koopman training only), plus those of `AbstractKoopmanModel`.
    """

    kind = "autoencoder"

    def __init__(
        self,
        hidden: int = 60,
        lifted: int | None = None,
        training: str = "reconstruction",
        random_state: int = 0,
        device: str = "cpu",
        progress: ProgressFn | None = None,
        *,
        rho: float = 1e-7,
        max_iter: int | None = None,
        patience: int = 4,
        check_every: int = 5,
        min_delta: float = 1e-4,
        history_size: int = 50,
        dtype: str = "float32",
        horizon: int | tuple[int, ...] | None = None,
        validation_horizon: int | None = None,
        pretrain_iter: int = 100,
        init_ridge: float | None = None,
        loss_weights: tuple[float, float, float] = (1.0, 1.0, 1.0),
        koopman_matrices: str = "lstsq",
        ridge: float = 0.0,
        subsample: int | None = None,
        state_stride: int = 1,
        chunk_size: int | None = 16384,
        n_threads: int | None = None,
        joint_optimizer: str = "adam",
        learning_rate: float = 3e-3,
        lr_decay: float = 0.03,
        batch_size: int = 16,
        window_stride: int | None = None,
        koopman_lr_factor: float = 0.01,
        joint_linear: str = "lstsq",
        joint_ridge: float = 1e-12,
        joint_patience: int = 10,
        regression: str = "lstsq",
    ) -> None:
        self.hidden = hidden
        self.lifted = lifted
        self.training = training
        self.random_state = random_state
        self.device = device
        self.progress = progress
        self.rho = rho
        self.max_iter = max_iter
        self.patience = patience
        self.check_every = check_every
        self.min_delta = min_delta
        self.history_size = history_size
        self.dtype = dtype
        self.horizon = tuple(horizon) if isinstance(horizon, (list, tuple)) else horizon
        self.validation_horizon = validation_horizon
        self.pretrain_iter = pretrain_iter
        self.init_ridge = init_ridge
        self.loss_weights = loss_weights
        self.koopman_matrices = koopman_matrices
        self.ridge = ridge
        self.subsample = subsample
        self.state_stride = state_stride
        self.chunk_size = chunk_size
        self.n_threads = n_threads
        self.joint_optimizer = joint_optimizer
        self.learning_rate = learning_rate
        self.lr_decay = lr_decay
        self.batch_size = batch_size
        self.window_stride = window_stride
        self.koopman_lr_factor = koopman_lr_factor
        self.joint_linear = joint_linear
        self.joint_ridge = joint_ridge
        self.joint_patience = joint_patience
        self.regression = regression

    # --- hyperparameters ---------------------------------------------------------------------

    def get_params(self) -> dict[str, Any]:
        """The constructor arguments (JSON-able ones; ``progress`` is left out)."""
        return {
            "hidden": self.hidden, "lifted": self.lifted, "training": self.training,
            "random_state": self.random_state, "device": self.device, "rho": self.rho,
            "max_iter": self.max_iter, "patience": self.patience, "check_every": self.check_every,
            "min_delta": self.min_delta, "history_size": self.history_size, "dtype": self.dtype,
            "horizon": list(self.horizon) if isinstance(self.horizon, tuple) else self.horizon,
            "validation_horizon": self.validation_horizon, "pretrain_iter": self.pretrain_iter,
            "init_ridge": self.init_ridge,
            "loss_weights": list(self.loss_weights),
            "koopman_matrices": self.koopman_matrices, "ridge": self.ridge, "subsample": self.subsample,
            "state_stride": self.state_stride,
            "chunk_size": self.chunk_size, "n_threads": self.n_threads,
            "joint_optimizer": self.joint_optimizer, "learning_rate": self.learning_rate,
            "lr_decay": self.lr_decay, "batch_size": self.batch_size, "window_stride": self.window_stride,
            "koopman_lr_factor": self.koopman_lr_factor, "joint_linear": self.joint_linear,
            "joint_ridge": self.joint_ridge, "joint_patience": self.joint_patience,
            "regression": self.regression,
        }

    @property
    def max_iterations(self) -> int:
        """``max_iter`` as resolved (None -> 100 for reconstruction; for the joint koopman phase 60 Adam
        epochs, or 60 L-BFGS iterations with ``joint_optimizer="lbfgs"``)."""
        if self.max_iter is not None:
            return int(self.max_iter)
        return 100 if self.training == "reconstruction" else 20

    def training_threads(self) -> int:
        """Torch threads of ``fit``: ``n_threads``, else chosen by the work's size (`engine.threads_for`:
        one for the paper's widths, whose small products gain little from a second thread while a core
        shared with another busy process slowed a 2-thread fit 7x, issue 13)."""
        if self.n_threads is not None:
            return int(self.n_threads)
        import torch

        from koopman_uq.engine import threads_for

        return threads_for(max(int(self.hidden), self.n_lifted), torch.get_num_threads())

    def pretraining_params(self) -> dict[str, Any]:
        """What determines the reconstruction training (the paper's model, or the koopman mode's
        pretraining): a reconstruction model whose dict equals a koopman model's can be its
        ``pretrained`` network."""
        keys = ("hidden", "lifted", "random_state", "device", "rho", "patience", "check_every", "min_delta",
                "history_size", "dtype", "subsample", "state_stride", "chunk_size", "n_threads")
        out = {k: getattr(self, k) for k in keys}
        out["lifted"] = self.n_lifted
        out["iterations"] = int(self.pretrain_iter) if self.training == "koopman" else self.max_iterations
        return out

    def _pretrained_start(self, pretrained: AutoencoderKoopman, x_min, x_max, net_data):
        """``(params, phase record)`` of ``pretrained`` as this model's pretraining (checked)."""
        if self.training != "koopman" or self.joint_optimizer != "adam":
            raise ConfigError("pretrained= applies to training='koopman' with joint_optimizer='adam'; "
                              "drop it for this model")
        if getattr(pretrained, "training", None) != "reconstruction" or not hasattr(pretrained, "weights_"):
            raise ConfigError("pretrained= must be a fitted reconstruction AutoencoderKoopman")
        mine, theirs = self.pretraining_params(), pretrained.pretraining_params()
        differ = sorted(k for k in mine if mine[k] != theirs[k])
        if differ:
            raise ConfigError(f"pretrained= was trained with other options ({differ}: "
                              f"{[theirs[k] for k in differ]} vs {[mine[k] for k in differ]}); "
                              "fit it with this model's pretraining options or drop pretrained=")
        info = pretrained.fit_info_
        phase = info.get("reconstruction_phase")
        same_data = (np.array_equal(pretrained.x_min_, x_min) and np.array_equal(pretrained.x_max_, x_max)
                     and info.get("n_train_states") == int(net_data.n_trajectories * (net_data.n_steps + 1)))
        if phase is None or not same_data:
            raise ConfigError("pretrained= was fitted on other data (or by an older version without its "
                              "training record); fit it on this data or drop pretrained=")
        params = {k: np.array(pretrained.weights_[k], dtype=float) for k in _NET_KEYS}
        return params, {**phase, "history": list(info.get("history", [])), "pretrained_from":
                        "the reconstruction model of the same seed and options (its training reused)"}

    def horizons_for(self, n_steps: int) -> tuple[int, ...]:
        """The curriculum stages of the joint phase for training trajectories of ``n_steps`` steps:
        ``horizon`` as a tuple, or for ``horizon=None`` ``(n_steps // 2, n_steps)``."""
        if self.horizon is None:
            return tuple(sorted({max(1, int(n_steps) // 2), int(n_steps)}))
        return self.horizon if isinstance(self.horizon, tuple) else (int(self.horizon),)

    @property
    def n_lifted(self) -> int:
        """N as configured (``lifted``, or ``hidden`` when ``lifted`` is None)."""
        return int(self.hidden if self.lifted is None else self.lifted)

    def _validate_params(self) -> None:
        def positive_int(name: str, value: Any, fix: str) -> None:
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
                raise ConfigError(f"{name} must be an integer >= 1, got {value!r}; {fix}")

        positive_int("hidden", self.hidden, "the paper uses 20, 60 or 100")
        if self.lifted is not None:
            positive_int("lifted", self.lifted, "or pass None for lifted = hidden")
        if self.training not in TRAINING_MODES:
            raise ConfigError(f"training must be one of {TRAINING_MODES}, got {self.training!r}")
        if self.koopman_matrices not in KOOPMAN_MATRICES:
            raise ConfigError(f"koopman_matrices must be one of {KOOPMAN_MATRICES}, "
                              f"got {self.koopman_matrices!r}")
        if self.dtype not in DTYPES:
            raise ConfigError(f"dtype must be one of {DTYPES}, got {self.dtype!r}")
        if isinstance(self.random_state, bool) or not isinstance(self.random_state, (int, np.integer)) \
                or self.random_state < 0:
            raise ConfigError(f"random_state must be a non-negative integer seed, got {self.random_state!r}")
        if self.joint_optimizer not in JOINT_OPTIMIZERS:
            raise ConfigError(f"joint_optimizer must be one of {JOINT_OPTIMIZERS}, "
                              f"got {self.joint_optimizer!r}")
        if self.joint_linear not in ("lstsq", "free"):
            raise ConfigError(f"joint_linear must be 'lstsq' or 'free', got {self.joint_linear!r}")
        for name in ("rho", "min_delta", "ridge", "init_ridge", "joint_ridge"):
            value = getattr(self, name)
            if name == "init_ridge" and value is None:
                continue
            if not isinstance(value, (int, float, np.floating)) or not math.isfinite(value) or value < 0:
                raise ConfigError(f"{name} must be a finite number >= 0, got {value!r}")
        check_regression(self.regression, self.ridge)
        if self.max_iter is not None:
            positive_int("max_iter", self.max_iter, "e.g. 100, or None for the default")
        positive_int("patience", self.patience, "the number of validation checks without improvement")
        positive_int("check_every", self.check_every, "L-BFGS iterations between validation checks")
        positive_int("history_size", self.history_size, "the L-BFGS memory, e.g. 50")
        if self.horizon is None:
            pass
        elif isinstance(self.horizon, tuple):
            if not self.horizon:
                raise ConfigError("horizon must be an integer >= 1 or a non-empty sequence of them, got ()")
            for h in self.horizon:
                positive_int("horizon", h, "the prediction window in steps, e.g. 50 or (50, 100, 200)")
            if list(self.horizon) != sorted(self.horizon):
                raise ConfigError(f"a horizon curriculum must be non-decreasing, got {self.horizon!r}; "
                                  "e.g. (50, 100, 200)")
        else:
            positive_int("horizon", self.horizon, "the prediction window in steps, e.g. 50")
        if self.validation_horizon is not None:
            positive_int("validation_horizon", self.validation_horizon,
                         "or None for the full validation trajectories")
        positive_int("pretrain_iter", self.pretrain_iter, "reconstruction iterations before joint training")
        positive_int("batch_size", self.batch_size, "prediction windows per Adam step, e.g. 512")
        positive_int("joint_patience", self.joint_patience, "Adam epochs without improvement, e.g. 10")
        if self.window_stride is not None:
            positive_int("window_stride", self.window_stride, "or None for horizon // 2")
        for name, value in (("learning_rate", self.learning_rate), ("lr_decay", self.lr_decay),
                            ("koopman_lr_factor", self.koopman_lr_factor)):
            if isinstance(value, bool) or not isinstance(value, (int, float, np.floating)) \
                    or not math.isfinite(value) or value <= 0 or (name == "lr_decay" and value > 1):
                bound = " and <= 1" if name == "lr_decay" else ""
                raise ConfigError(f"{name} must be a finite number > 0{bound}, got {value!r}")
        lw = tuple(self.loss_weights)
        if len(lw) != 3 or not all(isinstance(w, (int, float)) and math.isfinite(w) and w >= 0 for w in lw) \
                or lw[0] == 0 and lw[2] == 0:
            raise ConfigError("loss_weights must be three finite numbers >= 0 (reconstruction, linearity, "
                              "prediction), not both reconstruction and prediction 0; "
                              f"got {self.loss_weights!r}")
        if self.subsample is not None:
            positive_int("subsample", self.subsample, "or None to train on every trajectory")
        positive_int("state_stride", self.state_stride, "1 trains the reconstruction on every state")
        if self.chunk_size is not None:
            positive_int("chunk_size", self.chunk_size, "or None to evaluate the loss in one piece")
        if self.n_threads is not None:
            positive_int("n_threads", self.n_threads, "or None to keep torch's setting")
        if self.progress is not None and not callable(self.progress):
            raise ConfigError(f"progress must be None or a callable (n_done, n_total, message), "
                              f"got {type(self.progress).__name__}")
        if not isinstance(self.device, str):
            raise ConfigError(f"device must be a string such as 'cpu' or 'cuda', got {self.device!r}")

    def _torch_device(self):
        import torch

        try:
            dev = torch.device(self.device)
        except (RuntimeError, TypeError) as exc:
            raise ConfigError(f"device {self.device!r} is not a torch device ({exc}); use 'cpu' or "
                              "'cuda'") from None
        if dev.type == "cuda":
            if not torch.cuda.is_available():
                raise ConfigError(f"device {self.device!r} requested but CUDA is not available in this "
                                  f"torch build ({torch.__version__}) or machine; use device='cpu'")
            if dev.index is not None and dev.index >= torch.cuda.device_count():
                raise ConfigError(f"device {self.device!r}: only {torch.cuda.device_count()} CUDA "
                                  "device(s) visible")
        elif dev.type == "mps":
            if not (hasattr(torch.backends, "mps") and torch.backends.mps.is_available()):
                raise ConfigError(f"device {self.device!r} requested but MPS is not available; use 'cpu'")
            if self.dtype == "float64":
                raise ConfigError("MPS does not support float64; use dtype='float32' or device='cpu'")
        elif dev.type != "cpu":
            raise ConfigError(f"device {self.device!r} is not supported; use 'cpu' or 'cuda'")
        return dev

    # --- fitting -----------------------------------------------------------------------------

    def fit(self, data: TrajectorySet, validation: TrajectorySet | None = None, *,
            pretrained: AutoencoderKoopman | None = None) -> AutoencoderKoopman:
        """Train the network on ``data`` (early stopping on ``validation``) and fit ``[Phi Gamma]``.

        ``data`` and ``validation`` are `TrajectorySet` s with ``x (n_traj, T+1, n)``,
        ``u (n_traj, T, m)``. Without ``validation`` the network trains for ``max_iter`` iterations (or
        until L-BFGS converges) and the final weights are kept. Returns self.

        pretrained : koopman training only: a reconstruction model fitted on the same ``data`` and
            ``validation`` whose training equals this model's pretraining (`pretraining_params`); its
            network replaces the pretraining, which it reproduces exactly (the same seed, options and
            thread count give the same weights), so a reproduction that fits both modes trains it once.
        """
        import torch

        self._validate_params()
        if not isinstance(data, TrajectorySet):
            raise DataError(f"data must be a TrajectorySet, got {type(data).__name__}")
        if validation is not None:
            if not isinstance(validation, TrajectorySet):
                raise DataError("validation must be a TrajectorySet or None, "
                                f"got {type(validation).__name__}")
            if (validation.n_states, validation.n_inputs) != (data.n_states, data.n_inputs):
                raise DimensionError(f"validation has n={validation.n_states}, m={validation.n_inputs} but "
                                     f"the training data n={data.n_states}, m={data.n_inputs}")
        if self.training == "koopman":
            if max(self.horizons_for(data.n_steps)) > data.n_steps:
                raise ConfigError(f"horizon={self.horizon} exceeds the {data.n_steps} steps of the training "
                                  "trajectories; choose horizon <= the trajectory length")
            if validation is not None and (self.validation_horizon or 0) > validation.n_steps:
                raise ConfigError(f"validation_horizon={self.validation_horizon} exceeds the "
                                  f"{validation.n_steps} steps of the validation trajectories; choose it <= "
                                  "their length, or None for the full length")
            if validation is not None and self.joint_optimizer == "lbfgs" \
                    and max(self.horizons_for(data.n_steps)) > validation.n_steps:
                raise ConfigError(f"horizon={self.horizon} exceeds the {validation.n_steps} steps of the "
                                  "validation trajectories (the L-BFGS joint phase validates on the "
                                  "training loss); choose horizon <= their length")
        device = self._torch_device()
        t_start = time.perf_counter()

        x_min = data.states.min(axis=0)
        x_max = data.states.max(axis=0)
        if np.any(x_max - x_min <= 0):
            bad = [data.state_names[i] for i in np.flatnonzero(x_max - x_min <= 0)]
            raise DataError(f"state(s) {bad} are constant over the training data: min-max normalisation "
                            "needs a range > 0; remove them or vary the data")

        net_data = data
        if self.subsample is not None and self.subsample < data.n_trajectories:
            chosen = np.random.default_rng(self.random_state).choice(
                data.n_trajectories, self.subsample, replace=False)
            net_data = data.subset(np.sort(chosen))
            logger.info("training the network on %d of %d trajectories (subsample)", self.subsample,
                        data.n_trajectories)

        reuse = None
        if pretrained is not None:
            reuse = self._pretrained_start(pretrained, x_min, x_max, net_data)
        old_threads = torch.get_num_threads()
        old_det = torch.are_deterministic_algorithms_enabled()
        try:
            torch.set_num_threads(self.training_threads())
            if device.type == "cpu":
                torch.use_deterministic_algorithms(True)
            trainer = _Trainer(self, device, x_min, x_max, data.n_states, data.n_inputs)
            params, train_info = trainer.run(net_data, validation, data, pretrained=reuse)
        finally:
            torch.use_deterministic_algorithms(old_det)
            torch.set_num_threads(old_threads)

        for stale in ("Phi_trained_", "Gamma_trained_"):  # from an earlier koopman fit of this instance
            self.__dict__.pop(stale, None)
        self.weights_ = {k: params[k] for k in _NET_KEYS}
        self.x_min_ = x_min
        self.x_max_ = x_max
        self.n_states_ = data.n_states
        self.n_inputs_ = data.n_inputs
        self.n_lifted_ = self.n_lifted
        self.dt_ = data.dt
        self.state_names_ = data.state_names
        self.input_names_ = data.input_names

        t_ls = time.perf_counter()
        A, B, ls = self._least_squares(data)
        time_ls = time.perf_counter() - t_ls
        info: dict[str, Any] = {"training": self.training, **train_info}
        if self.training == "koopman":
            self.Phi_trained_ = params["koopman.Phi"]
            self.Gamma_trained_ = params["koopman.Gamma"]
            info["koopman_vs_lstsq"] = self._compare_koopman(A, B, data, validation,
                                                             self.horizons_for(data.n_steps)[-1])
            if self.koopman_matrices == "trained":
                A, B = self.Phi_trained_.copy(), self.Gamma_trained_.copy()
        self.A_, self.B_ = A, B
        info["koopman_matrices"] = "lstsq" if self.training == "reconstruction" else self.koopman_matrices
        info["lstsq"] = {"condition": ls.condition, "rank": ls.rank, "ridge": ls.ridge,
                         "method": ls.method, "n_pairs": data.n_pairs, "time_s": time_ls}
        info["condition"] = ls.condition  # the same top-level keys as EDMD's fit_info_
        info["lstsq_method"] = ls.method
        info["spectral_radius"] = self.spectral_radius
        if self.training == "koopman":
            info["stable"] = bool(info["spectral_radius"] <= 1.0 + STABILITY_TOL)
            if not info["stable"]:
                # fit() never raises for it: the certificates check stability themselves
                logger.warning("koopman training: the returned least-squares Phi has spectral radius %.6f > "
                               "1 + %g (no validated epoch was within the tolerance, or no validation "
                               "split); long rollouts may diverge", info["spectral_radius"], STABILITY_TOL)
        info["reconstruction_max_error_train"] = float(np.max(np.linalg.norm(
            self.decode(self.lift(data.states)) - data.states, axis=-1)))
        if validation is not None:
            w_val = self.residuals(validation)
            info["one_step_residual_rms_validation"] = float(np.sqrt(np.mean(w_val ** 2)))
        info["time_total_s"] = time.perf_counter() - t_start
        info["fit_time_s"] = info["time_total_s"]
        self.fit_info_ = info
        logger.info("autoencoder (%s) fitted in %.1f s: %s iterations, spectral radius %.6f, cond %.3g",
                    self.training, info["time_total_s"], info["iterations"], info["spectral_radius"],
                    ls.condition)
        return self

    def fit_linear(self, data: TrajectorySet) -> AutoencoderKoopman:
        """Re-fit only ``A_, B_`` (Phi, Gamma) by least squares on ``data``'s pairs with the current
        network (``weights_`` and normalisation must be set, e.g. by `fit` or `load`). Returns self."""
        if not hasattr(self, "weights_"):
            raise NotFittedError(f"this {type(self).__name__} has no trained network yet; call fit() first")
        if (data.n_states, data.n_inputs) != (self.n_states_, self.n_inputs_):
            raise DimensionError(f"data has n={data.n_states}, m={data.n_inputs}; the model expects "
                                 f"n={self.n_states_}, m={self.n_inputs_}")
        t0 = time.perf_counter()
        self.A_, self.B_, ls = self._least_squares(data)
        info = dict(getattr(self, "fit_info_", {}))
        info["lstsq"] = {"condition": ls.condition, "rank": ls.rank, "ridge": ls.ridge,
                         "method": ls.method, "n_pairs": data.n_pairs, "time_s": time.perf_counter() - t0}
        info["condition"] = ls.condition
        info["lstsq_method"] = ls.method
        info["koopman_matrices"] = "lstsq"
        info["spectral_radius"] = self.spectral_radius
        self.fit_info_ = info
        return self

    def _least_squares(self, data: TrajectorySet):
        """``[Phi Gamma]`` from ``lift(x+) ~= Phi lift(x) + Gamma u`` over the pairs within trajectories."""
        z = self._lift(data.x)  # (n_traj, T+1, N): every state lifted once
        N, m = self.n_lifted_, data.n_inputs
        features = np.concatenate([z[:, :-1], data.u], axis=-1).reshape(-1, N + m)
        targets = z[:, 1:].reshape(-1, N)
        res = regress(features, targets, regression=self.regression, ridge=float(self.ridge),
                      exact_columns=range(N, N + m))
        if res.rank < N + m:
            # usual for tanh features of a 2-D state (cond 1e10..1e13): the truncated minimum-norm
            # solution is the intended one; the rank is recorded in fit_info_["lstsq"]
            logger.info("encoded pairs are rank deficient (rank %d < %d): minimum-norm [Phi Gamma]",
                        res.rank, N + m)
        return res.coef[:N].T.copy(), res.coef[N:].T.copy(), res

    def _compare_koopman(self, A, B, data, validation, horizon: int) -> dict[str, Any]:
        """How far the jointly trained (Phi, Gamma) are from the least-squares refit, and which predicts
        better over the (last) training horizon (windowed mean squared error in normalised units)."""
        Phi, Gamma = self.Phi_trained_, self.Gamma_trained_
        out: dict[str, Any] = {
            "rel_diff_Phi": float(np.linalg.norm(Phi - A) / max(np.linalg.norm(A), 1e-300)),
            "rel_diff_Gamma": float(np.linalg.norm(Gamma - B) / max(np.linalg.norm(B), 1e-300)),
            "spectral_radius_trained": spectral_radius(Phi),
            "spectral_radius_lstsq": spectral_radius(A),
        }
        for split, ts in (("train", data), ("validation", validation)):
            if ts is None:
                continue
            out[f"window_mse_{split}_trained"] = self._window_mse(ts, Phi, Gamma, horizon)
            out[f"window_mse_{split}_lstsq"] = self._window_mse(ts, A, B, horizon)
        return out

    def _window_mse(self, ts: TrajectorySet, A: np.ndarray, B: np.ndarray, horizon: int) -> float:
        """Mean squared multi-step error (normalised units) over back-to-back windows of ``horizon``
        steps, each started from the lifted true state."""
        H = int(horizon)
        n_win = ts.n_steps // H
        scale = (self.x_max_ - self.x_min_) / 2
        z = self._lift(ts.x[:, 0:n_win * H:H])  # (n_traj, n_win, N)
        err = 0.0
        for j in range(1, H + 1):
            z = z @ A.T + ts.u[:, j - 1:n_win * H:H][:, :n_win] @ B.T
            target = ts.x[:, j:n_win * H + 1:H][:, :n_win]
            err += float(np.sum(((self._decode(z) - target) / scale) ** 2))
        return err / (ts.n_trajectories * n_win * H * ts.n_states)

    # --- evaluation (numpy float64) ------------------------------------------------------------

    def _normalisation(self) -> tuple[np.ndarray, np.ndarray]:
        center = (self.x_max_ + self.x_min_) / 2
        scale = (self.x_max_ - self.x_min_) / 2
        return center, scale

    def lift(self, x: np.ndarray) -> np.ndarray:
        """Lifted states ``(..., N)`` of states ``(..., n)`` (the encoder, in float64)."""
        self.check_fitted()
        return self._lift(x)

    def _lift(self, x: np.ndarray) -> np.ndarray:
        x = np.asarray(x, dtype=float)
        if x.ndim < 1 or x.shape[-1] != self.n_states_:
            raise DimensionError(f"x must have shape (..., {self.n_states_}), got {x.shape}")
        center, scale = self._normalisation()
        w = self.weights_
        h = np.tanh(((x - center) / scale) @ w["encoder.0.weight"].T + w["encoder.0.bias"])
        return np.tanh(h @ w["encoder.1.weight"].T + w["encoder.1.bias"])

    def decode(self, z: np.ndarray) -> np.ndarray:
        """Reconstructed states ``(..., n)`` of lifted states ``(..., N)`` (the decoder, in float64)."""
        self.check_fitted()
        return self._decode(z)

    def _decode(self, z: np.ndarray) -> np.ndarray:
        z = np.asarray(z, dtype=float)
        if z.ndim < 1 or z.shape[-1] != self.n_lifted_:
            raise DimensionError(f"z must have shape (..., {self.n_lifted_}), got {z.shape}")
        center, scale = self._normalisation()
        w = self.weights_
        h = np.tanh(z @ w["decoder.0.weight"].T + w["decoder.0.bias"])
        return (h @ w["decoder.1.weight"].T) * scale + center

    def encoder_network(self) -> DecoderNetwork:
        """The encoder as affine/tanh layers in physical units (normalisation folded into layer 0).

        ``z = tanh(W1 tanh(W0 x + b0) + b1)``; returned as a `DecoderNetwork` whose last layer is the
        pre-activation of z (apply tanh to its output), for bounding the lifting if needed.
        """
        self.check_fitted()
        center, scale = self._normalisation()
        w = self.weights_
        W0 = w["encoder.0.weight"] / scale[None, :]
        b0 = w["encoder.0.bias"] - W0 @ center
        return DecoderNetwork(weights=(W0, w["encoder.1.weight"].copy()),
                              biases=(b0, w["encoder.1.bias"].copy()))

    def decoder_network(self) -> DecoderNetwork:
        """The decoder in physical units: ``x = W1' tanh(W0 z + b0) + b1'`` with the de-normalisation
        folded into the last layer (``W1' = diag(s) D1``, ``b1' = c``)."""
        self.check_fitted()
        center, scale = self._normalisation()
        w = self.weights_
        return DecoderNetwork(
            weights=(w["decoder.0.weight"].copy(), scale[:, None] * w["decoder.1.weight"]),
            biases=(w["decoder.0.bias"].copy(), center.copy()),
            activation="tanh",
            slope=(0.0, 1.0),
        )

    # --- files -------------------------------------------------------------------------------

    def save(self, directory: str | Path) -> Path:
        """Write ``model.json``, ``weights.safetensors`` (float64 network) and ``koopman.npz`` (A, B).

        Every file is written atomically; ``model.json`` last, so a folder with a model.json is complete.
        """
        from safetensors.numpy import save_file

        self.check_fitted()
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        tensors = {k: np.ascontiguousarray(v, dtype=np.float64) for k, v in self.weights_.items()}
        if hasattr(self, "Phi_trained_"):
            tensors["koopman.Phi"] = np.ascontiguousarray(self.Phi_trained_, dtype=np.float64)
            tensors["koopman.Gamma"] = np.ascontiguousarray(self.Gamma_trained_, dtype=np.float64)
        atomic_write(directory / "weights.safetensors",
                     lambda p: save_file(tensors, p, metadata={"format_version": str(FORMAT_VERSION)}))
        normalisation = {"method": "minmax [-1, 1]", "x_min": self.x_min_.tolist(),
                         "x_max": self.x_max_.tolist()}
        return self._write_folder(directory, FORMAT_VERSION, {"koopman.npz": {"A": self.A_, "B": self.B_}},
                                  normalisation=normalisation,
                                  files={"weights": "weights.safetensors", "koopman": "koopman.npz"})

    @classmethod
    def load(cls, directory: str | Path) -> AutoencoderKoopman:
        """Read a model folder written by `save` (no pickle). Missing/corrupt files -> ModelFileError."""
        from safetensors import SafetensorError
        from safetensors.numpy import load_file

        directory = Path(directory)
        meta = cls._read_meta(directory, FORMAT_VERSION)
        try:
            hp = dict(meta["hyperparameters"])
            hp["loss_weights"] = tuple(hp["loss_weights"])
            hp["device"] = "cpu"  # a loaded model evaluates in numpy; re-training picks its own device
            model = cls(**hp)
            norm = meta["normalisation"]
            x_min = np.asarray(norm["x_min"], dtype=float)
            x_max = np.asarray(norm["x_max"], dtype=float)
            files = meta["files"]
            n1 = int(hp["hidden"])
        except (KeyError, TypeError, ValueError) as exc:
            raise ModelFileError(f"{directory / 'model.json'} lacks or garbles a field "
                                 f"({type(exc).__name__}: {exc}); re-run `koopman-uq fit`") from exc
        model._restore_common(meta, directory)
        n, m, N = model.n_states_, model.n_inputs_, model.n_lifted_
        w_path = directory / files["weights"]
        try:
            tensors = load_file(w_path)
        except FileNotFoundError:
            raise ModelFileError(f"{w_path} not found; the model folder is incomplete") from None
        except (SafetensorError, OSError, ValueError) as exc:
            raise ModelFileError(f"{w_path} is not a readable safetensors file ({exc})") from exc
        AB = cls._read_arrays(directory / files["koopman"], {"A": (N, N), "B": (N, m)})
        expected = {"encoder.0.weight": (n1, n), "encoder.0.bias": (n1,), "encoder.1.weight": (N, n1),
                    "encoder.1.bias": (N,), "decoder.0.weight": (n1, N), "decoder.0.bias": (n1,),
                    "decoder.1.weight": (n, n1)}
        if hp["training"] == "koopman":
            expected.update({"koopman.Phi": (N, N), "koopman.Gamma": (N, m)})
        for key, shape in expected.items():
            if key not in tensors or tensors[key].shape != shape:
                got = tensors[key].shape if key in tensors else "missing"
                raise ModelFileError(f"{w_path}: tensor {key!r} should have shape {shape}, got {got}")
        if x_min.shape != (n,) or x_max.shape != (n,):
            raise ModelFileError(f"{directory}: the normalisation range should have shape ({n},)")
        arrays = [x_min, x_max, *tensors.values()]
        if not all(np.all(np.isfinite(a)) for a in arrays) or np.any(x_max <= x_min):
            raise ModelFileError(f"{directory}: the stored arrays contain NaN/Inf or an empty range")
        model.weights_ = {k: np.asarray(tensors[k], dtype=float) for k in _NET_KEYS}
        if hp["training"] == "koopman":
            model.Phi_trained_ = np.asarray(tensors["koopman.Phi"], dtype=float)
            model.Gamma_trained_ = np.asarray(tensors["koopman.Gamma"], dtype=float)
        model.x_min_, model.x_max_ = x_min, x_max
        model.A_, model.B_ = AB["A"], AB["B"]
        return model


class _Trainer:
    """Full-batch L-BFGS with validation-based early stopping (keeps the best-validation weights).

    Reconstruction training is one L-BFGS run. Koopman training is two: the reconstruction run (up to
    ``pretrain_iter`` iterations; a random network makes the joint objective collapse to a near-constant
    latent state that satisfies linearity trivially), then (Phi, Gamma) initialised by least squares on
    the pretrained encoder (every training pair, the final refit's least squares) and the joint run (up
    to ``max_iter`` Adam epochs, `_adam_joint`, or L-BFGS iterations with ``joint_optimizer="lbfgs"``).
    """

    def __init__(self, model: AutoencoderKoopman, device, x_min, x_max, n: int, m: int) -> None:
        import torch

        self.model = model
        self.device = device
        self.tdtype = torch.float32 if model.dtype == "float32" else torch.float64
        self.center = (x_max + x_min) / 2
        self.scale = (x_max - x_min) / 2
        self.n, self.m = n, m
        self.n1, self.N = int(model.hidden), model.n_lifted
        self.horizons: tuple[int, ...] = (1,)  # the koopman curriculum; set by `run` from the data

    # data in normalised units, as torch tensors on the device
    def _tensors(self, ts: TrajectorySet):
        import torch

        xn = (ts.x - self.center) / self.scale
        x = torch.tensor(xn, dtype=self.tdtype, device=self.device)
        u = torch.tensor(np.array(ts.u), dtype=self.tdtype, device=self.device)
        return x, u

    def _init_params(self) -> dict[str, np.ndarray]:
        """Glorot-uniform weights, zero biases, from ``numpy.random.default_rng(random_state)`` (the same
        on every device)."""
        rng = np.random.default_rng(self.model.random_state)
        n, n1, N = self.n, self.n1, self.N

        def glorot(out_dim: int, in_dim: int) -> np.ndarray:
            a = math.sqrt(6.0 / (in_dim + out_dim))
            return rng.uniform(-a, a, size=(out_dim, in_dim))

        return {
            "encoder.0.weight": glorot(n1, n), "encoder.0.bias": np.zeros(n1),
            "encoder.1.weight": glorot(N, n1), "encoder.1.bias": np.zeros(N),
            "decoder.0.weight": glorot(n1, N), "decoder.0.bias": np.zeros(n1),
            "decoder.1.weight": glorot(n, n1),
        }

    @staticmethod
    def _encode(p, x):
        import torch

        h = torch.tanh(torch.nn.functional.linear(x, p["encoder.0.weight"], p["encoder.0.bias"]))
        return torch.tanh(torch.nn.functional.linear(h, p["encoder.1.weight"], p["encoder.1.bias"]))

    @staticmethod
    def _decode(p, z):
        import torch

        h = torch.tanh(torch.nn.functional.linear(z, p["decoder.0.weight"], p["decoder.0.bias"]))
        return torch.nn.functional.linear(h, p["decoder.1.weight"])

    def _losses(self, p, x, u, mode: str) -> dict[str, Any]:
        """Loss terms (normalised units) on trajectories ``x (B, T+1, n)``, ``u (B, T, m)``."""
        if mode == "reconstruction":
            xs = x.reshape(-1, self.n)
            return {"reconstruction": ((self._decode(p, self._encode(p, xs)) - xs) ** 2).mean()}
        import torch

        w_rec, w_lin, w_pred = self.model.loss_weights
        H = self.horizons[-1]
        z = self._encode(p, x)  # (B, T+1, N)
        Phi, Gamma = p["koopman.Phi"], p["koopman.Gamma"]
        out = {}
        if w_rec > 0:
            out["reconstruction"] = ((self._decode(p, z) - x) ** 2).mean()
        if w_lin > 0:
            out["linearity"] = ((z[:, 1:] - z[:, :-1] @ Phi.T - u @ Gamma.T) ** 2).mean()
        if w_pred > 0:
            T = u.shape[1]
            n_win = T // H
            # windows cut back to back: starts 0, H, 2H, ...; every later state is a target once
            zk = z[:, 0:n_win * H:H]  # (B, n_win, N)
            gu = (u[:, :n_win * H] @ Gamma.T).reshape(u.shape[0], n_win, H, self.N)
            preds = []
            # unbind once: indexing gu[:, :, j] in the loop would make backward cost O(H^2)
            for gu_j in gu.unbind(dim=2):
                zk = zk @ Phi.T + gu_j
                preds.append(zk)
            zp = torch.stack(preds, dim=2)  # (B, n_win, H, N)
            target = x[:, 1:n_win * H + 1].reshape(x.shape[0], n_win, H, self.n)
            out["prediction"] = ((self._decode(p, zp) - target) ** 2).mean()
        return out

    def _objective(self, terms: dict[str, Any], mode: str):
        if mode == "reconstruction":
            return terms["reconstruction"]
        w = dict(zip(("reconstruction", "linearity", "prediction"), self.model.loss_weights, strict=True))
        return sum(w[k] * v for k, v in terms.items())

    def run(self, train: TrajectorySet, validation: TrajectorySet | None,
            ls_data: TrajectorySet | None = None, pretrained: tuple[dict, dict] | None = None):
        import torch

        model = self.model
        t0 = time.perf_counter()
        data = (self._tensors(train), self._tensors(validation) if validation is not None else None)
        stride = int(model.state_stride)  # the reconstruction loss only needs states, not pairs
        rec_data = ((data[0][0][:, ::stride].contiguous(), data[0][1]), data[1])
        self.horizons = model.horizons_for(train.n_steps)
        params = self._init_params()
        phases = []
        if model.training == "koopman":
            if pretrained is not None:
                params, rec = pretrained
            else:
                params, rec = self._lbfgs(params, rec_data, "reconstruction", int(model.pretrain_iter), 0,
                                          int(model.pretrain_iter) + model.max_iterations)
            phases.append(rec)
            # the same least squares as the final refit (every training pair, even with subsample): on a
            # subsample the truncated fit let in barely excited directions with |eigenvalue| ~ 5
            ls_data = train if ls_data is None else ls_data
            if model.joint_optimizer == "adam" and model.joint_linear == "lstsq":
                # (Phi, Gamma) are the batch's least squares at every step: no initial fit needed
                params.update({"koopman.Phi": np.zeros((self.N, self.N)),
                               "koopman.Gamma": np.zeros((self.N, self.m))})
            else:
                params.update(self._init_koopman(params, ls_data))
            if model.joint_optimizer == "adam":
                params, joint = self._adam_joint(params, train, validation, ls_data, rec["iterations"],
                                                 int(model.pretrain_iter) + model.max_iterations)
            else:
                n_total = int(model.pretrain_iter) + model.max_iterations
                params, joint = self._lbfgs(params, data, "koopman", model.max_iterations,
                                            rec["iterations"], n_total)
            phases.append(joint)
        else:
            params, rec = self._lbfgs(params, rec_data, "reconstruction", model.max_iterations, 0,
                                      model.max_iterations)
            phases.append(rec)
        last = phases[-1]
        optimizer = "L-BFGS (torch, strong Wolfe), full batch"
        if model.training == "koopman" and model.joint_optimizer == "adam":
            optimizer += "; joint phase: Adam on mini-batches of prediction windows"
        info = {
            "optimizer": optimizer,
            "dtype": model.dtype,
            "device": str(self.device),
            "torch_version": torch.__version__,
            "torch_threads": torch.get_num_threads(),
            "deterministic": self.device.type == "cpu",  # CUDA kernels are not forced deterministic
            "iterations": sum(ph["iterations"] for ph in phases),
            "function_evaluations": sum(ph["function_evaluations"] for ph in phases),
            "nonfinite_evaluations": sum(ph["nonfinite_evaluations"] for ph in phases),
            "stopped": last["stopped"],
            "best_iteration": last["best_iteration"],
            "best_validation_loss": last["best_validation_loss"],
            "final_train_loss": last["history"][-1]["train"] if last["history"] else None,
            "n_train_trajectories": train.n_trajectories,
            "n_train_states": int(train.n_trajectories * (train.n_steps + 1)),
            "history": last["history"],
            "time_train_s": time.perf_counter() - t0,
        }
        if model.training == "koopman":
            info["pretraining"] = phases[0]
            info["joint"] = {k: v for k, v in last.items() if k != "history"}
        else:  # what a koopman model needs to reuse this training as its pretraining
            info["reconstruction_phase"] = {k: v for k, v in last.items() if k != "history"}
        return params, info

    def _lbfgs(self, init: dict[str, np.ndarray], data, mode: str, max_iter: int, offset: int,
               n_total: int) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """One L-BFGS run on the objective of ``mode`` from ``init``; returns the best-validation (or
        last) parameters as float64 arrays and a record of the run. ``offset``/``n_total`` position the
        run within the progress report."""
        import torch

        model = self.model
        t0 = time.perf_counter()
        (x, u), val = data
        p = {k: torch.tensor(v, dtype=self.tdtype, device=self.device, requires_grad=True)
             for k, v in init.items()}
        weights = [p[k] for k in _WEIGHT_KEYS]
        rho = float(model.rho)
        check_every = int(model.check_every)
        # max_eval is generous so that only max_iter or the tolerances end a chunk of iterations
        opt = torch.optim.LBFGS(list(p.values()), lr=1.0, max_iter=check_every, max_eval=25 * check_every,
                                history_size=int(model.history_size), line_search_fn="strong_wolfe",
                                tolerance_grad=1e-12, tolerance_change=1e-14)
        first = next(iter(p.values()))
        n_evals = 0
        n_nonfinite = 0

        chunks = self._chunks(x, u)
        val_chunks = self._chunks(*val) if val is not None else None
        # L-BFGS's stopping tests are absolute (tolerance_change on losses and directional
        # derivatives): optimise the objective divided by its initial value, so that they act relative
        # to it (unscaled, the joint phase starting near 1e-4 stopped after one iteration)
        with torch.no_grad():
            init_loss = sum(float(self._objective(self._losses(p, xc, uc, mode), mode)) * frac
                            for xc, uc, frac in chunks)
        loss_scale = 1.0 / init_loss if math.isfinite(init_loss) and init_loss > 0 else 1.0

        def closure():
            # the exact full-batch gradient, accumulated over chunks of trajectories (cache-friendly)
            nonlocal n_evals
            n_evals += 1
            opt.zero_grad()
            total = 0.0
            for xc, uc, frac in chunks:
                loss = self._objective(self._losses(p, xc, uc, mode), mode) * (frac * loss_scale)
                loss.backward()
                total += loss.detach()
            if rho > 0:
                penalty = (rho * loss_scale) * sum((w_ ** 2).sum() for w_ in weights)
                penalty.backward()
                total += penalty.detach()
            if not torch.isfinite(total):
                # a line-search trial point where the multi-step rollout overflowed: report a huge finite
                # loss with zero gradient, so the strong Wolfe search brackets and shrinks the step
                # (a NaN would poison its interpolation and be accepted)
                nonlocal n_nonfinite
                n_nonfinite += 1
                opt.zero_grad()
                return torch.tensor(_BAD_LOSS, dtype=torch.float64)
            return total

        def evaluate(parts) -> tuple[float, dict[str, float]]:
            terms: dict[str, float] = {}
            with torch.no_grad():
                for xc, uc, frac in parts:
                    for k, v in self._losses(p, xc, uc, mode).items():
                        terms[k] = terms.get(k, 0.0) + float(v) * frac
            return float(self._objective(terms, mode)), terms

        def snapshot() -> dict[str, np.ndarray]:
            return {k: v.detach().to("cpu", torch.float64).numpy().copy() for k, v in p.items()}

        history: list[dict[str, Any]] = []
        best_val, best_iter, best = math.inf, 0, snapshot()
        if val is not None:
            best_val, _ = evaluate(val_chunks)
        bad_checks, iters, stopped = 0, 0, "max_iter"
        while iters < max_iter:
            opt.param_groups[0]["max_iter"] = min(check_every, max_iter - iters)
            before, evals_before = opt.state[first].get("n_iter", 0), n_evals
            opt.step(closure)
            done = opt.state[first].get("n_iter", 0) - before
            step_evals = n_evals - evals_before
            iters += done
            train_loss, train_terms = evaluate(chunks)
            if not math.isfinite(train_loss) or train_loss >= _BAD_LOSS:
                # the line search accepted a non-finite point: stop this run at the last good weights
                logger.warning("L-BFGS (%s) reached a non-finite loss after %d iterations; stopping at the "
                               "best weights so far", mode, iters)
                stopped = "nonfinite"
                break  # `best` holds the best-validation (or, without validation, the last good) weights
            record: dict[str, Any] = {"iteration": iters, "train": train_loss, "train_terms": train_terms}
            if val is not None:
                val_loss, val_terms = evaluate(val_chunks)
                record.update({"validation": val_loss, "validation_terms": val_terms})
                if val_loss < best_val * (1.0 - float(model.min_delta)):
                    best_val, best_iter, best, bad_checks = val_loss, iters, snapshot(), 0
                else:
                    bad_checks += 1
            else:
                best_iter, best = iters, snapshot()
            history.append(record)
            if model.progress is not None:
                msg = f"{mode} train {train_loss:.3e}" + (f" val {best_val:.3e}" if val is not None else "")
                model.progress(offset + iters, n_total, msg)
            if val is not None and bad_checks >= int(model.patience):
                stopped = "early_stopping"
                break
            if done < opt.param_groups[0]["max_iter"]:
                # L-BFGS stopped early: on its tolerances, or its line searches used up max_eval
                stopped = "line_search_stalled" if step_evals >= opt.param_groups[0]["max_eval"] \
                    else "converged"
                break
        if model.progress is not None and iters < max_iter:  # the run ended early: say so at its end
            model.progress(offset + max_iter, n_total, f"{mode} {stopped}")
        return best, {
            "mode": mode,
            "iterations": iters,
            "function_evaluations": n_evals,
            "nonfinite_evaluations": n_nonfinite,
            "loss_scale": loss_scale,
            "stopped": stopped,
            "best_iteration": best_iter,
            "best_validation_loss": best_val if val is not None else None,
            "history": history,
            "time_s": time.perf_counter() - t0,
        }

    def _chunks(self, x, u) -> list[tuple[Any, Any, float]]:
        """``(x_c, u_c, fraction)`` over consecutive groups of whole trajectories of about ``chunk_size``
        states; every loss term is a mean over equally sized per-trajectory blocks, so the
        fraction-weighted sum of chunk losses is the full-batch loss."""
        n_traj, per_traj = x.shape[0], x.shape[1]
        size = self.model.chunk_size
        per = n_traj if size is None else max(1, int(size) // per_traj)
        return [(x[i:i + per], u[i:i + per], min(per, n_traj - i) / n_traj) for i in range(0, n_traj, per)]

    def _init_koopman(self, params: dict[str, np.ndarray], train: TrajectorySet) -> dict[str, np.ndarray]:
        """Initial (Phi, Gamma): least squares on the training pairs encoded by ``params``."""
        xn = (train.x - self.center) / self.scale
        h = np.tanh(xn @ params["encoder.0.weight"].T + params["encoder.0.bias"])
        z = np.tanh(h @ params["encoder.1.weight"].T + params["encoder.1.bias"])
        N = self.N
        feats = np.concatenate([z[:, :-1], train.u], axis=-1).reshape(-1, N + self.m)
        # Tikhonov-regularised: the plain fit is rank deficient (cond 1e10..1e13) and its eigenvalues in
        # the barely excited directions are arbitrary (seen: spectral radius 2.7), which makes the
        # multi-step loss overflow; the ridge puts them near 0 and leaves the fit itself unchanged
        ridge = self.model.ridge if self.model.init_ridge is None else self.model.init_ridge
        coef = lstsq(feats, z[:, 1:].reshape(-1, N), ridge=float(ridge)).coef
        return {"koopman.Phi": coef[:N].T.copy(), "koopman.Gamma": coef[N:].T.copy()}

    def _windows(self, ts: TrajectorySet, horizon: int, stride: int):
        """Prediction windows ``x (W, H+1, n)`` (normalised), ``u (W, H, m)`` of ``horizon`` steps cut
        from every trajectory of ``ts`` at starts 0, stride, 2 stride, ... (whole windows only), as
        torch tensors."""
        import torch

        H = int(horizon)
        starts = np.arange(0, ts.n_steps - H + 1, stride)
        xn = (ts.x - self.center) / self.scale
        xw = np.stack([xn[:, s:s + H + 1] for s in starts], axis=1).reshape(-1, H + 1, self.n)
        uw = np.stack([ts.u[:, s:s + H] for s in starts], axis=1).reshape(-1, H, self.m)
        return (torch.tensor(xw, dtype=self.tdtype, device=self.device),
                torch.tensor(uw, dtype=self.tdtype, device=self.device))

    def _window_losses(self, p, xw, uw, z=None, Phi=None, Gamma=None) -> dict[str, Any]:
        """Reconstruction, one-step latent linearity and multi-step prediction (through the decoder,
        normalised units) on windows ``xw (W, H+1, n)``, ``uw (W, H, m)``; each prediction starts from
        the encoded first state of its window. ``z (W, H+1, N)``: the encoded windows if already
        computed; ``Phi, Gamma``: the linear model (default: ``p``'s)."""
        import torch

        z = self._encode(p, xw) if z is None else z
        Phi = p["koopman.Phi"] if Phi is None else Phi
        Gamma = p["koopman.Gamma"] if Gamma is None else Gamma
        # the linear part in Phi's precision (float64), the network in its own (see `_adam_joint`)
        zl = z.to(Phi.dtype)
        gu = uw.to(Phi.dtype) @ Gamma.T
        zk, preds = zl[:, 0], []
        for gu_j in gu.unbind(dim=1):  # unbind once: indexing in the loop makes backward O(H^2)
            zk = zk @ Phi.T + gu_j
            preds.append(zk)
        zp = torch.stack(preds, dim=1).to(z.dtype)  # (W, H, N)
        return {
            "reconstruction": ((self._decode(p, z) - xw) ** 2).mean(),
            "linearity": ((zl[:, 1:] - zl[:, :-1] @ Phi.T - gu) ** 2).mean(),
            "prediction": ((self._decode(p, zp) - xw[:, 1:]) ** 2).mean(),
        }

    def _refit_window_mse(self, params: dict[str, np.ndarray], ls_data: TrajectorySet,
                          validation: TrajectorySet, horizon: int) -> tuple[float, float]:
        """``(mse, rho)`` of the model that `fit` will return with these network weights, (Phi, Gamma)
        by the same least squares as the final refit (`koopman_uq.linalg.lstsq`, ``ridge``) on every
        pair of ``ls_data``: ``mse`` is its multi-step error (normalised units) over back-to-back
        validation windows of ``horizon`` steps, ``rho`` the spectral radius of its Phi."""
        def enc(x):
            h = np.tanh(((x - self.center) / self.scale) @ params["encoder.0.weight"].T
                        + params["encoder.0.bias"])
            return np.tanh(h @ params["encoder.1.weight"].T + params["encoder.1.bias"])

        def dec(z):
            return np.tanh(z @ params["decoder.0.weight"].T + params["decoder.0.bias"]) \
                @ params["decoder.1.weight"].T

        N, m = self.N, self.m
        z = enc(ls_data.x)
        feats = np.concatenate([z[:, :-1], ls_data.u], axis=-1).reshape(-1, N + m)
        coef = lstsq(feats, z[:, 1:].reshape(-1, N), ridge=float(self.model.ridge)).coef
        A, B = coef[:N].T, coef[N:].T
        rho = spectral_radius(A)
        H = int(horizon)
        n_win = validation.n_steps // H
        xn = (validation.x - self.center) / self.scale
        zk = enc(validation.x[:, 0:n_win * H:H])
        err = 0.0
        with np.errstate(over="ignore", invalid="ignore"):
            for j in range(1, H + 1):
                zk = zk @ A.T + validation.u[:, j - 1:n_win * H:H][:, :n_win] @ B.T
                err += float(np.sum((dec(zk) - xn[:, j:n_win * H + 1:H][:, :n_win]) ** 2))
        out = err / (validation.n_trajectories * n_win * H * self.n)
        return (out if math.isfinite(out) else math.inf), rho

    def _adam_joint(self, init: dict[str, np.ndarray], train: TrajectorySet,
                    validation: TrajectorySet | None, ls_data: TrajectorySet, offset: int, n_total: int):
        """Joint phase with Adam: up to ``max_iter`` epochs over seeded mini-batches of prediction
        windows (one stage per curriculum horizon), learning rate decayed geometrically to
        ``lr_decay * learning_rate`` at the last epoch, objective
        ``w_rec * reconstruction + w_lin * linearity + w_pred * prediction + rho * sum W^2``.

        Epoch selection (epoch 0 = the pretrained network is a candidate): every epoch the model that
        `fit` returns (least squares on every pair of ``ls_data``) is validated by its rollout error
        over ``validation_horizon`` and its spectral radius; the kept epoch is the best by
        ``(spectral radius > 1 + STABILITY_TOL, validation error)``, i.e. the best epoch whose refitted
        Phi is stable within the tolerance if there is one. Early stopping: ``joint_patience`` epochs
        without a relative improvement of ``min_delta`` end the stage (the last stage: the run)."""
        import torch

        model = self.model
        t0 = time.perf_counter()
        horizons = self.horizons
        n_epochs = model.max_iterations
        # epochs per curriculum stage: equal shares, the remainder to the last stages
        shares = [n_epochs // len(horizons) + (1 if i >= len(horizons) - n_epochs % len(horizons) else 0)
                  for i in range(len(horizons))]
        val_h = None
        if validation is not None:
            val_h = int(model.validation_horizon) if model.validation_horizon is not None \
                else validation.n_steps
        # (Phi, Gamma), their least squares and the latent rollouts in float64 whatever ``dtype``: the
        # least-squares Phi of the tanh features is so ill-conditioned (eigenvector condition ~1e6+) that
        # rounding it to float32 moved its spectral radius from 1.0000 to 1.46 and made every 50-step
        # rollout diverge (measured, n1 = N = 60, paper's data). The network (encoder and decoder, the
        # bulk of the arithmetic) runs in ``dtype``: float32 by default (MEASURED below in `fit`)
        tdtype = torch.float64
        ndtype = self.tdtype
        p = {k: torch.tensor(v, dtype=tdtype if k in _KOOPMAN_KEYS else ndtype, device=self.device,
                             requires_grad=True) for k, v in init.items()}
        weights = [p[k] for k in _WEIGHT_KEYS]
        wts = dict(zip(("reconstruction", "linearity", "prediction"), model.loss_weights, strict=True))
        rho = float(model.rho)
        lr = float(model.learning_rate)
        net = [v for k, v in p.items() if k not in _KOOPMAN_KEYS]
        lin = [p[k] for k in _KOOPMAN_KEYS]
        ls_mode = model.joint_linear == "lstsq"
        groups = [{"params": net, "lr": lr}]
        if not ls_mode:
            groups.append({"params": lin, "lr": lr * float(model.koopman_lr_factor)})
        else:
            for v in lin:
                v.requires_grad_(False)
        opt = torch.optim.Adam(groups)
        N, m = self.N, self.m
        ridge_rel = float(model.joint_ridge)
        tol = 1.0 + STABILITY_TOL

        def ls_from(z, wu):
            """(Phi, Gamma) by Tikhonov-regularised least squares on the encoded pairs ``z`` of windows,
            differentiable in the encoder (Otto & Rowley 2019): QR of the augmented data matrix
            ``[F; sqrt(lam) I]`` with ``lam = joint_ridge * mean squared feature`` (no normal equations)."""
            z = z.to(tdtype)
            F = torch.cat([z[:, :-1], wu.to(tdtype)], dim=-1).reshape(-1, N + m)
            Y = z[:, 1:].reshape(-1, N)
            lam = ridge_rel * (F ** 2).sum() / (N + m)
            eye = torch.eye(N + m, dtype=F.dtype, device=F.device)
            Q, R = torch.linalg.qr(torch.cat([F, torch.sqrt(lam) * eye], dim=0))
            C = torch.linalg.solve_triangular(R, Q[:F.shape[0]].T @ Y, upper=True)
            return C[:N].T, C[N:].T

        gamma = float(model.lr_decay) ** (1.0 / max(1, n_epochs - 1))
        sched = torch.optim.lr_scheduler.ExponentialLR(opt, gamma=gamma)
        rng = np.random.default_rng([int(model.random_state), 1])  # own stream, independent of the init
        bs = int(model.batch_size)

        def snapshot() -> dict[str, np.ndarray]:
            return {k: v.detach().to("cpu", torch.float64).numpy().copy() for k, v in p.items()}

        def score(val: float, radius: float) -> tuple[bool, float]:
            return (not radius <= tol, val)  # stable first (NaN radius counts as unstable), then error

        best, best_epoch = snapshot(), 0
        initial_val, init_radius = (self._refit_window_mse(best, ls_data, validation, val_h)
                                    if validation is not None else (math.inf, math.nan))
        best_val, best_radius = initial_val, init_radius
        best_any = (initial_val, 0, init_radius)  # the best validation error whatever the radius
        history: list[dict[str, Any]] = []
        epoch, stopped, n_steps, n_nonfinite = 0, "max_iter", 0, 0
        stages = []
        for H, n_stage in zip(horizons, shares, strict=True):
            if n_stage == 0:
                continue
            stride = int(model.window_stride) if model.window_stride is not None else max(1, H // 2)
            xw, uw = self._windows(train, H, stride)  # in the network's dtype
            n_win, bad, stage_stop, stage_start = xw.shape[0], 0, "max_iter", epoch
            for _ in range(n_stage):
                order = torch.as_tensor(rng.permutation(n_win), device=self.device)
                train_sum, seen = 0.0, 0
                for i in range(0, n_win, bs):
                    idx = order[i:i + bs]
                    xb, ub = xw[idx], uw[idx]
                    z = self._encode(p, xb)
                    Phi, Gamma = ls_from(z, ub) if ls_mode else (p["koopman.Phi"], p["koopman.Gamma"])
                    terms = self._window_losses(p, xb, ub, z=z, Phi=Phi, Gamma=Gamma)
                    loss = sum(wts[k] * v for k, v in terms.items() if wts[k] > 0)
                    if rho > 0:
                        loss = loss + rho * sum((w_ ** 2).sum() for w_ in weights)
                    if not torch.isfinite(loss):
                        n_nonfinite += 1  # a diverging batch: skip its step
                        continue
                    opt.zero_grad()
                    loss.backward()
                    opt.step()
                    n_steps += 1
                    train_sum += float(loss.detach()) * idx.shape[0]
                    seen += idx.shape[0]
                sched.step()
                epoch += 1
                record: dict[str, Any] = {"iteration": epoch, "horizon": int(H),
                                          "train": train_sum / max(seen, 1),
                                          "lr": float(opt.param_groups[0]["lr"])}
                if validation is not None:
                    now = snapshot()
                    val_refit, radius = self._refit_window_mse(now, ls_data, validation, val_h)
                    record.update({"validation": val_refit, "spectral_radius": radius})
                    if val_refit < best_any[0]:
                        best_any = (val_refit, epoch, radius)
                    s_now, s_best = score(val_refit, radius), score(best_val, best_radius)
                    if s_now[0] < s_best[0] or (s_now[0] == s_best[0]
                                                and val_refit < best_val * (1.0 - float(model.min_delta))):
                        best_val, best_radius, best_epoch, best, bad = val_refit, radius, epoch, now, 0
                    else:
                        bad += 1
                else:
                    best_epoch, best = epoch, snapshot()
                history.append(record)
                if model.progress is not None:
                    msg = f"koopman H={H} train {record['train']:.3e}" + (
                        f" val {best_val:.3e}" if validation is not None else "")
                    model.progress(offset + epoch, n_total, msg)
                if seen == 0:
                    stage_stop = "nonfinite"
                    break
                if validation is not None and bad >= int(model.joint_patience):
                    stage_stop = "early_stopping"
                    break
            stages.append({"horizon": int(H), "window_stride": stride, "n_windows": int(n_win),
                           "epochs": epoch - stage_start, "stopped": stage_stop})
            stopped = stage_stop
            if stage_stop == "nonfinite":
                break
        if model.progress is not None and epoch < n_epochs:
            model.progress(offset + n_epochs, n_total, f"koopman {stopped}")
        # the kept weights; their (Phi, Gamma) of the joint loss: the regularised least squares on every
        # training window of the last stage (free mode: the trained matrices)
        with torch.no_grad():
            for k, v in best.items():
                p[k].copy_(torch.as_tensor(v, dtype=p[k].dtype))
            if ls_mode:
                z = self._encode(p, xw)
                Phi, Gamma = ls_from(z, uw)
                p["koopman.Phi"].copy_(Phi)
                p["koopman.Gamma"].copy_(Gamma)
            best = snapshot()
            if history:
                terms = {}
                for i in range(0, xw.shape[0], 4096):
                    frac = min(4096, xw.shape[0] - i) / xw.shape[0]
                    for k, v in self._window_losses(p, xw[i:i + 4096], uw[i:i + 4096]).items():
                        terms[k] = terms.get(k, 0.0) + float(v) * frac
                history[-1]["train_terms"] = terms  # at the kept weights, over the last stage's windows
        if validation is not None and best_radius <= tol and best_any[1] != best_epoch \
                and best_any[0] < best_val:
            logger.warning("koopman training: epoch %d validates better (%.3e) but its least-squares Phi has "
                           "spectral radius %.6f > 1 + %g; keeping the best stable epoch %d (%.3e, radius "
                           "%.6f)", best_any[1], best_any[0], best_any[2], STABILITY_TOL, best_epoch,
                           best_val, best_radius)
        return best, {
            "mode": "koopman",
            "optimizer": "adam",
            "iterations": epoch,
            "epochs": epoch,
            "adam_steps": n_steps,
            "function_evaluations": n_steps,
            "nonfinite_evaluations": n_nonfinite,
            "horizons": [int(h) for h in horizons],
            "stages": stages,
            "validation_horizon": val_h,
            "stopped": stopped,
            "best_iteration": best_epoch,
            "best_validation_loss": best_val if validation is not None else None,
            "initial_validation_loss": initial_val if validation is not None else None,
            "spectral_radius_init": init_radius,
            "spectral_radius_best": best_radius,
            "stability_tolerance": STABILITY_TOL,
            "best_unrestricted": {"iteration": best_any[1], "validation_loss": best_any[0],
                                  "spectral_radius": best_any[2]} if validation is not None else None,
            "validation_metric": "multi-step prediction MSE (normalised units) of the least-squares refit on "
                                 "every training pair (the returned model) over back-to-back validation "
                                 "windows of validation_horizon steps, each from the encoded true state",
            "history": history,
            "time_s": time.perf_counter() - t0,
        }
