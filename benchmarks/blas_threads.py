"""`certify` with the BLAS library's default threads against one thread, alone and beside a busy process.

`certify` works on small matrices: the model's (EDMD: 100 + n lifted states), and reach-kd's thousands of
leaf fits (at most 100 x n_feat rows, 47 features for 4 states and 2 inputs). With OpenBLAS's default of
one thread per core, every small product wakes a second thread that spin-waits for the first, and beside
another busy process each such wait costs a time slice (`engine.threads_for`: one thread below 256
columns). `certify` now runs with `engine.limited_threads(threads_for(n_lifted))`, and reach-kd's fit
with one thread wherever it is called, its leaves fit on the caller's threads instead (session 22:
`engine.caller_threads`, each leaf on its own). This script certifies one EDMD model as `certify` does
(its simulated calibration and tube data) in four variants, in one process: without either limit and
the leaves on one thread (the code before session 20), with reach-kd's limit alone, with both (session
20), and with both and the leaves on the caller's threads (now); alone and beside ``python -c 'while 1:
pass'``. It checks that the last two give identical certificate arrays, prints how far the first two
differ from them (more BLAS threads round otherwise), and prints wall and CPU time (medians of
``--repeats``), the slowest parts' times, the ratios to the code before and the peak memory.

    .venv/bin/python benchmarks/blas_threads.py [--system cartpole] [--trajectories 1000] [--repeats 1]

Do not set OMP_NUM_THREADS or OPENBLAS_NUM_THREADS: the baseline is the library's default.

Measured 2026-12-25, session 22 (cart-pole, 1 repeat each, alone, load 1.3 at the start and 1.6 at
the end; peak memory 2212 MB): the leaves on the caller's threads give the certificate of the leaves
on one thread exactly (37 arrays); with more BLAS threads it differs by rounding (largest relative
difference 4.9e-10 before, 1.3e-11 with reach-kd's limit alone: the rest of `certify` on two threads).

| beside | variant | wall s | CPU s | reach-kd | conf.-path | conf.-step | hull | / before |
|---|---|---|---|---|---|---|---|---|
| nothing | before | 239.1 | 442.8 | 198.6 | 23.1 | 8.9 | 4.9 | 1.00 |
| nothing | reach-kd's fit | 126.0 | 158.9 | 85.4 | 20.3 | 8.9 | 8.3 | 0.53 |
| nothing | both (session 20) | 128.9 | 144.3 | 89.3 | 17.8 | 8.4 | 11.0 | 0.54 |
| nothing | now | 101.7 | 150.3 | 62.1 | 21.0 | 8.5 | 8.1 | 0.43 |

Now against session 20's code: 0.79x the wall time, reach-kd's fit 0.70x. Beside a busy process not
rerun (a second thread for the leaves then shares a core; `engine.caller_threads` still gives it).

Measured 2026-12-21, session 20, 2 cores otherwise idle: through the CLI, `certify` of the 4-state,
2-input hanging arm (unseen_flow.py's arm_hanging, 200 000 pairs) took 8 min 8 s (187% CPU; reach-kd
417 s of it) with the default threads, 2 min 7 s (127% CPU; reach-kd 80 s) with reach-kd's fit on one
thread, the certificate identical in all 36 arrays; beside one busy process, 4 min 2 s (80% CPU:
conformal-step 36 s, hull 18 s, the invariant set 10 s, against 7, 5 and 0.1 s alone). reach-kd's fit
alone on the built-in cart-pole (4 states, 1 input, 10 147 leaves), default / one thread: 126.4 / 56.4 s
alone (2.24x), 186.4 / 44.8 s beside a busy process (4.16x). This script (cart-pole, 1 repeat each, load
0.96 at the start; the certificates identical in all 36 arrays, peak memory 2187 MB):

| beside | one BLAS thread in | wall s | CPU s | reach-kd | conf.-path | conf.-step | hull | / before |
|---|---|---|---|---|---|---|---|---|
| nothing | before | 132.7 | 246.3 | 105.8 | 11.7 | 7.6 | 4.7 | 1.00 |
| nothing | reach-kd's fit | 79.1 | 100.9 | 53.1 | 13.6 | 7.4 | 4.0 | 0.60 |
| nothing | now | 87.4 | 99.9 | 55.0 | 15.4 | 8.1 | 7.4 | 0.66 |
| a busy process | before | 354.8 | 486.6 | 265.7 | 34.3 | 28.0 | 21.0 | 1.00 |
| a busy process | reach-kd's fit | 154.3 | 173.0 | 76.5 | 23.2 | 20.3 | 25.7 | 0.43 |
| a busy process | now | 107.8 | 114.6 | 60.7 | 27.2 | 10.4 | 7.8 | 0.30 |

Again later, alone, 3 repeats with the variants in turn (medians; the machine slower then, load 1.2-1.8,
a 17 s test run beside one of them): before 206.0 s (CPU 373.5; reach-kd 156.9), reach-kd's fit
122.4 s (0.59), now 131.2 s (0.64; reach-kd 87.9, conformal-path 20.6, conformal-step 12.7, hull 10.3).

Alone, one thread for the rest of `certify` costs about 8 s (the conformal tubes' large rollouts and
the hull lose their second thread; one run each, within the machine's noise); beside a busy process it
saves 47 s. Kept: the machine is shared, and `engine.threads_for` gives tasks the same rule.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

# per variant: the modules whose BLAS limit is removed, and whether reach-kd fits its leaves on one thread
VARIANTS = {"before": (("certificate", "reach_kd"), True), "reach-kd's fit": (("certificate",), True),
            "both (session 20)": ((), True), "now": ((), False)}
PARTS = ("method_reach-kd_s", "method_conformal-path_s", "method_conformal-step_s", "method_hull_s",
         "invariant_set_s")


def prepare(system_name: str, n_trajectories: int):
    """The data, EDMD model and certify's simulated calibration (as `certify` draws it)."""
    from koopman_uq.certify import calibration as calib
    from koopman_uq.models.edmd import EDMD
    from koopman_uq.systems.datasets import random_dataset
    from koopman_uq.systems.registry import make_system

    data = random_dataset(make_system(system_name), n_trajectories=n_trajectories, n_steps=200, dt=0.01)
    fractions, seed = (0.7, 0.2, 0.1), 0
    train, validation, _ = data.split(fractions, seed=seed)
    model = EDMD().fit(train, validation)  # `fit --model edmd`
    steps = calib.default_steps(data.n_steps)
    cal = calib.calibration_for(data.system, data, fractions, seed, steps)
    return model, train, validation, cal, steps


