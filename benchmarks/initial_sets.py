"""Initial-set benchmark: lifting bounds over a box and the sound tubes from it (paper's Van der Pol).

For half-widths B of the box around the paper's test x0 = [-0.1, -0.5] and for EDMD and an AE60
model: (1) the width ratio of every lifting bound (`bounds.lifting`) to the sampled hull of
``lift(x) - lift(x0)`` (10 000 states from the box, its corners included), with its time;
``bound-propagation`` (PyPI), where installed, on the same encoder for comparison. (2) per step of
every sound tube from the box (``radius(..., x0_set=box)``) the ratio of its radius to the sampled
max error ``max_i ||x_k^i - x_hat_k||`` over 10 000 true trajectories from the box under the paper's
square-wave input, the violations where the method's assumption check passes, and the time.

    .venv/bin/python benchmarks/initial_sets.py [--bounds 0.01,0.02,0.05,0.1,0.3] [--steps 100]
        [--samples 10000] [--checks 2000] [--ae-trajectories 300] [--model-dir DIR]

Models: EDMD (the paper's, 100 centres) on the train split; AE60 trained on ``--ae-trajectories`` of
the train split (L-BFGS, the library's defaults) unless ``--model-dir DIR/ae60`` exists. Tubes:
hull and paper-box on the train split; reach with its margins from 1000 fresh trajectories.
Times are medians of 3 runs; peak memory from ``resource.getrusage``.
"""

from __future__ import annotations

import argparse
import resource
import time
from pathlib import Path

import numpy as np

from koopman_uq.bounds.lifting import lifted_initial_set, lifting_methods
from koopman_uq.evaluation import heldout_trajectories
from koopman_uq.sets import Box
from koopman_uq.systems import VanDerPol, simulate
from koopman_uq.systems.datasets import PAPER_TEST_X0, paper_dataset, paper_test
from koopman_uq.tubes.base import SOUND, TUBE_METHODS, tube_method_class


def _median_time(fn, *args, repeats=3, **kwargs):
    from koopman_uq.tubes import reach

    times, out = [], None
    for _ in range(repeats):
        reach._CACHE.clear()  # the reach tube caches its reach sets: time the computation
        t0 = time.perf_counter()
        out = fn(*args, **kwargs)
        times.append(time.perf_counter() - t0)
    return out, float(np.median(times))


def _box_samples(x0, half, k, rng):
    X = x0 + half * rng.uniform(-1, 1, (k, x0.size))
    X[:4] = x0 + half * np.array([[1, 1], [1, -1], [-1, 1], [-1, -1]])
    return X


def _library_bounds(model, x0, half):
    """bound-propagation's IBP and CROWN on the autoencoder's encoder (float32 torch), or {}."""
    try:
        import bound_propagation as bp
        import torch
    except ImportError:
        return {}
    net = model.encoder_network()
    layers = []
    for W, b in zip(net.weights, net.biases, strict=True):
        lin = torch.nn.Linear(W.shape[1], W.shape[0])
        lin.weight.data = torch.tensor(W, dtype=torch.float32)
        lin.bias.data = torch.tensor(b, dtype=torch.float32)
        layers += [lin, torch.nn.Tanh()]
    bound_net = bp.BoundModelFactory().build(torch.nn.Sequential(*layers))
    z0 = model.lift(x0)
    region = bp.HyperRectangle(torch.tensor((x0 - half)[None], dtype=torch.float32),
                               torch.tensor((x0 + half)[None], dtype=torch.float32))
    out = {}
    for name, fn in (("bound-propagation ibp", lambda: bound_net.ibp(region)),
                     ("bound-propagation crown", lambda: bound_net.crown(region).concretize())):
        res, t = _median_time(fn)
        lo, hi = res.lower.detach().numpy()[0] - z0, res.upper.detach().numpy()[0] - z0
        out[name] = (lo, hi, t)
    return out


def bounds_table(models, x0, bounds, n_samples):
    print("\n## Lifting bounds: width of the box hull of E_0 / width of the sampled hull\n")
    print("| model | B | method | pieces | width ratio | contains samples | time (ms) |")
    print("|---|---|---|---|---|---|---|")
    for name, model in models.items():
        for B in bounds:
            half = np.full(2, B)
            rng = np.random.default_rng(0)
            E = model.lift(_box_samples(x0, half, n_samples, rng)) - model.lift(x0)
            hull = float(np.sum(E.max(0) - E.min(0)))
            rows = [("auto", "auto")] + [(m, s) for m in lifting_methods(model) for s in (1, 8)]
            for method, s in rows:
                E0, t = _median_time(lifted_initial_set, model, x0, Box(x0, half), method, s)
                ok = bool(np.all(E >= E0.lower - 1e-12) and np.all(E <= E0.upper + 1e-12))
                pieces = "auto" if s == "auto" else f"{s}x{s}"
                print(f"| {name} | {B:g} | {method} | {pieces} | {E0.width / hull:.3f} | {ok} | "
                      f"{t * 1e3:.2f} |")
            if hasattr(model, "encoder_network"):
                for label, (lo, hi, t) in _library_bounds(model, x0, half).items():
                    ok = bool(np.all(E >= lo - 1e-12) and np.all(E <= hi + 1e-12))
                    print(f"| {name} | {B:g} | {label} (float32) | 1x1 | {np.sum(hi - lo) / hull:.3f} | "
                          f"{ok} | {t * 1e3:.2f} |")


