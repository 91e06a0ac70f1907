"""``report.md``: rendered from a run folder (config, manifest, results, tables, figures), never by
recomputing. The verdict is computed from ``results.json``.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from koopman_uq.experiments.reference import DEVIATIONS
from koopman_uq.io import write_text
from koopman_uq.report.summary import summary
from koopman_uq.report.tables import all_tables, certified_entry, fmt

FIGURE_CAPTIONS = {
    "predictions": "Predictions of x1 and x2 against the truth for every model (paper Fig. 1).",
    "phase_plane_paper": "Phase plane with the paper's set D (paper Fig. 3): paper-mrpi where the invariant "
                         "set exists, else the paper's finite-horizon box tube.",
    "phase_plane_sound": "Phase plane with our default sound set D.",
    "phase_plane_calibrated": "Phase plane with the calibrated (probabilistic, path-wise) set D.",
    "radius_vs_error": "Radius of D for every tube method against the actual error (log axis).",
    "evaluation": "Coverage and tightness on held-out trajectories.",
}


def _load(run_dir: Path, name: str) -> dict:
    path = run_dir / name
    return json.loads(path.read_text(encoding="utf-8")) if path.is_file() else {}


def verdict(results: dict) -> list[str]:
    """Plain-language statements about coverage and tightness, computed from the results."""
    lines: list[str] = []
    dt = (results.get("test") or {}).get("dt", 0.01)
    horizon = (results.get("test") or {}).get("n_steps", 0) * dt
    by_method: dict[str, list[tuple[str, dict]]] = {}
    for m in results.get("models", {}).values():
        c = certified_entry(m)
        if not c or c.get("status") != "ok":
            continue
        for name, t in (c.get("methods") or {}).items():
            by_method.setdefault(name, []).append((m["label"], t))
    if not by_method:
        return ["No model was certified, so there is no set D to judge (see the failures below)."]
    certified = [c for m in results.get("models", {}).values()
                 if (c := certified_entry(m)) and c.get("status") == "ok"]
    n_inv = sum(1 for c in certified if c.get("invariant_exists"))
    missing = ""
    if n_inv < len(certified):
        missing = (": where it is missing the paper's set D (paper-mrpi) does not exist, and the finite-"
                   "horizon tube of the paper's box W (paper-box) is what remains of its method")
    lines.append(f"- **The paper's invariant set** R(alpha, s) exists for {n_inv} of {len(certified)} "
                 f"certified model(s){missing}.")
    for name, items in by_method.items():
        guarantee = items[0][1].get("guarantee", "")
        kind = {"sound": "sound: a guarantee under its stated assumption",
                "calibrated": f"calibrated: probabilistic, level {items[0][1].get('level')}",
                "estimate": "estimate: no guarantee, shown for comparison"}.get(guarantee, guarantee)
        always = [lbl for lbl, t in items if t["coverage"].get("first_violation_s") is None]
        left = [(lbl, t["coverage"]["first_violation_s"]) for lbl, t in items
                if t["coverage"].get("first_violation_s") is not None]
        finite = [(lbl, t) for lbl, t in items if t.get("first_infinite_s") is None]
        useful = [(lbl, t["horizon_s"]) for lbl, t in items]
        ratios = [t["coverage"]["median_ratio"] for _, t in items if t["coverage"].get("median_ratio")]
        fractions = [t["coverage"]["fraction_inside"] for _, t in items]
        s = f"- **{name}** ({kind}): "
        vacuous = [lbl for lbl, t in items if t.get("first_infinite_s") == 0.0]
        if vacuous and len(vacuous) == len(items):
            s += (f"D has no finite radius from the first step on, for all {len(items)} model(s): the "
                  "set is vacuous on this trajectory. ")
            lines.append(s)
            continue
        if not left:
            s += f"the true state stayed inside D at every step of the {horizon:g} s test for all " \
                 f"{len(items)} certified model(s). "
        else:
            s += (f"the true state stayed inside D for {len(always)} of {len(items)} model(s); "
                  "it left D for " + ", ".join(f"{lbl} at {tt:g} s" for lbl, tt in left) + " (inside at "
                  f"{min(fractions):.1%} to {max(fractions):.1%} of the steps). ")
            if guarantee == "calibrated":
                s += "A calibrated set promises coverage only on average over trajectories (per step or " \
                     "path-wise at its level), so exits on a single trajectory are not a contradiction. "
            elif guarantee == "sound":
                s += "**A sound set was left: its stated assumption must have been violated on this " \
                     "trajectory** (see its assumption check in the evaluation). "
        if len(finite) < len(items):
            s += (f"D is unbounded (no finite radius) somewhere on the horizon for "
                  f"{len(items) - len(finite)} model(s). ")
        if ratios:
            lo, hi = min(ratios), max(ratios)
            s += f"Tightness: the radius is a median {fmt(lo)}" + (f" to {fmt(hi)}" if hi != lo else "") + \
                 " times the actual error. "
        hs = [h for _, h in useful]
        span = fmt(min(hs), 2) + (f" to {fmt(max(hs), 2)}" if max(hs) != min(hs) else "")
        s += f"The radius stays below 1.0 for {span} s."
        lines.append(s)
    held = _heldout_by_method(results)
    for name, recs in held.items():
        cov = [r["path_coverage"] for r in recs if isinstance(r.get("path_coverage"), int | float)]
        viol = [r["check_violations"] for r in recs if isinstance(r.get("check_violations"), int)]
        if not cov:
            continue
        text = (f"- **{name}** on the {results.get('evaluation_data', {}).get('n_trajectories')} held-out "
                f"trajectories: path coverage {min(cov):.1%}" + (f" to {max(cov):.1%}" if max(cov) != min(cov)
                                                                 else "") + f" over {len(cov)} model(s)")
        if viol:
            text += f"; its assumption check found {sum(viol)} violating step(s) in total"
        guarantee = next((r.get("guarantee") for r in recs if r.get("guarantee")), "")
        if guarantee == "sound" and min(cov) < 1.0:
            text += (". **The true state left this sound set on some held-out trajectories: its assumption "
                     "did not hold there** (the guarantee is conditional on it)")
        lines.append(text + ".")
    sound = {name: items for name, items in by_method.items() if items[0][1].get("guarantee") == "sound"}
    if sound:
        best = max(sound, key=lambda n: (np.median([t["horizon_s"] for _, t in sound[n]]), n))
        med = float(np.median([t["horizon_s"] for _, t in sound[best]]))
        text = (f"- **In short:** the sound set that stays useful longest on this trajectory is **{best}** "
                f"(median over models: radius below 1.0 for {fmt(med, 2)} s of {horizon:g} s)")
        paper = by_method.get("paper-box")
        if paper and best != "paper-box":
            pmed = float(np.median([t["horizon_s"] for _, t in paper]))
            r_end = [t["radius"][-1] for _, t in paper]
            r_end = [np.inf if r is None else r for r in r_end]
            text += (f"; the paper's box tube stays below 1.0 for {fmt(pmed, 2)} s and ends at a median "
                     f"radius of {fmt(float(np.median(r_end)))}")
        lines.append(text + ".")
    return lines


def render_report(run_dir: str | os.PathLike) -> str:
    """The text of report.md for a run folder."""
    run_dir = Path(run_dir)
    results = _load(run_dir, "results.json")
    manifest = _load(run_dir, "manifest.json")
    toml_path = run_dir / "config.toml"
    config_toml = (toml_path.read_text(encoding="utf-8") if toml_path.is_file()
                   else json.dumps(_load(run_dir, "config.json"), indent=2))
    env = manifest.get("environment", {})
    failures = results.get("failures", [])
    out: list[str] = []
    name = results.get("config_name", "?")
    out += [f"# koopman-uq reproduction: `{name}`", ""]
    status = "all stages succeeded" if not failures else f"{len(failures)} stage(s) failed"
    cmd = " ".join(manifest.get("command") or [])
    out += [f"Status: **{status}**. Started {manifest.get('started_utc', '?')} UTC; command `{cmd}`; "
            f"wall time {fmt(manifest.get('wall_s'), 1)} s (without the final rendering).", ""]
    if name == "quick":
        out += ["> This is a `--quick` run: the same pipeline on reduced sizes. Its numbers are a smoke "
                "test, not the paper's experiment.", ""]
    out += summary(results, manifest)  # the answer first (report/summary.py), then the details

    # what was run
    out += ["## What was run", ""]
    d = results.get("data") or {}
    if d:
        sp = d["split"]
        out += [f"- Data: `{d.get('source')}` with seed {d.get('seed')}: {d.get('n_trajectories')} "
                f"trajectories x {d.get('n_steps')} steps of {d.get('dt')} s ({d.get('n_pairs')} pairs "
                f"within trajectories), input sign {d.get('input_sign')}; split {sp['fractions']} by "
                f"trajectory with seed {sp['seed']} -> {sp['n_trajectories']} trajectories (train, "
                f"validation, test). Saved as `{d.get('file')}`."]
    t = results.get("test") or {}
    if t:
        out += [f"- Test trajectory: x0 = {t.get('x0')}, signal `{t.get('signal')}`, {t.get('n_steps')} "
                f"steps ({t.get('n_steps', 0) * t.get('dt', 0.01):g} s); metrics over "
                f"{t.get('horizons_s')} s."]
    cfg = _load(run_dir, "config.json")
    if cfg.get("certify"):
        c = cfg["certify"]
        methods = c.get('methods') or 'all registered'
        out += [f"- Certification (koopman_uq.certify.certify): methods {methods}, "
                f"Lipschitz solver `{c.get('lipschitz_solver')}`, tubes precomputed for {c.get('max_steps')} "
                f"steps; W and r_max on the training split (checked on validation); calibrated tubes "
                + (f"calibrated on {c.get('calibration_trajectories')} fresh trajectories of the test's "
                   f"length (seed {c.get('calibration_seed')}, never used for fitting or evaluation)."
                   if c.get("calibration") == "heldout" else
                   f"calibrated on the `{c.get('calibration')}` split.")]
    if cfg.get("evaluation", {}).get("enabled"):
        e = cfg["evaluation"]
        out += [f"- Evaluation (koopman_uq.evaluation): {e.get('n_trajectories')} held-out trajectories, "
                f"seed {e.get('seed')}, options {e.get('options')}."]
    for mname, m in results.get("models", {}).items():
        seeds = [int(k) for k in m.get("seeds", {})]
        certs = [int(k) for k in m.get("certification") or {}]
        out.append(f"- `{mname}` ({m['label']}): `{m['kind']}` with {json.dumps(m.get('params'))}; seeds "
                   f"{seeds}; certified seed(s) {certs}; model folders `models/{mname}-seed<k>/`.")
    v = env.get("versions", {})
    git = env.get("git", {})
    out += ["", "Versions: " + ", ".join(f"{k} {val}" for k, val in v.items() if val) + ".",
            f"Git revision `{git.get('revision')}`"
            + (" (working tree had local changes)" if git.get("dirty") else "")
            + f"; platform {env.get('platform')}, {env.get('cpu_count')} CPUs"
            + (f", torch threads {env['torch_threads']}" if env.get("torch_threads") else "") + ".", ""]
    timings = manifest.get("timings_s", {})
    if timings:
        cpu = manifest.get("cpu_timings_s", {})
        load = (manifest.get("load_average") or {}).get("end")
        eng = manifest.get("engine") or {}
        out += ["Time per stage: wall clock, and CPU time of the process that ran it (all threads; on a "
                "machine shared with other work the wall time grows, the CPU time much less); stages ran "
                f"{'in this process' if eng.get('kind') != 'dask' else 'as Dask tasks'} with "
                f"{eng.get('workers', 1)} worker(s) at once, so their sum exceeds the run's wall time"
                + (f"; load average (1, 5, 15 min) at the end: {load}" if load else "") + ".", "",
                "| stage | status | wall [s] | CPU [s] |", "|---|---|---|---|"]
        status = manifest.get("stages", {})
        for k, sec in timings.items():
            c = cpu.get(k)
            out.append(f"| {k} | {status.get(k, {}).get('status', '?')} | {sec:.1f} | "
                       + ("" if c is None else f"{c:.1f}") + " |")
        total = sum(timings.values())
        total_cpu = sum(cpu.values()) if cpu else None
        out += [f"| **total of the stages above** | | **{total:.1f}** | "
                + ("" if total_cpu is None else f"**{total_cpu:.1f}**") + " |", ""]
    out += ["<details><summary>Resolved configuration (config.toml)</summary>", "", "```toml",
            config_toml.rstrip(), "```", "", "</details>", ""]

    # tables
    out += ["## Results", ""]
    for table in all_tables(results):
        md = run_dir / "tables" / f"{table.name}.md"
        text = md.read_text(encoding="utf-8") if md.is_file() else table.to_markdown()
        out += [text, f"(also as [`tables/{table.name}.tex`](tables/{table.name}.tex))", ""]

    out += fit_diagnostics(results)

    # figures
    figs = sorted((run_dir / "figures").glob("*.png")) if (run_dir / "figures").is_dir() else []
    if figs:
        out += ["## Figures", ""]
        order = list(FIGURE_CAPTIONS)
        figs.sort(key=lambda p: order.index(p.stem) if p.stem in order else len(order))
        for p in figs:
            out += [f"![{p.stem}](figures/{p.name})", "",
                    f"*{FIGURE_CAPTIONS.get(p.stem, p.stem)}* ([PDF](figures/{p.stem}.pdf))", ""]

    # verdict
    out += ["## Verdict", "", "Did the true state stay inside the sets D on the test trajectory, and how "
            "tight were they? (computed from results.json)", ""]
    out += verdict(results) + [""]
    assumptions = {}
    for m in results.get("models", {}).values():
        c = certified_entry(m)
        for name, tube in ((c or {}).get("methods") or {}).items():
            if tube.get("assumption"):
                assumptions.setdefault(name, tube["assumption"])
    if assumptions:
        out += ["What each set guarantees, and under which assumption:", ""]
        out += [f"- **{k}**: {a}" for k, a in assumptions.items()] + [""]

    from koopman_uq.experiments.stages import with_timings
    from koopman_uq.report.noise import noise_markdown

    noise_timings = (manifest.get("section_timings") or {}).get("noise")
    out += noise_markdown(with_timings(results.get("noise"), noise_timings))  # --- hook: issue 11 ---

    # deviations
    out += ["## Deviations from the paper, and why", ""]
    devs = list(DEVIATIONS) + config_deviations(cfg)
    out += [f"{i}. **{title}.** {text}" for i, (title, text) in enumerate(devs, 1)]
    notes = _engineer_notes(results)
    if notes:
        out += ["", "Notes reported by the certification and tube methods in this run:", ""]
        out += [f"- {n}" for n in notes]
    out.append("")

    no_set = [(k, s) for k, s in (results.get("stages") or {}).items() if s.get("status") == "does not exist"]
    if no_set:
        out += ["Sets that provably do not exist for a model (a finding, not a failure of the run):", ""]
        out += [f"- `{k}`: {s.get('error')}" for k, s in no_set] + [""]

    if (results.get("control") or {}).get("summary"):  # issue 12: the closed-loop page (failed: see Failures)
        from koopman_uq.experiments.stages import with_timings
        from koopman_uq.report.control import render_control_section

        timings = (manifest.get("section_timings") or {}).get("control")
        out += render_control_section(with_timings(results["control"], timings))

    # failures
    out += ["## Failures", ""]
    if failures:
        out += ["Every stage that failed is listed; the run went on with the other models.", "",
                "| stage | error |", "|---|---|"]
        out += [f"| {f['stage']} | {str(f.get('error')).replace('|', '/')} |" for f in failures]
    else:
        out.append("None: every stage succeeded.")
    skipped = [(k, s) for k, s in (results.get("stages") or {}).items() if s.get("status") == "skipped"]
    if skipped:
        out += ["", "Skipped stages: " + "; ".join(f"{k} ({s.get('error')})" for k, s in skipped) + "."]
    out.append("")
    return "\n".join(out)


def fit_diagnostics(results: dict) -> list[str]:
    """A table of what the fits report about themselves (from results.json, per model and seed)."""
    rows = []
    for m in results.get("models", {}).values():
        for seed, e in m.get("seeds", {}).items():
            if e.get("status") != "ok":
                rows.append(f"| {m['label']} | {seed} | failed: {str(e.get('error'))[:60]} | | | | |")
                continue
            f = e.get("fit") or {}
            ls = f.get("lstsq") if isinstance(f.get("lstsq"), dict) else f
            stop = f.get("stopped")
            iters = f.get("iterations")
            stopped = (stop or "—") + (f" after {iters} it." if iters else "")
            loss = fmt(f.get("best_validation_loss"), 3, none="—")
            cond = fmt(ls.get("condition"), 3, none="—")
            rows.append(f"| {m['label']} | {seed} | {stopped} | {loss} | {cond} | {ls.get('rank', '—')} "
                        f"| {fmt(e.get('spectral_radius'), 6)} |")
    if not rows:
        return []
    return ["Fit diagnostics (as the models report them):", "",
            "| model | seed | training stopped | best validation loss | cond. of the least squares | rank "
            "| spectral radius of A |", "|---|---|---|---|---|---|---|", *rows, ""]


def _heldout_by_method(results: dict) -> dict[str, list[dict]]:
    from koopman_uq.report.tables import _records

    out: dict[str, list[dict]] = {}
    for per_seed in (results.get("evaluation") or {}).values():
        for entry in per_seed.values():
            if entry.get("status") != "ok":
                continue
            for r in _records(entry.get("table")):
                if not r.get("error") and r.get("method"):
                    out.setdefault(str(r["method"]), []).append(r)
    return out


def config_deviations(cfg: dict) -> list[tuple[str, str]]:
    """Deviations that follow from this run's configuration (computed from config.json)."""
    out: list[tuple[str, str]] = []
    if not cfg:
        return out
    c = cfg.get("certify", {})
    if c.get("calibration") == "heldout":
        out.append(("Calibration trajectories",
                    f"The conformal tubes need calibration trajectories as long as the test "
                    f"({cfg['test']['n_steps']} steps) while the data set's are {cfg['data']['n_steps']} "
                    f"steps: {c.get('calibration_trajectories')} fresh trajectories (seed "
                    f"{c.get('calibration_seed')}) are simulated for calibration, distinct from the "
                    f"{cfg['evaluation']['n_trajectories']} evaluation trajectories (seed "
                    f"{cfg['evaluation']['seed']})."))
    a = cfg.get("autoencoder", {})
    if a.get("enabled"):
        seeds = {t: a[t]["seeds"] for t in ("reconstruction", "koopman") if a[t]["enabled"]}
        if any(len(v) < 3 for v in seeds.values()):
            out.append(("Seeds", "Seeds per training mode: " + ", ".join(f"{t} {v}" for t, v in seeds.items())
                        + " (fewer than the 3 of the full design, to keep the default run within its "
                          "time budget on 2 cores; set autoencoder.<mode>.seeds to run more)."))
        for t in ("reconstruction", "koopman"):
            opts = a[t].get("options") or {}
            if opts:
                kw = ", ".join(f"{k} = {v}" for k, v in opts.items())
                sub = "".join(text for key, text in _OPTION_NOTES.items() if key in opts) or "."
                out.append((f"Autoencoder options ({t})", f"Non-default training keywords: {kw}{sub}"))
    return out


