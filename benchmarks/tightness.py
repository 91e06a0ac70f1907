"""Tube tightness benchmark: every tube method on EDMD and the autoencoders, paper setup.

Trains the models on the paper's data set (train split of ``split((0.7, 0.2, 0.1), seed=0)``), fits
the tube methods (residual sets and cell models on the train split; the reach margins and the
conformal tubes from 1000 separate fresh trajectories, seed 1), then evaluates on the paper's test
trajectory and on fresh held-out trajectories (seed 2). Prints Markdown tables.

    .venv/bin/python benchmarks/tightness.py [--models edmd,ae20,ae60,ae100] [--n-eval 50]
        [--n-cal 1000] [--methods hull,reach,conformal-step,conformal-path] [--model-dir DIR]
        [--json OUT.json] [--reanchor 50]

``--model-dir DIR`` loads ``DIR/<name>`` (a folder written by ``koopman-uq fit``) instead of training.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from koopman_uq.evaluation import evaluate_tubes, heldout_trajectories
from koopman_uq.systems.datasets import paper_dataset, paper_test
from koopman_uq.tubes.base import tube_method_class


def build_model(name: str, train, validation, model_dir: Path | None):
    if model_dir is not None and (model_dir / name).is_dir():
        from koopman_uq.models import load_model

        return load_model(model_dir / name)
    if name == "edmd":
        from koopman_uq.models.edmd import EDMD

        return EDMD().fit(train)
    if name.startswith("ae"):
        from koopman_uq.models.autoencoder import AutoencoderKoopman

        return AutoencoderKoopman(hidden=int(name[2:])).fit(train, validation)
    raise SystemExit(f"unknown model {name!r}: use edmd or aeNN (e.g. ae60)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--models", default="edmd,ae20,ae60,ae100")
    ap.add_argument("--methods", default="reach,hull,conformal-step,conformal-path")
    ap.add_argument("--n-eval", type=int, default=50)
    ap.add_argument("--n-cal", type=int, default=1000)
    ap.add_argument("--max-steps", type=int, default=700)
    ap.add_argument("--model-dir", type=Path, default=None)
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--reanchor", type=int, default=50, help="re-anchored reach row every N steps (0: off)")
    args = ap.parse_args()

    data = paper_dataset(seed=0)
    train, val, _ = data.split((0.7, 0.2, 0.1), seed=0)
    test = paper_test()
    cal = heldout_trajectories(args.n_cal, 700, seed=1)
    fresh = heldout_trajectories(args.n_eval, 700, seed=2)
    out = {}
    for name in args.models.split(","):
        t0 = time.perf_counter()
        model = build_model(name, train, val, args.model_dir)
        t_fit = time.perf_counter() - t0
        methods, fit_times = {}, {}
        for mname in args.methods.split(","):
            t1 = time.perf_counter()
            cls = tube_method_class(mname)
            kw = {"max_steps": args.max_steps} if mname == "hull" else {}
            calib = cal  # held-out trajectories (seed 1): conformal scores and the reach margins
            methods[mname] = cls(**kw).fit(model, train, calib)
            fit_times[mname] = time.perf_counter() - t1
        print(f"\n## {name}: model fit {t_fit:.1f} s; tube fits "
              + ", ".join(f"{k} {v:.1f} s" for k, v in fit_times.items()), flush=True)
        for label, trajs in (("paper test", test), (f"{args.n_eval} held-out", fresh)):
            table = evaluate_tubes(model, methods, trajs, model_name=name, description=label,
                                   reanchor_steps=args.reanchor or None)
            print(f"\n### {name} on the {label} ({table.time_s:.1f} s)\n")
            print(table.to_markdown(), flush=True)
            for r in table.rows:
                if r.warnings:
                    print(f"- {r.method}: {r.warnings[0]}")
            out[f"{name}/{label}"] = table.to_dict()
        if "reach" in methods:
            print(f"- reach margin: {methods['reach'].margin_:.4g} ({methods['reach'].margin_source_})")
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
