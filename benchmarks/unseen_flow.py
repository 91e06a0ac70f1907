"""The issue-10 Must-hold flow on systems the library does not ship, through the command line.

Per system: `simulate` 1000 x 200 steps of 0.01 s under i.i.d. inputs in its boxes (seed 0), `fit --model
edmd`, `certify` without `--calibration` (simulated calibration: the data-like draw, the square-wave / i.i.d.
mix and `--signal square`), then `predict --truth` on 5 tests of 200 steps under `--signal square` from x0
uniform in the x0 box (seed 7). Prints per test the time the sound radius stays at or below a quarter of
the training box's diagonal (withdrawn after the first failed check along the truth, as `predict` does),
whether it is finite at step 0 and holds the truth where finite, and the share of steps inside
`radius_calibrated`; then the reach-kd assumption check on 200 fresh mix and 100 fresh `--signal square`
trajectories (seeds 777 / 778): steps failed and trajectories with a failure. The systems are written as a
user would (`f(t, x, u, params)` in a module on PYTHONPATH).

Five (motor-driven pendulum, quadruple tank, kinematic bicycle, elastic joint, food chain) were added
after the tube's defaults were chosen, and were run once, as they are: on 2026-12-20 all 25 of their
tests kept r <= D/4 for 2.0 s (quadruple-tank test 1: 1.65 s), finite from step 0 with the truth inside,
and inside `radius_calibrated` at every step; fresh check violations 2 / 0, 0 / 0, 4 / 0, 0 / 0 and 26 / 6
(one trajectory each) of 40 000 / 20 000 steps; certify 41-162 s. With `certify`'s tube data (the
same day, later): all 25 for 2.0 s, violations 23 / 1, 51 / 0, 1 / 0, 0 / 3 and 3 / 6, certify 80-273 s
at load 2-3.4; the horizontal arm's 5 tests 1.0-2.0 s (before 0.10-0.17 s), 0 / 0.

The last three (acrobot, two masses on springs, epidemic) were added on 2026-12-21 and run once, as they
are (load about 1-2): the mass chain 1.19-2.0 s and the epidemic 2.0 s on all 5 tests, inside
`radius_calibrated` at every step, violations 6 / 9 and 0 / 1, certify 99 and 86 s (quadruple tank,
rerun: 90 s); the acrobot **0.29-0.69 s** (every reach set leaves the data's box first), calibrated at
every step, violations 17 / 8, certify 115 s; the two-link arm under gravity 0.03-0.26 s, calibrated
share 0.93 on its test 4 (1.0 on the rest; 0.99 of 300 more such tests fully inside). Why these two fall
short: `benchmarks/local_fit_floor.py`.

Seven more were added on 2026-12-21 (session 12) and run once, as they are, with the residual boxes'
rounding floor: a DC motor (linear), the Moore-Greitzer compressor, two coupled Van der Pol
oscillators, a rotary pendulum and the Bergman glucose-insulin model (in mg/dL, 1/min and mU/L), and
two in physical units (the reactor in kelvin, the quadruple tank in cm and V). All 35 tests kept r <=
D/4 for 2.0 s (one coupled Van der Pol test 1.8 s), finite from step 0 with the truth inside, and inside
`radius_calibrated` at every step; fresh check violations 0 / 0 on all but the compressor (8 / 6) and
the tank in cm (51 / 0, as the tank in its own units); certify 42-64 s at load 1-2. The mass chain,
rerun with the floor: 2.0 s on all 5 tests (1.19 and 1.77 s before: rounding-sized boxes), 0 / 0
(6 / 9), certify 68 s.

Rerun on 2026-12-21 (session 13) with reach-kd's smallest margin 0.25 (0.05 before), at load 3-4: the
same times on the 21 systems other than the two chaotic ones (all 2.0 s but the horizontal arm's 1.0,
1.35, 1.33, 1.8 s and one coupled Van der Pol test's 1.8 s), every test finite from step 0 with the
truth inside and inside `radius_calibrated` at every step; fresh check violations motor pendulum 3 / 0
(21 / 1 before), unicycle 7 / 12 (16 / 24), epidemic 6 / 0 (0 / 1), bicycle 0 / 0 (3 / 0), the rest the
same; certify 71-139 s.

Four more were added on 2026-12-21 (session 15) and run once, as they are, before any change: a
permanent-magnet synchronous motor and a chemostat (3 states), a translational oscillator with a
rotating actuator and a four-site Lorenz-96 (4 states). The motor, the chemostat and Lorenz-96 kept
r <= D/4 for 2.0 s on all 5 tests, finite from step 0 with the truth inside, inside
`radius_calibrated` at every step; fresh check violations 5 / 0, 31 / 2 and 2 / 0; certify 79-83 s
(load 1-2.4). The rotor oscillator: 0.1, 0.71, 0.9, 2.0 and 2.0 s (the margins of its leaves at and
beyond the box's edge: reach-kd's table), inside everywhere, violations 0 / 0, certify 85 s. What
followed: the slow square waves in `certify`'s tube data (`benchmarks/must_hold_tests.py`).

Three more were added later that day and run once, as they are, with the slow waves in the tube data
(load 1-2.7): a ship's manoeuvring model (3 states) kept r <= D/4 for 2.0 s on all 5 tests (50 of 50
in must_hold_tests.py), violations 0 / 0, certify 78 s. Two fail at once: the two-link arm under
gravity near its hanging equilibrium with torques 5 x u (0.19-0.41 s; 0 of 50: under the square wave
its truths swing beyond the data's box, where the leaves extrapolate, as the horizontal arm's do: of
200 such tests all leave it by over 10% of its range within 1 s, 67 by over 25%),
and a cart with an upright pendulum (unstable: 0.02-0.29 s; 0 of 50: the pendulum falls and spins in
the data, and leaves near upright reach over 10 rad of the angle with their pairs at one end, so
their models, fit over the whole leaf, leave residual boxes of 0.2-0.4 per step; reach-kd's table;
its truths stay in the box: 58 of 200 leave it within 1 s, none by 10%). On 14 of those 50 tests
(the arm: 4) the EDMD prediction's own error exceeds D/4 before 1 s, where no sound radius can stay
below it; the cart-pole's median error at 1 s is 4.6 (D/4 = 7.3).
Violations 0 / 1 and 0 / 0, certify 154 and 121 s.

Five more were added on 2026-12-21 (session 19), written before any run, and run once, as they are,
with the code of that morning (load 1-1.3): a gantry crane (cart and hanging load, 4 states), the Van de
Vusse reactor in its physical units (Klatt and Engell's parameters: mol/L, deg C, inputs 1/h and kJ/h,
4 states), the Hindmarsh-Rose neuron (3), two masses with smooth Coulomb friction (4) and an SEIR
epidemic with vaccination (4). The neuron, the masses and the epidemic kept r <= D/4 for 2.0 s on
all 5 tests, finite from step 0 with the truth inside, inside `radius_calibrated` at every step;
fresh check violations 7 / 1, 0 / 0, 7 / 1; certify 70, 86 and 140 s. The crane: 4 of 5 (test 1
0.64 s), violations 1 / 1, certify 81 s. **The Van de Vusse reactor: 0 of 5 (0.23-0.86 s)**,
violations 0 / 0, certify 91 s: its reach sets leave the root through large leaves at the data's
sparse edge (one spans half the temperature range, T 119-135 deg C), whose residual boxes are 35x
their neighbours' (the Arrhenius rate over a leaf fit grown by the pool); every test inside
`radius_calibrated`. In must_hold_tests.py, 25 / 25 / 25 tests under `simulate`'s / the 1 s / the
2 s wave: crane 23 / 2 / 0, Van de Vusse 1 / 0 / 8, neuron 23 / 21 / 17, masses 24 / 25 / 24,
epidemic 24 / 23 / 23: 95 / 71 / 72 of 125, where the 27 systems the tube was developed on pass 99%
/ 95% / 83% (the crane's and the reactor's failures are radii above D/4; the pendulum under the
slower waves swings beyond the data's box).

Five more were added on 2026-12-21 (session 20), written before any run, and run once, as they are,
with `certify` on one BLAS thread (the code of that evening; run without OMP_NUM_THREADS, as a user
would, load 1-1.4): a quarter car with a hardening spring (4 states), a synchronous machine on an
infinite bus (3), a rigid body's rates under three torques (3 states, 3 inputs), three tanks with
Torricelli outflows (3 states, 2 inputs) and a small aircraft's longitudinal flight in physical units
(airspeed in m/s, angles, pitch rate; thrust in N and elevator; 4 states, 2 inputs). The quarter car,
the machine and the rigid body: r <= D/4 for 2.0 s on all 5 tests, inside everywhere, inside
`radius_calibrated` at every step, fresh check violations 0 / 0; certify 120, 67 and 131 s. The
tanks: 4 of 5 (test 1 0.86 s), violations 7 / 10 (on 5 / 5 trajectories), certify 107 s, predict up to
5.6 s (10.3 s for that test beside another run: its reach sets meet many leaves). **The aircraft: 3
of 5 (0.34 and 0.58 s)**, violations 2 / 0, certify 164 s: under the held elevator the truth leaves the
training box within 0.05-0.15 s (the pitch rate up to 1.95 where the data reach 1.55) and stays beyond
it for 130-150 of the 200 steps; the reach set grows through the outer leaves' margins while the EDMD
prediction's error stays 0.13-0.35 (D/4 = 2.44). In must_hold_tests.py (25 / 25 / 25 tests under
`simulate`'s / the 1 s / the 2 s wave): quarter car 25 / 25 / 23, machine 25 / 23 / 18, rigid body 25
/ 25 / 14, tanks 25 / 25 / 24, aircraft 8 / 0 / 0: 108 / 98 / 79 of 125.

Five more were added on 2026-12-25 (session 24), written before any run (a check that 20 i.i.d.-input
trajectories stay finite, no change after it), and run once, as they are, with the code of that morning
(two streams, load 2-4): HIV dynamics within a host (3 states), Chua's circuit with a smooth diode (3), a
pneumatic cylinder whose valve flow is ``u sqrt(1 - p sign u)`` (3), a car's lateral dynamics with
saturating tyres (4) and two pendula coupled by a spring under two torques (4). All 25 of their tests
finite from step 0 with the truth inside and inside `radius_calibrated` at every step; r <= D/4 for 2.0 s
on HIV, Chua and the pendula, 1.33-2.0 s on the car, 1.42-2.0 s on the cylinder; fresh check violations 0
/ 0, 1 / 0, 0 / 0, 0 / 0 and 0 / 0; certify 116-233 s, predict up to 12.6 s at load 4 (the cylinder's
slowest test: its reach sets 4.5-4.9 s in process at load 1.5-2.6). In must_hold_tests.py (25 / 25 / 25
tests under `simulate`'s / the 1 s / the 2 s wave): HIV 25 / 25 / 25, Chua 25 / 25 / 24 (a calibrated
share 0.90), the pendula 25 / 25 / 25, **the car 25 / 3 / 19** (its reach sets ended at the root's edge
around truths a few percent past the data's yaw rate: reach-kd's ``root_slack``, then 25 / 18 / 23 through
certify) and **the cylinder 24 / 1 / 0** (the reach sets grow through the leaves where the pressure nears
1 and the flow's square root has no bounded slope; 24 / 2 / 0 with the larger slack; the model's own error
allows 25 / 24 / 15).

Five more were added later that day, written the same way, and run once, as they are, with `root_slack` at
0.25 (two streams, load 2-3): a ball on a tilting plate (4 states, 2 inputs), an averaged boost converter
behind an LC input filter (3), two rooms heated by a radiator (3), a quadrotor's altitude and roll (4
states, 2 inputs; under i.i.d. inputs it rolls and falls, 6.5 m in 2 s) and Goodwin's gene loop (3). All
25 of their tests kept r <= D/4 for 2.0 s, finite from step 0 with the truth inside, inside
`radius_calibrated` at every step; fresh check violations 0 / 0, 7 / 9, 2 / 1, 0 / 0 and 0 / 0; certify
123-327 s at that load (the 4-state ones 209 and 327 s), predict up to 5.5 s. In must_hold_tests.py: the
plate, the converter and the rooms 25 / 25 / 25, the quadrotor 25 / 25 / 11 (its EDMD prediction allows 11
under the 2 s wave), **Goodwin's loop 24 / 24 / 21**: calibrated shares, its test 19 (x0 near the box's
corner, where the data are sparse) 0.46 / 0.41 / 0.28, the calibrated radius shrinking as the prediction
enters the dense data while the error made near the corner stays.

Five more were added on 2026-12-25 (session 25), written before any run (the same check, no change
after it) in the styles users write: for one state at a time as for scipy's ``solve_ivp`` (``th, w, W =
x`` and a list; ``x[0]`` and ``np.array``; tuple unpacking of x and u) and batch-aware but returning the
coordinates as rows; koopman-uq calls each on the whole batch (`koopman_uq.systems.user`: looped as
before, the pendula written so took `certify` 1087 s, 135 s batched, the certificate the same). A
pendulum with a reaction wheel (3 states), a wind turbine's two-mass drivetrain (3), a stirred tank with
a free level (3 states, 2 inputs), a synchronous machine with flux decay and an exciter (4) and two cars
in a platoon (4 states, 2 inputs), run once with the code of that morning (two streams, load 1-2): all 25
of their tests kept r <= D/4 for 2.0 s, finite from step 0 with the truth inside, inside
`radius_calibrated` at every step; fresh check violations 0 / 0, 1 / 0, 0 / 0, 5 / 6 and 0 / 0; certify
87-136 s, predict up to 3.0 s. In must_hold_tests.py: the wheel and the tank 25 / 25 / 25, the turbine
25 / 21 / 25 (calibrated shares 0.82-0.94 under the 1 s wave: late steps, where its errors of about 0.01
outlast the calibrated radius), the platoon 25 / 25 / 22 (calibrated shares 0.86-0.93), **the machine
24 / 25 / 22**: failed checks, its truths' residuals 1.02-1.26x the widened boxes of leaves inside the
data, whose boxes fitted on their pairs were 2-4.6x too thin at their corners (reach-kd's
``leaf_corners``, after which the machine passed 25 / 25 / 25 in memory). With it, the SIR and SEIR
epidemics simulated, fitted and certified afresh: r <= D/4 for 2.0 s on all 5 tests each, inside
`radius_calibrated` at every step, fresh check violations 0 / 0 (SEIR in memory without it: 2 / 2),
certify 87 and 167 s.

Five more were added on 2026-12-25 (session 26), written before any run (the same check) in more users'
styles: a lithium cell with a thermal state (3 states; scipy's style), a DC servo with a saturating
amplifier and tanh Coulomb friction (3), a repressilator with an inducer (3; a list), a tumour-immune
model under chemotherapy (4; ``np.moveaxis``) and a surface vessel written for batches only (4 states, 2
inputs; ``x[:, 0]``, which `simulate` refused until that day). Run once with the code of that morning
(one stream, load 1-2): the cell and the repressilator r <= D/4 for 1.7-2.0 s on all 5 tests, fresh
check violations 1 / 0 each; **the servo 0.16-0.41 s** (its leaf models, polynomial in u, miss the
amplifier's clip; without the clip 2.0 s, its reach sets as thin as its model's error); the tumour model's
certify killed for memory (the grid tube's clip built 54 252 x 28 978 crossings before checking its cost
budget). With that fixed, reach-kd's ``corner_inputs`` (boxes per corner of the input box) and the grid
tube left out by default beyond 2 states: the tumour model and the vessel 2.0 s on all 5 tests, fresh
checks 0 / 0 each, certify 471 and 244 s with the grid tube at load 2-3 (the tumour's 77 s without it,
alone), predict 27.6 s while a certificate's grid tube built its hulls on restore (2.3 s once built on
first use). In must_hold_tests.py (also under a 0.3 s-period wave, `simulate --signal square-period`):
the cell 25 / 23 / 25 / 25 under simulate's / 0.3 s / 1 s / 2 s waves (a calibrated share 0.72), the
repressilator 25 / 25 / 25 / 22 (calibrated shares 0.66-0.87), the tumour model 25 / 25 / 25 / 21
(calibrated shares), the vessel 25 / 25 / 25 / 25; the servo 0 / 0 / 0 / 0 -> 8 / 6 / 0 / 5 with
``corner_inputs`` (recertified), its reach sets now ending where its friction's tanh(20 w) is steep, at w
= 0.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/unseen_flow.py [--systems unicycle,arm] [--work DIR] \
        [--option reach-kd.axis_margins=true ...]

``--option`` items go to `certify` as they are (a variant of the tube; the data, fit and tests stay).
"""

