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
per system the tests passed, the time r <= D/4 (median, least), in how many tests the model's own
error ||x_hat - x|| stays <= D/4 for 1 s (no sound radius around its prediction can be smaller: the
rest cannot pass) and why each failing test fails.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/must_hold_tests.py --work /tmp/kuq_unseen_flow \
        --systems quadtank,arm_flat [--tests 50] [--period 1.0]

Measured 2026-12-25, session 26, on the five systems unseen_flow.py added that day (written before any run;
through `certify`, 25 tests under simulate's / a 0.3 s-period / a 1 s / a 2 s wave, one stream at load
1-2): a lithium cell 25 / 23 / 25 / 25 (a calibrated share 0.72), a repressilator 25 / 25 / 25 / 22 and,
certified after the fixes of that day (the grid tube's memory, reach-kd's ``corner_inputs``), a tumour
model 25 / 25 / 25 / 21 (calibrated shares 0.90-0.93 and more) and a surface vessel 25 / 25 / 25 / 25; a
DC servo with a saturating amplifier 0 / 0 / 0 / 0, recertified with ``corner_inputs`` 8 / 6 / 0 / 5 (r <=
D/4 for 0.91 s median under simulate's wave, its model's own error within D/4 on all 25: the reach sets
widen where its Coulomb friction's tanh(20 w) is steep).

Measured 2026-12-25, session 25, on the five systems unseen_flow.py added that day (written before any run,
in users' styles; through `certify`, 25 / 25 / 25 tests, two streams at load 1-2), with the code of that
morning: a pendulum with a reaction wheel and a stirred tank with a free level 25 / 25 / 25, a wind
turbine's drivetrain 25 / 21 / 25 (calibrated shares 0.82-0.94), two cars in a platoon 25 / 25 / 22
(calibrated shares 0.86-0.93), a synchronous machine with an exciter 24 / 25 / 22 (failed checks at steps
52-91). With reach-kd's ``leaf_corners`` (its table), recertified: the machine 25 / 25 / 25; the pneumatic
cylinder 24 / 2 / 0 -> 22 / 1 / 0 (two radii above D/4 at 0.80 and 0.95 s: its square-root valve flow's
residuals peak at the leaves' corners; test 14's calibrated share 0.94 as before). Then the SIR and SEIR
epidemics (session 12's and 19's) simulated, fitted and certified afresh with it: 25 / 25 / 24 each (a
calibrated share under the 2 s wave: 0.78, 0.94; SEIR was 24 / 23 / 23 in session 19).

Measured 2026-12-25, session 24, on the ten systems unseen_flow.py added that day (written before any run;
through `certify`, 25 / 25 / 25 tests, two streams at load 2-4). The first five, with the code of that
morning: HIV dynamics and the coupled pendula 25 / 25 / 25, Chua's circuit 25 / 25 / 24 (a calibrated
share 0.90), the car's lateral dynamics 25 / 3 / 19 and the pneumatic cylinder 24 / 1 / 0 (sound radii
above D/4 within 1 s: the car's reach sets ending at the root's edge, the cylinder's growing where its
valve flow has no bounded slope). With the root's slack at 25% (reach-kd's table), recertified: the car 25
/ 18 / 23, the cylinder 24 / 2 / 0, the other three the same. The next five, with that slack: the plate,
the converter and the rooms 25 / 25 / 25, the quadrotor's altitude and roll 25 / 25 / 11 (its prediction
allows 11), Goodwin's loop 24 / 24 / 21 (calibrated shares: an x0 near the box's corner, where the data
are sparse). With conformal-path's floor per step as well (its docstring), recertified: Goodwin's loop 24
/ 24 / 22, HIV 25 / 25 / 24 (a calibrated share 0.81; its calibrated radius at 0.2 s 1320 -> 1.0), the
bicycle 25 / 25 / 24 (23 before; a calibrated share 0.51), the rigid body 25 / 25 / 23 (the same).

