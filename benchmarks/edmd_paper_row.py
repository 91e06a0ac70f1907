"""EDMD on the paper's test vs the paper's Table I row, over seeds (mean, spread, range).

    .venv/bin/python benchmarks/edmd_paper_row.py [--seeds 10] [--json out.json]

Seed s: data ``paper_dataset(seed=s)``, its by-trajectory 70/20/10 split with seed s (fit on the train
part), RBF centers ``EDMD(random_state=s)``. Tests: x0 = [-0.1, -0.5], Korda's square wave (switching
every 0.3 s) and the 0.3 s-period variant, 7 s and 3 s horizons. Metrics per state: ME = max |err|,
MSE = mean err^2 over steps 0..T (k = 0 included). Paper (EDMD row, 7 s): ME 0.350 / 0.497, MSE 0.013 / 0.028.
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from koopman_uq.metrics import prediction_errors
from koopman_uq.models.edmd import EDMD
from koopman_uq.systems import paper_dataset, paper_test

PAPER = {"ME": [0.350, 0.497], "MSE": [0.013, 0.028]}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, default=10)
    p.add_argument("--json", dest="json_path", default=None)
    args = p.parse_args(argv)
    tests = {"korda": paper_test("korda", 700), "period": paper_test("period", 700)}
    rows: dict[str, list] = {}
    for seed in range(args.seeds):
        train = paper_dataset(seed=seed).split((0.7, 0.2, 0.1), seed=seed)[0]
        for kernel in ("r2logr", "rlogr"):
            model = EDMD(kernel=kernel, random_state=seed, n_threads=1).fit(train)
            for sig, tt in tests.items():
                x_hat = model.predict(tt.x[0, 0], tt.u[0]).x
                for steps in (700, 300):
                    e = prediction_errors(tt.x[0, : steps + 1], x_hat[: steps + 1])
                    rows.setdefault(f"{kernel} {sig} {steps * 0.01:g}s", []).append(e["ME"] + e["MSE"])
    out = {}
    print(f"{'case':>22}  {'':>5} {'ME x1':>8} {'ME x2':>8} {'MSE x1':>8} {'MSE x2':>8}")
    print(f"{'paper (7 s)':>22}  {'':>5} {0.350:8.3f} {0.497:8.3f} {0.013:8.4f} {0.028:8.4f}")
    for case, r in rows.items():
        r = np.array(r)
        stats = {"mean": r.mean(0), "std": r.std(0, ddof=1), "min": r.min(0), "max": r.max(0)}
        out[case] = {k: v.tolist() for k, v in stats.items()} | {"per_seed": r.tolist()}
        for k, v in stats.items():
            label = case if k == "mean" else ""
            print(f"{label:>22}  {k:>5} {v[0]:8.3f} {v[1]:8.3f} {v[2]:8.4f} {v[3]:8.4f}")
    if args.json_path:
        with open(args.json_path, "w", encoding="utf-8") as fh:
            json.dump({"paper": PAPER, "seeds": args.seeds, "cases": out}, fh, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
