"""The paper's uncertainty sets on the paper's Van der Pol models (SPEC §2, issue 4).

For EDMD (r^2 log r and r log r) and the reconstruction autoencoders n1 = 20/60/100 (N = n1), trained
on the train split of ``paper_dataset(seed=0).split((0.7, 0.2, 0.1), seed=0)``, certifies the model
(``certify``: W and r_max on the train split, checked on validation) and reports: the spectral radius
of Phi, w_max, whether R(alpha, s) exists (s, alpha, or the best alpha), the certified L, r_max, the
radius of D ("paper-box": r_max + L max_{e in R_k} ||e||_2) along the 700-step test trajectory at
0.2, 0.5, 1, 2.1 and 7 s, the actual error there, and the coverage. Prints Markdown tables.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/paper_sets.py [--models edmd,ae20] [--json OUT]
        [--methods paper-box,paper-mrpi]
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from koopman_uq.certify.certificate import certify
from koopman_uq.certify.coverage import check_coverage
from koopman_uq.systems.datasets import paper_dataset, paper_test

STEPS = (20, 50, 100, 210, 700)


def build(name, train, val):
    if name.startswith("edmd"):
        from koopman_uq.models.edmd import EDMD

        kernel = "rlogr" if name.endswith("rlogr") else "r2logr"
        return EDMD(n_centers=100, kernel=kernel, random_state=0).fit(train)
    from koopman_uq.models.autoencoder import AutoencoderKoopman

    return AutoencoderKoopman(hidden=int(name[2:]), training="reconstruction", random_state=0).fit(
        train, validation=val)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--models", default="edmd,edmd-rlogr,ae20,ae60,ae100")
    ap.add_argument("--methods", default="paper-box,paper-mrpi")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    data = paper_dataset(seed=0)
    train, val, _ = data.split((0.7, 0.2, 0.1), seed=0)
    traj = paper_test(signal="korda", n_steps=700)
    x0, u = traj.x[0, 0], traj.u[0]
    rows = {}
    for name in args.models.split(","):
        t0 = time.perf_counter()
        model = build(name, train, val)
        t_fit = time.perf_counter() - t0
        cert = certify(model, train, validation=val, methods=args.methods.split(","), max_steps=700)
        roll = model.predict(x0, u)
        err = np.linalg.norm(traj.x[0] - roll.x, axis=1)
        inv = cert.invariant
        row = {"fit_s": t_fit, "certify_s": cert.timings["total_s"], "spectral_radius": cert.spectral_radius,
               "w_max": cert.residual.w_max, "w_outside_validation": cert.residual.check.fraction_outside,
               "r_max": cert.r_max, "r_max_validation": cert.r_max_validation,
               "L": None if cert.lipschitz is None else cert.lipschitz["value"],
               "invariant": {"exists": inv.exists, "status": inv.status, "s": inv.s, "alpha": inv.alpha,
                             "best_alpha": inv.best_alpha, "best_s": inv.best_s},
               "error": {k: float(err[k]) for k in STEPS}, "methods": {}, "method_errors": cert.method_errors}
        for m, tr in cert.radii(model, x0, u, roll).items():
            cov = check_coverage(traj.x[0], roll.x, tr.radius)
            above = np.flatnonzero(tr.radius > 1.0)
            row["methods"][m] = {"guarantee": tr.guarantee, "radius": {k: float(tr.radius[k]) for k in STEPS},
                                 "first_above_1_s": float(above[0] * traj.dt) if above.size else None,
                                 "coverage": cov.coverage, "median_ratio": cov.median_ratio}
        rows[name] = row
        print(f"{name}: fit {t_fit:.1f} s, certify {row['certify_s']:.1f} s", flush=True)
    print("\n| model | rho(Phi) | w_max | W: val. outside | r_max | L | R(alpha, s) |")
    print("|---|---|---|---|---|---|---|")
    for name, r in rows.items():
        inv = r["invariant"]
        rs = (f"s={inv['s']}, alpha={inv['alpha']:.3g}" if inv["exists"]
              else f"none ({inv['status']}; best alpha {inv['best_alpha']:.3g})")
        L = "failed" if r["L"] is None else f"{r['L']:.4g}"
        print(f"| {name} | {r['spectral_radius']:.7f} | {r['w_max']:.3g} | {r['w_outside_validation']:.2e} "
              f"| {r['r_max']:.3g} | {L} | {rs} |")
    print("\n| model | method | " + " | ".join(f"{k / 100:g} s" for k in STEPS)
          + " | first > 1 | coverage | actual error at 2.1 s / 7 s |")
    print("|---|---|" + "---|" * len(STEPS) + "---|---|---|")
    for name, r in rows.items():
        for m, mr in r["methods"].items():
            first = "never" if mr["first_above_1_s"] is None else f"{mr['first_above_1_s']:.2f} s"
            print(f"| {name} | {m} | " + " | ".join(f"{mr['radius'][k]:.3g}" for k in STEPS)
                  + f" | {first} | {mr['coverage']:.3f} | {r['error'][210]:.3g} / {r['error'][700]:.3g} |")
    if args.json:
        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump(rows, fh, indent=1)


if __name__ == "__main__":
    main()
