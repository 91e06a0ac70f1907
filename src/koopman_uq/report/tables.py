"""Tables (Markdown and LaTeX) from a run's ``results.json``: never recomputed from models.

``table_one(results)`` is the paper's Table I with our numbers beside the paper's;
``certification_table(results)`` the sets D on the test trajectory; ``evaluation_table(results)``
the held-out evaluation. ``write_tables(run_dir)`` writes all of them under ``tables/``.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

from koopman_uq.io import write_text


@dataclass(frozen=True)
class Table:
    """A rendered table: ``headers`` (columns), ``rows`` (tuples of cell strings), notes below."""

    name: str
    caption: str
    headers: tuple[str, ...]
    rows: tuple[tuple[str, ...], ...]
    notes: tuple[str, ...] = field(default=())

    def to_markdown(self) -> str:
        def esc(s: str) -> str:
            return s.replace("|", "\\|")

        lines = [f"**{self.caption}**", "", "| " + " | ".join(esc(h) for h in self.headers) + " |",
                 "|" + "|".join("---" for _ in self.headers) + "|"]
        lines += ["| " + " | ".join(esc(c) for c in row) + " |" for row in self.rows]
        if not self.rows:
            lines.append("| " + " | ".join(["(no rows)"] + [""] * (len(self.headers) - 1)) + " |")
        if self.notes:
            lines += [""] + [f"{n}" for n in self.notes]
        return "\n".join(lines) + "\n"

    def to_latex(self) -> str:
        cols = "l" + "r" * (len(self.headers) - 1)
        lines = ["\\begin{table}[t]", "\\centering", "\\small",
                 f"\\caption{{{_tex(self.caption)}}}", f"\\label{{tab:{self.name}}}",
                 f"\\begin{{tabular}}{{{cols}}}", "\\hline",
                 " & ".join(_tex(h) for h in self.headers) + " \\\\", "\\hline"]
        lines += [" & ".join(_tex(c) for c in row) + " \\\\" for row in self.rows]
        lines += ["\\hline", "\\end{tabular}"]
        if self.notes:
            lines += ["\\par\\smallskip", "\\footnotesize " + " ".join(_tex(n) for n in self.notes)]
        lines.append("\\end{table}")
        return "\n".join(lines) + "\n"


_TEX = {"\\": r"\textbackslash{}", "&": r"\&", "%": r"\%", "$": r"\$", "#": r"\#", "_": r"\_",
        "{": r"\{", "}": r"\}", "~": r"\textasciitilde{}", "^": r"\^{}"}
_UNICODE_TEX = {"±": r"$\pm$", "∞": r"$\infty$", "α": r"$\alpha$", "ρ": r"$\rho$", "≤": r"$\le$",
                "—": "--", "×": r"$\times$", "²": r"$^2$", "·": r"$\cdot$", "✓": "yes", "✗": "no"}


def _tex(s: str) -> str:
    out = "".join(_TEX.get(ch, ch) for ch in s)
    for k, v in _UNICODE_TEX.items():
        out = out.replace(k, v)
    return out


# --- number formatting ---------------------------------------------------------------------------

def fmt(x, digits: int = 3, none: str = "∞") -> str:
    """A number for a table: fixed point in [1e-3, 1e4), else scientific; None (non-finite) -> ``none``."""
    if x is None:
        return none
    if isinstance(x, bool):
        return "yes" if x else "no"
    x = float(x)
    if not math.isfinite(x):
        return "∞" if x > 0 else ("-∞" if x < 0 else "nan")
    if x == 0:
        return "0"
    if 1e-3 <= abs(x) < 1e4:
        return f"{x:.{digits}f}"
    return f"{x:.{max(digits - 1, 1)}e}"


def fmt_pm(mean, std, n: int, digits: int = 3) -> str:
    if mean is None:
        return "diverged"
    if n > 1 and std is not None:
        return f"{fmt(mean, digits)} ± {fmt(std, digits)}"
    return fmt(mean, digits)


# --- selection helpers ---------------------------------------------------------------------------

def certified_entry(model: dict) -> dict | None:
    """The first successful certification of a model (seed order), else the first attempt, else None."""
    certs = model.get("certification") or {}
    ok = [c for c in certs.values() if c.get("status") == "ok"]
    if ok:
        return ok[0]
    return next(iter(certs.values()), None)


def table_horizon(results: dict) -> str:
    return f"{results['test']['horizons_s'][0]:g}s" if results.get("test") else "7s"


def method_names(results: dict) -> list[str]:
    """Every tube method that appears in the run, in first-seen order."""
    names: list[str] = []
    for m in results.get("models", {}).values():
        c = certified_entry(m)
        for name in (c or {}).get("methods", {}) or {}:
            if name not in names:
                names.append(name)
    return names


# --- the tables ----------------------------------------------------------------------------------

def table_one(results: dict, horizon: str | None = None) -> Table:
    """Table I: per-state ME and MSE (mean ± std over seeds) beside the paper's, and the decoder's
    certified Lipschitz constant with its sampled lower bound and the trivial bound."""
    horizon = horizon or table_horizon(results)
    paper = results.get("paper", {})
    headers = ("model", "seeds", "x1 ME", "paper", "x1 MSE", "paper", "x2 ME", "paper", "x2 MSE", "paper",
               "L cert.", "L lower", "L trivial", "paper L*")
    rows = []
    for m in results.get("models", {}).values():
        s = m.get("summary", {})
        n = s.get("n_seeds", 0)
        h = s.get(horizon, {})
        p = paper.get(m.get("paper_row") or "", None)
        cells = [m["label"], f"{n}" + (f" ({s.get('n_failed')} failed)" if s.get("n_failed") else "")]
        for state in (0, 1):
            for metric in ("ME", "MSE"):
                if metric in h:
                    mean, std = h[metric]["mean"][state], h[metric]["std"][state]
                    cells.append(fmt_pm(mean, std, n))
                else:
                    cells.append("failed" if n == 0 else "—")
                cells.append(fmt(p[metric][state]) if p else "—")
        c = certified_entry(m)
        lip = (c or {}).get("lipschitz") or {}
        if c and c.get("status") == "ok" and lip:
            cells += [fmt(lip.get("value"), 4), fmt(lip.get("lower"), 4), fmt(lip.get("trivial"), 4)]
        else:
            cells += ["failed" if c else "—"] + ["—", "—"]
        cells.append(fmt(p["L"], 4) if p and p.get("L") is not None else "—")
        rows.append(tuple(cells))
    test = results.get("test") or {}
    notes = (
        f"ME = max |x - x_hat|, MSE = mean (x - x_hat)^2 per state over the test trajectory "
        f"(x0 = {test.get('x0')}, signal {test.get('signal')!r}, horizon {horizon}); mean ± sample std "
        "over the seeds. 'paper' = the paper's Table I. L cert. = certified upper bound on the decoder's "
        "Lipschitz constant (LipSDP-Neuron, eigenvalue-checked; ||C||_2 for EDMD), L lower = sampled lower "
        "bound, L trivial = product of spectral norms, all for the certified seed.",
    )
    return Table(name=f"table1_{horizon}", caption=f"Table I: prediction error on the paper's test "
                 f"trajectory ({horizon}), ours beside the paper's", headers=headers, rows=tuple(rows),
                 notes=notes)


def certification_table(results: dict) -> Table:
    """Per model and tube method: the lifted matrix, the residual set, the invariant set, the radius of D
    at the report times, the certified horizon and the coverage on the test trajectory."""
    times = (results.get("test") or {}).get("report_times_s", [])
    headers = ("model", "method", "guarantee", "ρ(A)", "w_max", "r_max", "R(α,s)") + tuple(
        f"r({t:g}s)" for t in times) + ("horizon", "inside", "first exit", "median ratio")
    rows = []
    for m in results.get("models", {}).values():
        c = certified_entry(m)
        if c is None:
            continue
        if c.get("status") != "ok":
            rows.append((m["label"], "failed: " + _short(c.get("error")), "") + ("",) * (len(headers) - 3))
            continue
        inv = "—"
        if c.get("invariant_exists") is True:
            inv = f"yes (s={c.get('invariant_s')}, α={fmt(c.get('invariant_alpha'))})"
        elif c.get("invariant_exists") is False:
            inv = "no" + (f" (best α={fmt(c.get('invariant_alpha'))})" if c.get("invariant_alpha") else "")
        base = (fmt(c.get("spectral_radius"), 4), fmt(c.get("w_max")), fmt(c.get("r_max")), inv)
        for name, t in (c.get("methods") or {}).items():
            cov = t.get("coverage", {})
            label = name + (" (default)" if name == c.get("default_method") else "")
            guarantee = t.get("guarantee", "")
            if t.get("level") is not None:
                guarantee += f" {t['level']:.0%}"
            first = cov.get("first_violation_s")
            rows.append((m["label"], label, guarantee) + base
                        + tuple(fmt(t.get("radius_at", {}).get(f"{x:g}s")) for x in times)
                        + (f"{t.get('horizon_s', 0):g} s", f"{cov.get('fraction_inside', 0):.1%}",
                           "never" if first is None else f"{first:g} s", fmt(cov.get("median_ratio"))))
    notes = ("ρ(A) = spectral radius of the lifted matrix; w_max = largest |w| (inf-norm box of the "
             "training residuals); r_max = reconstruction error; R(α,s) = the invariant-set outer "
             "approximation (exists only if ρ < 1 and some α(s) < 1); r(t) = radius of D at time t "
             "(∞: no bound); horizon = time before the radius first exceeds 1.0; inside = fraction of the "
             "test steps where the true state lies in D; median ratio = median of radius / actual error.",)
    return Table(name="certification", caption="Sets D on the paper's test trajectory (certified seed)",
                 headers=headers, rows=tuple(rows), notes=notes)


def evaluation_table(results: dict) -> Table:
    """H5's held-out evaluation: per model and tube method, coverage (all steps of a trajectory at once,
    and the worst single step), tightness, certified horizon, radius at the report times, and the
    check of the tube's assumption."""
    times = (results.get("test") or {}).get("report_times_s", [])
    n_traj = (results.get("evaluation_data") or {}).get("n_trajectories")
    headers = ("model", "tube", "guarantee", "path coverage", "min step coverage", "finite", "median ratio",
               "max ratio", "horizon median (min)") + tuple(f"r({t:g}s)" for t in times) + ("check",)
    rows = []
    for name, per_seed in (results.get("evaluation") or {}).items():
        label = results["models"].get(name, {}).get("label", name)
        for entry in per_seed.values():
            if entry.get("status") != "ok":
                rows.append((label, f"{entry.get('status')}: {_short(entry.get('error'))}")
                            + ("",) * (len(headers) - 2))
                continue
            for r in _records(entry.get("table")):
                if r.get("error"):
                    rows.append((label, r.get("method", "?"), "failed: " + _short(r["error"]))
                                + ("",) * (len(headers) - 3))
                    continue
                g = str(r.get("guarantee", "")) + (f" {r['level']:.0%}" if r.get("level") is not None else "")
                chk = "—"
                if r.get("check_violations") is not None:
                    chk = f"{r['check_violations']}/{r.get('check_steps')} steps"
                    chk += "" if r.get("check_exact") else " (necessary)"
                hmed, hmin = _num(r.get("horizon_median")), _num(r.get("horizon_min"))
                rows.append((label, str(r.get("method", "?")), g, _pct(r.get("path_coverage")),
                             _pct(r.get("coverage_min")), _pct(r.get("finite_fraction")),
                             fmt(_num(r.get("tightness_median"))), fmt(_num(r.get("tightness_max"))),
                             f"{fmt(hmed, 2)} ({fmt(hmin, 2)}) s")
                            + tuple(fmt(_num((r.get("radius_at") or {}).get(f"{t:g}")), none="—")
                                    for t in times)
                            + (chk,))
    notes = (f"On {n_traj} held-out trajectories (koopman_uq.evaluation: initial states in the data domain, "
             "half square waves of random period and phase, half i.i.d. uniform inputs). path coverage = "
             "fraction of trajectories inside D at every step; min step coverage = the worst step's "
             "fraction; "
             "finite = fraction of (trajectory, step) with a finite radius; ratio = radius / actual error; "
             "horizon = time before the radius exceeds 1.0; r(t) = median radius; check = violations of "
             "the tube's assumption found by its own check.",)
    return Table(name="evaluation", caption="Evaluation on held-out trajectories (coverage and tightness)",
                 headers=headers, rows=tuple(rows), notes=notes)


