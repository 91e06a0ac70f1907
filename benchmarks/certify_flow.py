"""The README flow on every built-in system and on a user's module:function: `certify` without
`--calibration`, simulated calibration (the reproduction's) against the data's own held-out trajectories.

Per system: `simulate` 1000 x 200 (dt 0.01, i.i.d. inputs in the system's box), `fit --model edmd`, then
`certify` twice: ``--calibration-source simulated`` (1000 fresh trajectories, seed 2024, `--max-steps`
long: the default 700) and ``--calibration-source heldout`` (the 300 validation + test trajectories,
200 steps: the baseline). Each certificate is then used by `predict --truth` on a square-wave test from
an x0 inside the domain, over ``--test-steps`` (default 200 = 2 s, the data's length) and over 700
steps, and on 2 x ``--fresh`` fresh trajectories (seed 777, x0 in the domain, once under i.i.d. inputs
like the data, once under the square wave) for the calibrated tube's path coverage. Prints one table
row per (system, source): calibrated radius present at how many steps of the long test, coverage of
the truth by ``radius_calibrated`` on the 2 s test, path coverage on the fresh trajectories, median
calibrated radius at 1 s, the default sound tube's horizon (radius <= 1) on the 2 s test and whether
the truth stayed inside it, `certify` wall and CPU time, and the peak memory of the largest child
process so far (the first `certify` of the row's system dominates); the ratio rows compare simulated
to held-out.

    OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 nice -n 10 .venv/bin/python benchmarks/certify_flow.py \
        [--systems vanderpol,lorenz,cartpole,quadrotor,user] [--work /tmp/certify_flow] [--fresh 200] \
        [--methods reach,conformal-path,conformal-step]
"""

from __future__ import annotations

import argparse
import csv
import os
import resource
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np

TEST_X0 = {"vanderpol": "-0.1,-0.5", "lorenz": "0.3,-0.2,0.1", "cartpole": "0.2,0.3,-0.2,0.5",
           "quadrotor": "0.2,-0.3,0.05,0.1,-0.2,0.1", "user": "0.4,-0.5,0.2"}
USER_MODULE = '''
"""A pendulum driven by a DC motor (angle, rate, motor current): a system the project does not ship."""
import numpy as np


def f(t, x, u, params):
    th, om, cur = x[..., 0], x[..., 1], x[..., 2]
    return np.stack([om, -4.0 * np.sin(th) - 0.5 * om + 2.0 * cur, -5.0 * cur + 5.0 * u[..., 0]], axis=-1)
'''
USER_ARGS = ["--system", "kuq_bench_motor:f", "--x0-box", "-1:1,-1:1,-1:1", "--input-box", "-1:1"]


