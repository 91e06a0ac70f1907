"""Calibrated tube benchmark: path-wise split-conformal tubes on the models of a reproduction run.

For every model folder in ``--run/models`` (default: the paper run's seed-0 models), fits the tubes on
the reproduction's calibration trajectories (``heldout_trajectories(200, 700, seed=2024)``; training
pairs of ``split((0.7, 0.2, 0.1), seed=0)`` as the distance scale's reference), then evaluates on 200
FRESH trajectories (``--fresh-seed``, default 777) and on the evaluation's 50 (seed 12345):

- ``conformal-path``: the default (distance-weighted scale),
- ``conformal-path/constant``: the earlier tube (per-step scale only), for comparison,
- ``conformal-step``: per-step marginal tube (not simultaneous; for reference).

Prints a Markdown table (path coverage with its binomial standard error, per-step minimum coverage,
median and max tightness ratio, median radius at 0.2/0.5/1/7 s) and the wall time and peak memory.

    OPENBLAS_NUM_THREADS=1 OMP_NUM_THREADS=1 .venv/bin/python benchmarks/conformal.py \
        [--run runs/paper] [--models edmd-r2logr-seed0,...] [--cal-seed 2024] [--fresh-seed 777] \
        [--n-cal 200] [--n-fresh 200] [--level 0.95] [--json OUT.json]
"""

from __future__ import annotations

import argparse
import json
import math
import resource
import time
from pathlib import Path

import numpy as np

DEFAULT_MODELS = ("edmd-r2logr-seed0,edmd-rlogr-seed0,ae20-reconstruction-seed0,ae60-reconstruction-seed0,"
                  "ae100-reconstruction-seed0,ae20-koopman-seed0,ae60-koopman-seed0,ae100-koopman-seed0")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", type=Path, default=Path("runs/paper"))
    ap.add_argument("--models", default=DEFAULT_MODELS)
    ap.add_argument("--cal-seed", type=int, default=2024)
    ap.add_argument("--fresh-seed", type=int, default=777)
    ap.add_argument("--eval-seed", type=int, default=12345)
    ap.add_argument("--n-cal", type=int, default=200)
    ap.add_argument("--n-fresh", type=int, default=200)
    ap.add_argument("--n-eval", type=int, default=50)
    ap.add_argument("--n-steps", type=int, default=700)
    ap.add_argument("--level", type=float, default=0.95)
    ap.add_argument("--threads", type=int, default=1, help="torch threads (set BLAS threads in the env)")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()

    import torch

    torch.set_num_threads(args.threads)
    from koopman_uq.data import TrajectorySet
    from koopman_uq.evaluation import evaluate_tubes, heldout_trajectories
    from koopman_uq.models import load_model
    from koopman_uq.systems.vanderpol import VanDerPol
    from koopman_uq.tubes.conformal import ConformalPathTube, ConformalStepTube

    t_all = time.perf_counter()
    config = json.loads((args.run / "config.json").read_text())
    system = VanDerPol(input_sign=config["data"]["input_sign"])
    train = TrajectorySet.load(args.run / "data.npz").split((0.7, 0.2, 0.1), seed=0)[0]
    cal = heldout_trajectories(args.n_cal, args.n_steps, seed=args.cal_seed, system=system)
    sets = {f"fresh {args.n_fresh} (seed {args.fresh_seed})":
            heldout_trajectories(args.n_fresh, args.n_steps, seed=args.fresh_seed, system=system),
            f"evaluation {args.n_eval} (seed {args.eval_seed})":
            heldout_trajectories(args.n_eval, args.n_steps, seed=args.eval_seed, system=system)}
    head = ("| model | tube | trajectories | covered | path coverage (+-SE) | min step coverage "
            "| median ratio | max ratio | r(0.2 s) | r(0.5 s) | r(1 s) | r(7 s) | fit s |")
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    out = {}
    for name in args.models.split(","):
        model = load_model(args.run / "models" / name)
        tubes, fit_s = {}, {}
        candidates = (("conformal-path", ConformalPathTube(level=args.level)),
                      ("conformal-path/constant", ConformalPathTube(level=args.level, scale="constant")),
                      ("conformal-step", ConformalStepTube(level=args.level)))
        for label, tube in candidates:
            t0 = time.perf_counter()
            tubes[label] = tube.fit(model, train, cal)
            fit_s[label] = time.perf_counter() - t0
        for set_label, trajs in sets.items():
            table = evaluate_tubes(model, tubes, trajs, model_name=name, description=set_label)
            for r in table.rows:
                n = r.n_trajectories
                k = int(round(r.path_coverage * n))
                se = math.sqrt(args.level * (1 - args.level) / n)
                ra = " | ".join(f"{r.radius_at.get(t, float('nan')):.3g}" for t in ("0.2", "0.5", "1", "7"))
                lines.append(f"| {name} | {r.method} | {set_label} | {k}/{n} "
                             f"| {r.path_coverage:.3f} (+-{se:.3f}) | {r.coverage_min:.3f} "
                             f"| {r.tightness_median:.2f} | {r.tightness_max:.3g} | {ra} "
                             f"| {fit_s[r.method]:.2f} |")
                out[f"{name}/{r.method}/{set_label}"] = {
                    "covered": k, "n": n, "path_coverage": r.path_coverage, "coverage_min": r.coverage_min,
                    "tightness_median": r.tightness_median, "tightness_max": r.tightness_max,
                    "radius_at": r.radius_at, "fit_s": fit_s[r.method]}
        print(f"done {name} ({time.perf_counter() - t_all:.0f} s)", flush=True)
    wall = time.perf_counter() - t_all
    peak_mib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    print(f"\nLevel {args.level}; calibration: {args.n_cal} trajectories (seed {args.cal_seed}); the "
          f"binomial standard error of a path coverage at the level is sqrt(l(1-l)/n).\n")
    print("\n".join(lines))
    print(f"\nwall time {wall:.1f} s, peak memory {peak_mib:.0f} MiB (max RSS)")
    summary = {name: max(v["tightness_median"] for k, v in out.items()
                         if k.startswith(name + "/conformal-path/") and "constant" not in k)
               for name in args.models.split(",")}
    print("worst median ratio of conformal-path per model:",
          ", ".join(f"{k} {v:.2f}" for k, v in summary.items()))
    if args.json:
        args.json.write_text(json.dumps({"rows": out, "wall_s": wall, "peak_mib": peak_mib,
                                         "args": {k: str(v) for k, v in vars(args).items()}}, indent=1,
                                        default=lambda o: float(o) if isinstance(o, np.floating) else str(o)))


if __name__ == "__main__":
    main()
