"""EDMD fit on the paper's 200 000 pairs (N = 102): koopman-uq vs pykoopman's EDMDc vs numpy.linalg.lstsq.

Run ``make bench-deps`` once (pykoopman without its pins), then::

    .venv/bin/python benchmarks/edmd_fit.py [--repeats 5] [--json out.json]

What is compared (one process, one data set, the same dictionary for all three):

- data: ``paper_dataset(seed)`` -- 1000 trajectories x 200 steps = 200 000 pairs formed within trajectories;
- dictionary: ``[x; 100 thin-plate RBFs r^2 log r]`` with the *same* centers (those of
  ``EDMD(random_state=seed)``); pykoopman's ``RadialBasisFunction("thinplate")`` is ``r^2 log r`` too, so
  it gets our centers and builds the identical dictionary itself;
- "end to end" times go from the state/input arrays to the fitted A, B, C, lifting included:
  koopman-uq ``EDMD.fit`` (lifts the 201 000 states once, Cholesky-QR2 with checked Householder fallback);
  pykoopman ``Koopman(observables=RBF, regressor=EDMDc()).fit(x, y, u)`` (lifts x and y, i.e. 400 000
  states, and solves the normal equations with ``pinv`` of the Gram matrix); numpy: our lifting, then
  ``numpy.linalg.lstsq`` (SVD) for ``[A B]`` and for ``C``;
- "regression only" times start from the same lifted matrices ``[Z_k, u_k] -> Z_{k+1}``;
- predictions: each method's A, B, C run through the same linear rollout on the paper's test (7 s, Korda's
  square wave, x0 = [-0.1, -0.5]), lifting x0 once; the maximum state difference to koopman-uq is printed
  and checked against 1e-6;
- time: median of ``--repeats`` runs, the methods interleaved within each repeat (so a busy machine
  slows them alike), as wall clock (``time.perf_counter``) and as process CPU time (``time.process_time``,
  all threads; with ``--threads 1`` it is the compute time on one otherwise idle core); ``--threads``
  caps the BLAS/OpenMP threads of every method alike (threadpoolctl); peak memory: one extra run per
  method under ``tracemalloc`` (numpy reports its buffers to it), so the timed runs carry no tracing cost.

pykoopman's ``regression`` package imports ``lightning`` for its neural regressor (NNDMD), which EDMDc
does not use; when lightning is not installed a stub module stands in for it (nothing of it is called).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
import tracemalloc
import types

import numpy as np

from koopman_uq.lifting import RBFLift
from koopman_uq.linalg import spectral_radius
from koopman_uq.models.edmd import EDMD
from koopman_uq.systems import paper_dataset, paper_test


def _import_pykoopman():
    try:
        import lightning  # noqa: F401
    except ImportError:
        import torch

        stub = types.ModuleType("lightning")
        stub.LightningModule = torch.nn.Module
        stub.LightningDataModule = object
        stub.Trainer = None
        sys.modules["lightning"] = stub
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        import pykoopman
        from pykoopman.observables import RadialBasisFunction
        from pykoopman.regression import EDMDc
    return pykoopman, RadialBasisFunction, EDMDc


def rollout(A, B, C, z0, u):
    z = z0.copy()
    out = [C @ z]
    for k in range(u.shape[0]):
        z = A @ z + B @ u[k]
        out.append(C @ z)
    return np.array(out)


def timed(fn):
    w0, c0 = time.perf_counter(), time.process_time()
    result = fn()
    return time.perf_counter() - w0, time.process_time() - c0, result


def peak_mib(fn):
    tracemalloc.start()
    try:
        fn()
        return tracemalloc.get_traced_memory()[1] / 2**20
    finally:
        tracemalloc.stop()


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--trajectories", type=int, default=1000)
    p.add_argument("--json", dest="json_path", default=None)
    p.add_argument("--skip-pykoopman", action="store_true")
    p.add_argument("--threads", type=int, default=None, help="cap BLAS/OpenMP threads (threadpoolctl)")
    args = p.parse_args(argv)
    if args.threads is not None:
        from threadpoolctl import threadpool_limits

        threadpool_limits(args.threads)

    data = paper_dataset(seed=args.seed, n_trajectories=args.trajectories)
    test = paper_test(n_steps=700)
    pairs = data.pairs()
    X1, X2, U = pairs.x, pairs.x_next, pairs.u
    n, N = data.n_states, 102
    load_before = os.getloadavg()

    ours_model = EDMD(random_state=args.seed)
    centers = ours_model.fit(data).lift_.centers_
    lift = RBFLift(centers=centers).fit(X1)

    def lifted():
        Z = lift.transform(data.x)
        F = np.concatenate([Z[:, :-1], data.u], axis=-1).reshape(-1, N + 1)
        return F, Z[:, 1:].reshape(-1, N)

    F, Y = lifted()

    results = {}

    # --- koopman-uq -------------------------------------------------------------------------------
    def ours():
        m = EDMD(random_state=args.seed).fit(data)
        return m.A_, m.B_, m.C_

    def ours_regression():
        from koopman_uq.linalg import qr_factor

        fac = qr_factor(F)
        AB = fac.solve(Y).coef
        return AB[:N].T, AB[N:].T, fac.solve(F[:, :n], n_leading=N).coef.T

    # --- numpy.linalg.lstsq (SVD) -------------------------------------------------------------------
    def numpy_regression(F=None, Y=None):
        if F is None:
            F, Y = lifted()
        AB = np.linalg.lstsq(F, Y, rcond=None)[0]
        C = np.linalg.lstsq(F[:, :N], F[:, :n], rcond=None)[0].T
        return AB[:N].T, AB[N:].T, C

    contenders = {
        "koopman-uq": (ours, ours_regression),
        "numpy.lstsq": (numpy_regression, lambda: numpy_regression(F, Y)),
    }
    if not args.skip_pykoopman:
        pk, RBF, EDMDc = _import_pykoopman()

        def pykoopman_fit():
            obs = RBF(rbf_type="thinplate", n_centers=centers.shape[0], centers=centers.T.copy(),
                      include_state=True)
            model = pk.Koopman(observables=obs, regressor=EDMDc()).fit(X1, y=X2, u=U)
            return np.asarray(model.A), np.asarray(model.B), np.asarray(model.C)

        def pykoopman_regression():
            reg = EDMDc().fit(F[:, :N], y=Y, u=F[:, N:])
            # pykoopman's C for include_state is the measurement matrix [I 0]
            return reg.state_matrix_, reg.control_matrix_, np.eye(n, N)

        contenders["pykoopman EDMDc"] = (pykoopman_fit, pykoopman_regression)
        # the dictionaries are identical: pykoopman's lifting of the test x0 equals ours
        obs = RBF(rbf_type="thinplate", n_centers=centers.shape[0], centers=centers.T.copy(),
                  include_state=True).fit(X1[:10])
        results["dictionary_max_diff"] = float(np.abs(obs.transform(test.x[0, :50])
                                                      - lift.transform(test.x[0, :50])).max())

    z0 = lift.transform(test.x[0, 0])
    u_test = test.u[0]
    runs = {name: {"e2e": [], "e2e_cpu": [], "reg": [], "reg_cpu": []} for name in contenders}
    fitted = {}
    for _ in range(args.repeats):
        for name, (end_to_end, _) in contenders.items():
            w, c, abc = timed(end_to_end)
            runs[name]["e2e"].append(w)
            runs[name]["e2e_cpu"].append(c)
            fitted[name] = abc
        for name, (_, regression) in contenders.items():
            w, c, abc = timed(regression)
            runs[name]["reg"].append(w)
            runs[name]["reg_cpu"].append(c)
            fitted[name + " (regression only)"] = abc
    ref = rollout(*fitted["koopman-uq"], z0, u_test)
    med = statistics.median
    for name, (end_to_end, _) in contenders.items():
        mem = peak_mib(end_to_end)
        A = fitted[name][0]
        pred = rollout(*fitted[name], z0, u_test)
        pred_reg = rollout(*fitted[name + " (regression only)"], z0, u_test)
        r = runs[name]
        A2, B2 = fitted[name + " (regression only)"][:2]
        resid = Y - F @ np.vstack([A2.T, B2.T])
        results[name] = {
            "lstsq_objective": float(np.sum(resid * resid)),
            "end_to_end_s": med(r["e2e"]), "end_to_end_cpu_s": med(r["e2e_cpu"]),
            "regression_s": med(r["reg"]), "regression_cpu_s": med(r["reg_cpu"]),
            "runs": r, "peak_mib": mem,
            "max_pred_diff_vs_ours": float(np.abs(pred - ref).max()),
            "max_pred_diff_vs_ours_regression_only": float(np.abs(pred_reg - ref).max()),
            "max_error_vs_truth": float(np.abs(pred - test.x[0]).max()),
            "spectral_radius": spectral_radius(A),
        }
        x = results[name]
        print(f"{name:>16}: end to end {x['end_to_end_s']:7.3f} s wall / {x['end_to_end_cpu_s']:7.3f} s CPU; "
              f"regression only {x['regression_s']:7.3f} s wall / {x['regression_cpu_s']:7.3f} s CPU; "
              f"peak {mem:6.1f} MiB; spectral radius {x['spectral_radius']:.6f}; "
              f"max |x_hat - x_hat_ours| = {x['max_pred_diff_vs_ours']:.2e}, "
              f"max |x_hat - x| = {x['max_error_vs_truth']:.3f}", flush=True)

    ours_t = results["koopman-uq"]
    print("\nleast-squares objective ||Z+ - [Z U][A B]'||_F^2 of the regression-only solutions (the QR/SVD "
          "solutions minimise it):")
    for name in contenders:
        print(f"{name:>16}: {results[name]['lstsq_objective']:.10e} "
              f"({results[name]['lstsq_objective'] / ours_t['lstsq_objective'] - 1:+.2e} relative to ours)")
    print("\nratios (time / koopman-uq time):")
    ok = True
    for name in contenders:
        r = results[name]
        print(f"{name:>16}: end to end {r['end_to_end_s'] / ours_t['end_to_end_s']:6.2f}x wall, "
              f"{r['end_to_end_cpu_s'] / ours_t['end_to_end_cpu_s']:6.2f}x CPU; regression only "
              f"{r['regression_s'] / ours_t['regression_s']:6.2f}x wall, "
              f"{r['regression_cpu_s'] / ours_t['regression_cpu_s']:6.2f}x CPU")
        ok &= r["max_pred_diff_vs_ours"] <= 1e-6
    results["conditions"] = {
        "n_pairs": int(X1.shape[0]), "n_lifted": N, "repeats": args.repeats,
        "cond_scaled_features": ours_model.fit_info_["condition"],
        "lstsq_method": ours_model.fit_info_["lstsq_method"],
        "load_average_before": load_before, "load_average_after": os.getloadavg(),
        "cpu_count": os.cpu_count(), "numpy": np.__version__, "threads_cap": args.threads,
        "blas_threads": _blas_threads(),
    }
    results["same_predictions_1e-6"] = bool(ok)
    print(f"\nsame predictions to 1e-6 on the 7 s test: {ok}; cond of the scaled data matrix "
          f"{ours_model.fit_info_['condition']:.3g}; load average {load_before} -> {os.getloadavg()}")
    if "dictionary_max_diff" in results:
        print(f"pykoopman's thin-plate dictionary vs ours on the test states: max diff "
              f"{results['dictionary_max_diff']:.1e}")
    if args.json_path:
        with open(args.json_path, "w", encoding="utf-8") as fh:
            json.dump(results, fh, indent=2)
    return 0 if ok else 1


def _blas_threads():
    try:
        from threadpoolctl import threadpool_info

        return [{"api": i.get("internal_api"), "threads": i.get("num_threads")} for i in threadpool_info()]
    except ImportError:
        return None


if __name__ == "__main__":
    sys.exit(main())