from __future__ import annotations

import argparse
import csv
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

SYSTEMS_MODULE = '''
"""Systems koopman-uq does not ship (benchmarks/unseen_flow.py)."""
import numpy as np


def unicycle(t, x, u, params):
    return np.stack([u[..., 0] * np.cos(x[..., 2]), u[..., 0] * np.sin(x[..., 2]), u[..., 1]], axis=-1)


def cstr(t, x, u, params):
    """Concentration, reactor and jacket temperature (scaled), coolant input."""
    c, T, Tj = x[..., 0], x[..., 1], x[..., 2]
    r = 0.5 * (1 - c) * np.exp(T / (1 + 0.2 * T))
    return np.stack([-c + r, -T + 2 * r - 1.5 * (T - Tj), -2 * (Tj - u[..., 0]) + (T - Tj)], axis=-1)


def rossler(t, x, u, params):
    return np.stack([-x[..., 1] - x[..., 2] + u[..., 0], x[..., 0] + 0.2 * x[..., 1],
                     0.2 + x[..., 2] * (x[..., 0] - 5.7)], axis=-1)


def drone(t, x, u, params):
    """Height rate, pitch, pitch rate; thrust and torque."""
    vz, th, w = x[..., 0], x[..., 1], x[..., 2]
    return np.stack([u[..., 0] * np.cos(th) - 0.3 * vz, w, -2 * np.sin(th) - 0.5 * w + 2 * u[..., 1]],
                    axis=-1)


def duffing2(t, x, u, params):
    """Two coupled Duffing oscillators, force on the first."""
    p1, p2, v1, v2 = x[..., 0], x[..., 1], x[..., 2], x[..., 3]
    return np.stack([v1, v2, -p1 - 2 * p1**3 - 0.3 * v1 + 0.5 * (p2 - p1) + u[..., 0],
                     -p2 - p2**3 - 0.3 * v2 + 0.5 * (p1 - p2)], axis=-1)


def ballbeam(t, x, u, params):
    r, rd, th, thd = x[..., 0], x[..., 1], x[..., 2], x[..., 3]
    return np.stack([rd, (5 / 7) * (r * thd**2 - 9.81 * np.sin(th)), thd,
                     -0.5 * thd + 3 * u[..., 0] - 2 * th], axis=-1)


def _arm(x, u, gain, g):
    """Planar two-link arm, unit links and masses, viscous friction 0.5, gravity g along -y."""
    q1, q2, w1, w2 = x[..., 0], x[..., 1], x[..., 2], x[..., 3]
    c2, s2 = np.cos(q2), np.sin(q2)
    a, b, d, h = 1 / 3 + 1 + 1 / 3 + c2, 1 / 3 + c2 / 2, 1 / 3, s2 / 2
    tau1 = (gain * u[..., 0] - 0.5 * w1 + h * (2 * w1 * w2 + w2**2)
            - g * (1.5 * np.cos(q1) + 0.5 * np.cos(q1 + q2)))
    tau2 = gain * u[..., 1] - 0.5 * w2 - h * w1**2 - g * 0.5 * np.cos(q1 + q2)
    det = a * d - b * b
    return np.stack([w1, w2, (d * tau1 - b * tau2) / det, (-b * tau1 + a * tau2) / det], axis=-1)


def arm(t, x, u, params):
    return _arm(x, u, 5.0, 9.81)


def arm_flat(t, x, u, params):
    return _arm(x, u, 1.0, 0.0)


def motorpend(t, x, u, params):
    """Pendulum driven by a DC motor: angle, rate, armature current; voltage input."""
    th, w, i = x[..., 0], x[..., 1], x[..., 2]
    return np.stack([w, -9.81 * np.sin(th) - 0.2 * w + 2 * i, -5 * i - 0.5 * w + 5 * u[..., 0]], axis=-1)


def quadtank(t, x, u, params):
    """Four tanks: levels, outflows by Torricelli's law; two pumps, each feeding a lower and an upper tank."""
    s = np.sqrt(np.maximum(x, 0.0))
    return np.stack([-0.8 * s[..., 0] + 0.6 * s[..., 2] + 0.7 * u[..., 0],
                     -0.8 * s[..., 1] + 0.6 * s[..., 3] + 0.6 * u[..., 1],
                     -0.6 * s[..., 2] + 0.4 * u[..., 1], -0.6 * s[..., 3] + 0.3 * u[..., 0]], axis=-1)


def bicycle(t, x, u, params):
    """Kinematic bicycle: position, heading, speed; acceleration and steering (at most 0.5 rad)."""
    psi, v = x[..., 2], x[..., 3]
    return np.stack([v * np.cos(psi), v * np.sin(psi), v * np.tan(0.5 * u[..., 1]), u[..., 0] - 0.1 * v],
                    axis=-1)


def flexjoint(t, x, u, params):
    """Single link with an elastic joint (Spong): link angle and rate, motor angle and rate; motor torque."""
    q1, w1, q2, w2 = x[..., 0], x[..., 1], x[..., 2], x[..., 3]
    return np.stack([w1, -10 * np.sin(q1) - 20 * (q1 - q2) - 0.1 * w1, w2,
                     20 * (q1 - q2) + 5 * u[..., 0] - 0.1 * w2], axis=-1)


def lotka(t, x, u, params):
    """Three-level food chain (prey, predator, top predator); the input adds or removes prey."""
    a, b, c = x[..., 0], x[..., 1], x[..., 2]
    return np.stack([a * (1 - a - 0.5 * b) + 0.3 * u[..., 0], b * (-0.5 + a - 0.5 * c), c * (-0.3 + 0.5 * b)],
                    axis=-1)

def acrobot(t, x, u, params):
    """Acrobot (Spong): unit links and masses, centres of mass at mid-link, q1 = 0 hanging down,
    torque 2u at the elbow only, joint friction 0.1."""
    q1, q2, w1, w2 = x[..., 0], x[..., 1], x[..., 2], x[..., 3]
    g, inertia = 9.81, 1 / 12
    d1 = 0.25 + 1 + 0.25 + np.cos(q2) + 2 * inertia
    d2 = 0.25 + 0.5 * np.cos(q2) + inertia
    phi2 = 0.5 * g * np.sin(q1 + q2)
    phi1 = -0.5 * w2**2 * np.sin(q2) - w1 * w2 * np.sin(q2) + 1.5 * g * np.sin(q1) + phi2
    a2 = (2 * u[..., 0] - 0.1 * w2 + d2 / d1 * (phi1 + 0.1 * w1) - 0.5 * w1**2 * np.sin(q2) - phi2) / (
        0.25 + inertia - d2**2 / d1)
    a1 = -(d2 * a2 + phi1 + 0.1 * w1) / d1
    return np.stack([w1, w2, a1, a2], axis=-1)


def masschain(t, x, u, params):
    """Two masses on springs (linear), force on the first."""
    p1, p2, v1, v2 = x[..., 0], x[..., 1], x[..., 2], x[..., 3]
    return np.stack([v1, v2, -2 * p1 + p2 - 0.2 * v1 + u[..., 0], p1 - p2 - 0.2 * v2], axis=-1)


def sir(t, x, u, params):
    """Epidemic (susceptible, infected, recovered shares); the input in [0, 1] is a vaccination rate."""
    s, i = x[..., 0], x[..., 1]
    return np.stack([-3 * s * i - 0.5 * u[..., 0] * s, 3 * s * i - i, i + 0.5 * u[..., 0] * s], axis=-1)


def dcmotor(t, x, u, params):
    """DC motor position servo (linear): angle, rate, current; voltage."""
    th, w, i = x[..., 0], x[..., 1], x[..., 2]
    return np.stack([w, -0.5 * w + 2 * i, -3 * i - 0.5 * w + 4 * u[..., 0]], axis=-1)


def mooregreitzer(t, x, u, params):
    """Moore-Greitzer compressor (mass flow, pressure rise, stall amplitude); throttle input."""
    phi, psi, r = x[..., 0], x[..., 1], x[..., 2]
    return np.stack([-psi - 1.5 * phi**2 - 0.5 * phi**3 - 3 * phi * r, phi + 1 - u[..., 0],
                     -7 * r**2 - 7 * r * (2 * phi + phi**2)], axis=-1)


def vdp2(t, x, u, params):
    """Two coupled Van der Pol oscillators (mu 1, coupling 0.5), force on the first."""
    p1, v1, p2, v2 = x[..., 0], x[..., 1], x[..., 2], x[..., 3]
    return np.stack([v1, (1 - p1**2) * v1 - p1 + 0.5 * (p2 - p1) + u[..., 0],
                     v2, (1 - p2**2) * v2 - p2 + 0.5 * (p1 - p2)], axis=-1)


def rotpend(t, x, u, params):
    """Rotary pendulum: arm angle and pendulum angle (0 hanging down), their rates; arm torque."""
    th, al, w, wa = x[..., 0], x[..., 1], x[..., 2], x[..., 3]
    acc = 3 * u[..., 0] - 0.2 * w
    return np.stack([w, wa, acc, -9.81 * np.sin(al) + 0.5 * np.cos(al) * acc - 0.05 * wa], axis=-1)


def bergman(t, x, u, params):
    """Bergman minimal model, time in units of 30 min: glucose (mg/dL), remote insulin action (1/min),
    plasma insulin (mU/L); insulin infusion input."""
    G, X, I = x[..., 0], x[..., 1], x[..., 2]
    return 30 * np.stack([-0.03 * (G - 90) - X * G, -0.02 * X + 1e-5 * (I - 10),
                          -0.3 * (I - 10) + u[..., 0]], axis=-1)


def cstr_k(t, x, u, params):
    """The reactor above in kelvin: T = 350 + 50 T', Tj = 300 + 50 Tj', coolant 300 + 20 u'."""
    xn = np.stack([x[..., 0], (x[..., 1] - 350) / 50, (x[..., 2] - 300) / 50], axis=-1)
    d = cstr(t, xn, (u - 300) / 20, params)
    return np.stack([d[..., 0], 50 * d[..., 1], 50 * d[..., 2]], axis=-1)


def tank_cm(t, x, u, params):
    """The quadruple tank above with levels in cm (10 + 20 h) and pump voltages in V (10 u)."""
    d = quadtank(t, (x - 10) / 20, u / 10, params)
    return 20 * d

def pmsm(t, x, u, params):
    """Permanent-magnet synchronous motor (scaled): d- and q-axis currents and speed; d/q voltages."""
    i_d, i_q, w = x[..., 0], x[..., 1], x[..., 2]
    return np.stack([-i_d + w * i_q + u[..., 0], -i_q - w * i_d - 0.5 * w + u[..., 1],
                     0.5 * i_q - 0.2 * w], axis=-1)


def chemostat(t, x, u, params):
    """Chemostat: biomass, substrate, product (Monod growth, yield 0.5, feed 1); dilution rate input."""
    X, S, P = x[..., 0], x[..., 1], x[..., 2]
    mu = S / (0.5 + S)
    D = u[..., 0]
    return np.stack([(mu - D) * X, D * (1 - S) - 2 * mu * X, mu * X - D * P], axis=-1)


def tora(t, x, u, params):
    """Translational oscillator with a rotating actuator (coupling 0.2, light damping); rotor torque."""
    p, v, th, w = x[..., 0], x[..., 1], x[..., 2], x[..., 3]
    eps, c, s = 0.2, np.cos(x[..., 2]), np.sin(x[..., 2])
    spring = -p - 0.1 * v + eps * w**2 * s
    torque = u[..., 0] - 0.1 * w
    den = 1 - eps**2 * c**2
    return np.stack([v, (spring - eps * c * torque) / den, w, (torque - eps * c * spring) / den], axis=-1)


def lorenz96(t, x, u, params):
    """Lorenz-96 with four sites, the forcing as the input."""
    return (np.roll(x, -1, axis=-1) - np.roll(x, 2, axis=-1)) * np.roll(x, 1, axis=-1) - x + u[..., :1]


def arm_hanging(t, x, u, params):
    """The two-link arm under gravity near its hanging equilibrium (the first angle from straight
    down), torques 5 x u."""
    return _arm(x - np.array([np.pi / 2, 0.0, 0.0, 0.0]), 5 * u, 1.0, 9.81)


def ship(t, x, u, params):
    """Ship manoeuvring (scaled): surge and sway speeds, yaw rate; thrust and rudder."""
    su, sv, r = x[..., 0], x[..., 1], x[..., 2]
    thrust, rudder = u[..., 0], u[..., 1]
    return np.stack([thrust - 0.5 * su * np.abs(su) + sv * r,
                     -su * r - 0.8 * sv - 0.3 * sv * np.abs(sv) + 0.2 * su * rudder,
                     -r + 0.5 * su * rudder - 0.1 * sv], axis=-1)


def cartpole_up(t, x, u, params):
    """Cart with an upright pendulum (unstable; angle 0 up), cart 1 kg, bob 0.1 kg, length 0.5 m,
    force 5 x u, light damping."""
    v, th, w = x[..., 1], x[..., 2], x[..., 3]
    s, c = np.sin(th), np.cos(th)
    force, den = 5 * u[..., 0] - 0.1 * v, 1 + 0.1 * s**2
    acc = (force + 0.1 * 0.5 * w**2 * s - 0.1 * 9.81 * s * c) / den
    alpha = (-force * c - 0.1 * 0.5 * w**2 * s * c + 1.1 * 9.81 * s) / (0.5 * den) - 0.05 * w
    return np.stack([v, acc, w, alpha], axis=-1)


def crane(t, x, u, params):
    """Gantry crane: cart position and speed, rope angle (0 hanging) and rate; cart 1 kg, load 0.5
    kg, rope 0.8 m, force 5 x u, cart friction 0.2, rope damping 0.02."""
    v, th, w = x[..., 1], x[..., 2], x[..., 3]
    M, m, l, g = 1.0, 0.5, 0.8, 9.81
    s, c = np.sin(th), np.cos(th)
    f1 = 5 * u[..., 0] - 0.2 * v + m * l * w**2 * s
    f2 = -m * g * l * s - 0.02 * w
    det = m * l**2 * (M + m * s**2)
    acc = (m * l**2 * f1 - m * l * c * f2) / det
    alpha = ((M + m) * f2 - m * l * c * f1) / det
    return np.stack([v, acc, w, alpha], axis=-1)


def vandevusse(t, x, u, params):
    """Van de Vusse reactor (Klatt and Engell's parameters): cA, cB (mol/L), reactor and jacket
    temperature (deg C); inputs F/V (1/h) and jacket heat Q (kJ/h); time in units of 0.2 h."""
    cA, cB, T, Tk = x[..., 0], x[..., 1], x[..., 2], x[..., 3]
    F, Q = u[..., 0], u[..., 1]
    k1 = 1.287e12 * np.exp(-9758.3 / (T + 273.15))
    k3 = 9.043e9 * np.exp(-8560.0 / (T + 273.15))
    heat = k1 * cA * 4.2 + k1 * cB * -11.0 + k3 * cA**2 * -41.85
    dT = F * (104.9 - T) + 866.88 * (Tk - T) / (0.9342 * 3.01 * 10.0) - heat / (0.9342 * 3.01)
    dTk = (Q + 866.88 * (T - Tk)) / (5.0 * 2.0)
    return 0.2 * np.stack([F * (5.1 - cA) - k1 * cA - k3 * cA**2, -F * cB + k1 * cA - k1 * cB, dT, dTk],
                          axis=-1)


def hindmarsh(t, x, u, params):
    """Hindmarsh-Rose neuron (a=1, b=3, c=1, d=5, r=0.006, s=4, xR=-1.6), input current; time x 3."""
    v, y, z = x[..., 0], x[..., 1], x[..., 2]
    return 3 * np.stack([y - v**3 + 3 * v**2 - z + u[..., 0], 1 - 5 * v**2 - y,
                         0.006 * (4 * (v + 1.6) - z)], axis=-1)


def friction2(t, x, u, params):
    """Two masses (1 and 0.5 kg) on a spring (4 N/m, damping 0.1), smooth Coulomb friction 0.3 tanh(v/0.1)
    on the first, force 2 x u on the first."""
    p1, p2, v1, v2 = x[..., 0], x[..., 1], x[..., 2], x[..., 3]
    spring = 4 * (p2 - p1) + 0.1 * (v2 - v1)
    return np.stack([v1, v2, spring - 0.3 * np.tanh(v1 / 0.1) + 2 * u[..., 0], -spring / 0.5], axis=-1)


def seir(t, x, u, params):
    """SEIR epidemic with vaccination rate u (beta 3, sigma 2, gamma 1)."""
    S, E, I = x[..., 0], x[..., 1], x[..., 2]
    inf, vac = 3 * S * I, u[..., 0] * S
    return np.stack([-inf - vac, inf - 2 * E, 2 * E - I, I + vac], axis=-1)

def quartercar(t, x, u, params):
    """Quarter car with a hardening suspension spring: suspension deflection (m), body speed, tyre
    deflection, wheel speed; body 1, wheel 0.15 (per 250 kg), spring 10 d + 20 d^3, damper 1, tyre 100,
    active force 2 x u between body and wheel, flat road."""
    d, vs, zu, vu = x[..., 0], x[..., 1], x[..., 2], x[..., 3]
    force = 10 * d + 20 * d**3 + 1.0 * (vs - vu) - 2 * u[..., 0]
    return np.stack([vs - vu, -force, vu, (force - 100 * zu) / 0.15], axis=-1)


def smib(t, x, u, params):
    """Synchronous machine on an infinite bus, flux-decay model: rotor angle (rad), speed deviation,
    transient EMF; inertia 0.1, damping 0.05, mechanical power 0.8, reactance 0.5, field time constant
    1, field voltage 1.2 + u."""
    delta, w, e = x[..., 0], x[..., 1], x[..., 2]
    return np.stack([w, (0.8 - e * np.sin(delta) / 0.5 - 0.05 * w) / 0.1, -e + 1.2 + u[..., 0]], axis=-1)


def rigidbody(t, x, u, params):
    """A rigid body's angular rates (Euler's equations, inertia diag(1, 2, 3), damping 0.05), three
    torques."""
    w1, w2, w3 = x[..., 0], x[..., 1], x[..., 2]
    return np.stack([(-1 * w2 * w3 - 0.05 * w1 + u[..., 0]) / 1, (2 * w1 * w3 - 0.05 * w2 + u[..., 1]) / 2,
                     (-1 * w1 * w2 - 0.05 * w3 + u[..., 2]) / 3], axis=-1)


def threetank(t, x, u, params):
    """Three tanks: two pumped ones (inflows u1, u2) draining into the middle one by Torricelli's law
    (0.5 sign(h - h3) sqrt|h - h3|), which drains by 0.6 sqrt(h3); levels in m."""
    h1, h2, h3 = x[..., 0], x[..., 1], x[..., 2]
    q13 = 0.5 * np.sign(h1 - h3) * np.sqrt(np.abs(h1 - h3))
    q23 = 0.5 * np.sign(h2 - h3) * np.sqrt(np.abs(h2 - h3))
    return np.stack([u[..., 0] - q13, u[..., 1] - q23, q13 + q23 - 0.6 * np.sqrt(np.maximum(h3, 0))],
                    axis=-1)


def uav(t, x, u, params):
    """A small aircraft's longitudinal flight: airspeed (m/s), flight-path angle, pitch angle (rad), pitch
    rate; 2 kg, wing 0.5 m^2, chord 0.25 m, CL = 0.3 + 5 alpha, CD = 0.03 + 0.05 CL^2, Cm = -0.5 alpha
    - elevator - 10 q c / (2 V); inputs thrust (N) and elevator (rad)."""
    V, gam, th, q = x[..., 0], x[..., 1], x[..., 2], x[..., 3]
    thrust, elev = u[..., 0], u[..., 1]
    alpha, qbar = th - gam, 0.5 * 1.2 * V**2 * 0.5
    cl = 0.3 + 5 * alpha
    lift, drag = qbar * cl, qbar * (0.03 + 0.05 * cl**2)
    moment = qbar * 0.25 * (-0.5 * alpha - elev - 10 * q * 0.25 / (2 * V))
    return np.stack([(thrust * np.cos(alpha) - drag) / 2 - 9.81 * np.sin(gam),
                     (lift + thrust * np.sin(alpha)) / (2 * V) - 9.81 * np.cos(gam) / V, q, moment / 0.1],
                    axis=-1)

def hiv(t, x, u, params):
    """Within-host HIV dynamics (scaled): healthy T cells, infected cells, virus; drug efficacy u in
    [0, 0.8] blocks infection. Production 1, death 0.1, infection 0.5 (1 - u) T V, infected death 1,
    virions 5 per infected cell, clearance 3."""
    T, I, V = x[..., 0], x[..., 1], x[..., 2]
    inf = 0.5 * (1 - u[..., 0]) * T * V
    return np.stack([1 - 0.1 * T - inf, inf - I, 5 * I - 3 * V], axis=-1)


def chua(t, x, u, params):
    """Chua's circuit (scaled) with a smooth cubic diode g(a) = -0.5 a + 0.3 a^3, alpha 3, beta 5, a
    damping 0.5 on the inductor and a source u on the first capacitor."""
    a, b, c = x[..., 0], x[..., 1], x[..., 2]
    g = -0.5 * a + 0.3 * a**3
    return np.stack([3 * (b - a - g) + u[..., 0], a - b + c, -5 * b - 0.5 * c], axis=-1)


def carlateral(t, x, u, params):
    """A car's lateral dynamics at 10 m/s (dynamic bicycle model): lateral speed (m/s), yaw rate
    (rad/s), heading (rad), lateral offset (m); front steering u (rad, scaled by 0.1); mass 1500 kg,
    yaw inertia 2500 kg m^2, axle distances 1.2 / 1.4 m, tyre forces 8000 tanh(8 slip) N."""
    vy, r, psi, y = x[..., 0], x[..., 1], x[..., 2], x[..., 3]
    vx, delta = 10.0, 0.1 * u[..., 0]
    af = delta - (vy + 1.2 * r) / vx
    ar = -(vy - 1.4 * r) / vx
    Ff, Fr = 8000 * np.tanh(8 * af), 8000 * np.tanh(8 * ar)
    return np.stack([(Ff * np.cos(delta) + Fr) / 1500 - vx * r, (1.2 * Ff * np.cos(delta) - 1.4 * Fr) / 2500,
                     r, vy * np.cos(psi) + vx * np.sin(psi)], axis=-1)


def pneumatic(t, x, u, params):
    """A pneumatic cylinder: piston position and speed, chamber pressure difference p (scaled), valve
    opening u in [-1, 1]; flow u sqrt(1 - p sign u) (supply / exhaust), a load spring 2 and damping 0.8."""
    s, v, p = x[..., 0], x[..., 1], x[..., 2]
    flow = u[..., 0] * np.sqrt(np.maximum(1 - p * np.sign(u[..., 0]), 0))
    return np.stack([v, 3 * p - 2 * s - 0.8 * v, 4 * flow - 2 * v], axis=-1)


def pendula(t, x, u, params):
    """Two pendula (length 1, mass 1, damping 0.1) joined by a spring 2 between their bobs' angles,
    each with its own torque: angles and rates, two inputs."""
    a1, a2, w1, w2 = x[..., 0], x[..., 1], x[..., 2], x[..., 3]
    k = 2 * (np.sin(a2) - np.sin(a1)) * np.cos(a1)
    k2 = 2 * (np.sin(a1) - np.sin(a2)) * np.cos(a2)
    return np.stack([w1, w2, -9.81 * np.sin(a1) - 0.1 * w1 + k + u[..., 0],
                     -9.81 * np.sin(a2) - 0.1 * w2 + k2 + u[..., 1]], axis=-1)


def ballplate(t, x, u, params):
    """A ball rolling on a tilting plate: positions and speeds (m, m/s) on two axes, the plate's two
    tilt angles as inputs (rad); (5/7) g sin(tilt) drive, viscous 0.2 and speed-dependent rolling drag
    0.3 |v| v coupling the axes."""
    px, py, vx, vy = x[..., 0], x[..., 1], x[..., 2], x[..., 3]
    speed = np.sqrt(vx**2 + vy**2)
    return np.stack([vx, vy, 5 / 7 * 9.81 * np.sin(u[..., 0]) - 0.2 * vx - 0.3 * speed * vx,
                     5 / 7 * 9.81 * np.sin(u[..., 1]) - 0.2 * vy - 0.3 * speed * vy], axis=-1)


def boost(t, x, u, params):
    """An averaged boost converter behind an LC input filter (scaled): filter capacitor voltage, inductor
    current, output voltage; duty cycle u in [0.2, 0.6]; source 1 through 0.5 ohm, load 2 ohm."""
    vf, i, vo = x[..., 0], x[..., 1], x[..., 2]
    d = u[..., 0]
    return np.stack([4 * ((1 - vf) / 0.5 - i), 5 * (vf - (1 - d) * vo - 0.05 * i),
                     3 * ((1 - d) * i - vo / 2)], axis=-1)


def rooms(t, x, u, params):
    """Two rooms heated by a radiator (deg C / 10): radiator water, room 1 (with the radiator), room 2;
    the valve u in [0, 1] lets in water at 7 (70 deg C); radiator output 0.8 (T_w - T_1)^1.3, walls to 0.5
    (5 deg C) and between the rooms."""
    tw, t1, t2 = x[..., 0], x[..., 1], x[..., 2]
    q = 0.8 * np.maximum(tw - t1, 0) ** 1.3
    return np.stack([2 * u[..., 0] * (7 - tw) - q, q - 0.3 * (t1 - 0.5) - 0.4 * (t1 - t2),
                     0.4 * (t1 - t2) - 0.3 * (t2 - 0.5)], axis=-1)


def quadalt(t, x, u, params):
    """A quadrotor's altitude and roll: height, climb rate, roll angle, roll rate; inputs the thrust
    about hover (g + 3 u1, along the tilted body axis) and the roll torque 5 u2; drag 0.3 and 0.5."""
    z, vz, phi, p = x[..., 0], x[..., 1], x[..., 2], x[..., 3]
    return np.stack([vz, (9.81 + 3 * u[..., 0]) * np.cos(phi) - 9.81 - 0.3 * vz, p, 5 * u[..., 1] - 0.5 * p],
                    axis=-1)


def goodwin(t, x, u, params):
    """Goodwin's gene-regulation loop: mRNA, protein, repressor; transcription 1 / (1 + x3^6) scaled by
    the inducer 1 + u (u in [0, 1]); degradation 0.5 each, translation and its product 1."""
    m, pr, r = x[..., 0], x[..., 1], x[..., 2]
    return np.stack([(1 + u[..., 0]) / (1 + r**6) - 0.5 * m, m - 0.5 * pr, pr - 0.5 * r], axis=-1)


# Written as users write them, for one state at a time (scipy's solve_ivp style) or returning the
# coordinates as rows: koopman-uq calls them on the whole batch (koopman_uq.systems.user).
def reactionwheel(t, x, u, params):
    """A pendulum (angle from hanging, rate) with a reaction wheel (its speed) at its tip; motor torque."""
    th, w, W = x
    return [w, -9.81 * np.sin(th) - 0.05 * w - 0.5 * u[0], 5.0 * u[0] - 0.1 * W]


def windturbine(t, x, u, params):
    """A wind turbine's two-mass drivetrain (scaled): rotor and generator speeds, shaft twist; the
    generator torque as input; aerodynamic torque 1.5 - 0.5 wr^2 at a fixed wind."""
    wr, wg, d = x[0], x[1], x[2]
    shaft = 4.0 * d + 0.5 * (wr - wg)
    return np.array([(1.5 - 0.5 * wr**2 - shaft) / 2.0, (shaft - u[0]) / 0.5, wr - wg])


def cstr_level(t, x, u, params):
    """A stirred tank with a free level: level h, concentration c, temperature T (scaled); inflow q
    (fresh feed of concentration 1 at temperature 0) and cooling Q; outflow 0.5 h; the reaction rate
    0.5 exp(2T / (1 + T)) c."""
    h, c, T = x
    q, Q = u
    rate = 0.5 * np.exp(2 * T / (1 + T)) * c
    return np.array([q - 0.5 * h, q * (1 - c) / h - rate, -q * T / h + 0.8 * rate - Q * T])


def smib_avr(t, x, u, params):
    """A synchronous machine on an infinite bus with flux decay and an exciter (scaled): rotor angle and
    speed, internal voltage E, field voltage F; the voltage reference as input."""
    d, w, E, F = x[0], x[1], x[2], x[3]
    return np.array([w, 5 * (0.6 - E * np.sin(d)) - 0.5 * w, 0.5 * (F - E) - 0.2 * (1 - np.cos(d)),
                     2 * (u[0] - E) - F])


def platoon(t, x, u, params):
    """Two cars: the gap, the leader's and the follower's speeds, the follower's engine force (lag 0.3 s);
    accelerator inputs, quadratic drag; returns its coordinates as rows (n, B)."""
    g, v1, v2, F = x[..., 0], x[..., 1], x[..., 2], x[..., 3]
    return np.array([v1 - v2, u[..., 0] - 0.05 * v1**2 - 0.1, F - 0.05 * v2**2 - 0.1, (u[..., 1] - F) / 0.3])


# Batch 6 (session 26), in more users' styles: for batches only (x[:, i]), np.clip / np.tanh
# non-smoothness, Hill functions, exp(-M) drug effects.
def battery(t, x, u, params):
    """A lithium cell (scaled): state of charge s, polarisation voltage v over an RC pair whose
    resistance falls with temperature, temperature T above ambient; the current I (discharge > 0)."""
    s, v, T = x[0], x[1], x[2]
    current = u[0]
    r1 = 0.5 * np.exp(-T)
    heat = 0.3 * current**2 * (0.2 + np.exp(-T))
    return np.array([-0.2 * current, (current - v / r1) / 2.0, heat - 0.2 * T])


def servo(t, x, u, params):
    """A DC servo (scaled): angle, speed, armature current; a saturating amplifier (gain 2, limits
    +-1.2), Coulomb friction smoothed by tanh, an unbalanced load; the voltage command."""
    th, w, i = x[..., 0], x[..., 1], x[..., 2]
    volts = np.clip(2.0 * u[..., 0], -1.2, 1.2)
    return np.stack([w, 2.0 * i - 0.2 * w - 0.3 * np.tanh(20.0 * w) - 0.5 * np.sin(th),
                     (volts - i - 0.5 * w) / 0.2], axis=-1)


def repressilator(t, x, u, params):
    """Three genes repressing each other in a ring (proteins p1-p3, Hill coefficient 2); an inducer
    adds to the first gene's expression."""
    p1, p2, p3 = x
    return [2.0 / (1 + p3**2) - p1 + 0.5 * u[0], 2.0 / (1 + p1**2) - p2, 2.0 / (1 + p2**2) - p3]


def tumor(t, x, u, params):
    """Tumour-immune-normal cells under chemotherapy (de Pillis-style, scaled, rates x 3): tumour T,
    immune I, normal N, drug M; the dose rate; the kill fraction 1 - exp(-M)."""
    T, I, N, M = np.moveaxis(x, -1, 0)
    kill = 1 - np.exp(-M)
    return np.stack([1.5 * T * (1 - T) - 3.0 * I * T - 0.9 * kill * T,
                     1.0 + 0.03 * I * T / (0.3 + T) - 0.6 * I - 3.0 * I * T - 0.6 * kill * I,
                     3.0 * N * (1 - N) - 3.0 * T * N - 0.3 * kill * N,
                     u[..., 0] - 3.0 * M], axis=-1)


def vessel(t, x, u, params):
    """A surface vessel following a line (scaled), written for batches only: surge speed U, yaw rate r,
    heading psi, cross-track offset y; thrust and rudder; quadratic drag."""
    U, r, psi, y = x[:, 0], x[:, 1], x[:, 2], x[:, 3]
    thrust, rudder = u[:, 0], u[:, 1]
    return np.stack([thrust - 0.4 * U * np.abs(U), 0.8 * U * rudder - 1.2 * r - 0.3 * r * np.abs(r), r,
                     U * np.sin(psi)], axis=1)

'''
BOX = {"unicycle": ("-1:1,-1:1,-1:1", "-1:1,-1:1"), "cstr": ("0:1,-1:1,-1:1", "-1:1"),
       "rossler": ("-1:1,-1:1,-1:1", "-1:1"), "drone": ("-1:1,-1:1,-1:1", "-1:1,-1:1"),
       "duffing2": ("-1:1,-1:1,-1:1,-1:1", "-1:1"), "ballbeam": ("-1:1,-1:1,-0.5:0.5,-1:1", "-1:1"),
       "arm": ("-1:1,-1:1,-1:1,-1:1", "-1:1,-1:1"), "arm_flat": ("-1:1,-1:1,-1:1,-1:1", "-1:1,-1:1"),
       # added after the tube's defaults were set, and not tuned on (see the module docstring)
       "motorpend": ("-1:1,-1:1,-1:1", "-1:1"), "quadtank": ("0.2:1,0.2:1,0.2:1,0.2:1", "0:1,0:1"),
       "bicycle": ("-1:1,-1:1,-1:1,-1:1", "-1:1,-1:1"), "flexjoint": ("-1:1,-1:1,-1:1,-1:1", "-1:1"),
       "lotka": ("0.2:1,0.2:1,0.2:1", "-1:1"),
       # added on 2026-12-21 and run once, as they are (see the module docstring)
       "acrobot": ("-1:1,-1:1,-1:1,-1:1", "-1:1"), "masschain": ("-1:1,-1:1,-1:1,-1:1", "-1:1"),
       "sir": ("0.5:1,0.01:0.2,0:0.3", "0:1"),
       # added on 2026-12-21 (session 12) and run once, as they are; the last two in physical units
       "dcmotor": ("-1:1,-1:1,-1:1", "-1:1"), "mooregreitzer": ("-1:1,-1:1,0:1", "0:2"),
       "vdp2": ("-1:1,-1:1,-1:1,-1:1", "-1:1"), "rotpend": ("-1:1,-1:1,-1:1,-1:1", "-1:1"),
       "bergman": ("80:200,0:0.02,10:50", "0:10"),
       "cstr_k": ("0:1,300:400,250:350", "280:320"), "tank_cm": ("14:30,14:30,14:30,14:30", "0:10,0:10"),
       # added on 2026-12-21 (session 15) and run once, as they are (see the module docstring)
       "pmsm": ("-1:1,-1:1,-1:1", "-1:1,-1:1"), "chemostat": ("0.1:0.5,0.1:1,0:0.5", "0.1:0.6"),
       "tora": ("-1:1,-1:1,-1:1,-1:1", "-1:1"), "lorenz96": ("-1:1,-1:1,-1:1,-1:1", "0:2"),
       # added on 2026-12-21 (session 15, later) and run once, as they are
       "arm_hanging": ("-0.5:0.5,-0.5:0.5,-1:1,-1:1", "-1:1,-1:1"),
       "ship": ("0.2:1,-0.3:0.3,-0.3:0.3", "0:1,-1:1"),
       "cartpole_up": ("-0.5:0.5,-0.5:0.5,-0.3:0.3,-0.5:0.5", "-1:1"),
       # added on 2026-12-21 (session 19), written before any run, and run once, as they are
       "crane": ("-1:1,-0.5:0.5,-0.5:0.5,-1:1", "-1:1"),
       "vandevusse": ("1:3,0.5:1.1,110:135,105:130", "5:35,-8500:0"),
       "hindmarsh": ("-1.5:1.5,-8:0,1:2", "0:2"),
       "friction2": ("-1:1,-1:1,-1:1,-1:1", "-1:1"),
       "seir": ("0.6:0.95,0:0.1,0.01:0.2,0:0.2", "0:0.5"),
       # added on 2026-12-21 (session 20), written before any run, and run once, as they are
       "quartercar": ("-0.2:0.2,-1:1,-0.02:0.02,-1:1", "-1:1"),
       "smib": ("0.1:0.7,-3:3,1:1.4", "-0.3:0.3"),
       "rigidbody": ("-1:1,-1:1,-1:1", "-1:1,-1:1,-1:1"),
       "threetank": ("0.2:1,0.2:1,0.1:0.6", "0:0.5,0:0.5"),
       "uav": ("13:17,-0.15:0.15,-0.1:0.2,-0.5:0.5", "0:6,-0.2:0.2"),
       # added on 2026-12-25 (session 24), written before any run, and run once, as they are
       "hiv": ("5:10,0:0.5,0:1", "0:0.8"), "chua": ("-1:1,-0.5:0.5,-1:1", "-1:1"),
       "carlateral": ("-0.5:0.5,-0.3:0.3,-0.2:0.2,-1:1", "-1:1"),
       "pneumatic": ("-0.5:0.5,-1:1,-0.5:0.5", "-1:1"),
       "pendula": ("-0.5:0.5,-0.5:0.5,-1:1,-1:1", "-2:2,-2:2"),
       # added on 2026-12-25 (session 24, later), written before any run, and run once, as they are
       "ballplate": ("-1:1,-1:1,-0.5:0.5,-0.5:0.5", "-0.2:0.2,-0.2:0.2"),
       "boost": ("0.6:1,0.2:1,0.8:1.6", "0.2:0.6"), "rooms": ("1:6,1:2.5,1:2.5", "0:1"),
       "quadalt": ("-1:1,-1:1,-0.3:0.3,-1:1", "-1:1,-1:1"), "goodwin": ("0:2,0:2,0:2", "0:1"),
       # added on 2026-12-25 (session 25), written before any run in users' styles, and run once
       "reactionwheel": ("-1:1,-1:1,-2:2", "-1:1"), "windturbine": ("0.5:1.5,0.5:1.5,-0.2:0.2", "0:1"),
       "cstr_level": ("0.5:1.5,0:1,0:1", "0.2:0.8,0:1"),
       "smib_avr": ("0.3:0.9,-1:1,0.8:1.2,0.8:1.2", "0.8:1.3"),
       "platoon": ("0.5:1.5,0.5:1.5,0.5:1.5,0:0.5", "-0.5:0.5,-0.5:0.5"),
       # added on 2026-12-25 (session 26), written before any run in more users' styles, and run once
       "battery": ("0.2:0.9,-0.2:0.2,0:0.5", "-1:1"), "servo": ("-1:1,-1:1,-1:1", "-1:1"),
       "repressilator": ("0.2:1.5,0.2:1.5,0.2:1.5", "0:1"),
       "tumor": ("0.1:0.6,0.1:1,0.5:1,0:1", "0:2"),
       "vessel": ("0.2:1.2,-0.5:0.5,-0.8:0.8,-1:1", "0:1,-1:1")}