def certify_once(prepared, unlimited, serial_leaves):
    """`certify` with the thread limits of the modules in ``unlimited`` removed, and reach-kd's leaves
    fit on one thread where ``serial_leaves`` (else on the caller's, `engine.caller_threads`)."""
    from koopman_uq.certify import certificate
    from koopman_uq.tubes import _common, reach_kd

    model, train, validation, cal, steps = prepared
    _common.FITTED_STATES.clear()  # a fit, not the cached one
    modules = {"certificate": certificate, "reach_kd": reach_kd}
    saved = {name: modules[name].limited_threads for name in unlimited}
    for name in unlimited:
        modules[name].limited_threads = lambda *args, **kwargs: contextlib.nullcontext()
    callers = reach_kd.caller_threads
    if serial_leaves:
        reach_kd.caller_threads = lambda: 1
    try:
        t0, c0 = time.perf_counter(), time.process_time()
        cert = certificate.certify(model, train, validation=validation, calibration=cal.calibrated_on,
                                   max_steps=steps, margin_calibration=cal.margins, tube_data=cal.tube_data,
                                   excursion_data=cal.excursions, true_step=cal.true_step)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    finally:
        for name, limit in saved.items():
            modules[name].limited_threads = limit
        reach_kd.caller_threads = callers
    with tempfile.TemporaryDirectory() as folder:  # its arrays as `certify` saves them
        cert.save(Path(folder))
        with np.load(Path(folder) / "certificate.npz") as saved_arrays:
            arrays = {k: saved_arrays[k] for k in saved_arrays.files}
    return wall, cpu, cert.timings, arrays