# what the non-default training keywords of paper.toml mean for the table (report's method notes)
_OPTION_NOTES = {
    "subsample": ". `subsample` trains the network on that many training trajectories (seeded); the least "
                 "squares for Phi, Gamma still use every training pair.",
    "state_stride": ". `state_stride` takes the reconstruction loss over every that-many-th state of every "
                    "training trajectory (validation and the least squares use all states).",
    "max_iter": " (`max_iter`: the number of L-BFGS iterations, or of Adam epochs in the koopman mode's "
                "joint phase; the reproduction's koopman budget is shorter than the class default of 20 "
                "epochs to keep the run within 5 minutes on 2 cores: benchmarks/autoencoder_table.py "
                "gives the full-budget figures).",
}


def _engineer_notes(results: dict) -> list[str]:
    seen: list[str] = []
    for m in results.get("models", {}).values():
        c = certified_entry(m) or {}
        for w in c.get("warnings", []) or []:
            s = f"{m['label']}: {w}"
            if s not in seen:
                seen.append(s)
        for name, tube in (c.get("methods") or {}).items():
            for w in tube.get("warnings", []) or []:
                s = f"{m['label']}, {name}: {w}"
                if s not in seen:
                    seen.append(s)
    return seen[:40]


def write_report(run_dir: str | os.PathLike) -> Path:
    """Write ``run_dir/report.md`` (atomically)."""
    return write_text(Path(run_dir) / "report.md", render_report(run_dir))
