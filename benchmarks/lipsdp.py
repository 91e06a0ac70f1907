"""LipSDP-Neuron timings and certified values for LMI dimensions 40 to 400 (one hidden tanh layer).

Random decoders ``z (N) -> tanh(n1) -> 2`` with N = n1 (LMI dim = 2 n1) and weights of the scale a
trained autoencoder decoder has (first layer ~1.5/sqrt(N), output layer ~3/sqrt(n1) after the
de-normalisation), plus any saved models passed with --model. For each solver: wall time of
`lipschitz_certificate` (solve + certification + lower bound), the certified L, the solver's own
optimum, the sampled lower bound, the trivial bound, and status.

    .venv/bin/python benchmarks/lipsdp.py [--dims 40,80,120,200,300,400] [--solvers barrier,scs,clarabel]
        [--clarabel-max-dim 120] [--model MODEL_DIR ...]
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import numpy as np

from koopman_uq.bounds.lipschitz import lipschitz_certificate
from koopman_uq.models.base import DecoderNetwork


def random_decoder(n1: int, seed: int = 0, n_out: int = 2) -> DecoderNetwork:
    rng = np.random.default_rng(seed)
    W0 = rng.normal(size=(n1, n1)) * 1.5 / np.sqrt(n1)
    W1 = rng.normal(size=(n_out, n1)) * 3.0 / np.sqrt(n1)
    return DecoderNetwork((W0, W1), (0.5 * rng.normal(size=n1), rng.normal(size=n_out)))


def run(name: str, dec: DecoderNetwork, solvers, clarabel_max_dim: int) -> list[str]:
    dim = dec.weights[0].shape[1] + sum(w.shape[0] for w in dec.weights[:-1])
    rows = []
    for solver in solvers:
        if solver == "clarabel" and dim > clarabel_max_dim:
            rows.append(f"| {name} | {dim} | clarabel | skipped (dim > {clarabel_max_dim}) | | | | | |")
            continue
        t0 = time.perf_counter()
        try:
            c = lipschitz_certificate(dec, solver=solver)
        except Exception as exc:  # report, keep benchmarking
            rows.append(f"| {name} | {dim} | {solver} | failed: {exc} | | | | | |")
            continue
        wall = time.perf_counter() - t0
        rows.append(f"| {name} | {dim} | {solver} | {wall:.2f} | {c.info.get('solve_s', float('nan')):.2f} | "
                    f"{c.value:.8f} | {c.sdp_value:.8f} | {c.lower:.6f} | {c.trivial:.4f} | "
                    f"{c.status}/{c.solver_status} |")
        print(rows[-1], flush=True)
    return rows


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--dims", default="40,80,120,200,300,400")
    p.add_argument("--solvers", default="barrier,scs,clarabel")
    p.add_argument("--clarabel-max-dim", type=int, default=120)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--model", action="append", default=[], help="a saved model folder (repeatable)")
    a = p.parse_args()
    solvers = a.solvers.split(",")
    print(f"# LipSDP benchmark: {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, "
          f"numpy {np.__version__}; times in s (wall = solve + certify + lower bound)")
    print("| decoder | LMI dim | solver | wall s | solve s | certified L | solver's L | lower | trivial "
          "| status |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for model_dir in a.model:
        from koopman_uq.models import load_model

        run(os.path.basename(os.path.normpath(model_dir)), load_model(model_dir).decoder_network(), solvers,
            a.clarabel_max_dim)
    for dim in (int(d) for d in a.dims.split(",")):
        run(f"random n1={dim // 2}", random_decoder(dim // 2, a.seed), solvers, a.clarabel_max_dim)


if __name__ == "__main__":
    main()
