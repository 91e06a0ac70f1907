"""A prediction-trained autoencoder fit alone and beside one busy process, with 1 and 2 torch threads.

Issue 13: on 2 cores beside one busy process, the n1 = 100 koopman fit took 1006 s instead of 139 s
with torch's default of 2 threads. The fix chooses the threads by the work's size (`engine.threads_for`:
one for the paper's widths). This prints, per thread count, the wall time alone and beside
``python -c 'while 1: pass'`` (medians of ``--repeats``), their ratio, the CPU time and peak memory.

    python benchmarks/contention.py --hidden 60 --epochs 2 --pretrain 20 --repeats 1
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import subprocess
import sys
import time


def fit_once(hidden: int, epochs: int, pretrain: int, threads: int) -> tuple[float, float]:
    from koopman_uq.models.autoencoder import AutoencoderKoopman
    from koopman_uq.systems.datasets import paper_dataset

    train, val, _ = paper_dataset().split((0.7, 0.2, 0.1), seed=0)
    model = AutoencoderKoopman(hidden=hidden, training="koopman", max_iter=epochs, pretrain_iter=pretrain,
                               n_threads=threads)
    t0, c0 = time.perf_counter(), time.process_time()
    model.fit(train, val)
    return time.perf_counter() - t0, time.process_time() - c0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--hidden", type=int, default=60)
    ap.add_argument("--epochs", type=int, default=2)
    ap.add_argument("--pretrain", type=int, default=20)
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    args = ap.parse_args()
    print(f"n1 = N = {args.hidden}, {args.pretrain} L-BFGS + {args.epochs} Adam epochs, paper data; "
          f"load at start {os.getloadavg()}; cores {len(os.sched_getaffinity(0))}")
    print("| threads | alone wall s | beside a busy process wall s | ratio | CPU s alone / beside |")
    print("|---|---|---|---|---|")
    for threads in args.threads:
        alone, busy, cpu_a, cpu_b = [], [], [], []
        for _ in range(args.repeats):
            w, c = fit_once(args.hidden, args.epochs, args.pretrain, threads)
            alone.append(w)
            cpu_a.append(c)
            hog = subprocess.Popen([sys.executable, "-c", "while 1: pass"])
            try:
                time.sleep(0.5)
                w, c = fit_once(args.hidden, args.epochs, args.pretrain, threads)
            finally:
                hog.terminate()
                hog.wait(timeout=10)
            busy.append(w)
            cpu_b.append(c)
        a, b = statistics.median(alone), statistics.median(busy)
        print(f"| {threads} | {a:.1f} | {b:.1f} | {b / a:.2f} | {statistics.median(cpu_a):.1f} / "
              f"{statistics.median(cpu_b):.1f} |")
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"peak RSS {peak:.0f} MiB; load at end {os.getloadavg()}")


if __name__ == "__main__":
    main()
