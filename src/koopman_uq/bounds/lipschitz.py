"""Certified Lipschitz constants of decoders: LipSDP-Neuron (Fazlyab et al. 2019), checked in numpy.

For a decoder ``x = W_L s_L + b_L``, ``s_{l+1} = phi(W_l s_l + b_l)``, ``s_0 = z``, whose activation
is slope-restricted in ``[alpha, beta]`` (tanh: ``[0, 1]``), write ``x_0 = dz`` and ``x_l = ds_l``
(l = 1..L, sizes ``n_l``). With one non-negative multiplier per neuron, ``T_l = diag(lambda_l)``,
every pair of inputs satisfies the incremental quadratic constraints

    QC_l = [W_{l-1} x_{l-1}; x_l]' [[-2 ab T_l, (a+b) T_l], [(a+b) T_l, -2 T_l]] [W_{l-1} x_{l-1}; x_l] >= 0.

If ``M(rho, lambda) = -rho E_0 + E_L' W_L' W_L E_L + sum_l QC_l <= 0`` (a block-tridiagonal LMI of
size ``N + sum n_l``), then ``||dx||^2 <= rho ||dz||^2``: ``L = sqrt(rho)`` is a Lipschitz constant.
For one hidden layer and ``[0, 1]`` this is ``[[-rho I, W0' T], [T W0, -2 T + W1' W1]] <= 0`` (SPEC
2.4; the paper's ``-2 T W1' W1`` is a typo). The coupled-multiplier "LipSDP-Network" variant is not
implemented: it is unsound.

Certification is independent of the SDP solver: its multipliers are clipped to ``>= 0``, the
smallest ``rho`` for those multipliers is computed by a Schur complement, and ``rho`` is raised until
the largest eigenvalue of the LMI, rebuilt in float64, is ``<= -margin`` where ``margin`` bounds the
rounding error of forming the matrix (entrywise, ``gamma_k |M|``) plus that of LAPACK's symmetric
eigensolver (backward stable: ``4 dim u ||M||_F``, ``u = 2^-53``). Weyl's inequality then proves the
exact matrix negative semidefinite. To keep the SDP well scaled, ``W_0`` and ``W_L`` are divided by
powers of two (exact in floating point); ``L`` scales back exactly.

Solvers: ``"clarabel"`` and ``"scs"`` through cvxpy, and ``"barrier"``, a log-det barrier
(Newton) method in numpy that exploits the rank-2 structure of each neuron's term; ``"auto"`` takes
the barrier method and falls back to Clarabel (up to 100 LMI rows) or SCS (above) if it fails.
Clarabel's interior point method factors the dense scaling of the ``dim(dim+1)/2``-dimensional PSD
cone, which is why it needs minutes at dim 120 (benchmarks/lipsdp.py).
"""

from __future__ import annotations

import logging
import time
import warnings
from dataclasses import dataclass, field

import numpy as np

from koopman_uq.engine import limited_threads
from koopman_uq.exceptions import CertificationError, ConfigError, DimensionError
from koopman_uq.models.base import DecoderNetwork

logger = logging.getLogger(__name__)

__all__ = [
    "ACTIVATION_SLOPES",
    "LipschitzCertificate",
    "lipschitz_certificate",
    "lipsdp_matrix",
    "sampled_lower_bound",
    "trivial_bound",
]

_U = 2.0**-53  # unit round-off of float64


SOLVERS = ("auto", "clarabel", "scs", "barrier")
AUTO_CLARABEL_MAX_ROWS = 100

# The true slope range of each known activation (sup/inf of phi'); a declared slope must contain it.
ACTIVATION_SLOPES: dict[str, tuple[float, float]] = {
    "tanh": (0.0, 1.0),
    "identity": (1.0, 1.0),
    "relu": (0.0, 1.0),
    "sigmoid": (0.0, 0.25),
}


