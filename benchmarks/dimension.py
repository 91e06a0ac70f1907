"""Sets beyond two states: the default sound tube (reach-kd), the grid tube it replaced (reach) and
the calibrated path-wise tube (conformal-path) on 2-, 3-, 4- and 6-state systems.

Data budget, the same for every system: ``--trajectories`` (1000) x ``--steps`` (200) steps of 0.01 s
from the system's x0 box under i.i.d. uniform inputs in its input box (200 000 pairs), split
0.7/0.2/0.1 by trajectory; EDMD (default options) on the train split. ``certify`` as the CLI does
without ``--calibration`` (`koopman_uq.certify.calibration.calibration_for`): every tube method, the
held-out trajectories simulated fresh (``--cal-trajectories`` x ``--cal-steps``, seed 2024, with the
CLI's further input families, its margin split and its slow-wave excursions), ``--tube-trajectories`` of
``--steps`` under the square-wave / i.i.d. mix (seed 2027) and half as many under slow square waves
(seed 2029) for reach-kd's leaf fits, the validation split for W and r_max. With
``--tube-trajectories 0``: as `reproduce` certifies, on the fresh mix alone, no tube data. Test: one
square wave (Korda & Mezic's, amplitude 1 on every input) of ``--test-steps`` from x0 = the centre of
the x0 box shifted by a quarter of its width along (+, -, +, ...) (Van der Pol: the paper's x0).
Held-out evaluation: ``--n-check`` fresh i.i.d.-input trajectories of ``--steps`` steps (seed 99) for the
assumption checks and the conformal tube's path coverage, the first ``--n-eval`` of them for the sound
radii. Prints one Markdown table (medians where there are several trajectories) with wall times,
peak memory (``resource.getrusage``) and the machine load.

    .venv/bin/python benchmarks/dimension.py [--systems vanderpol,lorenz,cartpole,quadrotor] [--quick]
"""

from __future__ import annotations

import argparse
import os
import resource
import time

import numpy as np

from koopman_uq.certify.calibration import TUBE_TRAJECTORIES, calibration_for, simulated_calibration
from koopman_uq.certify.certificate import certify
from koopman_uq.data import TrajectorySet
from koopman_uq.models.base import Rollout
from koopman_uq.models.edmd import EDMD
from koopman_uq.systems import make_system
from koopman_uq.systems.base import simulate
from koopman_uq.systems.datasets import PAPER_TEST_X0, random_dataset
from koopman_uq.systems.signals import square_wave

SOUND = ("reach-kd", "reach")


def _test(system, n_steps: int) -> TrajectorySet:
    lo, hi = system.x0_box
    if system.name == "vanderpol":
        x0 = np.array(PAPER_TEST_X0)
    else:
        sign = np.where(np.arange(system.n_states) % 2 == 0, 1.0, -1.0)
        x0 = (lo + hi) / 2 + sign * (hi - lo) / 4
    u = np.repeat(square_wave(n_steps, 0.01).reshape(n_steps, 1), system.n_inputs, axis=1)
    return simulate(system, x0[None], u[None], 0.01)


def _at(r: np.ndarray, t: float) -> str:
    k = min(int(round(t / 0.01)), r.size - 1)
    return f"{r[k]:.3g}" if np.isfinite(r[k]) else "inf"


def _horizon(r: np.ndarray, threshold: float) -> float:
    above = np.flatnonzero(~(r <= threshold))
    return max(above[0] - 1, 0) * 0.01 if above.size else (r.size - 1) * 0.01