@contextlib.contextmanager
def busy_process(on: bool):
    if not on:
        yield
        return
    hog = subprocess.Popen([sys.executable, "-c", "while 1: pass"])
    try:
        time.sleep(0.5)
        yield
    finally:
        hog.terminate()
        hog.wait(timeout=10)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--system", default="cartpole", help="a built-in system")
    ap.add_argument("--trajectories", type=int, default=1000, help="of 200 steps")
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--no-busy", action="store_true", help="skip the runs beside a busy process")
    args = ap.parse_args()
    if any(os.environ.get(k) for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS")):
        raise SystemExit("unset OMP_NUM_THREADS and OPENBLAS_NUM_THREADS: the baseline is the default")
    from threadpoolctl import threadpool_info

    blas = [(i["internal_api"], i["num_threads"]) for i in threadpool_info() if i["user_api"] == "blas"]
    prepared = prepare(args.system, args.trajectories)
    print(f"{args.system}, {args.trajectories} x 200 steps, EDMD; BLAS {blas}; cores "
          f"{len(os.sched_getaffinity(0))}; load at start {os.getloadavg()}")
    columns = ["beside", "variant", "wall s", "CPU s", *(p[:-2] for p in PARTS), "wall / before"]
    print("| " + " | ".join(columns) + " |\n" + "|---" * len(columns) + "|")
    certificates = {}
    for busy in (False,) if args.no_busy else (False, True):
        runs = {variant: [] for variant in VARIANTS}
        for _ in range(args.repeats):  # the variants in turn: a drift of the machine's speed hits all
            for variant, (unlimited, serial_leaves) in VARIANTS.items():
                with busy_process(busy):
                    wall, cpu, timings, arrays = certify_once(prepared, unlimited, serial_leaves)
                certificates.setdefault(variant, arrays)
                runs[variant].append((wall, cpu, timings))
        before = statistics.median(r[0] for r in runs["before"])
        for variant, rs in runs.items():
            wall = statistics.median(r[0] for r in rs)
            parts = " | ".join(f"{statistics.median(r[2].get(p, 0.0) for r in rs):.1f}" for p in PARTS)
            print(f"| {'a busy process' if busy else 'nothing'} | {variant} | {wall:.1f} | "
                  f"{statistics.median(r[1] for r in rs):.1f} | {parts} | {wall / before:.2f} |", flush=True)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    reference = certificates["both (session 20)"]
    for variant, arrays in certificates.items():
        if reference.keys() != arrays.keys():
            raise SystemExit(f"{variant}: the certificate holds other arrays")
        if variant == "now" and not all(np.array_equal(arrays[k], reference[k], equal_nan=True)
                                        for k in arrays):  # leaves on the caller's threads: the same tube
            raise SystemExit("now: the certificate differs from the one with the leaves fit on one thread")
        worst = max(_relative_difference(arrays[k], reference[k]) for k in arrays)
        print(f"{variant}: largest relative difference from 'both (session 20)' over the {len(arrays)} "
              f"arrays: {worst:.3g}")
    print(f"peak memory {peak:.0f} MB; load at end {os.getloadavg()}")


def _relative_difference(a: np.ndarray, b: np.ndarray) -> float:
    """max |a - b| / max |b| over the finite entries (0 where equal, inf where the non-finite differ)."""
    if a.shape != b.shape or a.dtype.kind not in "fiub":
        return 0.0 if np.array_equal(a, b) else np.inf
    a, b = a.astype(float), b.astype(float)
    if not np.array_equal(np.isfinite(a), np.isfinite(b)):
        return np.inf
    f = np.isfinite(b)
    scale = float(np.abs(b[f]).max(initial=0.0))
    diff = float(np.abs(a[f] - b[f]).max(initial=0.0))
    return 0.0 if diff == 0 else diff / max(scale, 1e-300)


if __name__ == "__main__":
    main()
