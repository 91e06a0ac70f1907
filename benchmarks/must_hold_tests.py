"""The issue-10 Must-hold, test by test, on many fresh square-wave tests per system.

For each system that `benchmarks/unseen_flow.py` has run (its work folder holds ``data.npz`` and the
fitted model ``m`` with its certificate): ``--tests`` trajectories of 200 steps under `simulate`'s
square wave (``--signal square``; with ``--period P`` a square wave of period P s, on every input
alike) from x0 uniform in the system's x0 box (seed 9), each predicted
with the certificate exactly as `predict --truth` does (`koopman_uq.certify.certificate.
prediction_radii`: the sound radius withdrawn after the first failed check along the truth). A test
passes when the sound radius is finite at step 0, holds the truth wherever it is finite, and stays at
or below a quarter of the training box's diagonal (D/4) for at least 1.0 s, and when
``radius_calibrated`` exists at every step with the truth inside it at >= 95% of the steps. Prints
per system the tests passed, the time r <= D/4 (median, least) and why each failing test fails.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/must_hold_tests.py --work /tmp/kuq_unseen_flow \
        --systems quadtank,arm_flat [--tests 50] [--period 1.0]

Measured 2026-12-21 (session 13, reach-kd's smallest margin 0.25; 50 tests each, load 2-4): of the
21 systems other than the two chaotic ones, 1021 of 1050 tests pass (session 12, smallest margin 0.05:
1018). Each failure has one cause:
- the horizontal two-link arm passes 34 of 50 (r > D/4 at 0.29-0.92 s on the rest);
- a failed check before 1 s fails 6 tests (before: 9; the motor pendulum's 2 and Bergman's 1 are
  gone): drone, Roessler, coupled Duffing, mass chain (its truth leaves the partition), elastic joint
  and Moore-Greitzer 1 each; three of them fail at step 15, where the wave first switches (from the
  top of the input box to the bottom);
- a calibrated share below 0.95 fails 7 tests (0.41-0.93): the reactor in kelvin 3, Bergman 2, the
  rotary pendulum and the elastic joint 1 each. Of 50 paths, 0.95 path coverage allows about 2.5 that
  are not inside at every step.

The chaotic ones pass 0 (arm under gravity, r > D/4 at 0.03-0.36 s) and 1 (acrobot, 0.26-0.96 s) of
50, as in session 12. The rest pass all 50: quadruple tank, epidemic, unicycle, reactor, motor pendulum,
DC motor, coupled Van der Pol, ball and beam, bicycle, food chain, tank in cm.

The test signal matters (session 13, the same folders, 50 tests each; load 1-2). With ``--period``
0.1 / 0.3 / 0.6 / 1.0 s: unicycle 50 / 50 / 50 / 43, drone 48 / 49 / 47 / 35, quadruple tank 50 / 50 /
48 / 24, reactor 50 / 50 / 50 / 24; at 0.1 and 1.0 s Roessler 50 / 38, bicycle 50 / 42, ball and beam
50 / 35, epidemic 50 / 50. Under the slow wave (0.5 s at a corner of the input box) most failures are
a calibrated share below 0.95 (down to 0.2: the calibrated tubes cover at their level the families
they are calibrated on, and a slow wave is a small, harder part of the square-wave mix's periods of
0.2-1.2 s), the rest failed checks (the margins are validated on the same families). Since then
`certify` calibrates the calibrated tubes on a family of slow square waves too
(`koopman_uq.certify.calibration`); recertified, the first four pass 45 / 43 / 42 / 49 of 50 under the
1 s-period wave, the rest failed checks (the sound tube is unchanged: its margins are not validated on
that family; the other systems were not rerun with it).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np


def run(folder: Path, n_tests: int, period: float | None = None) -> None:
    from koopman_uq.certify.certificate import load_certificate, prediction_radii
    from koopman_uq.data import TrajectorySet
    from koopman_uq.models import load_model
    from koopman_uq.systems.base import simulate
    from koopman_uq.systems.registry import system_from_record
    from koopman_uq.systems.signals import box_square_wave

    t0 = time.perf_counter()
    cert = load_certificate(folder / "m")
    model = load_model(folder / "m")
    data = TrajectorySet.load(folder / "data.npz")
    system = system_from_record(data.system)
    states = data.x.reshape(-1, data.n_states)
    quarter = float(np.linalg.norm(states.max(axis=0) - states.min(axis=0))) / 4
    x0 = np.random.default_rng(9).uniform(*system.x0_box, size=(n_tests, system.n_states))
    # simulate's test signal, or a square wave of another period (the tube is validated on the former)
    wave = (box_square_wave(200, data.dt, system.input_box, kind="korda") if period is None else
            box_square_wave(200, data.dt, system.input_box, kind="period", period=period))
    tests = simulate(system, x0, np.broadcast_to(wave, (n_tests,) + wave.shape).copy(), data.dt)
    passed, below_for, why = 0, [], {}
    for j in range(n_tests):
        x, u = tests.x[j], tests.u[j]
        rollout = model.predict(x[0], u)
        radii = prediction_radii(cert, model, x[0], u, rollout, x_true=x)  # the certificate read once
        r, r_cal = radii["radius"], radii["radius_calibrated"]
        err = np.linalg.norm(rollout.x - x, axis=1)
        finite = np.isfinite(r)
        below = r <= quarter
        lasted = (int(np.argmin(below)) if not below.all() else below.size) * data.dt
        share = float(np.mean(err <= r_cal))
        calibrated = bool(np.isfinite(r_cal).all()) and share >= 0.95
        inside = bool(np.all(err[finite] <= r[finite]))
        below_for.append(min(lasted, 200 * data.dt))
        if finite[0] and inside and lasted >= 1.0 - 1e-9 and calibrated:
            passed += 1
            continue
        check = radii.get("check")
        if check is not None and check.first_failure is not None and check.first_failure * data.dt < 1.0:
            why[j] = f"failed check at step {check.first_failure}"
        elif not inside:
            why[j] = "truth outside the sound radius"
        elif lasted < 1.0 - 1e-9:
            why[j] = f"r > D/4 at {lasted:.2f} s"
        else:
            why[j] = f"calibrated share {share:.3f}"
    held = np.array(below_for)
    print(f"{folder.name}: {passed} of {n_tests} tests pass; r <= D/4 for median {np.median(held):.2f} s, "
          f"least {held.min():.2f} s; {time.perf_counter() - t0:.0f} s", flush=True)
    for j, reason in why.items():
        print(f"  test {j}: {reason}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", required=True, help="the work folder of benchmarks/unseen_flow.py")
    ap.add_argument("--systems", required=True, help="comma-separated, as unseen_flow.py names them")
    ap.add_argument("--tests", type=int, default=50)
    ap.add_argument("--period", type=float, default=None,
                    help="test under a square wave of this period (s) instead of simulate's --signal square")
    args = ap.parse_args()
    work = Path(args.work)
    sys.path.insert(0, str(work))  # the systems' module, as the flow wrote it
    print(f"load before: {__import__('os').getloadavg()}")
    for name in args.systems.split(","):
        run(work / name, args.tests, args.period)


if __name__ == "__main__":
    main()