Measured 2026-12-25, session 23: the quadratic remainder bounded along the forms' eigenvectors too and
the root 10% of the range past the furthest state seen (reach-kd's table: ``root_slack``), recertified
by `certify` on session 22's data and models, 25 / 25 / 25 tests, two streams at load 2: the ship 25 /
25 / 22 -> 25 / 25 / 25, three tanks 25 / 25 / 24 -> 25 / 25 / 25, the rigid body 25 / 25 / 15 -> 25
/ 25 / 19 (the six left: calibrated shares 0.56-0.94, its sound part 25 of 25), the bicycle 25 / 25 /
23 (its failed check gone: both left are calibrated shares), the unicycle 25 / 25 / 20 and the crane
25 / 24 / 25 the same. The line "the model's own error <= D/4 for 1 s in N" is new: under the 2 s wave
the unicycle's EDMD prediction allows 20 (it passes 20), and with session 22's certificates the hanging
arm's 23 / 4 / 22 under the three waves (it passes 21 / 2 / 17): under the 1 s wave its truths go 50% of
the range past the training box and the prediction leaves D/4 of them at 0.54 s median, whatever the
RBF centres, their number (1-400) or the ridge. Then, with several inputs, the slow square waves two
calibration families (each input its own wave, one wave on all of them together; `certify`'s
calibration), recertified: the rigid body 25 / 25 / 19 -> 25 / 25 / 23 (two calibrated shares left,
0.67 and 0.81), the bicycle 25 / 25 / 23 (its two shares 0.76 / 0.57 -> 0.80 / 0.60).

Measured 2026-12-25, session 22: reach-kd's leaves fit on the caller's threads and ``beyond_models``
"auto" on up to 4 states (it had left out every 3-state system with 2 or 3 inputs and every 4-state one
with 2), the 8 systems it now turns on for, simulated, fitted and certified afresh (unseen_flow.py's
data, seed 0), 25 / 25 / 25 tests, two streams at load 2-4: the hanging arm 20 / 2 / 17 (0 / 0 / 0 of
25 / 25 / 20 in session 17), the small aircraft 25 / 25 / 3 (8 / 0 / 0; under the 2 s wave 22 truths
leave the root at its cap, 100% of the range beyond the training box), the horizontal arm 25 / 25 / 23
(23 / 13 / 7 of 25 / 25 / 20), the ship 25 / 25 / 22 (25 / 25 / 15 of 20), three tanks 25 / 25 / 24
(the same), the bicycle 25 / 25 / 23, the unicycle 25 / 25 / 20, the rigid body 25 / 24 / 15. With
``--option reach-kd.beyond_models=false`` on the same data and models: the unicycle 23 / 20 and the
rigid body 25 / 14 under the 1 s / 2 s waves (its test lost under the 1 s wave: a leaf beyond whose box
is 1.7e-7 wide, the truth 0.4% past its margin; the other failed checks under the 2 s wave are truths
leaving the root where no held-out or excursion state went, 9-15% beyond the training box). certify
took 153-512 s at that load; alone on 2 idle cores, the hanging arm 3 min 9 s and the quarter car 1 min
58 s. Then every leaf beyond fit on its corners with the input box's too (reach-kd's table), the same
data, recertified (load 2): the rigid body 25 / 25 / 15, the aircraft 25 / 23 / 3 (two tests' radii
cross D/4 at 0.97 s: about 8% larger at 1 s), the hanging arm 20 / 2 / 17, the unicycle 25 / 25 / 20,
the bicycle 25 / 25 / 23, the crane 25 / 24 / 25 (as in session 21).

