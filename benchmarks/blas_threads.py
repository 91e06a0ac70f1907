"""reach-kd's fit as `certify` makes it, with the BLAS library's default threads against one thread.

reach-kd fits thousands of leaf models on small matrices (at most 100 x n_feat rows, 47 features for
4 states and 2 inputs). With OpenBLAS's default of one thread per core, every small product and
factorisation wakes a second thread that spin-waits for the first (engine.threads_for: one thread below
256 columns). `KDReachTube.fit` now runs with one BLAS thread (`engine.limited_threads`); this script
fits the same tube both ways in one process, alone and beside one busy process (``python -c 'while 1:
pass'``), checks the two fits are identical, and prints wall and CPU time (medians of ``--repeats``),
their ratio and the process's peak memory.

    .venv/bin/python benchmarks/blas_threads.py [--system cartpole] [--trajectories 1000] [--repeats 1]

Do not set OMP_NUM_THREADS or OPENBLAS_NUM_THREADS: the baseline is the library's default.

Measured 2026-12-21, session 20 (2 cores, otherwise idle): through the CLI, `certify` of the 4-state,
2-input hanging arm (unseen_flow.py's arm_hanging, 200 000 pairs) took 8 min 8 s (187% CPU; reach-kd
417 s of it) before, 2 min 7 s (127% CPU; reach-kd 80 s) after, the certificate identical in all 36
arrays. This script on the built-in cart-pole (4 states, 1 input; 10 147 leaves; 1 repeat, load 0.6
at the start):

| beside | BLAS threads | wall s | CPU s |
|---|---|---|---|
| nothing | default (2) | 126.4 | 232.4 |
| nothing | 1 | 56.4 | 57.0 |
| ratio default / 1 | | 2.24 | |
| a busy process | default (2) | 186.4 | 268.3 |
| a busy process | 1 | 44.8 | 44.8 |
| ratio default / 1 | | 4.16 | |

The fits identical; peak memory 2144 MB. (One thread beside the busy process was faster than alone: the
machine is a shared virtual one; one repeat each.)
"""

from __future__ import annotations

import argparse
import contextlib
import os
import resource
import statistics
import subprocess
import sys
import time

import numpy as np

ARRAYS = ("theta_", "offset_", "frame_", "half_", "leaf_margin_")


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


def fit_once(prepared, one_thread: bool):
    """Fit reach-kd by `certify`; the baseline runs without the fit's thread limit."""
    from koopman_uq.certify.certificate import certify
    from koopman_uq.tubes import _common, reach_kd

    model, train, validation, cal, steps = prepared
    _common.FITTED_STATES.clear()  # a fit, not the cached one
    limit = reach_kd.limited_threads
    if not one_thread:
        reach_kd.limited_threads = lambda threads: contextlib.nullcontext()
    try:
        t0, c0 = time.perf_counter(), time.process_time()
        cert = certify(model, train, validation=validation, calibration=cal.calibrated_on,
                       methods=["reach-kd"], max_steps=steps, margin_calibration=cal.margins,
                       tube_data=cal.tube_data, excursion_data=cal.excursions, true_step=cal.true_step)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    finally:
        reach_kd.limited_threads = limit
    tube = cert.methods["reach-kd"]
    return wall, cpu, [np.array(getattr(tube, a)) for a in ARRAYS], tube.partition_.n_leaves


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
    print(f"{args.system}, {args.trajectories} x 200 steps; BLAS {blas}; cores "
          f"{len(os.sched_getaffinity(0))}; load at start {os.getloadavg()}")
    print("| beside | BLAS threads | wall s | CPU s | leaves |\n|---|---|---|---|---|")
    reference = None
    for busy in (False,) if args.no_busy else (False, True):
        walls = {}
        for one_thread in (False, True):
            runs = []
            for _ in range(args.repeats):
                with busy_process(busy):
                    wall, cpu, arrays, leaves = fit_once(prepared, one_thread)
                reference = arrays if reference is None else reference
                if not all(np.array_equal(a, b) for a, b in zip(arrays, reference, strict=True)):
                    raise SystemExit("the fits differ: the thread limit changed the tube")
                runs.append((wall, cpu))
            walls[one_thread] = statistics.median(w for w, _ in runs)
            print(f"| {'a busy process' if busy else 'nothing'} | {'1' if one_thread else 'default'} | "
                  f"{walls[one_thread]:.1f} | {statistics.median(c for _, c in runs):.1f} | {leaves} |",
                  flush=True)
        print(f"| ratio default / 1 | | {walls[False] / walls[True]:.2f} | | |")
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"the fits identical; peak memory {peak:.0f} MB; load at end {os.getloadavg()}")


if __name__ == "__main__":
    main()
