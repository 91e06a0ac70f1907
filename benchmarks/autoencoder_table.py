"""Seed table: the autoencoder Koopman models on the paper's test (SPEC §1), beside the paper's rows.

For hidden sizes n1 = N in {20, 60, 100}, both training modes and several initialisation seeds, fit on
the 70 % training split of the paper's data set (split seed 0, early stopping on the 20 % validation
split) and report per-state ME / MSE of the multi-step prediction from x0 = [-0.1, -0.5] under the
Korda-Mezic square wave, over 3 s and 7 s, with mean, standard deviation, min and max over seeds; also
the spectral radius of Phi, the condition number of the least-squares data matrix and the fit time.
EDMD (r^2 log r and r log r, the same seeds for the RBF centres) is run beside for reference.

    .venv/bin/python benchmarks/autoencoder_table.py --out runs/bench/ae_table [--seeds 0,1,2]

Writes ``results.json`` (every run, appended as it finishes) and ``table.md`` into ``--out``.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from koopman_uq.io import write_json, write_text
from koopman_uq.metrics import prediction_errors
from koopman_uq.models.autoencoder import AutoencoderKoopman
from koopman_uq.systems.datasets import paper_dataset, paper_test

PAPER = {  # Table I of the paper: (ME x1, MSE x1, ME x2, MSE x2), horizon not stated (7 s assumed)
    "EDMD": (0.350, 0.013, 0.497, 0.028),
    "AE20": (0.753, 0.108, 0.698, 0.081),
    "AE60": (0.203, 0.009, 0.460, 0.026),
    "AE100": (0.255, 0.010, 0.465, 0.025),
}
HORIZONS = {"3s": 300, "7s": 700}


def run_one(name: str, model, train, val, test) -> dict:
    t0 = time.perf_counter()
    model.fit(train, val)
    fit_s = time.perf_counter() - t0
    roll = model.predict(test.x[0, 0], test.u[0])
    out = {"name": name, "fit_s": fit_s, "spectral_radius": model.spectral_radius,
           "condition": model.fit_info_.get("lstsq", {}).get("condition",
                                                            model.fit_info_.get("condition"))}
    for key, k in HORIZONS.items():
        out[key] = prediction_errors(test.x[0, :k + 1], roll.x[:k + 1])
    info = model.fit_info_
    for field in ("iterations", "stopped", "best_validation_loss"):
        if field in info:
            out[field] = info[field]
    if "koopman_vs_lstsq" in info:
        out["koopman_vs_lstsq"] = info["koopman_vs_lstsq"]
        # the jointly trained (Phi, Gamma) on the same test, for the record
        A, B = model.A_, model.B_
        model.A_, model.B_ = model.Phi_trained_, model.Gamma_trained_
        roll_t = model.predict(test.x[0, 0], test.u[0])
        model.A_, model.B_ = A, B
        out["trained_matrices"] = {key: prediction_errors(test.x[0, :k + 1], roll_t.x[:k + 1])
                                   for key, k in HORIZONS.items()}
    return out


def summarise(runs: list[dict], horizon: str) -> list[str]:
    groups: dict[str, list[dict]] = {}
    for r in runs:
        groups.setdefault(r["group"], []).append(r)
    lines = [f"### Horizon {horizon} ({HORIZONS[horizon] // 100} s), mean ± std over seeds [min, max]", "",
             "| model | seeds | ME x1 | MSE x1 | ME x2 | MSE x2 | rho(Phi) | fit s "
             "| paper (ME1/MSE1/ME2/MSE2) |",
             "|---|---|---|---|---|---|---|---|---|"]
    for group, rs in groups.items():
        me = np.array([r[horizon]["ME"] for r in rs])
        mse = np.array([r[horizon]["MSE"] for r in rs])
        cells = []
        for arr, i in ((me, 0), (mse, 0), (me, 1), (mse, 1)):
            v = arr[:, i]
            cells.append(f"{v.mean():.3f} ± {v.std():.3f} [{v.min():.3f}, {v.max():.3f}]")
        rho = np.array([r["spectral_radius"] for r in rs])
        fit = np.array([r["fit_s"] for r in rs])
        key = group.split()[0]
        paper = "/".join(f"{v:.3f}" for v in PAPER[key]) if key in PAPER and horizon == "7s" else ""
        lines.append(f"| {group} | {len(rs)} | " + " | ".join(cells)
                     + f" | {rho.min():.5f}-{rho.max():.5f} | {fit.mean():.0f} | {paper} |")
    return lines + [""]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="runs/bench/ae_table")
    ap.add_argument("--sizes", default="20,60,100")
    ap.add_argument("--modes", default="reconstruction,koopman")
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--no-edmd", action="store_true")
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--subsample", type=int, default=None,
                    help="train the networks on this many of the 700 training trajectories (seeded); the "
                         "least-squares fit of [Phi Gamma] still uses all of them. Default: all")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    data = paper_dataset(seed=0)
    train, val, _ = data.split((0.7, 0.2, 0.1), seed=0)
    test = paper_test(signal="korda", n_steps=700)
    seeds = [int(s) for s in args.seeds.split(",")]
    runs: list[dict] = []
    jobs = []
    if not args.no_edmd:
        from koopman_uq.models.edmd import EDMD

        for kernel in ("r2logr", "rlogr"):
            for s in seeds:
                jobs.append((f"EDMD {kernel}", s,
                             lambda s=s, kernel=kernel: EDMD(kernel=kernel, random_state=s)))
    for mode in args.modes.split(","):
        for n1 in (int(v) for v in args.sizes.split(",")):
            for s in seeds:
                jobs.append((f"AE{n1} {mode}", s, lambda s=s, n1=n1, mode=mode: AutoencoderKoopman(
                    hidden=n1, training=mode, random_state=s, n_threads=args.threads,
                    subsample=args.subsample)))
    for group, seed, make in jobs:
        r = run_one(group, make(), train, val, test)
        r.update({"group": group, "seed": seed})
        runs.append(r)
        print(f"{group} seed {seed}: 7s ME {np.round(r['7s']['ME'], 3)} MSE {np.round(r['7s']['MSE'], 4)} "
              f"rho {r['spectral_radius']:.5f} fit {r['fit_s']:.1f}s", flush=True)
        write_json(out / "results.json", {"split": {"fractions": [0.7, 0.2, 0.1], "seed": 0},
                                          "subsample": args.subsample, "threads": args.threads,
                                          "test": "paper_test(signal='korda')", "runs": runs})
    lines = ["# Autoencoder Koopman models on the paper's test", ""]
    for h in HORIZONS:
        lines += summarise(runs, h)
    write_text(out / "table.md", "\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
