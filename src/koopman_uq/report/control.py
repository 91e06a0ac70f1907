"""Figures and the report page of closed-loop control runs (`koopman-uq control`, the reproduction's
control page). Plot functions take the arrays a run folder stores (``arrays.npz``) and return a
Figure; `write_control_figures` renders them from the folder."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

COLORS = {"tube": "#1f77b4", "plain": "#d62728"}


def _constraint_view(c: dict, state_names) -> tuple[str, float, float]:
    """How to draw ``a^T x <= b``: for one state with coefficient +-c, that state against its bound
    (sign -1: a lower bound); otherwise ``a^T x`` against b. Returns (label, scale, sign)."""
    a = np.asarray(c["a"], dtype=float)
    nz = np.flatnonzero(a)
    if nz.size == 1:
        return str(state_names[nz[0]]), 1.0 / abs(a[nz[0]]), float(np.sign(a[nz[0]]))
    return f"a^T x ({c['text']})", 1.0, 1.0


def plot_constraint_traces(summary: dict, arrays, n_show: int = 5) -> Figure:
    """For every constraint: the constrained quantity of the first ``n_show`` episodes of each
    controller, the constraint and the tightened bound the tube controller imposed at step 1."""
    cons = summary["setting"]["constraints"]
    names = summary["setting"].get("state_names") or [f"x{i + 1}" for i in range(len(cons[0]["a"]))]
    controllers = [c for c in ("plain", "tube") if f"{c}/x" in arrays]
    fig = Figure(figsize=(10, 3.2 * max(len(cons), 1)), layout="constrained")
    axes = fig.subplots(max(len(cons), 1), 1, squeeze=False)[:, 0]
    t = arrays["t"]
    for i, c in enumerate(cons):
        ax = axes[i]
        label, scale, sign = _constraint_view(c, names)
        a = np.asarray(c["a"], dtype=float)
        for name in controllers:
            x = arrays[f"{name}/x"][:n_show]  # (E, T+1, n)
            val = (x @ a) * scale * sign
            for e in range(val.shape[0]):
                ax.plot(t, val[e], color=COLORS[name], lw=0.8, alpha=0.7, label=name if e == 0 else None)
        bound = c["b"] * scale * sign
        ax.axhline(bound, color="black", lw=1.2, label="constraint")
        if "tube/margin" in arrays:
            mg = arrays["tube/margin"][:n_show, :, i]  # (E, T)
            tight = (c["b"] - mg) * scale * sign
            for e in range(tight.shape[0]):
                ax.plot(t[:-1], tight[e], color="black", lw=0.8, ls="--", alpha=0.6,
                        label="tightened bound (step 1)" if e == 0 else None)
        ax.set_ylabel(label)
        ax.set_title(f"{c['text']}: first {min(n_show, arrays['t'].size)} episodes", fontsize=10)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="upper right")
    axes[-1].set_xlabel("t [s]")
    return fig


def plot_violation_vs_tightening(summary: dict, arrays) -> Figure:
    """Per episode: the mean tightening (margin at step 1, over steps and constraints) against the
    worst violation of the true state (0 when none), for each controller."""
    fig = Figure(figsize=(6.5, 4.2), layout="constrained")
    ax = fig.subplots()
    for name in ("plain", "tube"):
        if f"{name}/x" not in arrays:
            continue
        viol = np.maximum(arrays[f"{name}/violation"][:, 1:].max(axis=(1, 2)), 0.0)
        mg = arrays[f"{name}/margin"].mean(axis=(1, 2)) if f"{name}/margin" in arrays else np.zeros(viol.size)
        ax.scatter(mg, viol, s=12, alpha=0.7, color=COLORS[name],
                   label=f"{name}: {int(np.sum(viol > 1e-9))}/{viol.size} episodes violate")
    ax.set_xlabel("mean tightening of the constraints (step-1 margin)")
    ax.set_ylabel("worst violation of the true state")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return fig


def write_control_figures(run_dir: str | os.PathLike) -> list[Path]:
    """Render the control figures of a run folder (``summary.json`` + ``arrays.npz``) into
    ``figures/*.png`` and ``.pdf``."""
    from koopman_uq.io import atomic_write

    run_dir = Path(run_dir)
    summary = json.loads((run_dir / "summary.json").read_text(encoding="utf-8"))
    with np.load(run_dir / "arrays.npz", allow_pickle=False) as f:
        arrays = {k: f[k] for k in f.files}
    figures = {"violations_vs_tightening": plot_violation_vs_tightening(summary, arrays)}
    if summary["setting"]["constraints"]:
        figures["constraint_traces"] = plot_constraint_traces(summary, arrays)
    written = []
    for name, fig in figures.items():
        for ext in ("png", "pdf"):
            written.append(atomic_write(run_dir / "figures" / f"{name}.{ext}",
                                        lambda p, f=fig, e=ext: f.savefig(p, format=e, dpi=130)))
    return written


def control_rows(summary: dict) -> list[tuple[str, dict]]:
    """(controller name, metrics) pairs of a summary: the main controller, then "plain" if present."""
    main = "tube" if "tighten_steps" in summary else "plain"
    rows = [(main, summary)]
    if "plain" in summary:
        rows.append(("plain", summary["plain"]))
    return rows


def render_control_section(record: dict) -> list[str]:
    """Markdown lines of the reproduction's control page from its record (`experiments.control`)."""
    s = record["summary"]
    lines = ["## Closed loop: Koopman MPC with a tube-tightened constraint", "",
             record["description"], "",
             "| controller | episodes violating (95% CI) | steps violating | worst violation | tracking RMSE "
             "| solve median / p99 [ms] | infeasible steps | fallback steps |",
             "|---|---|---|---|---|---|---|---|"]
    for name, d in control_rows(s):
        lo, hi = d["episodes_violating_ci95"]
        lines.append(f"| {name} | {d['episodes_violating']}/{d['episodes']} ({lo:.2f}-{hi:.2f}) | "
                     f"{100 * d['steps_violating_fraction']:.2f}% | {d['worst_violation']:.3g} | "
                     f"{d['rmse']:.4g} | {d['solve_time_median_ms']:.3f} / {d['solve_time_p99_ms']:.3f} | "
                     f"{d['infeasible_steps']} | "
                     f"{d['fallback_steps']} |")
    lines.append("")
    if "rmse_ratio_vs_plain" in s:
        lines.append(f"Tracking RMSE of the tightened controller: {s['rmse_ratio_vs_plain']:.3f} x the "
                     "plain one.")
    cov = s.get("closed_loop_coverage")
    if cov:
        lines.append(f"Coverage of the true state by the tube on the controller's own episodes: "
                     f"{100 * cov['windows_covered_fraction']:.2f}% of {cov['window_steps']}-step windows, "
                     f"{100 * cov['one_step_covered_fraction']:.2f}% of one-step predictions.")
    lines += ["", f"What the tightening guarantees: {s.get('controller', '')}.", ""]
    return lines
