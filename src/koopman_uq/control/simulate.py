"""The closed-loop simulator: a true system (`koopman_uq.systems`) driven by the controller.

Kept apart from the controller (as python-control and do-mpc do): the simulator owns the truth (RK4
with the input held over each step), the noise and the random initial state; the controller only
sees measurements. One step k of an episode:

    y_k = x_k + v_k                      (measurement; v Gaussian with noise_std or uniform in +-noise_bound)
    u_k = MPC(y_k, reference_{k+1..k+Np}, tightening from y_k)
    x_{k+1} = RK4(x_k, u_k, dt) + w_k    (w_k uniform in +-process_noise, per state)

Randomness is explicit: episode i draws its initial state, process noise and measurement noise from
three streams of ``root.spawn(n_episodes)[i].spawn(3)`` (root: `episode_seeds`), so the plain and the
tightened controller meet the same initial states and noise sequences (paired comparison).
Episodes are independent pure functions of their inputs (`run_episode`).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from koopman_uq.exceptions import DataError, DimensionError
from koopman_uq.systems.base import noise_vector, rk4_step

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class Disturbance:
    """Noise of the closed loop, each ``(n,)`` per state (0 = none): ``process`` half-widths of the
    uniform additive process noise per step, ``noise_std`` Gaussian and ``noise_bound`` uniform
    measurement noise."""

    process: np.ndarray
    noise_std: np.ndarray
    noise_bound: np.ndarray

    @classmethod
    def build(cls, n: int, process=0.0, noise_std=0.0, noise_bound=0.0) -> Disturbance:
        """Each level a scalar (every state) or one value per state, finite and >= 0."""
        return cls(noise_vector(process, n, "process_noise"), noise_vector(noise_std, n, "noise_std"),
                   noise_vector(noise_bound, n, "noise_bound"))

    def to_dict(self) -> dict:
        return {"process_noise": self.process.tolist(), "noise_std": self.noise_std.tolist(),
                "noise_bound": self.noise_bound.tolist()}


@dataclass(frozen=True)
class Episode:
    """One closed-loop episode of T steps.

    t (T+1,); x (T+1, n) true states; y (T+1, n) measurements; u (T, m) applied inputs;
    reference (T+1, nt); margin (T, nc) the tightening of step 1 at every step; radius1 (T,) the
    tube's radius at step 1 (nan without a tube); x_pred1 (T, n) the one-step prediction;
    solve_time, solve_cpu_time (T,) s (wall clock, CPU); status (T,) str; fallback (T,) str ("" = the
    solver's solution); relaxed (T,) bool (soft QP needed a slack); violation (T+1, nc) ``a^T x - b``
    of the true state.
    """

    t: np.ndarray
    x: np.ndarray
    y: np.ndarray
    u: np.ndarray
    reference: np.ndarray
    margin: np.ndarray
    radius1: np.ndarray
    x_pred1: np.ndarray
    solve_time: np.ndarray
    solve_cpu_time: np.ndarray
    status: np.ndarray
    fallback: np.ndarray
    relaxed: np.ndarray
    violation: np.ndarray
    index: int  # the episode's position i in SeedSequence(seed).spawn(n_episodes)


def episode_seeds(seed, n_episodes: int) -> list[np.random.SeedSequence]:
    """Per-episode seed sequences ``root.spawn(n_episodes)``, root = ``seed`` (a SeedSequence) or
    ``SeedSequence(seed)``."""
    root = seed if isinstance(seed, np.random.SeedSequence) else np.random.SeedSequence(int(seed))
    return root.spawn(int(n_episodes))


def run_episode(system, mpc, reference: np.ndarray, n_steps: int, dt: float, x0_box, disturbance: Disturbance,
                seed_seq: np.random.SeedSequence, tightening=None) -> Episode:
    """Simulate one episode.

    system : ControlSystem (the truth); mpc : fitted `KoopmanMPC`; reference : (n_steps + 1, nt)
    at steps 0..T (held at its last value over the preview beyond T); x0_box : (low (n,), high (n,));
    tightening : fitted `TubeTightening` or None (plain controller).
    """
    n, m = system.n_states, system.n_inputs
    T, Np, nc = int(n_steps), int(mpc.horizon), mpc.n_constraints
    reference = np.asarray(reference, dtype=float)
    if reference.shape[0] != T + 1:
        raise DimensionError(f"reference must have n_steps + 1 = {T + 1} rows, got {reference.shape[0]}")
    ref_ext = np.vstack([reference, np.repeat(reference[-1:], Np, axis=0)])
    s_x0, s_w, s_v = seed_seq.spawn(3)
    low, high = (np.asarray(b, dtype=float) for b in x0_box)
    rng_w, rng_v = np.random.default_rng(s_w), np.random.default_rng(s_v)
    x = np.empty((T + 1, n))
    y = np.empty((T + 1, n))
    x[0] = np.random.default_rng(s_x0).uniform(low, high)
    u = np.empty((T, m))
    margin = np.zeros((T, nc))
    radius1 = np.full(T, np.nan)
    x_pred1 = np.empty((T, n))
    solve_time = np.empty(T)
    solve_cpu = np.empty(T)
    status = np.empty(T, dtype=object)
    fallback = np.empty(T, dtype=object)
    relaxed = np.zeros(T, dtype=bool)
    session = mpc.session()
    d = disturbance
    for k in range(T):
        y[k] = x[k] + _measurement_noise(rng_v, d)
        mg = None
        if tightening is not None:
            tm = tightening.margins(y[k], session.guess())
            mg = tm.margins
            radius1[k] = tm.radius[1]
            margin[k] = mg[0]
        sol = session.step(y[k], ref_ext[k + 1:k + 1 + Np], mg)
        u[k] = sol.u
        x_pred1[k] = sol.x_pred[1]
        solve_time[k], solve_cpu[k], status[k] = sol.solve_time, sol.solve_cpu_time, sol.status
        fallback[k], relaxed[k] = sol.fallback, sol.relaxed
        with np.errstate(over="ignore", invalid="ignore"):
            nxt = rk4_step(system, k * dt, x[k], u[k], dt)
        w = rng_w.uniform(-d.process, d.process) if np.any(d.process > 0) else 0.0
        x[k + 1] = nxt + w
        if not np.all(np.isfinite(x[k + 1])):
            raise DataError(f"the closed loop diverged at step {k + 1} (state {x[k + 1].tolist()}); "
                            "the model "
                            "or the controller does not fit this system (check --input-sign and the model)")
    y[T] = x[T] + _measurement_noise(rng_v, d)
    A = mpc.con_A_
    violation = x @ A.T - mpc.con_b_[None, :]
    return Episode(t=np.arange(T + 1) * float(dt), x=x, y=y, u=u, reference=reference, margin=margin,
                   radius1=radius1, x_pred1=x_pred1, solve_time=solve_time, solve_cpu_time=solve_cpu,
                   status=status.astype(str),
                   fallback=fallback.astype(str), relaxed=relaxed, violation=violation,
                   index=int(seed_seq.spawn_key[-1]) if seed_seq.spawn_key else 0)


def _measurement_noise(rng, d: Disturbance) -> np.ndarray:
    v = np.zeros(d.noise_std.shape)
    if np.any(d.noise_std > 0):
        v = v + rng.normal(0.0, 1.0, size=v.shape) * d.noise_std
    if np.any(d.noise_bound > 0):
        v = v + rng.uniform(-d.noise_bound, d.noise_bound)
    return v


def run_episodes(system, mpc, reference, n_steps: int, dt: float, x0_box, disturbance: Disturbance,
                 n_episodes: int, seed: int, tightening=None, progress=None) -> list[Episode]:
    """``n_episodes`` independent episodes (see `run_episode`; ``seed`` an int or a SeedSequence),
    serially; ``progress(i, n)`` after each."""
    seqs = episode_seeds(seed, n_episodes)
    out = []
    for i, s in enumerate(seqs):
        out.append(run_episode(system, mpc, reference, n_steps, dt, x0_box, disturbance, s, tightening))
        if progress is not None:
            progress(i + 1, len(seqs))
    return out