def _act(name: str, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Activation value and derivative."""
    if name == "tanh":
        v = np.tanh(s)
        return v, 1.0 - v * v
    if name == "identity":
        return s, np.ones_like(s)
    if name == "relu":
        return np.maximum(s, 0.0), (s > 0).astype(float)
    if name == "sigmoid":
        v = 1.0 / (1.0 + np.exp(-s))
        return v, v * (1.0 - v)
    raise ConfigError(f"activation {name!r} is not known to be slope-restricted; "
                      f"use one of {sorted(ACTIVATION_SLOPES)}")


@dataclass(frozen=True)
class LipschitzCertificate:
    """A certified upper bound on the global Lipschitz constant (2-norm to 2-norm) of a decoder.

    value : certified upper bound ``L`` (the constant to use).
    sdp_value : ``sqrt`` of the solver's optimum (not certified); for a linear decoder the computed
        ``||C||_2``.
    trivial : product of spectral norms times the largest |slope| per hidden layer (sound, loose).
    lower : sampled lower bound (max of Jacobian norms and difference quotients at sampled points).
    solver : the solver that produced the multipliers ("clarabel", "scs", "barrier", "svd").
    status : "exact" (linear decoder), "certified" (LMI checked), or "trivial" (the SDP did not
        improve on the trivial bound, which is then the value).
    certified : True when ``value`` is a guarantee (always, unless ``on_failure="trivial"`` had to
        fall back after a solver failure — then ``status`` says so and ``value`` is still sound).
    max_eig : largest eigenvalue of the rebuilt LMI at ``value`` (normalised units), ``<= -margin``.
    margin : the rounding-error margin used in that check.
    solver_status : the solver's own status text (cvxpy's OPTIMAL, OPTIMAL_INACCURATE, ...).
    multipliers : the per-neuron multipliers lambda (original units, layer by layer): with them
        ``lipsdp_matrix(decoder, value, multipliers)`` is negative semidefinite.
    """

    value: float
    sdp_value: float | None
    trivial: float
    lower: float
    solver: str
    status: str
    certified: bool
    max_eig: float
    time_s: float
    method: str
    margin: float = 0.0
    solver_status: str = ""
    lmi_dim: int = 0
    slope: tuple[float, float] = (0.0, 1.0)
    multipliers: tuple[float, ...] = ()
    info: dict = field(default_factory=dict)

    @property
    def gap(self) -> float:
        """``value / lower``: how far the certificate can be from the true constant."""
        return float(self.value / self.lower) if self.lower > 0 else float("inf")

    def to_dict(self) -> dict:
        """JSON-able record (multipliers as a list)."""
        out = {k: getattr(self, k) for k in self.__dataclass_fields__}
        out["multipliers"] = [float(v) for v in self.multipliers]
        out["slope"] = [float(v) for v in self.slope]
        return out

    @classmethod
    def from_dict(cls, d: dict) -> LipschitzCertificate:
        d = dict(d)
        d["multipliers"] = tuple(d.get("multipliers", ()))
        d["slope"] = tuple(d.get("slope", (0.0, 1.0)))
        return cls(**{k: d[k] for k in cls.__dataclass_fields__ if k in d})


# --------------------------------------------------------------------------------------------------
# validation and the structure of the LMI


def _validate(decoder: DecoderNetwork) -> tuple[list[np.ndarray], float, float]:
    ws = [np.asarray(w, dtype=float) for w in decoder.weights]
    if not ws:
        raise DimensionError("decoder.weights is empty; a decoder needs at least one affine layer")
    for i, w in enumerate(ws):
        if w.ndim != 2 or w.size == 0:
            raise DimensionError(f"decoder.weights[{i}] must be a non-empty matrix, got shape {w.shape}")
        if not np.all(np.isfinite(w)):
            raise CertificationError(f"decoder.weights[{i}] contains NaN or Inf: the decoder is broken; "
                                     "refit the model")
        if i and w.shape[1] != ws[i - 1].shape[0]:
            raise DimensionError(f"decoder.weights[{i}] has {w.shape[1]} columns but layer {i - 1} "
                                 f"has {ws[i - 1].shape[0]} outputs")
    if len(ws) == 1:
        return ws, 1.0, 1.0
    name = decoder.activation
    if name not in ACTIVATION_SLOPES:
        raise ConfigError(f"decoder activation {name!r} is not known to be slope-restricted, so no "
                          f"Lipschitz certificate exists for it; use one of {sorted(ACTIVATION_SLOPES)}")
    try:
        alpha, beta = (float(v) for v in decoder.slope)
    except (TypeError, ValueError):
        raise ConfigError(f"decoder.slope must be a pair (alpha, beta), got {decoder.slope!r}") from None
    lo, hi = ACTIVATION_SLOPES[name]
    if not (np.isfinite(alpha) and np.isfinite(beta) and alpha <= beta):
        raise ConfigError(f"decoder.slope={decoder.slope!r} is not a finite interval [alpha, beta]; "
                          f"{name} is slope-restricted in [{lo}, {hi}]")
    if alpha > lo or beta < hi:
        raise ConfigError(f"decoder.slope={decoder.slope!r} does not contain the slope range [{lo}, {hi}] "
                          f"of {name}: a certificate for it would be unsound; pass slope=({lo}, {hi})")
    return ws, alpha, beta


def _pow2(x: float) -> float:
    """A power of two near ``x`` (dividing by it is exact in floating point)."""
    if not (x > 0 and np.isfinite(x)):
        return 1.0
    return float(2.0 ** np.round(np.log2(x)))


class _LMI:
    """The LipSDP-Neuron LMI of a decoder with W_0 and W_L normalised by powers of two."""

    def __init__(self, ws: list[np.ndarray], alpha: float, beta: float, normalise: bool = True):
        self.a0 = _pow2(np.linalg.norm(ws[0], 2)) if normalise else 1.0
        self.aL = _pow2(np.linalg.norm(ws[-1], 2)) if normalise else 1.0
        w = [m.copy() for m in ws]
        if len(w) == 1:
            raise ValueError("a linear decoder has no LMI")
        w[0] = w[0] / self.a0
        w[-1] = w[-1] / self.aL
        self.ws = w
        self.alpha, self.beta = alpha, beta
        self.K = np.array([[-2.0 * alpha * beta, alpha + beta], [alpha + beta, -2.0]])
        self.sizes = [w[0].shape[1]] + [m.shape[0] for m in w[:-1]]  # N, n_1..n_L
        self.off = np.concatenate([[0], np.cumsum(self.sizes)]).astype(int)
        self.N = self.sizes[0]
        self.dim = int(self.off[-1])
        self.n = self.dim - self.N  # number of neurons = number of multipliers
        # C: column j holds neuron j's pre-activation row, placed at its input block.
        self.C = np.zeros((self.dim, self.n))
        for l in range(len(w) - 1):
            j0 = self.off[l + 1] - self.N
            self.C[self.off[l]:self.off[l + 1], j0:j0 + self.sizes[l + 1]] = w[l].T
        WL = w[-1]
        self.WLtWL = WL.T @ WL
        self.max_inner = self.n + w[-1].shape[0]  # longest sum in forming any entry of M

    def matrix(self, rho: float, lam: np.ndarray, absolute: bool = False) -> np.ndarray:
        """``M(rho, lam)`` (or, with ``absolute``, the same sum with every term in absolute value)."""
        k11, k12, k22 = self.K[0, 0], self.K[0, 1], self.K[1, 1]
        C = np.abs(self.C) if absolute else self.C
        lam = np.abs(lam) if absolute else lam
        if absolute:
            k11, k12, k22 = abs(k11), abs(k12), abs(k22)
        N = self.N
        M = np.zeros((self.dim, self.dim))
        if k11 != 0.0:
            M += k11 * (C * lam) @ C.T
        CL = k12 * (C * lam)
        M[:, N:] += CL
        M[N:, :] += CL.T
        idx = np.arange(N, self.dim)
        M[idx, idx] += k22 * lam
        M[np.arange(N), np.arange(N)] += abs(rho) if absolute else -rho
        WtW = np.abs(self.ws[-1]).T @ np.abs(self.ws[-1]) if absolute else self.WLtWL
        s = self.off[-2]
        M[s:, s:] += WtW
        return M

    def margin(self, M: np.ndarray, Mabs: np.ndarray) -> float:
        """Bound on |lambda_max(exact M) - computed lambda_max(fl M)|."""
        k = self.max_inner + 8
        gamma = k * _U / (1.0 - k * _U)
        form = 2.0 * gamma * np.linalg.norm(Mabs)  # entrywise |fl(M) - M| <= gamma |M|abs, Frobenius
        eig = 4.0 * self.dim * _U * np.linalg.norm(M)  # backward error of the symmetric eigensolver
        return float(1.01 * (form + eig) + 1e-300)

    def check(self, rho: float, lam: np.ndarray) -> tuple[float, float]:
        """Largest computed eigenvalue of M(rho, lam) and the rounding margin."""
        M = self.matrix(rho, lam)
        mu = float(np.linalg.eigvalsh(M)[-1])
        return mu, self.margin(M, self.matrix(rho, lam, absolute=True))

    def feasible_start(self) -> tuple[float, np.ndarray]:
        """A strictly feasible (rho, lam) from ``2 a b <= a^2 + b^2`` layer by layer (see module)."""
        c = self.alpha**2 + self.beta**2
        L = len(self.ws) - 1
        taus = [0.0] * (L + 1)
        taus[L] = max(2.0 * np.linalg.norm(self.ws[-1], 2) ** 2, 1e-8)
        for l in range(L - 1, 0, -1):
            taus[l] = max(2.0 * taus[l + 1] * c * np.linalg.norm(self.ws[l], 2) ** 2, 1e-8)
        rho = max(2.0 * taus[1] * c * np.linalg.norm(self.ws[0], 2) ** 2, 1e-8)
        lam = np.concatenate([np.full(self.sizes[l], taus[l]) for l in range(1, L + 1)])
        return rho, lam

    def schur_rho(self, lam: np.ndarray) -> float:
        """Smallest rho with M(rho, lam) <= 0 (in exact arithmetic), given the hidden block < 0."""
        M = self.matrix(0.0, lam)
        N = self.N
        R = np.linalg.cholesky(-M[N:, N:])
        X = np.linalg.solve(R, M[N:, :N])  # R^-1 P'
        S = M[:N, :N] + X.T @ X
        return float(np.linalg.eigvalsh(0.5 * (S + S.T))[-1])


# --------------------------------------------------------------------------------------------------
# certification of a given multiplier vector


def _certify(lmi: _LMI, lam: np.ndarray, max_iter: int = 200) -> tuple[float, np.ndarray, float, float, dict]:
    """Certified ``rho`` for multipliers ``lam`` (repaired towards a feasible point if needed)."""
    lam = np.maximum(np.asarray(lam, dtype=float), 0.0)
    rho_f, lam_f = lmi.feasible_start()
    info = {"mix": 0.0, "raises": 0}
    # The hidden block must be provably negative definite; Q is affine in lam, so mixing with the
    # strictly feasible start repairs a solver's slightly infeasible multipliers.
    for theta in (0.0, 1e-9, 1e-7, 1e-5, 1e-3, 1e-2, 0.1, 0.3, 1.0):
        trial = (1.0 - theta) * lam + theta * lam_f
        M = lmi.matrix(0.0, trial)
        Q, Qabs = M[lmi.N:, lmi.N:], lmi.matrix(0.0, trial, absolute=True)[lmi.N:, lmi.N:]
        muQ = float(np.linalg.eigvalsh(Q)[-1])
        if muQ + lmi.margin(Q, Qabs) < 0:
            try:
                rho0 = lmi.schur_rho(trial)
            except np.linalg.LinAlgError:
                continue
            lam, info["mix"] = trial, theta
            break
    else:
        raise CertificationError("could not make the LMI's hidden block provably negative definite, "
                                 "even at the analytic feasible point: the decoder weights are degenerate "
                                 "(huge or tiny); rescale the decoder or use the trivial bound")
    rho = max(rho0, 0.0)
    mu, marg = lmi.check(rho, lam)
    step = max(marg, 1e-15 * max(rho, 1.0))
    for _ in range(max_iter):
        if mu + marg <= 0.0:
            return rho, lam, mu, marg, info
        rho = rho + max(mu + marg, step)
        step *= 2.0
        info["raises"] += 1
        mu, marg = lmi.check(rho, lam)
    raise CertificationError(f"raising rho to {rho:.6g} did not make the rebuilt LMI provably negative "
                             f"semidefinite (largest eigenvalue {mu:.3g}, margin {marg:.3g}); "
                             "try solver='barrier'")


# --------------------------------------------------------------------------------------------------
# solvers


def _solve_cvxpy(lmi: _LMI, solver: str, options: dict) -> tuple[np.ndarray, float, str, dict]:
    import cvxpy as cp
    import scipy.sparse as sp

    dim, N, n = lmi.dim, lmi.N, lmi.n
    k11, k12, k22 = lmi.K[0, 0], lmi.K[0, 1], lmi.K[1, 1]
    # vec(M) = F @ [rho; lam] + m0 (column-major), assembled column by column as COO triplets.
    rows, cols, vals = [], [], []
    d = np.arange(N)
    rows.append(d * dim + d)
    cols.append(np.zeros(N, dtype=int))
    vals.append(-np.ones(N))
    for j in range(n):
        c = lmi.C[:, j]
        nz = np.flatnonzero(c)
        p = N + j
        parts_r, parts_v = [], []
        if k11 != 0.0:
            rr, cc = np.meshgrid(nz, nz, indexing="ij")
            parts_r.append((cc * dim + rr).ravel())
            parts_v.append(k11 * np.outer(c[nz], c[nz]).ravel())
        parts_r += [p * dim + nz, nz * dim + p, np.array([p * dim + p])]
        parts_v += [k12 * c[nz], k12 * c[nz], np.array([k22])]
        rows.append(np.concatenate(parts_r))
        cols.append(np.full(sum(len(r) for r in parts_r), j + 1))
        vals.append(np.concatenate(parts_v))
    F = sp.csc_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                      shape=(dim * dim, n + 1))
    m0 = np.zeros((dim, dim))
    s = lmi.off[-2]
    m0[s:, s:] = lmi.WLtWL
    y = cp.Variable(n + 1)
    Mexpr = cp.reshape(F @ y + m0.ravel(order="F"), (dim, dim), order="F")
    negM = -0.5 * (Mexpr + Mexpr.T)
    prob = cp.Problem(cp.Minimize(y[0]), [negM >> 0, y[1:] >= 0])
    opts = dict(options)
    if solver == "scs":
        opts.setdefault("eps_abs", 1e-7)
        opts.setdefault("eps_rel", 1e-7)
        opts.setdefault("max_iters", 20000)
    try:
        with warnings.catch_warnings():  # the status is acted on below; cvxpy's warning would duplicate it
            warnings.filterwarnings("ignore", message="Solution may be inaccurate")
            prob.solve(solver=solver.upper(), **opts)
    except cp.error.SolverError as exc:
        raise CertificationError(f"LipSDP solver {solver!r} failed ({exc}); try solver='barrier' or the "
                                 f"other of 'clarabel'/'scs'") from exc
    status = str(prob.status)
    info = {"solver_time_s": float(prob.solver_stats.solve_time or float("nan"))
            if prob.solver_stats is not None else None,
            "iterations": getattr(prob.solver_stats, "num_iters", None)}
    if status not in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE):
        raise CertificationError(f"LipSDP solver {solver!r} returned status {status}: the problem is "
                                 f"always feasible, so this is a numerical failure; try solver='barrier' "
                                 f"or the other of 'clarabel'/'scs'")
    if status == cp.OPTIMAL_INACCURATE:
        logger.warning("LipSDP solver %s returned OPTIMAL_INACCURATE; the multipliers are still "
                       "certified independently, the bound may be slightly loose", solver)
    yv = np.asarray(y.value, dtype=float)
    return yv[1:], float(yv[0]), status, info


def _solve_barrier(lmi: _LMI, tol: float = 1e-8, max_newton: int = 1500,
                   mu: float = 4.0) -> tuple[np.ndarray, float, str, dict]:
    """Log-det barrier method for min rho s.t. M(rho, lam) < 0, lam > 0: path following with a
    tangent predictor after each increase of t and damped Newton correctors.

    Each neuron's term is ``U_j K U_j'`` with ``U_j = [c_j, e_j]``, so the Hessian of ``-log det(-M)``
    is ``H_ij = tr(K G_ij K G_ji)`` with ``G = U' (-M)^-1 U``: O(dim^3) per Newton step. The
    barrier is self-concordant, so the damped step ``1 / (1 + sqrt(decrement))`` is feasible and
    decreasing; a longer step is tried first. Status "converged" means the last centring met its
    tolerance and the duality-gap bound ``(dim + n) / t`` is below ``tol * rho``.
    """
    N, n, dim = lmi.N, lmi.n, lmi.dim
    K = lmi.K
    C = lmi.C
    rho, lam = lmi.feasible_start()
    m = dim + n  # barrier parameter: log det of dim, plus n log terms
    t = m / rho
    newton = 0

    def value(rho, lam, t):
        if np.any(lam <= 0):
            return None
        try:
            R = np.linalg.cholesky(-lmi.matrix(rho, lam))
        except np.linalg.LinAlgError:
            return None
        return t * rho - 2.0 * np.sum(np.log(np.diag(R))) - np.sum(np.log(lam)), R

    def system(R, lam, t):
        Rinv = np.linalg.solve(R, np.eye(dim))  # R^-1, so S = (-M)^-1 = R^-T R^-1
        S = Rinv.T @ Rinv
        SC = S @ C
        Gcc = C.T @ SC
        Gcd = SC[N:, :].T
        Gdd = S[N:, N:]
        A = np.stack([np.stack([Gcc, Gcd]), np.stack([Gcd.T, Gdd])])  # (2, 2, n, n)
        B = np.einsum("pq,qrij,rs->psij", K, A, K)
        H = np.einsum("psij,psij->ij", B, A)
        g_lam = K[0, 0] * np.diag(Gcc) + 2 * K[0, 1] * np.diag(Gcd) + K[1, 1] * np.diag(Gdd)
        Yc, Yd = SC[:N, :], S[:N, N:]
        h_rl = -(K[0, 0] * np.sum(Yc * Yc, 0) + 2 * K[0, 1] * np.sum(Yc * Yd, 0)
                 + K[1, 1] * np.sum(Yd * Yd, 0))
        grad = np.concatenate([[t - np.trace(S[:N, :N])], g_lam - 1.0 / lam])
        Hf = np.empty((n + 1, n + 1))
        Hf[0, 0], Hf[0, 1:], Hf[1:, 0] = np.sum(S[:N, :N] ** 2), h_rl, h_rl
        Hf[1:, 1:] = H + np.diag(1.0 / lam**2)
        return grad, Hf

    def solve(Hf, rhs):
        try:
            Lh = np.linalg.cholesky(Hf)
            return np.linalg.solve(Lh.T, np.linalg.solve(Lh, rhs))
        except np.linalg.LinAlgError:
            return np.linalg.lstsq(Hf, rhs, rcond=None)[0]

    cur = value(rho, lam, t)
    if cur is None:
        raise CertificationError("the analytic feasible start of the LipSDP barrier method is not "
                                 "strictly feasible: the decoder weights are degenerate")
    status, centred, stages = "max_newton", False, 0
    while newton < max_newton:
        centred = False
        while newton < max_newton:  # centring at this t
            f, R = cur
            grad, Hf = system(R, lam, t)
            dy = -solve(Hf, grad)
            dec = float(-grad @ dy)
            newton += 1
            if dec / 2 <= 1e-9:
                centred = True
                break
            damped = 1.0 / (1.0 + np.sqrt(max(dec, 0.0)))
            s, nxt = 1.0, None
            while s >= damped * 0.99:  # a long step if it is feasible and decreases f
                nxt = value(rho + s * dy[0], lam + s * dy[1:], t)
                if nxt is not None and (nxt[0] <= f - 0.25 * s * dec or (dec < 0.1 and s == 1.0)):
                    break
                nxt, s = None, s * 0.5
            if nxt is None:
                s = damped
                nxt = value(rho + s * dy[0], lam + s * dy[1:], t)
                if nxt is None:  # infeasible only through rounding: stop centring here
                    break
            rho, lam, cur = rho + s * dy[0], lam + s * dy[1:], nxt
            if dec < 1e-6:  # f's rounding noise; the point is centred to working accuracy
                centred = True
                break
        if centred and m / t <= tol * max(rho, 1e-300):
            status = "converged"
            break
        if not centred:
            status = "not_centred"
            break
        # predictor: the central path's tangent dy/dt = -H^-1 e_rho, scaled to the new t
        t_new = t * mu
        e0 = np.zeros(n + 1)
        e0[0] = 1.0
        tangent = -solve(Hf, e0) * (t_new - t)
        t = t_new
        stages += 1
        base = value(rho, lam, t)
        s = 1.0
        while s > 1e-3:
            trial = value(rho + s * tangent[0], lam + s * tangent[1:], t)
            if trial is not None and trial[0] < base[0]:
                rho, lam, base = rho + s * tangent[0], lam + s * tangent[1:], trial
                break
            s *= 0.5
        cur = base
    return lam, float(rho), status, {"newton_steps": newton, "stages": stages, "duality_gap_bound": m / t}


# --------------------------------------------------------------------------------------------------
# the bounds beside the certificate


def trivial_bound(decoder: DecoderNetwork) -> float:
    """``prod_l ||W_l||_2 * max(|alpha|, |beta|)^L`` (sound; rounded up for the SVD's error)."""
    ws, alpha, beta = _validate(decoder)
    out = 1.0
    for w in ws:
        out *= float(np.linalg.norm(w, 2)) * (1.0 + 8.0 * max(w.shape) * _U)
    return float(np.nextafter(out * max(abs(alpha), abs(beta)) ** (len(ws) - 1), np.inf))


def _jacobians(decoder: DecoderNetwork, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Outputs ``(B, n)`` and Jacobians ``(B, n, N)`` at points ``z (B, N)``."""
    s = z
    slopes = []
    for W, b in zip(decoder.weights[:-1], decoder.biases[:-1], strict=True):
        s, ds = _act(decoder.activation, s @ W.T + b)
        slopes.append(ds)
    WL = decoder.weights[-1]
    out = s @ WL.T + decoder.biases[-1]
    # reverse mode: the output side is narrow (n rows), so J = W_L D_L W_{L-1} ... costs O(B n N n1)
    J = np.broadcast_to(WL, (z.shape[0],) + WL.shape)
    for W, ds in zip(decoder.weights[-2::-1], slopes[::-1], strict=True):
        J = (J * ds[:, None, :]) @ W
    return out, J


def sampled_lower_bound(decoder: DecoderNetwork, n_samples: int = 2000, random_state=0) -> float:
    """A lower bound on the global Lipschitz constant from sampled points (an estimate of it).

    Takes the largest Jacobian spectral norm (valid: the constant is at least the norm of the
    Jacobian at any point) and the largest difference quotient ``||f(a)-f(b)|| / ||a-b||`` over
    points around ``z*``, the least-norm solution of ``W_0 z = -b_0`` (where every first-layer slope
    is largest), and at random. ``n_samples`` points in all; seeded by ``random_state``.
    """
    ws, _, _ = _validate(decoder)
    if n_samples < 2:
        raise ConfigError(f"n_samples must be >= 2, got {n_samples}")
    rng = np.random.default_rng(random_state)
    W0, b0 = ws[0], np.asarray(decoder.biases[0], dtype=float)
    N = W0.shape[1]
    if len(ws) == 1:
        return float(np.linalg.norm(W0, 2) * (1.0 - 8.0 * max(W0.shape) * _U))
    zstar = np.linalg.lstsq(W0, -b0, rcond=None)[0]
    scale = 1.0 / max(np.linalg.norm(W0, 2), 1e-300)
    # radii log-spaced from 1e-3 to 30 "pre-activation units"
    radii = scale * np.exp(rng.uniform(np.log(1e-3), np.log(30.0), size=(n_samples, 1)))
    dirs = rng.normal(size=(n_samples, N))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    z = zstar + radii * dirs
    z[: n_samples // 10] = rng.uniform(-1.0, 1.0, size=(n_samples // 10, N))
    z[0] = zstar
    best = 0.0
    for chunk in np.array_split(np.arange(n_samples), max(1, n_samples // 500)):
        out, J = _jacobians(decoder, z[chunk])
        best = max(best, float(np.max(np.linalg.norm(J, 2, axis=(1, 2)))))
        # difference quotients along the top right singular vector (the steepest direction)
        _, _, vt = np.linalg.svd(J, full_matrices=False)
        h = 1e-4 * scale
        out2, _ = _jacobians(decoder, z[chunk] + h * vt[:, 0, :])
        q = np.linalg.norm(out2 - out, axis=1) / (h * np.linalg.norm(vt[:, 0, :], axis=1))
        best = max(best, float(np.max(q)))
    # a few steps of ascent on ||J(z) v|| from the best points (power-iteration style)
    _, J = _jacobians(decoder, z)
    norms = np.linalg.norm(J, 2, axis=(1, 2))
    top = z[np.argsort(norms)[-8:]]
    for _ in range(20):
        _, J = _jacobians(decoder, top)
        _, sv, vt = np.linalg.svd(J, full_matrices=False)
        best = max(best, float(np.max(sv[:, 0])))
        # move in the direction that increases the top singular value (finite differences)
        eps = 1e-3 * scale
        base = sv[:, 0]
        # forward differences in every coordinate, all points at once: (n_top * N, N)
        shifted = (top[:, None, :] + eps * np.eye(N)[None]).reshape(-1, N)
        _, Jk = _jacobians(decoder, shifted)
        grad = (np.linalg.svd(Jk, compute_uv=False)[:, 0].reshape(top.shape[0], N) - base[:, None]) / eps
        gn = np.linalg.norm(grad, axis=1, keepdims=True)
        top = top + 0.1 * scale * grad / np.maximum(gn, 1e-300)
    return float(best * (1.0 - 1e-12))


# --------------------------------------------------------------------------------------------------
# the public entry point


def lipschitz_certificate(decoder: DecoderNetwork, solver: str = "auto", n_samples: int = 2000,
                          random_state=0, on_failure: str = "raise",
                          solver_options: dict | None = None) -> LipschitzCertificate:
    """Certified upper bound on the decoder's global Lipschitz constant (2-norm), with context.

    Parameters
    ----------
    decoder : DecoderNetwork in physical units; its activation must be slope-restricted
        (``decoder.slope`` must contain the activation's true slope range).
    solver : "auto" ("barrier", and if that fails Clarabel up to 100 LMI rows, SCS above),
        "clarabel", "scs", or "barrier" (numpy log-det barrier method; fastest, optimal to ~1e-8).
        Whatever the solver, the value is certified by the eigenvalue check of the module docstring.
    n_samples : points for the sampled lower bound.
    random_state : seed of that sampling.
    on_failure : "raise" (default) raises CertificationError when the SDP fails; "trivial" returns
        the trivial bound instead (status "trivial", still sound).
    solver_options : extra keyword arguments for cvxpy's ``solve``.

    Returns a LipschitzCertificate; a single-layer (linear) decoder gives ``||C||_2`` (status
    "exact", rounded up by the SVD's error bound). Raises CertificationError when no certified
    value can be produced, or when a sampled lower bound exceeds the certified value.
    """
    # small matrices (dim <= a few hundred): multi-threaded OpenBLAS on a loaded machine spin-waits
    # (measured 10-40x slower)
    with limited_threads(1, blas_only=True):
        return _lipschitz_certificate(decoder, solver, n_samples, random_state, on_failure,
                                      solver_options or {})


def _lipschitz_certificate(decoder, solver, n_samples, random_state, on_failure, solver_options):
    t0 = time.perf_counter()
    if solver not in SOLVERS:
        raise ConfigError(f"solver={solver!r} is not supported; choose one of {SOLVERS}")
    if on_failure not in ("raise", "trivial"):
        raise ConfigError(f"on_failure={on_failure!r}; choose 'raise' or 'trivial'")
    ws, alpha, beta = _validate(decoder)
    triv = trivial_bound(decoder)
    lower = sampled_lower_bound(decoder, n_samples=n_samples, random_state=random_state)
    if len(ws) == 1:
        s = float(np.linalg.norm(ws[0], 2))
        return LipschitzCertificate(
            value=triv, sdp_value=s, trivial=triv, lower=lower, solver="svd", status="exact",
            certified=True, max_eig=0.0, time_s=time.perf_counter() - t0, method="linear: ||C||_2",
            lmi_dim=0, slope=(1.0, 1.0))
    lmi = _LMI(ws, alpha, beta)
    # "auto": the barrier method first (fastest and most accurate, see benchmarks/lipsdp.py); if it
    # fails, the cvxpy solver for the size (Clarabel up to 100 LMI rows, SCS above).
    fallback = "clarabel" if lmi.dim <= AUTO_CLARABEL_MAX_ROWS else "scs"
    attempts = ["barrier", fallback] if solver == "auto" else [solver]
    scale = lmi.a0 * lmi.aL
    failures = []
    for chosen in attempts:
        t1 = time.perf_counter()
        try:
            if chosen == "barrier":
                lam, rho_sdp, sstatus, info = _solve_barrier(lmi)
            else:
                lam, rho_sdp, sstatus, info = _solve_cvxpy(lmi, chosen, solver_options)
            info["solve_s"] = time.perf_counter() - t1
            rho, lam, mu, marg, cinfo = _certify(lmi, lam)
            break
        except CertificationError as exc:
            logger.warning("LipSDP with solver %s failed: %s", chosen, exc)
            failures.append(f"{chosen}: {exc}")
    else:
        if on_failure == "raise":
            raise CertificationError("LipSDP could not be certified; " + " | ".join(failures)
                                     + "; pass on_failure='trivial' to fall back to the trivial bound")
        logger.warning("LipSDP failed; returning the trivial bound")
        return LipschitzCertificate(
            value=triv, sdp_value=None, trivial=triv, lower=lower, solver=attempts[-1], status="trivial",
            certified=True, max_eig=float("nan"), time_s=time.perf_counter() - t0,
            method="trivial (LipSDP failed)", solver_status=" | ".join(failures), lmi_dim=lmi.dim,
            slope=(alpha, beta))
    if failures:
        info["failed_attempts"] = failures
    info.update(cinfo)
    info["scale"] = scale
    value = float(np.nextafter(np.sqrt(rho), np.inf) * scale)  # power-of-two scale: exact
    status = "certified"
    if value > triv:
        value, status = triv, "trivial"
    sdp_value = float(np.sqrt(max(rho_sdp, 0.0)) * scale)
    if lower > value * (1.0 + 1e-9):
        raise CertificationError(f"sampled lower bound {lower:.12g} exceeds the certified Lipschitz bound "
                                 f"{value:.12g}: this is a bug in koopman_uq.bounds.lipschitz; please "
                                 "report it with the decoder weights")
    return LipschitzCertificate(
        value=value, sdp_value=sdp_value, trivial=triv, lower=lower, solver=chosen, status=status,
        certified=True, max_eig=mu, time_s=time.perf_counter() - t0,
        method="LipSDP-Neuron, eigenvalue-certified", margin=marg, solver_status=sstatus,
        lmi_dim=lmi.dim, slope=(alpha, beta), multipliers=tuple(float(v) * lmi.aL**2 for v in lam),
        info=info)


def lipsdp_matrix(decoder: DecoderNetwork, L: float, multipliers: np.ndarray) -> np.ndarray:
    """The LipSDP-Neuron LMI ``M(L^2, lambda)`` of ``decoder`` in its original units.

    ``multipliers`` (one per hidden neuron, layer by layer, as in a certificate) form
    ``T = diag(lambda)``. A certificate's ``value`` and ``multipliers`` make this matrix negative
    semidefinite (up to float64 rounding of forming it). Shape ``(N + sum n_l, N + sum n_l)``.
    """
    ws, alpha, beta = _validate(decoder)
    if len(ws) == 1:
        raise ConfigError("a linear decoder has no LMI: its Lipschitz constant is ||C||_2")
    lmi = _LMI(ws, alpha, beta, normalise=False)
    lam = np.asarray(multipliers, dtype=float)
    if lam.shape != (lmi.n,):
        raise DimensionError(f"multipliers must have shape ({lmi.n},), one per hidden neuron, "
                             f"got {lam.shape}")
    return lmi.matrix(float(L) ** 2, lam)
