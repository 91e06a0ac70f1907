"""Seed table: the autoencoder Koopman models on the paper's test (SPEC §1), beside the paper's rows.

For hidden sizes n1 = N in {20, 60, 100}, both training modes and several initialisation seeds, fit on
the 70 % training split of the paper's data set (split seed 0, early stopping on the 20 % validation
split) and report per-state ME / MSE of the multi-step prediction from x0 = [-0.1, -0.5] under the
Korda-Mezic square wave, over 3 s and 7 s, with mean, standard deviation, min and max over seeds; also
the error of full-length (200-step) rollouts of the 200 validation trajectories (mean squared error in
units of the training data's min-max half-range, every state and step, each rollout from its true
x0: the long-horizon figure that does not hinge on one test trajectory), the spectral radius of Phi,
the fit time and the peak memory. EDMD (r^2 log r and r log r, the same seeds for the RBF centres) is
run beside for reference.

Every fit runs in a fresh (spawned) process, so its peak resident memory (``ru_maxrss``, torch's
allocations included) is its own; ``baseline`` is the process's RSS after importing and loading the data.

    .venv/bin/python benchmarks/autoencoder_table.py --out runs/bench/ae_table [--seeds 0,1,2]
        [--threads 1] [--workers 1] [--koopman-options '{"max_iter": 20}']

Writes ``results.json`` (every run, rewritten as each finishes) and ``table.md`` into ``--out``.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import resource
import time
from pathlib import Path

import numpy as np

PAPER = {  # Table I of the paper: (ME x1, MSE x1, ME x2, MSE x2), horizon not stated (7 s assumed)
    "EDMD": (0.350, 0.013, 0.497, 0.028),
    "AE20": (0.753, 0.108, 0.698, 0.081),
    "AE60": (0.203, 0.009, 0.460, 0.026),
    "AE100": (0.255, 0.010, 0.465, 0.025),
}
HORIZONS = {"3s": 300, "7s": 700}


def _rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: KiB


def run_one(job: dict) -> dict:
    """Fit one model (in this fresh process) and evaluate it; ``job``: group, seed, kind, options."""
    threads = job["threads"]
    if threads is not None:
        os.environ["OMP_NUM_THREADS"] = os.environ["OPENBLAS_NUM_THREADS"] = str(threads)
    import torch

    from koopman_uq.metrics import prediction_errors
    from koopman_uq.systems.datasets import paper_dataset, paper_test

    if threads is not None:
        torch.set_num_threads(threads)
    data = paper_dataset(seed=0)
    train, val, _ = data.split((0.7, 0.2, 0.1), seed=0)
    test = paper_test(signal="korda", n_steps=700)
    if job["kind"] == "edmd":
        from koopman_uq.models.edmd import EDMD

        model = EDMD(random_state=job["seed"], **job["options"])
    else:
        from koopman_uq.models.autoencoder import AutoencoderKoopman

        model = AutoencoderKoopman(random_state=job["seed"], n_threads=threads, **job["options"])
    base = _rss_mib()
    load0 = os.getloadavg()[0]
    t0, c0 = time.perf_counter(), time.process_time()
    model.fit(train, val)
    fit_s, cpu_s = time.perf_counter() - t0, time.process_time() - c0
    peak = _rss_mib()
    roll = model.predict(test.x[0, 0], test.u[0])
    scale = (train.states.max(axis=0) - train.states.min(axis=0)) / 2
    val_roll = model.predict(val.x[:, 0], val.u)
    with np.errstate(over="ignore", invalid="ignore"):
        val_mse = float(np.mean(((val_roll.x[:, 1:] - val.x[:, 1:]) / scale) ** 2))
    info = model.fit_info_
    out = {"group": job["group"], "seed": job["seed"], "options": job["options"], "fit_s": fit_s,
           "cpu_s": cpu_s, "load_average_1min": [load0, os.getloadavg()[0]], "peak_rss_mib": peak,
           "baseline_rss_mib": base, "spectral_radius": model.spectral_radius,
           "condition": info.get("lstsq", {}).get("condition", info.get("condition")),
           "val_rollout_mse": val_mse, "torch_threads": torch.get_num_threads()}
    for key, k in HORIZONS.items():
        out[key] = prediction_errors(test.x[0, :k + 1], roll.x[:k + 1])
    for field in ("iterations", "stopped", "best_validation_loss", "stable"):
        if field in info:
            out[field] = info[field]
    if "joint" in info:
        out["joint"] = {k: info["joint"].get(k) for k in (
            "epochs", "best_iteration", "initial_validation_loss", "best_validation_loss", "stopped",
            "spectral_radius_init", "spectral_radius_best", "time_s", "horizons", "validation_horizon")}
        out["pretraining"] = {k: info["pretraining"][k] for k in ("iterations", "stopped", "time_s")}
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
             "| model | seeds | ME x1 | MSE x1 | ME x2 | MSE x2 | val 200-step MSE | rho(Phi) | fit s "
             "| peak MiB | paper (ME1/MSE1/ME2/MSE2) |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for group, rs in groups.items():
        me = np.array([r[horizon]["ME"] for r in rs])
        mse = np.array([r[horizon]["MSE"] for r in rs])
        cells = []
        for arr, i in ((me, 0), (mse, 0), (me, 1), (mse, 1)):
            v = arr[:, i]
            cells.append(f"{v.mean():.3f} ± {v.std():.3f} [{v.min():.3f}, {v.max():.3f}]")
        vm = np.array([r["val_rollout_mse"] for r in rs])
        cells.append(f"{vm.mean():.2e} ± {vm.std():.1e}")
        rho = np.array([r["spectral_radius"] for r in rs])
        fit = np.array([r["fit_s"] for r in rs])
        peak = max(r["peak_rss_mib"] for r in rs)
        key = group.split()[0]
        paper = "/".join(f"{v:.3f}" for v in PAPER[key]) if key in PAPER and horizon == "7s" else ""
        lines.append(f"| {group} | {len(rs)} | " + " | ".join(cells)
                     + f" | {rho.min():.5f}-{rho.max():.5f} | {fit.mean():.0f} | {peak:.0f} | {paper} |")
    return lines + [""]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="runs/bench/ae_table")
    ap.add_argument("--sizes", default="20,60,100")
    ap.add_argument("--modes", default="reconstruction,koopman")
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--no-edmd", action="store_true")
    ap.add_argument("--threads", type=int, default=None, help="BLAS/torch threads per fit (default: as is)")
    ap.add_argument("--workers", type=int, default=1,
                    help="fits run at the same time (each in its own process); >1 slows each fit")
    ap.add_argument("--subsample", type=int, default=None,
                    help="train the networks on this many of the 700 training trajectories (seeded); the "
                         "least-squares fit of [Phi Gamma] still uses all of them. Default: all")
    ap.add_argument("--koopman-options", default="{}", help="JSON: further AutoencoderKoopman keywords for "
                    "training='koopman'")
    ap.add_argument("--reconstruction-options", default="{}", help="JSON: the same for 'reconstruction'")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    seeds = [int(s) for s in args.seeds.split(",")]
    extra = {"koopman": json.loads(args.koopman_options),
             "reconstruction": json.loads(args.reconstruction_options)}
    jobs = []
    if not args.no_edmd:
        for kernel in ("r2logr", "rlogr"):
            jobs += [{"group": f"EDMD {kernel}", "seed": s, "kind": "edmd", "options": {"kernel": kernel}}
                     for s in seeds]
    for mode in args.modes.split(","):
        for n1 in (int(v) for v in args.sizes.split(",")):
            opts = {"hidden": n1, "training": mode, "subsample": args.subsample, **extra[mode]}
            jobs += [{"group": f"AE{n1} {mode}", "seed": s, "kind": "autoencoder", "options": opts}
                     for s in seeds]
    for job in jobs:
        job["threads"] = args.threads
    from koopman_uq.io import write_json, write_text

    runs: list[dict] = []
    t0 = time.perf_counter()
    # a fresh process per fit (maxtasksperchild=1): each peak memory is the fit's own
    with mp.get_context("spawn").Pool(args.workers, maxtasksperchild=1) as pool:
        for r in pool.imap(run_one, jobs):
            runs.append(r)
            print(f"{r['group']} seed {r['seed']}: 7s ME {np.round(r['7s']['ME'], 3)} "
                  f"MSE {np.round(r['7s']['MSE'], 4)} val {r['val_rollout_mse']:.2e} "
                  f"rho {r['spectral_radius']:.5f} fit {r['fit_s']:.1f}s peak {r['peak_rss_mib']:.0f} MiB",
                  flush=True)
            write_json(out / "results.json", {
                "split": {"fractions": [0.7, 0.2, 0.1], "seed": 0}, "subsample": args.subsample,
                "threads": args.threads, "workers": args.workers, "options": extra,
                "test": "paper_test(signal='korda')", "cpus": os.cpu_count(),
                "elapsed_s": time.perf_counter() - t0, "runs": runs})
    lines = ["# Autoencoder Koopman models on the paper's test", "",
             f"threads per fit: {args.threads}, fits at a time: {args.workers}, options: {extra}", ""]
    for h in HORIZONS:
        lines += summarise(runs, h)
    write_text(out / "table.md", "\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