def run(name: str, args) -> list[dict]:
    system = make_system(name)
    t0 = time.perf_counter()
    data = random_dataset(system, seed=0, n_trajectories=args.trajectories, n_steps=args.steps)
    train, val, _ = data.split((0.7, 0.2, 0.1), seed=0)
    model = EDMD().fit(train)
    if args.tube_trajectories:  # what `certify` draws: its calibration families, margin split,
        # excursions (slow square waves) and tube data
        cal = calibration_for(data.system, data, (0.7, 0.2, 0.1), 0, args.cal_steps, source="simulated",
                              n_trajectories=args.cal_trajectories,
                              n_tube_trajectories=args.tube_trajectories)
        extra = dict(margin_calibration=cal.margins, tube_data=cal.tube_data, excursion_data=cal.excursions,
                     true_step=cal.true_step)
    else:  # as `reproduce` fits it: fresh trajectories under the square-wave / i.i.d. mix alone
        cal, extra = simulated_calibration(system, args.cal_steps, n_trajectories=args.cal_trajectories), {}
    t_setup = time.perf_counter() - t0
    t0 = time.perf_counter()
    cert = certify(model, train, validation=val, calibration=cal.calibrated_on,
                   max_steps=max(args.test_steps, args.steps), **extra)
    t_cert = time.perf_counter() - t0
    X = train.x.reshape(-1, train.n_states)
    quarter = float(np.linalg.norm(X.max(axis=0) - X.min(axis=0))) / 4
    test = _test(system, args.test_steps)
    check = random_dataset(system, seed=99, n_trajectories=args.n_check, n_steps=args.steps)
    roll_check = model.predict(check.x[:, 0], check.u)
    rows = []
    for method in SOUND + ("conformal-path",):
        row = {"system": f"{name} ({system.n_states})", "method": method, "certify_s": t_cert,
               "fit_s": cert.timings.get(f"method_{method}_s", float("nan"))}
        if method not in cert.methods:
            row["note"] = cert.method_errors.get(method, "not fitted")[:70]
            rows.append(row)
            continue
        tube = cert.methods[method]
        x0, u = test.x[0, 0], test.u[0]
        t0 = time.perf_counter()
        roll = model.predict(x0, u)
        r = tube.radius(model, x0, u, roll).radius
        row["predict_s"] = time.perf_counter() - t0
        err = np.linalg.norm(test.x[0] - roll.x, axis=1)
        finite = np.isfinite(r)
        row.update(finite_s=(finite.sum() - 1) * 0.01 if finite[0] else 0.0, horizon_q=_horizon(r, quarter),
                   horizon_1=_horizon(r, 1.0), inside=bool(np.all(err[finite] <= r[finite])),
                   r=[_at(r, t) for t in (0.2, 1.0, 3.0)], quarter=quarter)
        if method in SOUND:
            checks = [tube.check_assumption(model, check.x[i], check.u[i])
                      for i in range(check.n_trajectories)]
            row["violations"] = (sum(c.n_violations for c in checks), sum(c.n_checked for c in checks))
            n = args.n_eval
        else:
            n = check.n_trajectories
        inside, ratios = [], []
        for i in range(n):
            ri = tube.radius(model, check.x[i, 0], check.u[i],
                             Rollout(t=roll_check.t, x=roll_check.x[i], z=roll_check.z[i])).radius
            ei = np.linalg.norm(check.x[i] - roll_check.x[i], axis=1)
            fi = np.isfinite(ri)
            inside.append(bool(np.all(ei[fi] <= ri[fi])))
            ok = fi & (ei > 0)
            ratios.extend((ri[ok] / ei[ok]).tolist())
        row.update(path_coverage=float(np.mean(inside)), n_traj=n,
                   tightness=float(np.median(ratios)) if ratios else float("nan"))
        rows.append(row)
    for row in rows:
        row["setup_s"] = t_setup
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--systems", default="vanderpol,lorenz,cartpole,quadrotor")
    ap.add_argument("--trajectories", type=int, default=1000)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--cal-trajectories", type=int, default=1000)
    ap.add_argument("--cal-steps", type=int, default=700)
    ap.add_argument("--tube-trajectories", type=int, default=TUBE_TRAJECTORIES,
                    help="simulated trajectories for reach-kd's leaf fits, as certify draws them (0: none)")
    ap.add_argument("--test-steps", type=int, default=300)
    ap.add_argument("--n-check", type=int, default=200)
    ap.add_argument("--n-eval", type=int, default=20)
    ap.add_argument("--quick", action="store_true",
                    help="200 x 100 data, 100 calibration, 400 tube trajectories, 20 checks")
    args = ap.parse_args()
    if args.quick:
        args.trajectories, args.steps, args.cal_trajectories, args.cal_steps = 200, 100, 100, 300
        args.tube_trajectories = 400
        args.n_check, args.n_eval = 20, 5
    print(f"load before: {os.getloadavg()}")
    rows = []
    for name in args.systems.split(","):
        t0 = time.perf_counter()
        new = run(name, args)
        rows.extend(new)
        print(f"{name}: {time.perf_counter() - t0:.0f} s, load {os.getloadavg()[0]:.1f}", flush=True)
        _table(new)
    print("\nall systems:")
    _table(rows)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"\npeak memory {peak:.0f} MB; load after: {os.getloadavg()}")


def _table(rows: list[dict]) -> None:
    print("| system (n) | method | certify s (method fit s) | predict s | finite / r <= D/4 / r <= 1 (s) "
          "| truth inside | r 0.2 / 1 / 3 s | D/4 | check violations | path coverage | median tightness |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        if "note" in r:
            print(f"| {r['system']} | {r['method']} | {r['certify_s']:.0f} ({r['fit_s']:.1f}) | - | - | - "
                  f"| - | - | - | - | {r['note']} |")
            continue
        viol = f"{r['violations'][0]} of {r['violations'][1]}" if "violations" in r else "-"
        print(f"| {r['system']} | {r['method']} | {r['certify_s']:.0f} ({r['fit_s']:.1f}) "
              f"| {r['predict_s']:.2f} | {r['finite_s']:.2f} / {r['horizon_q']:.2f} / {r['horizon_1']:.2f} "
              f"| {r['inside']} "
              f"| {' / '.join(r['r'])} | {r['quarter']:.2f} | {viol} "
              f"| {r['path_coverage']:.3f} ({r['n_traj']} traj.) | {r['tightness']:.3g} |", flush=True)


if __name__ == "__main__":
    main()
