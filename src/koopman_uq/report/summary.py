"""The one-screen summary that opens report.md: which sets held, how long each stayed useful, and the
table's headline against the paper (all read from results.json and manifest.json)."""

from __future__ import annotations

import numpy as np

from koopman_uq.report.tables import certified_entry, fmt, table_horizon

_KIND = {"sound": "sound", "calibrated": "calibrated", "estimate": "estimate (no guarantee)"}


def summary(results: dict, manifest: dict | None = None) -> list[str]:
    """Markdown lines of the summary (a heading, a table of the sets, the headline of Table I)."""
    out = ["## Summary", ""]
    test = results.get("test") or {}
    horizon = test.get("n_steps", 0) * test.get("dt", 0.01)
    by_method: dict[str, list[dict]] = {}
    for m in (results.get("models") or {}).values():
        c = certified_entry(m)
        if c and c.get("status") == "ok":
            for name, t in (c.get("methods") or {}).items():
                by_method.setdefault(name, []).append(t)
    held = _heldout(results)
    if by_method:
        n_held = (results.get("evaluation_data") or {}).get("n_trajectories")
        out += [f"Each set on the {horizon:g} s test trajectory (over the certified models) and on the "
                + (f"{n_held} held-out trajectories" if n_held else "held-out trajectories (none)")
                + "; *useful* = the radius stays below 1.0.", "",
                "| set | kind | held on the test | useful on the test (median) | held-out path coverage "
                "| held-out useful (median) |", "|---|---|---|---|---|---|"]
        for name, items in by_method.items():
            guarantee = items[0].get("guarantee", "")
            kind = _KIND.get(guarantee, guarantee)
            if guarantee == "calibrated" and items[0].get("level") is not None:
                kind += f", level {items[0]['level']:g}"
            inside = sum(1 for t in items if t["coverage"].get("first_violation_s") is None)
            hs = [t["horizon_s"] for t in items if t.get("horizon_s") is not None]
            rows = held.get(name, [])
            cov = [r["path_coverage"] for r in rows if isinstance(r.get("path_coverage"), int | float)]
            hh = [r["horizon_median"] for r in rows if isinstance(r.get("horizon_median"), int | float)]
            out.append(f"| {name} | {kind} | {inside} of {len(items)} models at every step | "
                       + (f"{fmt(float(np.median(hs)), 2)} s" if hs else "-") + " | "
                       + (_span(cov, pct=True) if cov else "-") + " | "
                       + (f"{fmt(float(np.median(hh)), 2)} s" if hh else "-") + " |")
        out.append("")
        broken = [n for n, items in by_method.items() if items[0].get("guarantee") == "sound"
                  and (any(t["coverage"].get("first_violation_s") is not None for t in items)
                       or any(r.get("path_coverage", 1.0) < 1.0 for r in held.get(n, [])
                              if isinstance(r.get("path_coverage"), int | float)))]
        if broken:
            out += ["**A sound set was left** (" + ", ".join(broken) + "): its stated assumption did not "
                    "hold there; see the verdict and the assumption checks below.", ""]
    else:
        out += ["No model was certified: there are no sets to judge (see the failures below).", ""]
    out += _headline(results)
    failures = results.get("failures") or []
    wall = (manifest or {}).get("wall_s")
    eng = (manifest or {}).get("engine") or {}
    out += [f"{len(failures)} stage(s) failed" if failures else "Every stage succeeded"]
    if wall is not None:
        out[-1] += (f"; the run took {fmt(wall, 1)} s ({eng.get('kind', '?')}, {eng.get('workers', '?')} "
                    f"worker(s), {eng.get('threads_per_task', '?')} thread(s) per task)")
    out[-1] += ". Details follow."
    return out + [""]


def _headline(results: dict) -> list[str]:
    """Our Table I rows (mean over seeds) against the paper's, per state, at the table's horizon."""
    key = table_horizon(results)
    paper = results.get("paper") or {}
    lines = []
    for m in (results.get("models") or {}).values():
        row = m.get("paper_row")
        ours = ((m.get("summary") or {}).get(key) or {}).get("ME")
        if row not in paper or not ours:
            continue
        p = paper[row]["ME"]
        mean = ours["mean"]
        n = (m.get("summary") or {}).get("n_seeds", "?")
        verdicts = ["lower" if a < b else "higher" for a, b in zip(mean, p, strict=False)]
        lines.append(f"- {m['label']}: ME " + " / ".join(fmt(v) for v in mean) + f" (mean of {n} seeds) vs "
                     "the paper's " + " / ".join(fmt(v) for v in p) + " (" + ", ".join(
                         f"x{i + 1} {v}" for i, v in enumerate(verdicts)) + ")")
    if not lines:
        return []
    return [f"Table I headline (max error per state over {key}, ours vs the paper):", ""] + lines + [""]


def _heldout(results: dict) -> dict[str, list[dict]]:
    out: dict[str, list[dict]] = {}
    for per_model in (results.get("evaluation") or {}).values():
        for entry in per_model.values():
            for row in ((entry.get("table") or {}).get("rows") or []):
                out.setdefault(row.get("method"), []).append(row)
    return out


def _span(values: list[float], pct: bool = False) -> str:
    f = (lambda v: f"{v:.0%}") if pct else (lambda v: fmt(v, 2))
    lo, hi = min(values), max(values)
    return f(lo) if lo == hi else f"{f(lo)} to {f(hi)}"