MODULE = "kuq_unseen_systems"


def cli(env, *args) -> float:
    t0 = time.perf_counter()
    out = subprocess.run([sys.executable, "-m", "koopman_uq.cli", *map(str, args)], capture_output=True,
                         text=True, env=env)
    if out.returncode != 0:
        raise SystemExit(f"koopman-uq {' '.join(map(str, args))} failed:\n{out.stderr[-2000:]}")
    return time.perf_counter() - t0


def _floats(row, key):
    return float(row[key]) if row.get(key, "") not in ("", "inf") else np.inf


def run(name: str, work: Path, env, options=()) -> None:
    from koopman_uq.certify.certificate import load_certificate
    from koopman_uq.data import TrajectorySet
    from koopman_uq.evaluation import heldout_trajectories
    from koopman_uq.systems.base import simulate
    from koopman_uq.systems.registry import system_from_record
    from koopman_uq.systems.signals import box_square_wave

    d = work / name
    d.mkdir(parents=True, exist_ok=True)
    x0_box, input_box = BOX[name]
    spec = ["--system", f"{MODULE}:{name}", "--x0-box", x0_box, "--input-box", input_box]
    cli(env, "simulate", *spec, "--trajectories", 1000, "--steps", 200, "--seed", 0,
        "--out", d / "data.npz")
    cli(env, "fit", "--data", d / "data.npz", "--model", "edmd", "--out", d / "m")
    t_cert = cli(env, "certify", "--model", d / "m", "--data", d / "data.npz", "--no-progress",
                 *[a for o in options for a in ("--option", o)])
    data = TrajectorySet.load(d / "data.npz")
    X = data.x.reshape(-1, data.n_states)
    quarter = float(np.linalg.norm(X.max(axis=0) - X.min(axis=0))) / 4
    lo = np.array([float(b.split(":")[0]) for b in x0_box.split(",")])
    hi = np.array([float(b.split(":")[1]) for b in x0_box.split(",")])
    rng = np.random.default_rng(7)
    rows, t_pred = [], 0.0
    for i in range(5):
        x0 = ",".join(f"{v:.4f}" for v in rng.uniform(lo, hi))
        cli(env, "simulate", *spec, "--x0", x0, "--signal", "square", "--steps", 200,
            "--out", d / f"t{i}.npz")
        t_pred = max(t_pred, cli(env, "predict", "--model", d / "m", "--truth", d / f"t{i}.npz",
                                 "--out", d / f"p{i}.csv"))
        with open(d / f"p{i}.csv") as fh:
            table = list(csv.DictReader(fh))
        names = [k[:-5] for k in table[0] if k.endswith("_true")]
        err = np.array([np.linalg.norm([float(r[k]) - float(r[k + "_true"]) for k in names]) for r in table])
        r_sound = np.array([_floats(r, "radius") for r in table])
        r_cal = np.array([_floats(r, "radius_calibrated") for r in table])
        ok = r_sound <= quarter
        finite = np.isfinite(r_sound)
        rows.append({"r<=D/4 s": round(float(np.argmin(ok) if not ok.all() else ok.size) * data.dt, 2),
                     "finite at 0": bool(finite[0]),
                     "inside where finite": bool(np.all(err[finite] <= r_sound[finite])),
                     "calibrated at every step": bool(np.isfinite(r_cal).all()),
                     "steps inside calibrated": round(float(np.mean(err <= r_cal)), 3)})
    tube = load_certificate(d / "m").methods["reach-kd"]
    system = system_from_record(data.system)
    mix = heldout_trajectories(200, 200, 777, system, data.dt)
    x0 = np.random.default_rng(778).uniform(*system.x0_box, size=(100, system.n_states))
    wave = box_square_wave(200, data.dt, system.input_box, kind="korda")
    u = np.broadcast_to(wave, (100, 200, system.n_inputs))
    square = simulate(system, x0, np.array(u), data.dt)
    checks = {}
    for label, trajs in (("mix", mix), ("square", square)):
        c = [tube.check_assumption(None, trajs.x[j], trajs.u[j]) for j in range(trajs.n_trajectories)]
        checks[label] = (sum(a.n_violations for a in c), sum(a.n_checked for a in c),
                         sum(a.n_violations > 0 for a in c))
    print(f"\n{name} ({data.n_states} states): D/4 = {quarter:.3g}, certify {t_cert:.0f} s, "
          f"predict <= {t_pred:.1f} s", flush=True)
    for i, row in enumerate(rows):
        print(f"  test {i}: {row}")
    for label, (bad, n, traj) in checks.items():
        print(f"  check on fresh {label} trajectories: {bad} of {n} steps failed, on {traj} trajectories")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--systems", default=",".join(BOX))
    ap.add_argument("--work", default="/tmp/kuq_unseen_flow")
    ap.add_argument("--option", action="append", default=[], help="passed to certify (repeatable)")
    args = ap.parse_args()
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    (work / f"{MODULE}.py").write_text(SYSTEMS_MODULE)
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(work), os.environ.get("PYTHONPATH", "")]))
    sys.path.insert(0, str(work))
    print(f"load before: {os.getloadavg()}")
    for name in args.systems.split(","):
        run(name, work, env, args.option)
    print(f"\nload after: {os.getloadavg()}")


if __name__ == "__main__":
    main()
