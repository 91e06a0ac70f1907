"""The paper's published numbers (Table I of Kim, Quan, Chung), for the tables beside ours."""

from __future__ import annotations

# row -> per-state ME and MSE over the 7 s test trajectory (x1, x2), and the paper's L* (None for EDMD)
PAPER_TABLE_I: dict[str, dict] = {
    "EDMD": {"ME": (0.350, 0.497), "MSE": (0.013, 0.028), "L": None},
    "AE20": {"ME": (0.753, 0.698), "MSE": (0.108, 0.081), "L": 1.6889},
    "AE60": {"ME": (0.203, 0.460), "MSE": (0.009, 0.026), "L": 2.1974},
    "AE100": {"ME": (0.255, 0.465), "MSE": (0.010, 0.025), "L": 2.7883},
}

# Where we deviate from or correct the paper, and why (SPEC §1-2). The report lists these; engineers'
# own notes are added from the run's results (warnings, assumptions).
DEVIATIONS: tuple[tuple[str, str], ...] = (
    ("Sign of the input",
     "The paper's Van der Pol has `- u` in x2'; Korda & Mezic's code uses `+ u`. We use the paper's sign "
     "(data.input_sign = -1) and keep it a parameter."),
    ("Test signal",
     "\"Square wave of frequency 0.3 s\" is ambiguous; 0.3 Hz gives errors 5x the paper's. We use Korda & "
     "Mezic's u_k = (-1)^round(k/30) (switching every 0.3 s) and offer a 0.3 s period as a variant "
     "(test.signal = \"period\")."),
    ("Thin-plate RBF",
     "The paper prints r log r; the canonical thin plate (Korda & Mezic) is r^2 log r. We report both EDMD "
     "rows (r = 0 gives 0)."),
    ("Lifted size of the autoencoder",
     "The paper does not give N. We use N = n1 (the best match to its table), configurable "
     "(autoencoder.lifted)."),
    ("Training algorithm",
     "The paper trains with MATLAB's scaled conjugate gradient and early stopping; we use full-batch "
     "L-BFGS with validation-based stopping, the faithful quasi-Newton analogue."),
    ("Least squares",
     "The paper solves T = M G with the Gram matrix G; cond(G) is the square of cond(data) (1e6..1e17 for "
     "tanh features), which gives spectral radii up to 1.65 and diverging predictions. We solve the least "
     "squares on the data matrix by QR of the column-scaled matrix and record the condition number."),
    ("LipSDP matrix",
     "The paper's bottom-right LMI block `-2 T W1' W1` is a typo; we use `-2T + W1' W1` (LipSDP-Neuron, "
     "Fazlyab et al. 2019), never the unsound coupled-T variant, and certify the optimum by putting the "
     "multiplier back and checking the eigenvalues in float64."),
    ("Reconstruction error in the set D",
     "The paper's bound ||x - x_hat|| <= L max ||e|| drops the autoencoder's own reconstruction error "
     "r_max = max ||x - dec(enc(x))||, so it already fails at k = 0. Our sound tubes add r_max; the "
     "paper's version is reported beside them as \"paper-mrpi\"."),
    ("Finite-horizon tubes",
     "The invariant set R(alpha, s) exists only if Phi is Schur stable with some alpha(s) < 1; with a limit "
     "cycle the Koopman eigenvalues sit on the unit circle and it usually does not exist. We also report "
     "the finite-horizon tube R_k = sum_{i<k} Phi^i W (exact for e_0 = 0, no stability needed)."),
    ("Residual set on a named split",
     "w_max is taken over the training split's one-step residuals and checked on held-out data."),
    ("Tighter and calibrated sets",
     "Beyond the paper: residual-hull and reachability tubes (sound under the assumption each states) and "
     "split-conformal tubes (probabilistic, labelled with their level)."),
)
