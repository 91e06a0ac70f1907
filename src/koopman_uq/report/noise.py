"""The noise section of report.md (from ``results.json["noise"]``, `koopman_uq.experiments.noise`) and
the coverage/tightness-against-noise figure of ``benchmarks/noise.py``."""

from __future__ import annotations

import numpy as np
from matplotlib.figure import Figure

from koopman_uq.report.tables import fmt


def noise_markdown(record: dict | None) -> list[str]:
    """Markdown lines of the noise section (empty when the run has none)."""
    if not record:
        return []
    out = ["## Measurement noise (issue 11)", ""]
    if record.get("error"):
        return out + [f"The noise study failed: {record['error']}", ""]
    out += [f"Van der Pol with Gaussian measurement noise sigma = {fmt(record['sigma'])} on every recorded "
            f"state; EDMD ({record['n_centers']} RBFs) fitted on {record['n_train']} noisy trajectories of "
            f"{record['n_steps']} steps; {record['n_calibration']} held-out noisy trajectories calibrate, "
            f"{record['n_evaluation']} fresh noisy trajectories evaluate, each predicted from its first "
            f"measured state, coverage against its clean states.", "",
            "| fit | test RMSE (from clean x0) | spectral radius |", "|---|---|---|"]
    for name, f in record["fits"].items():
        if f.get("error"):
            out.append(f"| {name} | failed: {f['error'][:80]} | |")
        else:
            out.append(f"| {name} | {fmt(f['rmse_from_clean_x0'])} | {f['spectral_radius']:.6f} |")
    out += ["", f"Path-wise conformal tube at {fmt(record['level'])} (least-squares model):", "",
            "| calibration | true-state path coverage | min step coverage | median ratio |",
            "|---|---|---|---|"]
    for label, t in record["tubes"].items():
        if t.get("error"):
            out.append(f"| {label} | failed: {t['error'][:80]} | | |")
        else:
            out.append(f"| {label} | {fmt(t['path_coverage'])} | {fmt(t['step_coverage_min'])} "
                       f"| {fmt(t['median_ratio'])} |")
    ls, tl = record["fits"].get("lstsq", {}), record["fits"].get("tls", {})
    if not tl.get("error") and not ls.get("error"):
        e_ls, e_tl = ls["rmse_from_clean_x0"], tl["rmse_from_clean_x0"]
        if e_tl is None or (e_ls is not None and e_tl > e_ls):
            text = (f"Total least squares predicted worse than least squares here (spectral radius "
                    f"{tl['spectral_radius']:.3g}): on the RBF lifting it treats the dictionary's closure "
                    "error as noise")
        else:
            text = "Total least squares predicted at least as well as least squares here"
        out += ["", text + "; on a linear system it removes the damping bias of least squares "
                "(`koopman_uq.linalg.tls`)."]
    out += ["", "The guarantee of each tube is stated in `certificate.json`.", ""]
    return out


def plot_noise(rows: list[dict]) -> Figure:
    """Coverage (left) and median tightness ratio (right) of every tube against the noise level.

    ``rows``: one dict per (sigma, method) with ``sigma``, ``method``, ``path_coverage``,
    ``median_ratio`` and optionally ``level``.
    """
    fig = Figure(figsize=(10, 4), constrained_layout=True)
    ax_c, ax_r = fig.subplots(1, 2)
    methods = list(dict.fromkeys(r["method"] for r in rows))
    for name in methods:
        sel = sorted((r for r in rows if r["method"] == name), key=lambda r: r["sigma"])
        s = [r["sigma"] for r in sel]
        cov = [np.nan if r["path_coverage"] is None else r["path_coverage"] for r in sel]
        ratio = [np.nan if r["median_ratio"] is None else r["median_ratio"] for r in sel]
        ax_c.plot(s, cov, marker="o", label=name)
        ax_r.plot(s, ratio, marker="o", label=name)
    levels = {r.get("level") for r in rows if r.get("level") is not None}
    for lv in levels:
        ax_c.axhline(lv, color="k", lw=0.8, ls=":")
    ax_c.set(xlabel="measurement noise sigma", ylabel="true-state path coverage", ylim=(-0.02, 1.02),
             title="coverage of the true state from a noisy x0")
    ax_r.set(xlabel="measurement noise sigma", ylabel="median radius / |error|", yscale="log",
             title="tightness")
    ax_c.legend(fontsize=7)
    return fig