def tubes_table(models, tubes, x0, bounds, steps, n_samples, n_checks):
    test = paper_test(n_steps=steps)
    u = test.u[0]
    show = [k for k in (0, 1, 10, 25, 50, 100, 200, 700) if k <= steps]
    print("\n## Sound tubes from the box: radius / sampled max error at step k "
          f"({n_samples} truths; violations among the steps the check covers, on {n_checks} truths)\n")
    print("| model | B | method | " + " | ".join(f"k={k}" for k in show)
          + " | finite steps | check | violations / steps | radius time (s) |")
    print("|---|---|---|" + "---|" * len(show) + "---|---|---|---|")
    for name, model in models.items():
        roll = model.predict(x0, u)
        for B in bounds:
            half = np.full(2, B)
            rng = np.random.default_rng(1)
            X0 = _box_samples(x0, half, n_samples, rng)
            truth = simulate(VanDerPol(), X0, np.broadcast_to(u, (n_samples,) + u.shape).copy(), test.dt)
            err = np.linalg.norm(truth.x - roll.x[None], axis=2)
            emax = err.max(axis=0)
            for mname, tube in tubes[name].items():
                r, t = _median_time(tube.radius, model, x0, u, roll, x0_set=Box(x0, half))
                rad = r.radius
                ratio = rad / np.maximum(emax, 1e-300)
                finite = np.isfinite(rad)
                bad = checked = 0
                kind = "none (every step counted)"
                for i in range(min(n_checks, n_samples)):
                    ok = np.ones(steps + 1, dtype=bool)
                    if hasattr(tube, "check_assumption"):
                        chk = tube.check_assumption(model, truth.x[i], truth.u[i])
                        kind = "exact" if chk.exact else "necessary"
                        if chk.first_violation is not None:
                            ok[chk.first_violation + 1:] = False
                    ok &= finite
                    checked += int(ok.sum())
                    bad += int(np.sum(ok & (err[i] > rad * (1 + 1e-9) + 1e-12)))
                cells = " | ".join("inf" if not np.isfinite(ratio[k]) else f"{ratio[k]:.3g}" for k in show)
                print(f"| {name} | {B:g} | {mname} | {cells} | {int(finite.sum())}/{steps + 1} | {kind} | "
                      f"{bad} / {checked} | {t:.3f} |", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bounds", default="0.01,0.02,0.05,0.1,0.3")
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--samples", type=int, default=10_000)
    ap.add_argument("--checks", type=int, default=2000)
    ap.add_argument("--ae-trajectories", type=int, default=300)
    ap.add_argument("--model-dir", type=Path, default=None)
    args = ap.parse_args()
    bounds = [float(b) for b in args.bounds.split(",")]
    t_start = time.perf_counter()
    data = paper_dataset(seed=0)
    train, val, _ = data.split((0.7, 0.2, 0.1), seed=0)
    x0 = np.asarray(PAPER_TEST_X0, dtype=float)
    from koopman_uq.models.autoencoder import AutoencoderKoopman
    from koopman_uq.models.edmd import EDMD

    models = {"edmd": EDMD().fit(train)}
    t0 = time.perf_counter()
    if args.model_dir is not None and (args.model_dir / "ae60").is_dir():
        from koopman_uq.models import load_model

        models["ae60"] = load_model(args.model_dir / "ae60")
        ae_note = f"loaded from {args.model_dir / 'ae60'}"
    else:
        sub = train.subset(slice(0, args.ae_trajectories))
        models["ae60"] = AutoencoderKoopman(hidden=60).fit(sub, val.subset(slice(0, 100)))
        ae_note = f"trained on {args.ae_trajectories} train trajectories in {time.perf_counter() - t0:.0f} s"
    print(f"# Initial sets (load: {open('/proc/loadavg').read().split()[:3]}); AE60 {ae_note}")
    bounds_table(models, x0, bounds, args.samples)
    cal = heldout_trajectories(1000, max(args.steps, 200), seed=1)
    tubes = {}
    for name, model in models.items():
        tubes[name] = {}
        for mname in TUBE_METHODS:
            cls = tube_method_class(mname)
            if cls.guarantee != SOUND:
                continue
            kw = {"max_steps": args.steps} if mname in ("hull", "paper-box") else {}
            t1 = time.perf_counter()
            tubes[name][mname] = cls(**kw).fit(model, train, cal)
            print(f"fitted {mname} on {name} in {time.perf_counter() - t1:.1f} s", flush=True)
    tubes_table(models, tubes, x0, bounds, args.steps, args.samples, args.checks)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"\nwall time {time.perf_counter() - t_start:.0f} s, peak memory {peak:.0f} MB, "
          f"load {open('/proc/loadavg').read().split()[:3]}")


if __name__ == "__main__":
    main()