def cli(*args, env=None):
    """Run `koopman-uq ARGS` in a child process: (wall s, cpu s, peak RSS MiB of the child, stdout)."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    out = subprocess.run([sys.executable, "-m", "koopman_uq.cli", *map(str, args)], capture_output=True,
                         text=True, env=env)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if out.returncode != 0:
        raise SystemExit(f"koopman-uq {' '.join(map(str, args))} failed:\n{out.stderr}")
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return wall, cpu, after.ru_maxrss / 1024, out.stdout


def read_prediction(path, names):
    with open(path) as fh:
        rows = list(csv.DictReader(fh))
    x_hat = np.array([[float(r[n]) for n in names] for r in rows])
    x = np.array([[float(r[n + "_true"]) for n in names] for r in rows])
    col = lambda key: np.array([float(r[key]) if r[key] else np.inf for r in rows])  # noqa: E731
    return np.linalg.norm(x - x_hat, axis=1), col("radius"), col("radius_calibrated")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--systems", default="vanderpol,lorenz,cartpole,quadrotor,user")
    ap.add_argument("--work", type=Path, default=Path("/tmp/certify_flow"))
    ap.add_argument("--test-steps", type=int, default=200)
    ap.add_argument("--fresh", type=int, default=200)
    ap.add_argument("--methods", default="", help="comma list of tube methods to certify (default: all)")
    args = ap.parse_args()
    method_args = [a for m in filter(None, args.methods.split(",")) for a in ("--method", m)]
    from koopman_uq.data import TrajectorySet
    from koopman_uq.models import load_model

    args.work.mkdir(parents=True, exist_ok=True)
    (args.work / "kuq_bench_motor.py").write_text(textwrap.dedent(USER_MODULE))
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(args.work), os.environ.get("PYTHONPATH", "")])}
    print(f"load average at start: {os.getloadavg()}")
    header = ("| system | calibration | cal. steps of 700 | truth in cal. (2 s) | path cov. fresh random / "
              "square | cal. radius 1 s | sound horizon (2 s) | truth in sound | certify wall s | cpu s | "
              "peak MiB |")
    print(header)
    print("|" + "---|" * (header.count("|") - 1))
    for system in args.systems.split(","):
        sys_args = USER_ARGS if system == "user" else ["--system", system]
        d = args.work / system
        d.mkdir(exist_ok=True)
        cli("simulate", *sys_args, "--trajectories", 1000, "--steps", 200, "--seed", 0,
            "--out", d / "data.npz", env=env)
        cli("fit", "--data", d / "data.npz", "--model", "edmd", "--threads", 1, "--out", d / "model", env=env)
        names = load_model(d / "model").state_names_
        for steps in (args.test_steps, 700):
            cli("simulate", *sys_args, "--x0", TEST_X0[system], "--signal", "square", "--steps", steps,
                "--out", d / f"truth{steps}.npz", env=env)
        for signal in ("random", "square"):
            cli("simulate", *sys_args, "--trajectories", args.fresh, "--steps", args.test_steps,
                "--seed", 777, "--signal", signal, "--out", d / f"fresh-{signal}.npz", env=env)
        fresh = {s: TrajectorySet.load(d / f"fresh-{s}.npz") for s in ("random", "square")}
        rows = {}
        for source in ("simulated", "heldout"):
            wall, cpu, peak, _ = cli("certify", "--model", d / "model", "--data", d / "data.npz",
                                     "--calibration-source", source, "--no-progress", *method_args,
                                     env=env)
            cli("predict", "--model", d / "model", "--truth", d / f"truth{args.test_steps}.npz",
                "--out", d / "p2.csv", env=env)
            cli("predict", "--model", d / "model", "--truth", d / "truth700.npz", "--out", d / "p7.csv",
                env=env)
            err, rad, cal = read_prediction(d / "p2.csv", names)
            _, _, cal7 = read_prediction(d / "p7.csv", names)
            covered = [_path_coverage(d, fresh[s], names, env) for s in ("random", "square")]
            above = np.flatnonzero(~(rad <= 1.0))
            horizon = (max(above[0] - 1, 0) if above.size else rad.size - 1) * 0.01
            fin = np.isfinite(rad)
            rows[source] = (int(np.isfinite(cal7).sum()), float(np.mean(err <= cal)), covered,
                            float(cal[min(100, cal.size - 1)]), horizon,
                            bool(np.all(err[fin] <= rad[fin])), wall, cpu, peak)
            r = rows[source]
            print(f"| {system} | {source} | {r[0]}/701 | {r[1]:.1%} | {r[2][0]:.1%} / {r[2][1]:.1%} | "
                  f"{r[3]:.3g} | {r[4]:.2f} s | {r[5]} | {r[6]:.1f} | {r[7]:.1f} | {r[8]:.0f} |", flush=True)
        s, h = rows["simulated"], rows["heldout"]
        print(f"| {system} | ratio sim/held | {s[0] / max(h[0], 1):.2f} | | | {s[3] / h[3]:.2f} | | | "
              f"{s[6] / h[6]:.2f} | {s[7] / h[7]:.2f} | |", flush=True)
    print(f"load average at end: {os.getloadavg()}")


def _path_coverage(d, fresh, names, env) -> float:
    """Fraction of the fresh trajectories inside the path-wise calibrated tube at every step."""
    from koopman_uq.certify.certificate import load_certificate
    from koopman_uq.models import load_model

    model = load_model(d / "model")
    tube = load_certificate(d / "model").methods["conformal-path"]
    inside = 0
    for i in range(fresh.n_trajectories):
        roll = model.predict(fresh.x[i, 0], fresh.u[i])
        r = tube.radius(model, fresh.x[i, 0], fresh.u[i], roll).radius
        inside += bool(np.all(np.linalg.norm(fresh.x[i] - np.asarray(roll.x), axis=1) <= r))
    return inside / fresh.n_trajectories


if __name__ == "__main__":
    main()
