"""Closed-loop Koopman MPC: plain vs tube-tightened constraints, and the QP solvers.

    python benchmarks/control.py --model runs/edmd [--model runs/ae] [--episodes 200] [--seconds 12]
        [--noise 0,0.005,0.01] [--horizons 30,100] [--tubes conformal-path,conformal-step,hull]
        [--calibrate-episodes 50] [--solvers] [--json out.json]

Setup (issue 12, Korda & Mezic's Van der Pol): dt 0.01 s, u in [-1, 1], x1 tracks a +-0.5 square
reference of period 6 s, constraint x2 >= -0.4, Q = 1 on x1, R = 0.01, soft constraints, process
noise uniform in +-W on x2 each step, initial states uniform in [-0.1, 0.1]^2, the same seeded
episodes for every controller. Each model folder must hold a certificate with the tubes asked for.

Part 1 (``--solvers``): the QPs of one closed-loop episode per horizon solved by DAQP (warm-started
workspace, as the controller runs it; and cold, one call per QP) and OSQP (warm-started by
``update``; eps 1e-6), hard and soft constraints: median and p99 solve time and the largest
difference to DAQP's solution. Part 2: every controller x noise x horizon: violating episodes with
Clopper-Pearson 95% intervals, violating steps, worst violation, tracking RMSE and its ratio to the
plain controller, solve times, infeasible and fallback steps. Prints Markdown tables, the wall time,
the peak memory (getrusage) and the load average.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import time

import numpy as np

from koopman_uq.certify.certificate import load_certificate
from koopman_uq.control.mpc import KoopmanMPC
from koopman_uq.control.run import ControlSetup, run_control
from koopman_uq.models import load_model
from koopman_uq.systems import VanDerPol


def setup_for(horizon, noise, tube, episodes, seconds, calibrate=0, soft=True, seed=0):
    return ControlSetup(track=("x1",), reference="square:0.5,6", constraints=("x2>=-0.4",), horizon=horizon,
                        tube=tube, level=0.95, calibrate_episodes=calibrate, episodes=episodes,
                        seconds=seconds, process_noise=(noise,), noise_states=("x2",), soft=soft, seed=seed)


def solver_comparison(model, horizons, seconds):
    import daqp
    import osqp
    import scipy.sparse as sp

    rows = []
    for H in horizons:
        run = run_control(model, None, VanDerPol(), setup_for(H, 0.005, None, 1, seconds))
        ep = run.controllers["plain"].episodes[0]
        ref = np.vstack([ep.reference, np.repeat(ep.reference[-1:], H, axis=0)])
        for soft in (False, True):
            mpc = KoopmanMPC(horizon=H, constraints=run.constraints, soft=soft).fit(model)
            # margins of 0.1 on the hard problems make some of them infeasible (as with a tube)
            margins = np.full((H, 1), 0.0 if soft else 0.1)
            qps = [mpc.condensed_qp(ep.y[k], ref[k + 1:k + 1 + H], margins) for k in range(ep.u.shape[0])]
            sess = mpc.session()
            t_warm, sol_warm, flags = [], [], []
            for k in range(len(qps)):
                s = sess.step(ep.y[k], ref[k + 1:k + 1 + H], margins)
                t_warm.append(s.solve_time)
                sol_warm.append(s.plan.ravel())
                flags.append(s.status)
            t_cold = []
            for qp in qps:
                t0 = time.perf_counter()
                daqp.solve(qp.H, qp.f, qp.G, qp.upper, qp.lower)
                t_cold.append(time.perf_counter() - t0)
            nv = qps[0].H.shape[0]
            A = sp.vstack([sp.eye(nv), sp.csc_matrix(qps[0].G)]).tocsc()
            prob = osqp.OSQP()
            prob.setup(sp.csc_matrix(np.triu(qps[0].H)), qps[0].f, A, qps[0].lower, qps[0].upper,
                       eps_abs=1e-6, eps_rel=1e-6, verbose=False, warm_starting=True, polishing=True)
            t_osqp, diff, osqp_bad = [], 0.0, 0
            for k, qp in enumerate(qps):
                t0 = time.perf_counter()
                prob.update(q=qp.f, l=qp.lower, u=qp.upper)
                res = prob.solve()
                t_osqp.append(time.perf_counter() - t0)
                status = str(res.info.status)
                if "solved" in status.lower() and "inaccurate" not in status.lower():
                    if flags[k] == "optimal":
                        diff = max(diff, float(np.max(np.abs(res.x[:qp.n_inputs_total] - sol_warm[k]))))
                else:
                    osqp_bad += 1
            n_inf = sum(f != "optimal" for f in flags)
            for name, t in (("DAQP warm", t_warm), ("DAQP cold", t_cold), ("OSQP warm", t_osqp)):
                t = 1e3 * np.asarray(t)
                rows.append({"horizon": H, "constraints": "soft" if soft else "hard (margin 0.1)",
                             "solver": name,
                             "qps": len(qps), "daqp_not_optimal": n_inf, "median_ms": float(np.median(t)),
                             "p99_ms": float(np.percentile(t, 99)),
                             "osqp_not_solved": osqp_bad if name.startswith("OSQP") else None,
                             "max_diff_to_daqp": diff if name.startswith("OSQP") else None})
    return rows


def closed_loop_grid(label, model, cert, horizons, noises, tubes, episodes, seconds, calibrate):
    rows = []
    for H in horizons:
        for W in noises:
            plain = None
            controllers = [("plain", None, 0)] + [(t, t, 0) for t in tubes]
            if calibrate:
                controllers.append((f"{tubes[0]} + closed-loop cal.", tubes[0], calibrate))
            for name, tube, cal in controllers:
                t0 = time.perf_counter()
                setup = setup_for(H, W, tube, episodes, seconds, cal)
                s = run_control(model, cert, VanDerPol(), setup).summary
                if tube is None:
                    plain = s
                rows.append({"model": label, "horizon": H, "noise": W, "controller": name,
                             "episodes": s["episodes"], "violating": s["episodes_violating"],
                             "ci95": s["episodes_violating_ci95"],
                             "steps_pct": 100 * s["steps_violating_fraction"],
                             "worst": s["worst_violation"], "rmse": s["rmse"],
                             "rmse_ratio": s["rmse"] / plain["rmse"],
                             "solve_median_ms": s["solve_time_median_ms"],
                             "solve_p99_ms": s["solve_time_p99_ms"], "infeasible": s["infeasible_steps"],
                             "fallback": s["fallback_steps"], "gamma": s.get("scale"),
                             "coverage_windows": (s.get("closed_loop_coverage") or {}).get(
                                 "windows_covered_fraction"),
                             "wall_s": time.perf_counter() - t0})
                r = rows[-1]
                print(f"  {label} H={H} W={W} {name}: {r['violating']}/{r['episodes']} violating, RMSE ratio "
                      f"{r['rmse_ratio']:.3f} ({r['wall_s']:.0f} s)", file=sys.stderr, flush=True)
    return rows


def print_tables(solver_rows, grid_rows):
    if solver_rows:
        print("\n| horizon | constraints | solver | QPs | median [ms] | p99 [ms] | DAQP not optimal "
              "| OSQP not solved | max |U - U_daqp| |")
        print("|---|---|---|---|---|---|---|---|---|")
        for r in solver_rows:
            bad = "" if r["osqp_not_solved"] is None else r["osqp_not_solved"]
            diff = "" if r["max_diff_to_daqp"] is None else f"{r['max_diff_to_daqp']:.1e}"
            print(f"| {r['horizon']} | {r['constraints']} | {r['solver']} | {r['qps']} | "
                  f"{r['median_ms']:.3f} | {r['p99_ms']:.3f} | {r['daqp_not_optimal']} | {bad} | {diff} |")
    if grid_rows:
        print("\n| model | Np | noise | controller | episodes violating [95% CI] | steps violating | worst "
              "| RMSE | RMSE / plain | solve median / p99 [ms] | infeasible | fallback | gamma "
              "| tube coverage (CL) |")
        print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
        for r in grid_rows:
            cov = "" if r["coverage_windows"] is None else f"{100 * r['coverage_windows']:.1f}%"
            gam = "" if r["gamma"] is None else f"{r['gamma']:.3g}"
            print(f"| {r['model']} | {r['horizon']} | {r['noise']:g} | {r['controller']} | {r['violating']}/"
                  f"{r['episodes']} [{r['ci95'][0]:.3f}, {r['ci95'][1]:.3f}] | {r['steps_pct']:.2f}% | "
                  f"{r['worst']:.3g} | {r['rmse']:.4f} | {r['rmse_ratio']:.3f} | "
                  f"{r['solve_median_ms']:.3f} / "
                  f"{r['solve_p99_ms']:.2f} | {r['infeasible']} | {r['fallback']} | {gam} | {cov} |")


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", action="append", required=True,
                   help="model folder with a certificate (repeatable)")
    p.add_argument("--episodes", type=int, default=200)
    p.add_argument("--seconds", type=float, default=12.0)
    p.add_argument("--noise", default="0,0.005,0.01")
    p.add_argument("--horizons", default="30,100")
    p.add_argument("--tubes", default="conformal-path,conformal-step,hull")
    p.add_argument("--calibrate-episodes", type=int, default=50, help="0: no closed-loop-calibrated variant")
    p.add_argument("--solvers", action="store_true", help="also compare the QP solvers (on the first model)")
    p.add_argument("--no-grid", action="store_true", help="only the solver comparison")
    p.add_argument("--json", default=None, help="write the rows to this JSON file")
    a = p.parse_args(argv)
    horizons = [int(h) for h in a.horizons.split(",")]
    noises = [float(w) for w in a.noise.split(",")]
    tubes = [t for t in a.tubes.split(",") if t]
    load0 = os.getloadavg()
    t0 = time.perf_counter()
    solver_rows, grid_rows = [], []
    for i, path in enumerate(a.model):
        model, cert = load_model(path), load_certificate(path)
        if a.solvers and i == 0:
            solver_rows = solver_comparison(model, horizons, a.seconds)
        if not a.no_grid:
            label = f"{model.kind} ({os.path.basename(os.path.normpath(path))})"
            grid_rows += closed_loop_grid(label, model, cert, horizons, noises, tubes, a.episodes, a.seconds,
                                          a.calibrate_episodes)
    print_tables(solver_rows, grid_rows)
    wall = time.perf_counter() - t0
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"\nwall {wall:.0f} s, peak memory {peak:.0f} MiB, load average at start {load0[0]:.2f}, at end "
          f"{os.getloadavg()[0]:.2f} (2 shared cores)")
    if a.json:
        with open(a.json, "w", encoding="utf-8") as fh:
            json.dump({"solvers": solver_rows, "grid": grid_rows, "wall_s": wall, "peak_mib": peak,
                       "load": [load0, os.getloadavg()], "episodes": a.episodes, "seconds": a.seconds},
                      fh, indent=1)


if __name__ == "__main__":
    main()
