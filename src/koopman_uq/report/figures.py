"""Figures from a run folder (``results.json`` + ``arrays.npz``). Plot functions return a Figure;
`write_figures` saves PNG and PDF under ``figures/``. Figures are built with ``matplotlib.figure.Figure``
directly (Agg canvas), so no global pyplot state or display is touched.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure
from matplotlib.patches import Circle

from koopman_uq.report.tables import certified_entry, fmt

GROUP_TITLES = {"edmd": "EDMD (Korda & Mezic)", "reconstruction": "Autoencoders, paper training",
                "koopman": "Autoencoders, prediction-trained"}
PALETTE = ("#d62728", "#1f77b4", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b", "#e377c2", "#17becf")
METHOD_STYLE = {"paper-mrpi": ("#7f7f7f", ":"), "paper-box": ("#8c564b", "--"), "hull": ("#1f77b4", "-"),
                "reach": ("#2ca02c", "-"), "reach-kd": ("#17becf", "-"), "conformal-step": ("#ff7f0e", "-."),
                "conformal-path": ("#d62728", "-.")}


def _radius(values) -> np.ndarray:
    return np.array([np.inf if v is None else v for v in values], dtype=float)


def _first_ok_seed(model: dict) -> str | None:
    for seed, entry in model.get("seeds", {}).items():
        if entry.get("status") == "ok":
            return seed
    return None


def plot_predictions(results: dict, arrays) -> Figure:
    """Paper Fig. 1: x1 and x2 against the truth for every model (first successful seed), one row
    per model family."""
    t, x = arrays["test/t"], arrays["test/x"]
    groups = [g for g in ("edmd", "reconstruction", "koopman")
              if any(m["group"] == g for m in results["models"].values())]
    n_rows = max(len(groups), 1)
    fig = Figure(figsize=(12, 3.0 * n_rows + 0.6), layout="constrained")
    axes = fig.subplots(n_rows, 2, squeeze=False, sharex=True)
    names = results.get("data", {}).get("state_names") or ["x1", "x2"]
    lim = [(x[:, i].min() - 0.5 * np.ptp(x[:, i]), x[:, i].max() + 0.5 * np.ptp(x[:, i])) for i in range(2)]
    for r, g in enumerate(groups):
        models = [(n, m) for n, m in results["models"].items() if m["group"] == g]
        for i in range(2):
            ax = axes[r, i]
            ax.plot(t, x[:, i], color="black", lw=2.0, label="true")
            for j, (name, m) in enumerate(models):
                seed = _first_ok_seed(m)
                key = f"pred/{name}/seed{seed}"
                if seed is None or key not in arrays:
                    ax.plot([], [], color=PALETTE[j % len(PALETTE)], label=f"{m['label']}: fit failed")
                    continue
                xh = arrays[key][:, i]
                ax.plot(t, xh, color=PALETTE[j % len(PALETTE)], lw=1.4, ls=("--", "-.", ":")[j % 3],
                        label=f"{m['label']} (seed {seed})")
            ax.set_ylim(*lim[i])
            ax.set_ylabel(names[i])
            ax.set_title(f"{GROUP_TITLES.get(g, g)}: {names[i]}", fontsize=10)
            ax.grid(alpha=0.3)
            if i == 1:
                ax.legend(fontsize=8, loc="upper right")
    for ax in axes[-1]:
        ax.set_xlabel("t [s]")
    fig.suptitle("Multi-step prediction on the test trajectory (only x0 and the input are given)")
    return fig


def pick_method(entry: dict, want: str) -> str | None:
    """The tube method to draw: ``want`` may be a method name, "sound" (the certificate's default),
    "paper" (paper-mrpi where finite somewhere, else paper-box) or "calibrated" (conformal-path)."""
    methods = entry.get("methods") or {}
    if want == "sound":
        d = entry.get("default_method")
        if d in methods:
            return d
        sound = [n for n, t in methods.items() if t.get("guarantee") == "sound" and not n.startswith("paper")]
        return sound[0] if sound else None
    if want == "paper":
        mrpi = methods.get("paper-mrpi")
        if mrpi and any(v is not None for v in mrpi.get("radius", [])):
            return "paper-mrpi"
        return "paper-box" if "paper-box" in methods else None
    if want == "calibrated":
        for n in ("conformal-path", "conformal-step"):
            if n in methods:
                return n
        return None
    return want if want in methods else None


DRAW_LIMIT = 10.0  # a set wider than this many times the orbit's extent is annotated, not drawn


def plot_phase_plane(results: dict, arrays, which: str = "sound") -> Figure:
    """Paper Fig. 3: the phase plane over the test horizon, with the sets D drawn at the configured
    times around the prediction. A disk up to the orbit's extent is filled; up to DRAW_LIMIT times the
    extent it is outlined (it covers the window); beyond that, or where D is infinite, it is not drawn
    and the panel says so. Every panel lists the radii at the set times."""
    t, x = arrays["test/t"], arrays["test/x"]
    dt = float(t[1] - t[0]) if t.size > 1 else 0.01
    set_times = results["test"]["set_times_s"]
    models = [(n, m) for n, m in results["models"].items() if certified_entry(m) is not None]
    n = max(len(models), 1)
    cols = min(n, 4)
    rows = int(np.ceil(n / cols))
    fig = Figure(figsize=(max(4.4 * cols, 10.0), 5.0 * rows + 0.8), layout="constrained")
    axes = fig.subplots(rows, cols, squeeze=False)
    extent = float(max(np.ptp(x[:, 0]), np.ptp(x[:, 1])))
    center = 0.5 * (x.min(axis=0) + x.max(axis=0))
    half = 0.7 * extent
    names = results.get("data", {}).get("state_names") or ["x1", "x2"]
    for ax in axes.flat[n:]:
        ax.set_axis_off()
    shown = []
    for ax, (name, m) in zip(axes.flat, models, strict=False):
        entry = certified_entry(m)
        ax.plot(x[:, 0], x[:, 1], color="black", lw=1.5, label="true")
        ax.plot(*x[0], marker="*", ms=14, color="green", ls="none", label="x0")
        ax.set_xlim(center[0] - half, center[0] + half)
        ax.set_ylim(center[1] - half, center[1] + half)
        ax.set_aspect("equal")
        ax.grid(alpha=0.3)
        ax.set_xlabel(names[0])
        ax.set_ylabel(names[1])
        key = f"pred/{name}/seed{entry.get('seed')}"
        if key not in arrays or entry.get("status") != "ok":
            ax.set_title(f"{m['label']}\ncertification failed", fontsize=9)
            ax.text(0.5, 0.5, str(entry.get("error", ""))[:80], transform=ax.transAxes, ha="center",
                    va="center", fontsize=7, wrap=True)
            continue
        xh = arrays[key]
        ax.plot(xh[:, 0], xh[:, 1], color="#d62728", lw=1.2, ls="--", label="prediction")
        method = pick_method(entry, which)
        radius = _radius(entry["methods"][method]["radius"]) if method else None
        if method:
            shown.append(method)
        notes = []
        for tk in set_times:
            k = int(round(tk / dt))
            if k >= x.shape[0]:
                continue
            ax.plot(*x[k], marker="o", color="black", ms=6, ls="none")
            ax.plot(*xh[k], marker="s", color="#d62728", ms=6, ls="none")
            ax.annotate(f"{tk:g}s", x[k], textcoords="offset points", xytext=(5, 4), fontsize=7)
            if radius is None or k >= radius.size:
                continue
            r = radius[k]
            inside = bool(np.linalg.norm(x[k] - xh[k]) <= r)
            flag = "" if inside else ", true state OUTSIDE"
            if np.isfinite(r) and r <= extent:
                ax.add_patch(Circle(tuple(xh[k]), r, facecolor="0.5", alpha=0.25, edgecolor="0.3", lw=0.8))
                notes.append(f"{tk:g} s: r = {fmt(r)}{flag}")
            elif np.isfinite(r) and r <= DRAW_LIMIT * extent:
                ax.add_patch(Circle(tuple(xh[k]), r, facecolor="0.5", alpha=0.06, edgecolor="0.3", lw=0.8,
                                    ls="--"))
                notes.append(f"{tk:g} s: r = {fmt(r)} (covers the window{flag})")
            else:
                why = "infinite" if not np.isfinite(r) else f"{r / extent:.1e} x the orbit"
                notes.append(f"{tk:g} s: r = {fmt(r)}: NOT DRAWN ({why})")
        guarantee = entry["methods"][method].get("guarantee") if method else None
        head = f"D = {method} ({guarantee})" if method else "no tube method of this kind"
        ax.set_title(f"{m['label']}\n{head}\n" + "\n".join(notes), fontsize=8, loc="left")
    if models:
        axes.flat[0].legend(fontsize=7, loc="upper right")
    span = f"0-{(x.shape[0] - 1) * dt:g} s"
    methods = ", ".join(dict.fromkeys(shown)) or "none"
    fig.suptitle(f"Phase plane over {span}: true (black) and predicted (red dashed); set D = {which} "
                 f"({methods}) at {', '.join(f'{v:g}' for v in set_times)} s (circles: true, squares: "
                 "predicted)", fontsize=10)
    return fig


def plot_radius_vs_error(results: dict) -> Figure:
    """The radius of D of every tube method against the actual error ||x - x_hat||, log axis."""
    models = [(n, m) for n, m in results["models"].items()
              if (certified_entry(m) or {}).get("status") == "ok"]
    n = max(len(models), 1)
    cols = min(n, 4)
    rows = int(np.ceil(n / cols))
    fig = Figure(figsize=(max(4.6 * cols, 9.0), 3.6 * rows + 0.8), layout="constrained")
    axes = fig.subplots(rows, cols, squeeze=False, sharex=True)
    for ax in axes.flat[n:]:
        ax.set_axis_off()
    dt = results["test"]["dt"]
    for ax, (_, m) in zip(axes.flat, models, strict=False):
        entry = certified_entry(m)
        err = _radius(entry["error_norm"])
        t = np.arange(err.size) * dt
        ax.semilogy(t, np.where(err > 0, err, np.nan), color="black", lw=2, label="actual error")
        for name, tube in entry["methods"].items():
            r = _radius(tube["radius"])
            color, ls = METHOD_STYLE.get(name, (None, "-"))
            lbl = name + (" (default)" if name == entry.get("default_method") else "")
            inf = np.flatnonzero(~np.isfinite(r))
            if inf.size:
                lbl += f", ∞ from {inf[0] * dt:g} s"
            ax.semilogy(t[: r.size], np.where(np.isfinite(r), r, np.nan), color=color, ls=ls, lw=1.3,
                        label=lbl)
        ax.axhline(1.0, color="0.6", lw=0.8, ls=":")
        positive = err[1:][np.isfinite(err[1:]) & (err[1:] > 0)]
        if positive.size:  # the error at k = 0 may be ~1e-16 (exact reconstruction): not the axis limit
            ax.set_ylim(bottom=10.0 ** np.floor(np.log10(np.percentile(positive, 2)) - 0.5))
        ax.set_title(m["label"], fontsize=10)
        ax.set_xlabel("t [s]")
        ax.set_ylabel("||x - x_hat||, radius of D")
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=6.5, loc="upper left")
    fig.suptitle("Radius of D (per tube method) against the actual prediction error on the test trajectory")
    return fig


def evaluation_records(results: dict) -> list[dict]:
    """Flatten the evaluation section into records ``{model, method, coverage, ratio, ...}``."""
    from koopman_uq.report.tables import _records

    out = []
    for name, per_seed in (results.get("evaluation") or {}).items():
        label = results["models"].get(name, {}).get("label", name)
        for entry in per_seed.values():
            if entry.get("status") != "ok":
                continue
            for rec in _records(entry.get("table")):
                out.append({"model": label, **rec})
    return out


def plot_evaluation(results: dict) -> Figure | None:
    """Path coverage and median tightness ratio on held-out trajectories, per model and tube method."""
    from koopman_uq.report.tables import _num

    recs = [r for r in evaluation_records(results) if not r.get("error")]
    if not recs:
        return None
    methods = list(dict.fromkeys(str(r.get("method")) for r in recs))
    models = list(dict.fromkeys(r["model"] for r in recs))
    fig = Figure(figsize=(13, 0.5 * len(models) * max(len(methods), 1) ** 0.7 + 1.8), layout="constrained")
    axes = fig.subplots(1, 2, squeeze=False)[0]
    h = 0.8 / max(len(methods), 1)
    panels = (("path_coverage", "path coverage (all steps inside)"),
              ("tightness_median", "median tightness ratio radius / error (log)"))
    for ax, (key, title) in zip(axes, panels, strict=True):
        for j, meth in enumerate(methods):
            vals = []
            for mod in models:
                v = next((_num(r.get(key)) for r in recs
                          if r["model"] == mod and str(r.get("method")) == meth), None)
                vals.append(np.nan if v is None else float(v))
            vals = np.array(vals)
            color = METHOD_STYLE.get(meth, (PALETTE[j % len(PALETTE)], "-"))[0]
            y = np.arange(len(models)) + j * h
            if key == "tightness_median":
                vals = np.where(np.isfinite(vals), vals, np.nan)
            ax.barh(y, vals, height=h, color=color, label=meth)
        ax.set_yticks(np.arange(len(models)) + 0.4 - h / 2, models, fontsize=8)
        ax.invert_yaxis()
        ax.set_title(title, fontsize=10)
        if key == "tightness_median":
            ax.set_xscale("log")
            ax.axvline(1.0, color="black", lw=0.8)
        else:
            ax.set_xlim(0, 1.05)
            ax.axvline(1.0, color="black", lw=0.8)
            level = next((r.get("level") for r in recs if r.get("level")), None)
            if level:
                ax.axvline(level, color="0.4", lw=0.8, ls="--")
        ax.grid(alpha=0.3, axis="x")
    axes[1].legend(fontsize=7, loc="lower right")
    n = (results.get("evaluation_data") or {}).get("n_trajectories")
    fig.suptitle(f"Evaluation on {n} held-out trajectories: coverage and tightness per tube method "
                 "(missing bar: no finite radius)", fontsize=11)
    return fig


def figure_names(results: dict, arrays) -> list[str]:
    """The figures a run folder has data for, in the order they are written."""
    names = []
    if "test/x" in arrays:
        names.append("predictions")
        if any(certified_entry(m) for m in results["models"].values()):
            names += [f"phase_plane_{which}" for which in ("paper", "sound", "calibrated")]
            names.append("radius_vs_error")
    return names + ["evaluation"]


def render_figure(name: str, results: dict, arrays) -> dict[str, bytes] | None:
    """Figure ``name`` of `figure_names` as PNG and PDF bytes (None: nothing to draw)."""
    import io

    if name == "predictions":
        fig = plot_predictions(results, arrays)
    elif name.startswith("phase_plane_"):
        fig = plot_phase_plane(results, arrays, name[len("phase_plane_"):])
    elif name == "radius_vs_error":
        fig = plot_radius_vs_error(results)
    else:
        fig = plot_evaluation(results)
    if fig is None:
        return None
    out = {}
    for ext in ("png", "pdf"):
        buf = io.BytesIO()
        fig.savefig(buf, format=ext, dpi=130)
        out[ext] = buf.getvalue()
    return out


def write_figures(run_dir: str | os.PathLike, map=None) -> list[Path]:
    """Render every figure from the run folder into ``figures/<name>.png`` and ``.pdf``.

    map : ``map(render_figure, names, results, arrays)`` renders them (e.g. `Engine.map`, on the
    workers of a reproduction: a figure takes a second or two); default: one after another here.
    """
    from koopman_uq.io import atomic_write

    run_dir = Path(run_dir)
    results = json.loads((run_dir / "results.json").read_text(encoding="utf-8"))
    with np.load(run_dir / "arrays.npz", allow_pickle=False) as npz:
        arrays = {k: npz[k] for k in npz.files}
    names = figure_names(results, arrays)
    if map is None:
        rendered = [render_figure(n, results, arrays) for n in names]
    else:
        rendered = map(render_figure, names, results, arrays)
    written: list[Path] = []
    for name, files in zip(names, rendered, strict=True):
        for ext, data in (files or {}).items():
            written.append(atomic_write(run_dir / "figures" / f"{name}.{ext}",
                                        lambda p, d=data: p.write_bytes(d)))
    return written
