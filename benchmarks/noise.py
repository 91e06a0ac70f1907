"""Noise benchmark (issue 11): fitting and tubes on Van der Pol data with Gaussian measurement noise.

For every sigma in ``--sigmas`` (default 0, 0.01, 0.02, 0.05), on ``--n-train`` noisy trajectories of
``--n-steps`` (split 70/20/10 by trajectory, as `koopman-uq fit`; the validation part calibrates):

- fitting: EDMD by least squares, total least squares and forward-backward least squares
  (``regression``): fit time, spectral radius, test RMSE on ``--n-fresh`` fresh trajectories
  predicted from their clean x0 against their clean states, and its ratio to least squares';
- tubes: the least-squares model certified with the declared noise (``certify(..., noise=...)``), every
  method of ``--methods`` evaluated on the fresh trajectories predicted from their *noisy* first state,
  coverage against the clean states (`evaluate_tubes`): path coverage, minimum per-step coverage,
  median tightness ratio and time; plus ``conformal-path (exact)``, the path tube calibrated on exact
  states (the issue's failure mode), and the tightness ratio of the noise-aware path tube to it.

First, the mathematics (``linear_bias``): a 6-state linear system (three damped rotations, moduli
0.99/0.97/0.95, random coordinates, one i.i.d. input), 300 snapshots, noise 5/10/20% of each state's
RMS, 20 draws: mean eigenvalue-modulus bias and relative operator error of least squares and TLS.

Prints Markdown tables, the wall time, peak memory and load average; ``--figure`` saves the
coverage/tightness-against-sigma figure (`koopman_uq.report.noise.plot_noise`), ``--json`` the rows.

    OPENBLAS_NUM_THREADS=1 OMP_NUM_THREADS=1 nice .venv/bin/python benchmarks/noise.py \\
        [--sigmas 0,0.01,0.02,0.05] [--n-train 1000] [--n-fresh 500] [--n-steps 200] \\
        [--methods conformal-path,conformal-step,hull] [--level 0.95] [--figure noise.png] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import resource
import time
from pathlib import Path

import numpy as np


def linear_bias(noise_levels=(0.05, 0.1, 0.2), n_draws: int = 20, n_snapshots: int = 300) -> list[dict]:
    """Eigenvalue-modulus bias and relative error of [A B] by least squares and TLS (see above)."""
    from koopman_uq.linalg import regress

    rng = np.random.default_rng(0)
    A = np.zeros((6, 6))
    for i, (r, a) in enumerate(zip((0.99, 0.97, 0.95), (0.3, 0.7, 1.2), strict=True)):
        A[2 * i:2 * i + 2, 2 * i:2 * i + 2] = r * np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    Q, _ = np.linalg.qr(rng.standard_normal((6, 6)))
    A, B = Q @ A @ Q.T, rng.standard_normal((6, 1))
    true = np.sort(np.abs(np.linalg.eigvals(A)))
    rows = []
    for level in noise_levels:
        out = {"lstsq": ([], []), "tls": ([], [])}
        for d in range(n_draws):
            g = np.random.default_rng(100 + d)
            x = np.zeros((n_snapshots + 1, 6))
            x[0] = g.standard_normal(6)
            u = g.uniform(-1, 1, (n_snapshots, 1))
            for k in range(n_snapshots):
                x[k + 1] = A @ x[k] + B @ u[k]
            y = x + level * np.sqrt(np.mean(x ** 2, axis=0)) * g.standard_normal(x.shape)
            F = np.hstack([y[:-1], u])
            for reg, (bias, err) in out.items():
                Ah = regress(F, y[1:], regression=reg, exact_columns=[6]).coef[:6].T
                bias.append(np.mean(np.sort(np.abs(np.linalg.eigvals(Ah))) - true))
                err.append(np.linalg.norm(Ah - A) / np.linalg.norm(A))
        for reg, (bias, err) in out.items():
            rows.append({"noise": level, "regression": reg, "bias": float(np.mean(bias)),
                         "relative_error": float(np.mean(err))})
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sigmas", default="0,0.01,0.02,0.05")
    ap.add_argument("--n-train", type=int, default=1000)
    ap.add_argument("--n-fresh", type=int, default=500)
    ap.add_argument("--n-steps", type=int, default=200)
    ap.add_argument("--n-centers", type=int, default=100)
    ap.add_argument("--methods", default="conformal-path,conformal-step,hull")
    ap.add_argument("--level", type=float, default=0.95)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--figure", type=Path, default=None)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()

    from koopman_uq.certify.certificate import certify
    from koopman_uq.evaluation import evaluate_tubes
    from koopman_uq.exceptions import KoopmanUQError
    from koopman_uq.experiments.noise import fit_errors, noisy_vanderpol
    from koopman_uq.linalg import REGRESSIONS
    from koopman_uq.models.edmd import EDMD
    from koopman_uq.noise import measurement_noise
    from koopman_uq.tubes.conformal import ConformalPathTube

    t_all = time.perf_counter()
    load0 = os.getloadavg()
    methods = [m for m in args.methods.split(",") if m]
    print("## Errors in variables: 6-state linear system, 300 snapshots, 20 noise draws\n")
    print("| noise (of RMS) | regression | mean eigenvalue-modulus bias | relative operator error |")
    print("|---|---|---|---|")
    for r in linear_bias():
        print(f"| {r['noise']:.0%} | {r['regression']} | {r['bias']:+.4f} | {r['relative_error']:.3f} |")
    print(flush=True)
    fit_rows, tube_rows = [], []
    for sigma in (float(s) for s in args.sigmas.split(",")):
        data = noisy_vanderpol(args.n_train, args.n_steps, sigma, args.seed)
        fresh = noisy_vanderpol(args.n_fresh, args.n_steps, sigma, args.seed + 1)
        train, validation, _ = data.split((0.7, 0.2, 0.1), seed=0)
        models = {}
        for regression in REGRESSIONS:  # every fitting option
            t0 = time.perf_counter()
            try:
                models[regression] = EDMD(n_centers=args.n_centers, regression=regression,
                                          n_threads=1).fit(train)
            except KoopmanUQError as exc:  # a fit that refuses is a row, not the end of the benchmark
                fit_rows.append({"sigma": sigma, "regression": regression, "error": str(exc)})
                continue
            fit_rows.append({"sigma": sigma, "regression": regression, "fit_s": time.perf_counter() - t0,
                             **fit_errors(models[regression], fresh)})
        model = models["lstsq"]
        noise = measurement_noise(std=sigma, n_states=2) if sigma > 0 else None
        t0 = time.perf_counter()
        cert = certify(model, train, validation=validation, calibration=validation, methods=methods,
                       max_steps=args.n_steps, noise=noise)
        cert_s = time.perf_counter() - t0
        tubes = dict(cert.methods)
        exact = validation._replace(x=validation.x if validation.x_true is None else validation.x_true,
                                    x_true=None, noise={}, system=None)
        tubes["conformal-path (exact)"] = ConformalPathTube(level=args.level).fit(model, train, exact)
        table = evaluate_tubes(model, tubes, fresh, level=args.level)
        for r in table.rows:
            tube_rows.append({"sigma": sigma, "method": r.method, "guarantee": r.guarantee, "level": r.level,
                              "path_coverage": r.path_coverage, "step_coverage_min": r.coverage_min,
                              "median_ratio": r.tightness_median, "time_s": r.time_s, "certify_s": cert_s,
                              "error": r.error})
        print(f"sigma {sigma:g}: done ({time.perf_counter() - t_all:.0f} s)", flush=True)

    print("\n## Fitting (EDMD, test RMSE from clean x0 on fresh trajectories; ratio = option / LS)\n")
    print("| sigma | regression | fit s | spectral radius | test RMSE | ratio to LS |")
    print("|---|---|---|---|---|---|")
    for r in fit_rows:
        if "error" in r:
            print(f"| {r['sigma']:g} | {r['regression']} | - | - | refused: {r['error'][:90]} | - |")
            continue
        ls = next(f for f in fit_rows if f["sigma"] == r["sigma"] and f["regression"] == "lstsq")
        ratio = (r["rmse_from_clean_x0"] / ls["rmse_from_clean_x0"]
                 if r["rmse_from_clean_x0"] is not None and ls["rmse_from_clean_x0"] else math.inf)
        rmse = "diverged" if r["rmse_from_clean_x0"] is None else f"{r['rmse_from_clean_x0']:.4g}"
        print(f"| {r['sigma']:g} | {r['regression']} | {r['fit_s']:.2f} | {r['spectral_radius']:.6g} "
              f"| {rmse} | {ratio:.3g} |")
    print(f"\n## Tubes from a noisy x0, true-state coverage on {args.n_fresh} fresh trajectories "
          f"(level {args.level:g}; ratio = median ratio / that of conformal-path (exact))\n")
    print("| sigma | tube | guarantee | path coverage | min step coverage | median ratio | ratio to exact "
          "| eval s |")
    print("|---|---|---|---|---|---|---|---|")
    for r in tube_rows:
        if r["error"]:
            print(f"| {r['sigma']:g} | {r['method']} | failed: {r['error'][:80]} | | | | | |")
            continue
        base = next(t for t in tube_rows
                    if t["sigma"] == r["sigma"] and t["method"] == "conformal-path (exact)")
        rel = r["median_ratio"] / base["median_ratio"] if base["median_ratio"] else math.nan
        print(f"| {r['sigma']:g} | {r['method']} | {r['guarantee']} | {r['path_coverage']:.3f} "
              f"| {r['step_coverage_min']:.3f} | {r['median_ratio']:.3g} | {rel:.3g} | {r['time_s']:.1f} |")
    wall = time.perf_counter() - t_all
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"\nwall {wall:.1f} s, peak memory {peak:.0f} MiB, load average {load0[0]:.2f} at start, "
          f"{os.getloadavg()[0]:.2f} at end (2 cores shared)")
    if args.figure is not None:
        from koopman_uq.report.noise import plot_noise

        fig = plot_noise([r for r in tube_rows if not r["error"]])
        fig.savefig(args.figure, dpi=120)
        print(f"figure: {args.figure}")
    if args.json is not None:
        args.json.write_text(json.dumps({"fits": fit_rows, "tubes": tube_rows}, indent=1, default=float))


if __name__ == "__main__":
    main()