Measured 2026-12-22, session 21: reach-kd's leaves beyond the training box with models of their own
(``beyond_models``, "auto": on up to 31 leaf-model features), recertified by `certify` on the same
data, 25 / 25 / 25 tests: the gantry crane 25 / 4 / 2 (session 19) -> 25 / 24 / 25 (its certify 1 min
27 s), the quarter car 25 / 25 / 23 -> 25 / 25 / 25 (3 min 47 s alone), the synchronous machine 25 /
23 / 18 -> 25 / 25 / 20 (under the 2 s wave 2 failed checks at steps 93-95 and 3 calibrated shares
0.905-0.93). In memory, 10 tests per wave on 21 systems (reach-kd's table): 185 / 162 / 142 -> 199 /
192 / 175 of 210.

Measured 2026-12-21, session 20: five more systems the tube had never seen (unseen_flow.py's last
five, written before any run), run once, 25 / 25 / 25 tests under `simulate`'s / the 1 s / the 2 s
wave: quarter car 25 / 25 / 23, synchronous machine 25 / 23 / 18, rigid body under three torques 25 /
25 / 14, three tanks 25 / 25 / 24, a small aircraft in physical units 8 / 0 / 0 (108 / 98 / 79 of
125; session 19's five, before its change, 95 / 71 / 72). What fails: the aircraft's radius above D/4
at 0.39-0.94 s under `simulate`'s wave (its truth beyond the training box from 0.05-0.15 s on, the
held elevator driving the pitch rate 13% of its range past the data), and under the 1 s and 2 s waves
all of its tests (failed checks at steps 79-96 of the 2 s wave); under the 2 s wave 15 failed checks
(steps 46-98, after the wave's holds of 1 s) and 11 calibrated shares below 0.95 (the rigid body 6 of
them, 0.56-0.94; the machine 3).

Measured 2026-12-21, session 19: five systems the tube had never seen (unseen_flow.py's last five),
run once before any change, 25 / 25 / 25 tests under `simulate`'s / the 1 s / the 2 s wave: crane 23 /
2 / 0, Van de Vusse reactor 1 / 0 / 8, Hindmarsh-Rose neuron 23 / 21 / 17, masses with friction 24 /
25 / 24, SEIR 24 / 23 / 23 (95 / 71 / 72 of 125, against 99% / 95% / 83% on the systems the tube was
developed on). Then reach-kd's leaf samples (pairs of the system's step from states uniform in every
leaf; reach-kd's table), recertified by `certify` on the same data: the Van de Vusse reactor 1 / 0 /
8 -> 23 / 22 / 22, the crane 23 / 2 / 0 -> 25 / 4 / 2; the rotary pendulum 25 / 25 / 25 (the 2 s
wave 20 of 20 before, of 20 tests), Moore-Greitzer 24 / 24 / 21 (23 / 24 / 18 of 25 / 25 / 20),
Lorenz-96 22 / 24 / 12 (25 / 23 / 9 of 25 / 25 / 20), the bicycle 25 / 21 / 20 (the 2 s wave 17 of
20); unseen_flow.py's fresh checks (failed steps on mix / square trajectories) for the rotary
pendulum 0 / 0, Moore-Greitzer 6 / 6 (7 / 1 before), Lorenz-96 12 / 11 (2 / 0 when it was added), the
bicycle 0 / 0. The other systems were not recertified (reach-kd's table has them in memory).

Measured 2026-12-21, session 18: reach-kd with pool "auto" raised to 0.5 per model leaf where that
validates smaller boxes than the pool 0 chosen for all (only the 13 of 26 systems whose pool is 0 can
change). The four that changed in memory, recertified by `certify` on the same data, 25 / 25 / 20
tests under `simulate`'s / the 1 s / the 2 s wave, load 2-4: the horizontal arm 18 / 9 / 5 -> 23 / 13 /
7, the rotor oscillator 25 / 21 / 13 -> 25 / 22 / 14, Moore-Greitzer 23 / 23 / 18 -> 23 / 24 / 18, the
flexible joint 25 / 23 / 18 -> 25 / 24 / 18 (91 / 76 / 54 -> 96 / 83 / 57); the fresh checks of
unseen_flow.py the same (0 / 0, 0 / 0, 7 / 1, 0 / 2 failed steps). The other nine with pool 0 kept
their counts under the first two waves in memory and, recertified, under the 2 s wave (their fresh
checks the same, the hanging arm's 14 / 2 -> 9 / 2); the other 13 systems cannot change. With the
session-17 figures, the 25 non-chaotic systems now pass 620 / 594 / 417 of 625 / 625 / 500.

Measured 2026-12-21, session 17: every folder recertified by `certify` with the leaves beyond the
training box taking the base of their band (5%, 25%, 50% of its range from it) and the root reaching
100% toward the excursions, 25 / 25 / 20 tests under `simulate`'s / the 1 s / a 2 s-period wave
(``--period 2.0``), load 2-5. The 25 non-chaotic systems: 615 / 587 / 414 of 625 / 625 / 500. The 22
of them that fail any, recertified by the code before (the same data, models and tests): 532 / 511 /
333 -> 540 / 512 / 349; the rotary pendulum under the 2 s wave 7 -> 20 of 20 (its failed checks were
all the truth leaving the 50% root), ball and beam 18 -> 20, the rotor oscillator 21 / 19 / 12 -> 25 /
21 / 13, the horizontal arm 14 / 8 / 5 -> 18 / 9 / 5; the drone 1 s 24 -> 23, 2 s 15 -> 16, the
unicycle 1 s 25 -> 24, Lotka-Volterra 2 s 18 -> 17; 15 the same. The ship 25 / 25 / 15, the hanging
arm 0 / 0 / 0. What the 2 s wave still fails (86 of 500): 44 failed checks (before this change most
lay in leaves beyond the box: residuals just past a margin validated on held-out pairs elsewhere); 23
radii above D/4 before 1 s (the horizontal arm 14, the rotor oscillator 6); 19 calibrated shares
below 0.95 (Bergman and Lorenz-96 5 each; not diagnosed).

Measured 2026-12-21, session 16: every folder recertified by `certify` with the partition inside
the training box independent of the root extension and the root reaching 50% toward the excursions
(25% before; reach-kd's table), 50 tests each, load 2-3.8 (up to four streams). The 25 non-chaotic
systems: under `simulate`'s wave 1220 of 1250 (1220 before), under the 1 s-period wave 1180 (1155).
Under the 1 s wave: rotary pendulum 39 -> 50, ball and beam 44 -> 50 (their failed checks were all
the truth leaving the 25% root), horizontal arm 12 -> 20, Bergman 41 -> 43, coupled Duffing 48 ->
50, six others +1; flexible joint 50 -> 46 and Moore-Greitzer 50 -> 46 (their leaves inside changed
with the partition: the flexible joint's pool="auto" now picks 0, whose largest validated box is
0.43), Lorenz-96 and the rotor oscillator -1. Under `simulate`'s wave: horizontal arm 29 -> 32,
chemostat +1, Moore-Greitzer 49 -> 47, rotor oscillator 46 -> 44. Rerun too: the hanging arm 0 and 0
(median 0.29 / 0.24 s), the upright cart-pole 0 and 0 (median 0.08 s), the ship 50 and 50; the chaotic
two: the arm under gravity 0 and 0 (median 0.18 s), the acrobot 3 and 2.

Session 15 ( every folder recertified by `certify` with half as many slow square
waves as the mix joining the tube data the reach-kd leaf models are fit on, `simulated_tube_data`;
50 tests each, load 2-2.6, the chaotic two not rerun). The 21 systems below: under `simulate`'s wave
1025 of 1050 (1021 before), under the 1 s-period wave 974 (977). Under `simulate`'s wave: r > D/4
before 1 s only on the horizontal arm (21: it passes 29, 30 before); a failed check 2 (Moore-
Greitzer and coupled Duffing, at step 15; 5 before); a calibrated share below 0.95 the same 2 (Bergman
0.64, the reactor in kelvin 0.92). Moore-Greitzer 47 -> 49, the drone 48 -> 50. Under the 1 s-period
wave: Moore-Greitzer 44 -> 50, the drone 47 -> 49, but Bergman 49 -> 41 (its reach sets leave the
root at 0.34-0.97 s: leaves at the insulin's equilibrium under a held input are fit on pairs of one
input value, and the held-out pairs there need their boxes widened up to 2e9x; reach-kd's table);
the others within one test. The four systems added this session (unseen_flow.py): the rotor
oscillator 46 (27 with the mix alone) and 39, the motor 50 and 45, the chemostat 49 and 49, Lorenz-96
50 and 48: all 25, 1220 of 1250 and 1155. Added after the rerun, under `simulate`'s wave: a ship
50, the arm under gravity near its hanging equilibrium 0 (r <= D/4 for median 0.29 s), a cart with
an upright pendulum 0 (median 0.12 s): unseen_flow.py's docstring says why. The chaotic two, rerun:
the arm under gravity 0 and 0 (median 0.16 s), the acrobot 1 and 1 (0.52 and 0.68 s).

Session 14: every folder recertified by `certify` with the slow-wave family
calibrating the calibrated tubes and, every other one of its waves, raising reach-kd's margins where
it goes, its root reaching up to 25% toward them: ``excursion_data``; 50 tests each, load 2-3). Of
the 21 systems other than the two chaotic ones, under `simulate`'s wave 1021 of 1050 tests pass, under
a 1 s-period wave (``--period 1.0``) 977. Each failure has one cause. Under `simulate`'s wave:
- r > D/4 before 1 s: the horizontal two-link arm 20 (it passes 30 of 50, at 0.24-0.85 s on the rest)
  and Moore-Greitzer 2 (0.15 and 0.23 s);
- a failed check before 1 s: 5 (drone 2, one of them at step 0; Moore-Greitzer, coupled Duffing,
  Roessler 1 each);
- a calibrated share below 0.95: 2 (Bergman 0.64, the reactor in kelvin 0.92).
Under the 1 s-period wave most failures are failed checks (the truth's states beyond the root or
residuals beyond their leaf's margin): the horizontal arm passes 12, the rotary pendulum 39, ball and
beam and Moore-Greitzer 44, the drone 47, coupled Duffing 48, seven others 49 and the other eight 50.
The chaotic ones pass 0 (arm under gravity) and 0 (acrobot; 1 under the slow wave) of 50.

Before (session 13, the same folders and tests, without the excursions): under `simulate`'s wave
1021 of 1050 without the slow family, 1026 with it calibrating the calibrated tubes alone (the four
systems whose calibrated share had failed, rerun: reactor in kelvin 47 -> 49, Bergman 48 -> 49,
elastic joint 48 -> 49, rotary pendulum 49 -> 50; the rest cannot lose by it: their sound tubes are
the same and a calibrated radius only grows); the horizontal arm 34, the drone and Moore-Greitzer 49.
The excursions cost those three 4, 1 and 2 tests under `simulate`'s wave (the arm: the root reaching
toward the slow waves' states, 36 -> 31 of 50 with the root at 25% either way; see reach-kd's table).
Under the 1 s-period wave, with the slow family calibrating alone: unicycle 45, drone 43, quadruple
tank 42, reactor 49 (now 50 / 47 / 49 / 50); without it 43 / 35 / 24 / 24, and Roessler 38, bicycle
42, ball and beam 35 (now 49 / 49 / 44). Most of what the slow wave failed with the family calibrating
alone were the truth leaving the training box by 10-25% of its range within 1 s (the unicycle: all 22
of 200 failed checks), where no leaf reached. By period (0.1 / 0.3 / 0.6 / 1.0 s, without the
family): unicycle 50 / 50 / 50 / 43, drone 48 / 49 / 47 / 35, quadruple tank 50 / 50 / 48 / 24, reactor
50 / 50 / 50 / 24.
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
    passed, below_for, why, model_allows = 0, [], {}, 0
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
        # the model's own error bounds every sound radius around its prediction from below
        model_allows += bool(np.all(err[:int(round(1.0 / data.dt))] <= quarter))  # as `lasted`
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
          f"least {held.min():.2f} s; the model's own error <= D/4 for 1 s in {model_allows}; "
          f"{time.perf_counter() - t0:.0f} s", flush=True)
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
