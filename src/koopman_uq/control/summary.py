"""Metrics of a set of closed-loop episodes (the fields of ``summary.json``)."""

from __future__ import annotations

import numpy as np

from koopman_uq.exceptions import DataError
from koopman_uq.metrics import clopper_pearson

# a true state counts as violating when a^T x - b exceeds this (float noise of an active constraint)
VIOLATION_TOL = 1e-9


def summarise(episodes, track) -> dict:
    """Violations (of the true state, steps 1..T), tracking RMSE (tracked states vs reference, steps
    1..T), solve times and solver outcomes over ``episodes`` (a list of `Episode`).

    episodes_violating: episodes with ``a^T x_k - b > VIOLATION_TOL`` at some step k >= 1 (with a
    Clopper-Pearson 95% interval); steps_violating_fraction: the fraction of all steps k >= 1 that
    violate; worst_violation: the largest ``a^T x_k - b`` (0 when none is positive); rmse: over all
    tracked states, steps and episodes; solve times: the QP solver(s) per step, in ms, wall clock
    (``solve_time_*``: includes waiting for a core on a loaded machine) and CPU (``solve_cpu_time_*``);
    infeasible_steps: steps whose constraints could not be met as posed (hard: the solver proved
    infeasibility; soft: a positive slack was needed); fallback_steps: steps whose input is not the
    solver's solution (by kind in ``fallbacks``); solver_status: counts of the solver's status.
    """
    if not episodes:
        raise DataError("no episodes to summarise")
    track = list(np.atleast_1d(track))
    viol = np.stack([e.violation[1:] for e in episodes])  # (E, T, nc)
    worst_step = viol.max(axis=2) if viol.shape[2] else np.full(viol.shape[:2], -np.inf)
    step_bad = worst_step > VIOLATION_TOL
    ep_bad = step_bad.any(axis=1)
    err = np.stack([e.x[1:, track] - e.reference[1:] for e in episodes])
    st = np.concatenate([e.solve_time for e in episodes]) * 1e3
    sc = np.concatenate([e.solve_cpu_time for e in episodes]) * 1e3
    status = np.concatenate([e.status for e in episodes])
    fallback = np.concatenate([e.fallback for e in episodes])
    relaxed = np.concatenate([e.relaxed for e in episodes])
    names, counts = np.unique(status, return_counts=True)
    n_ep = len(episodes)
    lo, hi = clopper_pearson(int(ep_bad.sum()), n_ep)
    worst = float(np.max(worst_step)) if np.isfinite(np.max(worst_step)) else 0.0
    return {
        "episodes": n_ep,
        "steps": int(step_bad.size),
        "episodes_violating": int(ep_bad.sum()),
        "episodes_violating_fraction": float(ep_bad.mean()),
        "episodes_violating_ci95": [lo, hi],
        "steps_violating_fraction": float(step_bad.mean()),
        "worst_violation": max(worst, 0.0),
        "rmse": float(np.sqrt(np.mean(err ** 2))),
        "solve_time_median_ms": float(np.median(st)),
        "solve_time_p99_ms": float(np.percentile(st, 99)),
        "solve_time_max_ms": float(np.max(st)),
        "solve_cpu_time_median_ms": float(np.median(sc)),
        "solve_cpu_time_p99_ms": float(np.percentile(sc, 99)),
        "infeasible_steps": int(np.sum((status == "infeasible") | relaxed)),
        "fallback_steps": int(np.sum(fallback != "")),
        "fallbacks": {str(k): int(v) for k, v in zip(*np.unique(fallback[fallback != ""], return_counts=True),
                                                       strict=True)},
        "solver_status": {str(k): int(v) for k, v in zip(names, counts, strict=True)},
    }
