"""Training benchmark: n1 = N = 60 on the full training split of the paper's data set, both modes.

Each mode runs in a fresh subprocess so that its peak memory (``ru_maxrss``, the process's resident-set
high-water mark, which includes torch's allocations) is its own; the baseline RSS after importing torch
and loading the data is reported beside it. Reports wall time of ``fit`` (network training + least
squares), iterations, why training stopped, the final (best) validation loss (the mode's own
validation metric: reconstruction MSE, or for koopman the full-length validation rollout MSE of the
returned model), and for both modes the same full-length (200-step) validation rollout MSE (normalised
units, steps 1..200, each rollout from the true x0) and the paper's test.

    .venv/bin/python benchmarks/autoencoder_train.py [--modes reconstruction,koopman] [--threads 2]
        [--out runs/bench/ae_train.json] [--koopman-options '{"max_iter": 20}']
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import platform
import resource
import time


def _rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: KiB


def _job(mode: str, hidden: int, seed: int, threads: int | None, options: dict, queue) -> None:
    if threads is not None:
        os.environ["OMP_NUM_THREADS"] = os.environ["OPENBLAS_NUM_THREADS"] = str(threads)
    import numpy as np
    import torch

    from koopman_uq.models.autoencoder import AutoencoderKoopman
    from koopman_uq.systems.datasets import paper_dataset

    data = paper_dataset(seed=0)
    train, val, _ = data.split((0.7, 0.2, 0.1), seed=0)
    base = _rss_mib()
    model = AutoencoderKoopman(hidden=hidden, training=mode, random_state=seed, n_threads=threads, **options)
    t0, c0 = time.perf_counter(), time.process_time()
    model.fit(train, val)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    info = model.fit_info_
    res = {
        "mode": mode, "hidden": hidden, "lifted": model.n_lifted_, "seed": seed,
        "n_train_states": int(train.n_trajectories * (train.n_steps + 1)), "n_train_pairs": train.n_pairs,
        "wall_s": wall, "cpu_s": cpu, "load_average": os.getloadavg(),
        "time_train_s": info["time_train_s"], "time_lstsq_s": info["lstsq"]["time_s"],
        "iterations": info["iterations"], "function_evaluations": info["function_evaluations"],
        "stopped": info["stopped"], "best_validation_loss": info["best_validation_loss"],
        "spectral_radius": info["spectral_radius"], "condition": info["lstsq"]["condition"],
        "rank": info["lstsq"]["rank"], "peak_rss_mib": _rss_mib(), "baseline_rss_mib": base,
        "torch_threads": info["torch_threads"], "dtype": info["dtype"], "torch": torch.__version__,
        "options": options,
    }
    scale = (model.x_max_ - model.x_min_) / 2
    roll_v = model.predict(val.x[:, 0], val.u)
    res["val_rollout_mse"] = float(np.mean(((roll_v.x[:, 1:] - val.x[:, 1:]) / scale) ** 2))
    from koopman_uq.metrics import prediction_errors
    from koopman_uq.systems.datasets import paper_test

    test = paper_test(signal="korda", n_steps=700)
    roll = model.predict(test.x[0, 0], test.u[0])
    res["paper_test"] = {f"{k // 100}s": prediction_errors(test.x[0, :k + 1], roll.x[:k + 1])
                         for k in (300, 700)}
    if "pretraining" in info:
        res["pretraining"] = {k: info["pretraining"][k] for k in ("iterations", "stopped", "time_s",
                                                                   "best_validation_loss")}
        res["joint"] = {k: info["joint"].get(k) for k in ("epochs", "best_iteration", "time_s", "stopped",
                                                          "initial_validation_loss", "horizons",
                                                          "spectral_radius_best")}
        res["koopman_vs_lstsq"] = info["koopman_vs_lstsq"]
    queue.put(res)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--modes", default="reconstruction,koopman")
    ap.add_argument("--hidden", type=int, default=60)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--out", default="runs/bench/ae_train.json")
    ap.add_argument("--koopman-options", default="{}", help="JSON: further keywords for training='koopman'")
    args = ap.parse_args()
    koopman_options = json.loads(args.koopman_options)
    ctx = mp.get_context("spawn")
    results = []
    for mode in args.modes.split(","):
        queue = ctx.Queue()
        proc = ctx.Process(target=_job, args=(mode, args.hidden, args.seed, args.threads,
                                                koopman_options if mode == "koopman" else {}, queue))
        proc.start()
        res = queue.get()
        proc.join()
        results.append(res)
        print(json.dumps({k: v for k, v in res.items() if k != "koopman_vs_lstsq"}), flush=True)
    meta = {"machine": platform.processor() or platform.machine(), "cpus": os.cpu_count(),
            "load_average_at_end": os.getloadavg(), "results": results}
    from koopman_uq.io import write_json

    write_json(args.out, meta)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
