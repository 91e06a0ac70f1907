"""The reach-kd margins' neighbour smoothing: the leaves touching each leaf and the q-quantile of their
needs, by the partition's tree (`KDPartition.touching`, then one sort for every leaf at once: the code
reach-kd runs, `koopman_uq.tubes.reach_kd._smoothed`) against the plain all-pairs way it replaced (an
``(L, L, n)`` overlap test and ``np.nanquantile`` over an ``(L, L)`` matrix per axis).

The partition: `kd_partition` of the states of a 4-state system's data as large as `certify` fits
reach-kd on (the data's pairs and the tube data's: about 1.3 million), with held-out states and the
root extended as `certify` extends it, so that it has as many leaves as a 4-state certificate (10 000
to 12 000). Prints, per way, the median wall time over the repeats and the peak memory it allocates
(tracemalloc), the ratio, and whether the two give the same margins to the bit.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/margin_smoothing.py [--pairs 1300000] [--repeats 5]

Measured 2026-12-21 (2 cores, load 0.9-1.0; 1.3 million training states, 15 661 leaves, 6 776 beyond
the training box; median of 5):

    way         median s   peak MB
    all pairs     33.099      2107
    tree           0.246        29
    ratio all pairs / tree: time 134x, memory 72x; the same margins to the bit: True

Through `certify` of a 4-state ball and beam (EDMD on 1000 x 200 pairs, its tube data; 11 652 leaves),
the code before against this, in turn, 3 runs each: wall 112 -> 76 s (median ratio 0.68), peak memory
2.64 -> 1.62 GB, the certificate's arrays the same.
"""

from __future__ import annotations

import argparse
import os
import time
import tracemalloc

import numpy as np

from koopman_uq.tubes.partition import kd_partition
from koopman_uq.tubes.reach_kd import _smoothed


def plain(part, need, seen, q):
    """The all-pairs smoothing (reach-kd before 2026-12-21)."""
    beyond = part.beyond_of
    near = np.all((part.lo[:, None] <= part.hi[None]) & (part.hi[:, None] >= part.lo[None]), axis=2)
    near &= seen[None] & (beyond[:, None] | ~beyond[None])
    out = need.copy()
    for i in range(need.shape[1]):
        around = np.nanquantile(np.where(near, need[None, :, i], np.nan), q, axis=1)
        out[:, i] = np.maximum(need[:, i], np.nan_to_num(around))
    return out


def measure(fn, *args, repeats):
    times, peak, out = [], 0, None
    for _ in range(repeats):
        tracemalloc.start()
        t0 = time.perf_counter()
        out = fn(*args)
        times.append(time.perf_counter() - t0)
        peak = max(peak, tracemalloc.get_traced_memory()[1])
        tracemalloc.stop()
    return float(np.median(times)), peak / 2**20, out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--pairs", type=int, default=1_300_000)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--quantile", type=float, default=0.5, help="reach-kd's smooth (default 0.5)")
    args = ap.parse_args()
    from koopman_uq.systems.datasets import random_dataset
    from koopman_uq.systems.registry import make_system

    system = make_system("cartpole")
    steps = 200
    data = random_dataset(system, seed=0, n_trajectories=max(1, args.pairs // steps), n_steps=steps, dt=0.01)
    held = random_dataset(system, seed=1, n_trajectories=max(1, args.pairs // (4 * steps)), n_steps=steps,
                          dt=0.01)
    x = data.x[:, :-1].reshape(-1, data.n_states)
    xh = held.x[:, :-1].reshape(-1, held.n_states) * 1.2  # some beyond the training box
    t0 = time.perf_counter()
    part = kd_partition(x, xh, min_train=100, min_held=20, refine_held=30, root_extension=1.0)
    print(f"{x.shape[0]} training states of the cart-pole, {xh.shape[0]} held out: {part.n_leaves} leaves "
          f"({int(part.beyond_of.sum())} beyond the training box), partition "
          f"{time.perf_counter() - t0:.1f} s; load {os.getloadavg()[0]:.2f}")
    rng = np.random.default_rng(0)
    need = rng.exponential(size=(part.n_leaves, data.n_states)) * (rng.random((part.n_leaves, 1)) < 0.7)
    seen = rng.random(part.n_leaves) < 0.8
    t_plain, m_plain, a = measure(plain, part, need, seen, args.quantile, repeats=args.repeats)
    t_tree, m_tree, b = measure(_smoothed, part, need, seen, args.quantile, repeats=args.repeats)
    print(f"{'way':10s} {'median s':>9s} {'peak MB':>9s}")
    print(f"{'all pairs':10s} {t_plain:9.3f} {m_plain:9.0f}")
    print(f"{'tree':10s} {t_tree:9.3f} {m_tree:9.0f}")
    print(f"ratio all pairs / tree: time {t_plain / t_tree:.0f}x, memory {m_plain / m_tree:.0f}x; "
          f"the same margins to the bit: {np.array_equal(a, b)}; load after {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
