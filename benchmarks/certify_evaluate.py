"""The certify and evaluation stages of the default `reproduce`, this checkout against a baseline, on
models already trained.

Every fit of the run is replaced by loading the model a finished run folder holds (``--models RUN``,
e.g. ``runs/paper`` of a default `make reproduce`), so that the run is the default pipeline minus the
training: data, calibration and held-out trajectories, every certificate (1000 calibration
trajectories x 700 steps), every evaluation (50 held-out trajectories x 700 steps), the sections,
figures and report, on ``--workers`` Dask workers. The baseline is the ``src`` folder of an older
checkout (``git archive cec3aa3 src | tar -x -C /tmp/base``) with its own default configuration.
Each variant runs in a fresh interpreter, one after another; printed: wall time, CPU time of all
processes, peak memory of the largest process, and the certify and evaluation totals (task wall and
CPU seconds, from the manifests), with ratios against the baseline and the machine load.

    python benchmarks/certify_evaluate.py --baseline /tmp/base/src --models runs/paper
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

# Installed in every process of the run (the Dask workers too) through sitecustomize: the fit stage
# loads the model instead of training it.
LOADER = '''
import os
if os.environ.get("KUQ_BENCH_MODELS"):
    import numpy as np
    from koopman_uq.experiments import stages as _st

    def _load_fit(spec, seed, data, test, config, progress=None, pretrained=None):
        from koopman_uq.models import load_model

        folder = os.path.join(os.environ["KUQ_BENCH_MODELS"], "models", f"{spec.name}-seed{seed}")
        model = load_model(folder)
        x_true, u_test = test.value.x[0], test.value.u[0]
        rollout = model.predict(x_true[0], u_test)
        x_hat = np.asarray(rollout.x, dtype=float)
        record = {"status": _st.OK, "model_dir": f"models/{spec.name}-seed{seed}",
                  "metrics": _st.trajectory_metrics(x_true, x_hat, test.value.dt,
                                                    config["test"]["horizons_s"]),
                  "spectral_radius": float(model.spectral_radius), "n_lifted": int(model.n_lifted_),
                  "fit": {}}
        return _st.Produced(record=record, value=(model, rollout), info={"fit_info": {}})

    _st.fit_stage = _load_fit
'''

RUN = """
import json, resource, sys
from koopman_uq.experiments import load_config, run_reproduction
config = load_config(None)
run_reproduction(config, sys.argv[1], workers=int(sys.argv[2]))
peak = max(resource.getrusage(w).ru_maxrss for w in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN))
open(sys.argv[3], "w").write(json.dumps(peak / 1024))
"""


def run(label: str, src: str | None, models: Path, out: Path, workers: int, site: Path) -> dict:
    env = dict(os.environ, KUQ_BENCH_MODELS=str(models.resolve()))
    env["PYTHONPATH"] = os.pathsep.join([str(site)] + ([src] if src else []) + [env.get("PYTHONPATH", "")])
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    load = os.getloadavg()
    t0 = time.perf_counter()
    peak_file = out.parent / f"{out.name}.peak"
    subprocess.run([sys.executable, "-c", RUN, str(out), str(workers), str(peak_file)], env=env, check=True,
                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    m = json.loads((out / "manifest.json").read_text())

    def total(timings: dict, groups: tuple[str, ...]) -> float:
        return sum(v for k, v in timings.items() if k.split("/", 1)[0] in groups)

    cert, evl = ("certify", "model_free_tubes"), ("evaluation", "reach_sets")
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return {"label": label, "wall": wall, "cpu": cpu,
            "peak_mib": json.loads(peak_file.read_text()),  # the largest process of this variant
            "load": [round(v, 2) for v in (*load, *os.getloadavg())],
            "certify": total(m["timings_s"], cert), "certify_cpu": total(m["cpu_timings_s"], cert),
            "evaluation": total(m["timings_s"], evl), "evaluation_cpu": total(m["cpu_timings_s"], evl),
            "figures": m["timings_s"].get("figures", 0.0), "failures": len(m.get("failures", [])),
            "run_wall": m["wall_s"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--baseline", required=True, help="src folder of the baseline checkout")
    ap.add_argument("--models", required=True, help="a finished default run folder (its models/)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--only", choices=("both", "baseline", "this"), default="both")
    args = ap.parse_args()
    print(f"load at start {os.getloadavg()}; cores {len(os.sched_getaffinity(0))}; models {args.models}")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        site = Path(tmp) / "site"
        site.mkdir()
        (site / "sitecustomize.py").write_text(LOADER)
        variants = [("baseline", args.baseline), ("this checkout", None)]
        variants = [v for v in variants if args.only == "both" or v[0].startswith(args.only)]
        for label, src in variants:
            rows.append(run(label, src, Path(args.models), Path(tmp) / label.replace(" ", "-"), args.workers,
                            site))
    base = rows[0]
    print(f"| variant (--workers {args.workers}) | wall s | ratio | CPU s (all processes) | peak RSS MiB | "
          "certify task s (CPU) | evaluation task s (CPU) | eval+certify ratio | figures s | failures | "
          "load start / end |")
    print("|---|" + "---|" * 10)
    for r in rows:
        both, base_both = r["certify"] + r["evaluation"], base["certify"] + base["evaluation"]
        print(f"| {r['label']} | {r['wall']:.1f} | {base['wall'] / r['wall']:.2f}x | {r['cpu']:.1f} | "
              f"{r['peak_mib']:.0f} | {r['certify']:.1f} ({r['certify_cpu']:.1f}) | "
              f"{r['evaluation']:.1f} ({r['evaluation_cpu']:.1f}) | {base_both / both:.2f}x | "
              f"{r['figures']:.1f} | {r['failures']} | {r['load'][:3]} / {r['load'][3:]} |")
    print(f"load at end {os.getloadavg()}")


if __name__ == "__main__":
    main()
