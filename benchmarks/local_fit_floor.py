"""What no partition can beat: the residual box of a local model fitted on the data nearest a test.

For a system that `benchmarks/unseen_flow.py` has run (its work folder holds ``data.npz``, the fitted
model ``m`` with its certificate and the tests ``t0.npz``...), per test and step k (0, 10, 30, 60, 100)
along the true trajectory: the ``--neighbours`` fit pairs nearest the true state (the pairs of all the
data's trajectories, not only its training split, and the reach-kd tube's simulated ones inside their
box, as `certify` joins them; distances in units of the data box's range), the reach-kd leaf model
(its features, ridge 1e-6) fitted on them, and the largest residual of that fit over them: the
per-step half-width a leaf of that many pairs around the test would get before any margin.

Also how far the EDMD prediction itself is from the truth (the sound radius is measured from the
prediction, so it can never be smaller), on the tests and on 50 more square-wave tests (x0 uniform in
the system's box, seed 9): on how many it passes a quarter of the training box's diagonal (D/4, the
issue-10 line) within 1 s, where no sound radius can stay below it; and how much the true system
stretches a small perturbation of x0 under the test's input over 1 s (what any reach set multiplies
its per-step widths by).

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/local_fit_floor.py --work /tmp/kuq_unseen_flow \
        --systems arm,arm_flat [--neighbours 600]

Measured 2026-12-21 (the flow's data, 600 neighbours; median (range) over 5 tests x 5 steps):

    system          box per step          EDMD above D/4 in 1 s   stretch in 1 s   reach-kd r <= D/4
    acrobot         0.002 (0.0004-0.013)  12 of 50                7.4x             0.29-0.69 s
    gravity arm     0.017 (0.0014-0.62)    3 of 50                6x               0.03-0.26 s
    horizontal arm  0.00033 (2e-5-0.001)   0 of 50                1.2x             1.0-2.0 s
    quadruple tank  1.4e-6                 0 of 50                0.73x            2.0 s
    mass chain      3e-8                   0 of 50                1.3x             1.19-2.0 s
    epidemic        5e-8                   0 of 50                2x               2.0 s
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

STEPS = (0, 10, 30, 60, 100)


def run(d: Path, neighbours: int) -> None:
    from koopman_uq.certify.calibration import simulated_tube_data
    from koopman_uq.certify.certificate import load_certificate
    from koopman_uq.data import TrajectorySet
    from koopman_uq.models import load_model
    from koopman_uq.systems.base import simulate
    from koopman_uq.systems.registry import system_from_record
    from koopman_uq.systems.signals import box_square_wave

    data = TrajectorySet.load(d / "data.npz")
    model = load_model(d / "m")
    cert = load_certificate(d / "m")
    tube = cert.methods["reach-kd"]
    system = system_from_record(data.system)
    record = cert.splits["calibration_data"]
    if "tube_data" in record:  # the tube data certify drew (none where it did not simulate)
        tube.tube_data = simulated_tube_data(system, data.n_steps, int(record["seed"]),
                                             int(record["tube_data"]["n_trajectories"]), data.dt).data
    p, _ = tube._fit_and_margin_pairs(data, None)  # all the data's trajectories: a floor, not the fit
    X = data.x.reshape(-1, data.n_states)
    scale = X.max(axis=0) - X.min(axis=0)
    quarter = float(np.linalg.norm(scale)) / 4
    tree = cKDTree(p.x / scale)
    boxes, own, err_1s, stretch = [], [], [], []
    tests = sorted(d.glob("t[0-9]*.npz"))
    for path in tests:
        t = TrajectorySet.load(path)
        x, u = t.x[0], t.u[0]
        for k in STEPS:
            idx = tree.query(x[k] / scale, neighbours)[1]
            F = tube._phi(p.x[idx], p.u[idx])
            theta = tube._ridge_fit(p.x[idx], p.u[idx], p.x_next[idx], F, p.x[idx].min(axis=0),
                                    p.x[idx].max(axis=0), (1e-6,))[0]
            boxes.append(float(np.abs(p.x_next[idx] - F @ theta).max()))
            own.append(float(np.abs(x[k + 1] - tube._phi(x[k:k + 1], u[k:k + 1]) @ theta).max()))
        steps = min(100, u.shape[0])
        roll = model.predict(x[0], u[:steps])
        err_1s.append(float(np.linalg.norm(roll.x - x[:steps + 1], axis=1).max()))
        base = simulate(system, x[None, 0], u[None, :steps], data.dt).x[0, -1]
        grow = [np.linalg.norm(simulate(system, x[None, 0] + 1e-6 * np.eye(data.n_states)[i],
                                        u[None, :steps], data.dt).x[0, -1] - base) / 1e-6
                for i in range(data.n_states)]
        stretch.append(max(grow))
    x0 = np.random.default_rng(9).uniform(*system.x0_box, size=(50, data.n_states))
    wave = box_square_wave(100, data.dt, system.input_box, kind="korda")
    more = simulate(system, x0, np.array(np.broadcast_to(wave, (50, 100, data.n_inputs))), data.dt)
    passed = sum(np.linalg.norm(model.predict(more.x[j, 0], more.u[j]).x - more.x[j], axis=1).max() > quarter
                 for j in range(50))
    q = lambda v: f"{np.median(v):.2g} ({np.min(v):.2g}-{np.max(v):.2g})"  # noqa: E731
    print(f"{d.name} ({data.n_states} states, {len(tests)} tests, D/4 = {quarter:.3g}): per-step residual "
          f"box of a fit on the {neighbours} nearest pairs {q(boxes)}, the test's own residual under it "
          f"{q(own)}; EDMD error's largest in the first 1 s {q(err_1s)} (above D/4 within 1 s on {passed} of "
          f"50 more tests); a perturbation of x0 stretched {q(stretch)}x in 1 s", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", default="/tmp/kuq_unseen_flow", help="benchmarks/unseen_flow.py's --work")
    ap.add_argument("--systems", default="arm,arm_flat")
    ap.add_argument("--neighbours", type=int, default=600)
    args = ap.parse_args()
    sys.path.insert(0, args.work)  # the flow's systems module, for the data's provenance record
    for name in args.systems.split(","):
        run(Path(args.work) / name, args.neighbours)


if __name__ == "__main__":
    main()
