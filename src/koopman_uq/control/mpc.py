"""Koopman MPC: a condensed QP over the inputs on the lifted linear model (Korda & Mezic 2018).

From the measured state ``x`` the model lifts once, ``z_0 = lift(x)``, and predicts
``z_{j+1} = A z_j + B u_j``; the decoded state is ``x_j = C z_j`` for EDMD (exact: its decoder is
linear) and, for a nonlinear decoder (the autoencoder), its first-order expansion
``x_j ~ dec(zbar_j) + J_j (z_j - zbar_j)`` along the trajectory ``zbar`` predicted under the previous
plan shifted by one step, **re-linearised at every step** (the constraints on the decoded state are
then exact only to first order). Eliminating the states gives the condensed QP over
``U = [u_0 .. u_{Np-1}]``:

    min  sum_{j=1..Np} sum_t q_t (x_{j,t} - ref_{j,t})^2 + sum_{j<Np} r ||u_j||^2 (+ soft penalty)
    s.t. u_low <= u_j <= u_high,   a_i^T x_j <= b_i - margin_{j,i}   (j = 1..Np, every constraint i)

``margin`` is the tightening (0 for the plain controller; `koopman_uq.control.tightening` computes
it from a tube). Soft constraints (``soft=True``) add one slack ``s_{j,i} >= 0`` per row,
``a_i^T x_j - s_{j,i} <= b_i - margin_{j,i}``, with the exact L1 penalty ``penalty * sum s`` (plus
``slack_weight / 2 * ||s||^2``, which keeps the Hessian positive definite and, being flat at 0, does
not change the exactness): whenever the hard problem is feasible and ``penalty`` exceeds its largest
multiplier, the soft QP returns the hard solution with zero slacks.

The matrices that depend only on (model, horizon) are built once in ``fit``; per step only the
linear term and the bounds change (and, for a nonlinear decoder, the linearised rows).

Solver: DAQP (dual active set, dense), warm-started by keeping its workspace and working set from
the previous step. Chosen by measurement: the issue's independent figures are DAQP 0.04 ms (Np = 30)
/ 0.49 ms (Np = 100) median per solve against OSQP warm-started 0.38 / 1.6 ms with a p99 of 119 ms on
infeasible problems. Ours (``benchmarks/control.py --solvers``: the 1200 QPs of one closed-loop
Van der Pol episode, EDMD N = 102, one constraint, wall clock on 2 shared cores at load 8-10):
soft constraints, DAQP warm 0.020 / 0.13 ms median at Np = 30 / 100 (cold, one call per QP: 0.13 /
36 ms: the warm start is what makes the long horizon cheap), OSQP warm-started (eps 1e-6) 1.2 / 79 ms
with 191 / 494 of the 1200 not solved to tolerance; hard constraints with a margin that makes 21-26%
of the QPs infeasible, DAQP 0.011 / 0.032 ms (it proves infeasibility exactly), OSQP 0.11 / 32 ms.
OSQP's solutions differ from DAQP's by up to 3e-5 (hard) and 4e-3 (soft, Np = 100) where both
solve. An active-set method also returns an exact vertex solution and a definite infeasibility
status, which the fallback logic branches on, where an ADMM solver returns an approximate iterate
and a tolerance flag.

Solver status is data: every step records it; a failed or infeasible solve is counted and replaced by
a recorded fallback: the previous plan shifted by one step (if there is one), else the input that
minimises the worst constraint violation over the horizon (a second QP), else the input nearest 0.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import numpy as np

from koopman_uq.control.constraints import StateConstraint
from koopman_uq.exceptions import ConfigError, DimensionError, NotFittedError

logger = logging.getLogger(__name__)

# DAQP exit flags (https://darnstrom.github.io/daqp/parameters)
DAQP_STATUS = {1: "optimal", 2: "soft_optimal", -1: "infeasible", -2: "cycling", -3: "unbounded",
               -4: "iteration_limit", -5: "nonconvex", -6: "overdetermined_initial_set"}
OPTIMAL = "optimal"
INFEASIBLE = "infeasible"
# no fallback / the previous plan shifted / the minimum worst violation QP / the input nearest 0
FALLBACKS = ("", "shifted", "min_violation", "zero")
_SLACK_TOL = 1e-7


@dataclass(frozen=True)
class QPData:
    """``min 0.5 v^T H v + f^T v  s.t.  lower <= v <= upper (first len(v) bounds), lower_rows <=
    G v <= upper_rows``; v = [U (Np m); slacks (Np nc) when soft]. Also the affine map of the
    inputs to the decoded states over the horizon, ``X = x_free + S U`` (``(Np n,)``, ``(Np n, Np m)``)."""

    H: np.ndarray
    f: np.ndarray
    G: np.ndarray
    upper: np.ndarray  # (n_var + n_rows,)
    lower: np.ndarray
    n_inputs_total: int
    x_free: np.ndarray
    S: np.ndarray
    z0: np.ndarray


@dataclass(frozen=True)
class MPCSolution:
    """One MPC step.

    u : (m,) the input applied; plan : (Np, m) the input sequence behind it; x_pred : (Np+1, n) the
    model's decoded prediction along ``plan`` from the measured state (``x_pred[0]`` its
    reconstruction). status : the solver's status text (``"optimal"``, ``"infeasible"``, ...);
    fallback : "" when the solver's solution is applied, else which fallback gave ``u``;
    relaxed : the soft QP needed a positive slack (the hard problem with these margins has no
    solution, or the penalty is too small to be exact); solve_time, solve_cpu_time : wall-clock and
    CPU (this thread's) seconds in the QP solver(s); on a loaded machine the wall time includes the
    time the process waited for a core.
    """

    u: np.ndarray
    plan: np.ndarray
    x_pred: np.ndarray
    status: str
    solver_flag: int
    fallback: str
    relaxed: bool
    max_slack: float
    solve_time: float
    solve_cpu_time: float
    iterations: int

    @property
    def infeasible(self) -> bool:
        """The constraints as posed (hard, or with zero slack) could not be met at this step."""
        return self.status == INFEASIBLE or self.relaxed


class KoopmanMPC:
    """Koopman MPC on a fitted model (scikit-learn style: ``fit(model)`` precomputes, returns self).

    Parameters
    ----------
    horizon : int
        Prediction horizon Np (steps).
    track : sequence of int
        Indices of the tracked states (the reference has one column per tracked state).
    q : float or sequence
        Weight(s) on the tracking error of each tracked state.
    r : float
        Weight on ``||u_j||^2``.
    u_low, u_high : float or (m,)
        Input bounds.
    constraints : sequence of StateConstraint
        ``a^T x <= b`` on the decoded state, imposed at steps 1..Np.
    soft : bool
        Soft constraints with the exact L1 penalty (default) or hard constraints.
    penalty, slack_weight : float
        L1 and (small) quadratic weights of the slacks.
    iter_limit : int
        DAQP's iteration limit per solve.

    Learned attributes: ``model_``, ``n_states_``, ``n_inputs_``, ``n_lifted_``, ``linear_decoder_``
    (True for EDMD's C), ``A_pow_ (Np, N, N)`` = A^j (j = 1..Np), ``B_conv_ (Np, N, Np m)`` (the
    lifted states' dependence on U), and for a linear decoder the condensed ``S_``, ``P_``.
    """

    def __init__(self, horizon: int = 30, track=(0,), q=1.0, r: float = 0.01, u_low=-1.0, u_high=1.0,
                 constraints=(), soft: bool = True, penalty: float = 1e3, slack_weight: float = 1e-4,
                 iter_limit: int = 1000):
        self.horizon = horizon
        self.track = track
        self.q = q
        self.r = r
        self.u_low = u_low
        self.u_high = u_high
        self.constraints = constraints
        self.soft = soft
        self.penalty = penalty
        self.slack_weight = slack_weight
        self.iter_limit = iter_limit

    # --- set-up -----------------------------------------------------------------------------------

    def _check_options(self, n: int, m: int) -> None:
        if int(self.horizon) != self.horizon or self.horizon < 1:
            raise ConfigError(f"horizon must be a positive integer (steps), got {self.horizon!r}")
        track = np.atleast_1d(np.asarray(self.track))
        if (track.size < 1 or not np.issubdtype(track.dtype, np.integer) or track.min() < 0
                or track.max() >= n):
            raise ConfigError(f"track must list state indices in 0..{n - 1}, got {self.track!r}")
        q = np.broadcast_to(np.asarray(self.q, dtype=float), track.shape)
        if not (np.all(np.isfinite(q)) and np.all(q >= 0)):
            raise ConfigError(f"q must be finite and >= 0 (one per tracked state), got {self.q!r}")
        if not (np.isfinite(self.r) and self.r > 0):
            raise ConfigError(f"r must be a finite number > 0 (it keeps the QP strictly convex), "
                              f"got {self.r!r}")
        lo = np.broadcast_to(np.asarray(self.u_low, dtype=float), (m,))
        hi = np.broadcast_to(np.asarray(self.u_high, dtype=float), (m,))
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.all(lo < hi)):
            raise ConfigError(f"need finite input bounds with u_low < u_high, got {self.u_low!r}, "
                              f"{self.u_high!r}")
        for c in self.constraints:
            if not isinstance(c, StateConstraint) or c.a.shape != (n,):
                raise DimensionError(f"every constraint must be a StateConstraint over {n} states, got {c!r}")
        if not (np.isfinite(self.penalty) and self.penalty > 0 and np.isfinite(self.slack_weight)
                and self.slack_weight > 0):
            raise ConfigError(f"penalty and slack_weight must be finite and > 0, got {self.penalty!r}, "
                              f"{self.slack_weight!r}")
        self.track_, self.q_, self.u_low_, self.u_high_ = track.astype(int), q.copy(), lo.copy(), hi.copy()

    def fit(self, model):
        """Precompute the condensed matrices of ``model`` over the horizon. Returns self."""
        model.check_fitted()
        n, m, N = int(model.n_states_), int(model.n_inputs_), int(model.n_lifted_)
        self._check_options(n, m)
        Np = int(self.horizon)
        A, B = np.asarray(model.A_, dtype=float), np.asarray(model.B_, dtype=float)
        A_pow = np.empty((Np, N, N))
        AkB = np.empty((Np, N, m))  # A^k B, k = 0..Np-1
        P, Q = A.copy(), B.copy()
        for k in range(Np):
            A_pow[k], AkB[k] = P, Q
            P, Q = A @ P, A @ Q
        # z_j = A^j z0 + sum_{i<j} A^(j-1-i) B u_i  ->  B_conv[j-1][:, i m:(i+1) m] = A^(j-1-i) B
        B_conv = np.zeros((Np, N, Np * m))
        for j in range(1, Np + 1):
            for i in range(j):
                B_conv[j - 1, :, i * m:(i + 1) * m] = AkB[j - 1 - i]
        self.model_ = model
        self.n_states_, self.n_inputs_, self.n_lifted_ = n, m, N
        self.A_pow_, self.B_conv_ = A_pow, B_conv
        C = getattr(model, "C_", None)
        self.linear_decoder_ = C is not None
        self.con_A_ = np.array([c.a for c in self.constraints]).reshape(-1, n)
        self.con_b_ = np.array([c.b for c in self.constraints], dtype=float)
        R = 2.0 * float(self.r) * np.eye(Np * m)
        self._R = R
        if self.linear_decoder_:
            C = np.asarray(C, dtype=float)
            self.S_ = np.einsum("in,jnk->jik", C, B_conv).reshape(Np * n, Np * m)
            self.P_ = np.einsum("in,jnk->jik", C, A_pow).reshape(Np * n, N)
            H, self._SyT_Q, self._Sy = self._cost_parts(self.S_)
            self._HG_lin = self._assemble(H, self._constraint_rows(self.S_))
        ns = Np * self.n_constraints if self.soft else 0
        # bounds of the variables v = [U; slacks]: the input box, slacks >= 0
        self._var_bounds = (np.concatenate([np.tile(self.u_low_, Np), np.zeros(ns)]),
                            np.concatenate([np.tile(self.u_high_, Np), np.full(ns, np.inf)]))
        return self

    def _check(self):
        if not hasattr(self, "A_pow_"):
            raise NotFittedError("this KoopmanMPC is not fitted yet; call fit(model) first")

    @property
    def n_constraints(self) -> int:
        return len(self.constraints)

    def _cost_parts(self, S):
        """Hessian of the input part and the tracked rows of ``S``."""
        Np, n = int(self.horizon), self.n_states_
        rows = (np.arange(Np)[:, None] * n + self.track_[None, :]).ravel()  # (Np * nt,)
        Sy = S[rows]
        qw = np.tile(self.q_, Np)
        SyT_Q = Sy.T * qw
        H = 2.0 * SyT_Q @ Sy + self._R
        return 0.5 * (H + H.T), SyT_Q, rows

    def _constraint_rows(self, S):
        """``(Np nc, Np m)`` rows ``a_i^T S_j`` ordered step-major (j, then i)."""
        Np, n = int(self.horizon), self.n_states_
        rows = np.einsum("cn,jnk->jck", self.con_A_, S.reshape(Np, n, -1))
        return rows.reshape(Np * self.n_constraints, S.shape[1])

    # --- the QP of one step ---------------------------------------------------------------------

    def _decoded_map(self, z0: np.ndarray, guess: np.ndarray | None):
        """``X = x_free + S U`` (decoded states at steps 1..Np) about ``guess`` (Np, m)."""
        if self.linear_decoder_:
            return (self.P_ @ z0), self.S_
        Np, n = int(self.horizon), self.n_states_
        z_free = self.A_pow_ @ z0  # (Np, N)
        U = np.zeros(Np * self.n_inputs_) if guess is None else np.asarray(guess, dtype=float).ravel()
        zbar = z_free + self.B_conv_ @ U  # (Np, N)
        J, xbar = _decoder_jacobian(self.model_, zbar)  # (Np, n, N), (Np, n)
        S = np.einsum("jnN,jNk->jnk", J, self.B_conv_).reshape(Np * n, -1)
        x_free = (xbar + np.einsum("jnN,jN->jn", J, z_free - zbar)).ravel()
        return x_free, S

    def condensed_qp(self, x: np.ndarray, reference: np.ndarray, margins: np.ndarray | None = None,
                     guess: np.ndarray | None = None) -> QPData:
        """The QP of one step from the measured state ``x (n,)``.

        reference : (Np, nt) reference of the tracked states at steps 1..Np.
        margins : (Np, nc) tightening of each constraint at steps 1..Np (None = 0).
        guess : (Np, m) plan along which a nonlinear decoder is linearised (None = zeros).
        """
        self._check()
        Np, n, m, nc = int(self.horizon), self.n_states_, self.n_inputs_, self.n_constraints
        x = np.asarray(x, dtype=float)
        reference = np.asarray(reference, dtype=float)
        if x.shape != (n,):
            raise DimensionError(f"x must be ({n},), got {x.shape}")
        if reference.shape != (Np, self.track_.size):
            raise DimensionError(f"reference must be (horizon, n_tracked) = ({Np}, {self.track_.size}), "
                                 f"got {reference.shape}")
        z0 = np.asarray(self.model_.lift(x), dtype=float)
        x_free, S = self._decoded_map(z0, guess)
        if self.linear_decoder_:
            SyT_Q, rows, (H, G) = self._SyT_Q, self._Sy, self._HG_lin
        else:
            H, SyT_Q, rows = self._cost_parts(S)
            H, G = self._assemble(H, self._constraint_rows(S))
        f = 2.0 * SyT_Q @ (x_free[rows] - reference.ravel())
        nU = Np * m
        lo_v, hi_v = self._var_bounds
        if nc == 0:
            return QPData(H, f, G, hi_v, lo_v, nU, x_free, S, z0)
        mg = np.zeros((Np, nc)) if margins is None else np.asarray(margins, dtype=float)
        if mg.shape != (Np, nc):
            raise DimensionError(f"margins must be (horizon, n_constraints) = ({Np}, {nc}), got {mg.shape}")
        h = (self.con_b_[None, :] - mg).ravel() - np.einsum("cn,jn->jc", self.con_A_,
                                                             x_free.reshape(Np, n)).ravel()
        h = np.where(np.isfinite(h), h, -1e20)  # an infinite margin: the row cannot be met
        if self.soft:
            f = np.concatenate([f, np.full(Np * nc, float(self.penalty))])
        return QPData(H, f, G, np.concatenate([hi_v, h]), np.concatenate([lo_v, np.full(h.size, -np.inf)]),
                      nU, x_free, S, z0)

    def _assemble(self, H: np.ndarray, Gc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The QP's Hessian and constraint rows over v = [U; slacks] (slacks only when soft)."""
        nU, ns = H.shape[0], Gc.shape[0]
        if not self.soft or ns == 0:
            return H, Gc
        Hs = np.zeros((nU + ns, nU + ns))
        Hs[:nU, :nU] = H
        Hs[nU:, nU:] = float(self.slack_weight) * np.eye(ns)
        return Hs, np.hstack([Gc, -np.eye(ns)])

    def session(self) -> MPCSession:
        """A fresh closed-loop session (own solver workspace, no previous plan)."""
        self._check()
        return MPCSession(self)


class MPCSession:
    """The controller's state over one episode: the DAQP workspace (warm start) and the last plan."""

    def __init__(self, mpc: KoopmanMPC):
        self.mpc = mpc
        self._daqp = None
        self._plan: np.ndarray | None = None
        self._shape = None

    def guess(self) -> np.ndarray:
        """The previous plan shifted by one step (its last input repeated), ``(Np, m)``; zeros clipped
        into the input bounds before the first step."""
        mpc = self.mpc
        if self._plan is None:
            return np.tile(np.clip(0.0, mpc.u_low_, mpc.u_high_), (int(mpc.horizon), 1))
        return np.vstack([self._plan[1:], self._plan[-1:]])

    def step(self, x: np.ndarray, reference: np.ndarray, margins: np.ndarray | None = None) -> MPCSolution:
        """Solve the MPC from the measured state ``x (n,)`` (see `KoopmanMPC.condensed_qp`)."""
        import daqp

        mpc = self.mpc
        Np, m = int(mpc.horizon), mpc.n_inputs_
        guess = self.guess()
        qp = mpc.condensed_qp(x, reference, margins, guess)
        t0, c0 = time.perf_counter(), time.thread_time()
        shape = (qp.H.shape[0], qp.G.shape[0])
        if self._daqp is None or self._shape != shape or not mpc.linear_decoder_:
            self._daqp = daqp.Model()
            self._daqp.settings = {"iter_limit": int(mpc.iter_limit)}
            self._daqp.setup(qp.H, qp.f, qp.G, qp.upper, qp.lower)
            self._shape = shape
        else:
            self._daqp.update(f=qp.f, bupper=qp.upper, blower=qp.lower)  # keeps the working set
        v, _, flag, info = self._daqp.solve()
        iterations = int(info.get("iterations", 0))
        status = DAQP_STATUS.get(int(flag), f"failed({int(flag)})")
        fallback, relaxed, max_slack = "", False, 0.0
        if flag == 1 or flag == 2:
            v = np.asarray(v, dtype=float)
            U = v[:qp.n_inputs_total]
            if mpc.soft and v.size > qp.n_inputs_total:
                max_slack = float(np.max(v[qp.n_inputs_total:]))
                relaxed = max_slack > _SLACK_TOL
            plan = np.clip(U.reshape(Np, m), mpc.u_low_, mpc.u_high_)
        else:
            self._daqp = None  # cold start after a failure: the working set may be corrupt
            plan, fallback = self._fallback(qp)
        solve_time, solve_cpu_time = time.perf_counter() - t0, time.thread_time() - c0
        self._plan = plan
        x_pred = np.vstack([mpc.model_.decode(qp.z0),
                            (qp.x_free + qp.S @ plan.ravel()).reshape(Np, -1)])
        if status != OPTIMAL:
            logger.debug("MPC step: solver status %s, fallback %s", status, fallback or "none")
        return MPCSolution(u=plan[0].copy(), plan=plan, x_pred=x_pred, status=status, solver_flag=int(flag),
                           fallback=fallback, relaxed=relaxed, max_slack=max_slack, solve_time=solve_time,
                           solve_cpu_time=solve_cpu_time, iterations=iterations)

    def _fallback(self, qp: QPData) -> tuple[np.ndarray, str]:
        mpc = self.mpc
        Np, m = int(mpc.horizon), mpc.n_inputs_
        if self._plan is not None:
            return self.guess(), "shifted"
        U = min_violation_inputs(qp, mpc.n_constraints, Np * m, soft=mpc.soft)
        if U is not None:
            return U.reshape(Np, m), "min_violation"
        return np.tile(np.clip(0.0, mpc.u_low_, mpc.u_high_), (Np, 1)), "zero"


def min_violation_inputs(qp: QPData, n_constraints: int, n_u: int, soft: bool) -> np.ndarray | None:
    """The inputs ``(n_u,)`` that minimise the worst violation ``t`` of the constraint rows of ``qp``
    (a QP over [U; t] with a small regularisation), or None if that solve fails too."""
    import daqp

    G = qp.G[:, :n_u]
    n_rows = G.shape[0]
    h = qp.upper[qp.H.shape[0]:]
    lo_u, hi_u = qp.lower[:n_u], qp.upper[:n_u]
    if n_rows == 0:
        return None
    reg = 1e-6
    H = reg * np.eye(n_u + 1)
    f = np.zeros(n_u + 1)
    f[-1] = 1.0
    A = np.hstack([G, -np.ones((n_rows, 1))])
    upper = np.concatenate([hi_u, [np.inf], h])
    lower = np.concatenate([lo_u, [0.0], np.full(n_rows, -np.inf)])
    v, _, flag, _ = daqp.solve(H, f, A, upper, lower)
    if flag not in (1, 2):
        return None
    return np.clip(np.asarray(v, dtype=float)[:n_u], lo_u, hi_u)


def _decoder_jacobian(model, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Decoded states ``(K, n)`` and Jacobians ``(K, n, N)`` of the model's decoder at ``z (K, N)``
    (from its affine-tanh layers in physical units)."""
    net = model.decoder_network()
    s = np.asarray(z, dtype=float)
    J = np.broadcast_to(np.eye(s.shape[-1]), s.shape[:1] + (s.shape[-1],) * 2)
    for W, b in zip(net.weights[:-1], net.biases[:-1], strict=True):
        pre = s @ W.T + b
        if net.activation == "tanh":
            s = np.tanh(pre)
            d = 1.0 - s * s
        elif net.activation == "identity":
            s, d = pre, np.ones_like(pre)
        else:
            raise ConfigError(f"cannot linearise a decoder with activation {net.activation!r}")
        J = d[:, :, None] * np.einsum("hk,jkN->jhN", W, J)
    W, b = net.weights[-1], net.biases[-1]
    return np.einsum("nh,jhN->jnN", W, J), s @ W.T + b
