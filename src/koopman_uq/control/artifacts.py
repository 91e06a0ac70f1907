"""The run folder of a closed-loop experiment, written atomically (`koopman_uq.io.staged_folder`):

    summary.json      metrics (see `koopman_uq.control.summary`), the resolved setting, the labels
    config.json       the options (`ControlSetup`)
    manifest.json     tool, versions, seeds, wall time (written last: marks the folder complete)
    arrays.npz        per-controller arrays the figures are drawn from
    episodes/<controller>/episode_<i>.csv   one row per step: t, true and measured states, input,
                      reference, tightening of each constraint at step 1, tube radius at step 1,
                      solve time, solver status, fallback, relaxed, constraint values a^T x - b
    figures/          constraint_traces, violations_vs_tightening (PNG and PDF)
"""

from __future__ import annotations

import datetime as _dt
import io
import os
import platform
from pathlib import Path

import numpy as np

from koopman_uq.io import atomic_write, staged_folder, write_json, write_text


def episode_csv(ep, state_names, input_names, track_names, constraints) -> str:
    """One episode as CSV text (T+1 rows; the input and solver columns of the last row are empty)."""
    cols = (["t"] + list(state_names) + [f"measured_{s}" for s in state_names] + list(input_names)
            + [f"reference_{s}" for s in track_names] + [f"tightening_{i}" for i in range(len(constraints))]
            + ["tube_radius_step1", "solve_time_ms", "solve_cpu_time_ms", "status", "fallback", "relaxed"]
            + [f"constraint_{i}" for i in range(len(constraints))])
    buf = io.StringIO()
    buf.write(",".join(cols) + "\n")
    T = ep.u.shape[0]
    for k in range(T + 1):
        row = [f"{ep.t[k]:.6g}"] + [repr(float(v)) for v in ep.x[k]] + [repr(float(v)) for v in ep.y[k]]
        if k < T:
            row += [repr(float(v)) for v in ep.u[k]] + [repr(float(v)) for v in ep.reference[k]]
            row += [repr(float(v)) for v in ep.margin[k]]
            row += ["" if np.isnan(ep.radius1[k]) else repr(float(ep.radius1[k])),
                    f"{1e3 * ep.solve_time[k]:.4f}", f"{1e3 * ep.solve_cpu_time[k]:.4f}", ep.status[k],
                    ep.fallback[k],
                    str(bool(ep.relaxed[k])).lower()]
        else:
            row += [""] * len(input_names) + [repr(float(v)) for v in ep.reference[k]]
            row += [""] * len(constraints) + ["", "", "", "", "", ""]
        row += [repr(float(v)) for v in ep.violation[k]]
        buf.write(",".join(row) + "\n")
    return buf.getvalue()


def write_run(run, out_dir, setup, tool: str, command_line=None) -> Path:
    """Write the folder of a `ControlRun` (see the module docstring); returns its path."""
    from koopman_uq import __version__
    from koopman_uq.report.control import write_control_figures

    out = Path(out_dir)
    track_names = [run.state_names[i] for i in run.track_index]
    with staged_folder(out, tool) as tmp:
        arrays = {"t": run.controllers[next(iter(run.controllers))].episodes[0].t}
        for name, ctl in run.controllers.items():
            folder = tmp / "episodes" / name
            folder.mkdir(parents=True)
            for ep in ctl.episodes:
                write_text(folder / f"episode_{ep.index:04d}.csv",
                           episode_csv(ep, run.state_names, run.input_names, track_names, run.constraints))
            arrays[f"{name}/x"] = np.stack([e.x for e in ctl.episodes])
            arrays[f"{name}/violation"] = np.stack([e.violation for e in ctl.episodes])
            arrays[f"{name}/margin"] = np.stack([e.margin for e in ctl.episodes])

        def write(p: Path) -> None:
            with open(p, "wb") as fh:
                np.savez(fh, **arrays)

        atomic_write(tmp / "arrays.npz", write)
        write_json(tmp / "summary.json", run.summary)
        write_json(tmp / "config.json", setup.to_dict())
        write_control_figures(tmp)
        write_json(tmp / "manifest.json", {
            "tool": tool, "complete": True, "koopman_uq": __version__, "python": platform.python_version(),
            "numpy": np.__version__, "command": command_line, "seed": int(setup.seed),
            "seed_streams": run.summary["setting"]["seed_streams"], "wall_s": run.summary.get("wall_s"),
            "load_average": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
            "finished_utc": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")})
    return out
