"""`reproduce` on a reduced configuration: this checkout's engine against another checkout (the baseline).

Runs the same configuration (``--config``, merged over the packaged defaults like `reproduce`) with
the baseline's code (``--baseline SRC``: the ``src`` folder of an older checkout, e.g. from
``git archive f89c8ae src | tar -x -C /tmp/base``; it runs in-process, as it did) and with this
checkout at ``--workers 1`` and ``--workers N``, each in a fresh interpreter, one after another, and
prints wall time, CPU time of all processes, peak memory and the per-stage totals of each manifest,
with the ratios against the baseline. Medians of ``--repeats`` on a shared machine; the load is printed.

    python benchmarks/reproduce_engine.py --baseline /tmp/base/src --config benchmarks/reproduce_medium.toml
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

RUN = """
import sys
from koopman_uq.experiments import load_config, run_reproduction
config = load_config(sys.argv[1] or None, quick=sys.argv[4] == "1")
kw = {} if sys.argv[3] == "baseline" else {"workers": int(sys.argv[3].rsplit(":", 1)[-1])}
run_reproduction(config, sys.argv[2], **kw)
"""


def run(label: str, config: str, out: Path, src: str | None, workers: str, quick: bool) -> dict:
    env = dict(os.environ)
    if src is not None:
        env["PYTHONPATH"] = src + os.pathsep + env.get("PYTHONPATH", "")
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-c", RUN, config or "", str(out), workers, "1" if quick else "0"],
                   env=env, check=True,
                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    manifest = json.loads((out / "manifest.json").read_text())
    totals: dict[str, float] = dict(manifest.get("stage_totals_s") or {})  # shared stages in their group
    if not totals:
        for name, sec in manifest["timings_s"].items():
            group = name.split("/", 1)[0]
            totals[group] = totals.get(group, 0.0) + sec
    return {"label": label, "wall": wall, "cpu": cpu, "peak_mib": after.ru_maxrss / 1024, "totals": totals,
            "failures": len(manifest.get("failures", []))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--baseline", required=True, help="src folder of the baseline checkout")
    ap.add_argument("--config", default="", help="TOML merged over the packaged paper.toml")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--quick", action="store_true", help="the [quick] sections (like reproduce --quick)")
    ap.add_argument("--no-serial", action="store_true", help="skip this checkout's --workers 1 run")
    ap.add_argument("--baseline-workers", type=int, default=None,
                    help="run the baseline with --workers N (a baseline with the engine; default in-process)")
    args = ap.parse_args()
    print(f"load at start {os.getloadavg()}; cores {len(os.sched_getaffinity(0))}; "
          f"config {args.config or 'default'}")
    base = ("baseline (in-process)", args.baseline, "baseline") if args.baseline_workers is None else \
        (f"baseline --workers {args.baseline_workers}", args.baseline, f"baseline:{args.baseline_workers}")
    variants = [base, ("engine --workers 1", None, "1"),
                (f"engine --workers {args.workers}", None, str(args.workers))]
    if args.no_serial:
        del variants[1]
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        for label, src, workers in variants:
            reps = [run(label, args.config, Path(tmp) / f"{workers.replace(':', '-')}-{i}", src, workers,
                        args.quick)
                    for i in range(args.repeats)]
            med = {k: statistics.median(r[k] for r in reps) for k in ("wall", "cpu", "peak_mib")}
            results.append({**reps[0], **med})
    base = results[0]
    print("| variant | wall s | ratio | CPU s (all processes) | peak RSS MiB (largest child) | failures |")
    print("|---|---|---|---|---|---|")
    for r in results:
        print(f"| {r['label']} | {r['wall']:.1f} | {base['wall'] / r['wall']:.2f}x | {r['cpu']:.1f} | "
              f"{r['peak_mib']:.0f} | {r['failures']} |")
    groups = sorted({g for r in results for g in r["totals"]}, key=lambda g: -base["totals"].get(g, 0.0))
    print("\nper-stage totals (sum of the stage wall times; with workers they overlap):")
    print("| stage | " + " | ".join(r["label"] for r in results) + " |")
    print("|---|" + "---|" * len(results))
    for g in groups:
        print(f"| {g} | " + " | ".join(f"{r['totals'].get(g, 0.0):.1f}" for r in results) + " |")
    print(f"load at end {os.getloadavg()}")


if __name__ == "__main__":
    main()