def _num(v):
    """A number from results.json: None, "inf" and "-inf" as H5 writes them."""
    if v in ("inf", "Infinity"):
        return math.inf
    if v in ("-inf", "-Infinity"):
        return -math.inf
    return v


def _pct(v) -> str:
    v = _num(v)
    return "—" if v is None else f"{float(v):.1%}"


def _records(table) -> list[dict]:
    if isinstance(table, list):
        return [r for r in table if isinstance(r, dict)]
    if isinstance(table, dict):
        if isinstance(table.get("rows"), list):
            return [r for r in table["rows"] if isinstance(r, dict)]
        if all(isinstance(v, dict) for v in table.values()):
            return [{"method": k, **v} for k, v in table.items()]
        return [table]
    return []


def _short(text, n: int = 80) -> str:
    text = str(text or "")
    return text if len(text) <= n else text[: n - 1] + "…"


def all_tables(results: dict) -> list[Table]:
    tables = [table_one(results)]
    for h in (results.get("test") or {}).get("horizons_s", [])[1:]:
        tables.append(table_one(results, f"{h:g}s"))
    tables.append(certification_table(results))
    if results.get("evaluation"):
        tables.append(evaluation_table(results))
    return tables


def write_tables(run_dir: str | os.PathLike) -> list[Path]:
    """Render every table from ``run_dir/results.json`` into ``run_dir/tables/<name>.md`` and ``.tex``."""
    run_dir = Path(run_dir)
    results = json.loads((run_dir / "results.json").read_text(encoding="utf-8"))
    written = []
    for t in all_tables(results):
        written.append(write_text(run_dir / "tables" / f"{t.name}.md", t.to_markdown()))
        written.append(write_text(run_dir / "tables" / f"{t.name}.tex", t.to_latex()))
    return written
