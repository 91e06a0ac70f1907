"""`koopman-uq certify`: compute and save the certificate of a fitted model (certificate.json)."""

from __future__ import annotations

import json
from pathlib import Path

import click

from koopman_uq.exceptions import ConfigError, ModelFileError


def recorded_split(model, model_dir: Path) -> tuple[tuple[float, ...], int]:
    """The (fractions, seed) of the train/validation/test split recorded by `koopman-uq fit`."""
    split = (getattr(model, "fit_info_", None) or {}).get("split")
    if split is None:
        try:
            meta = json.loads((model_dir / "model.json").read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError) as exc:
            raise ModelFileError(f"cannot read {model_dir / 'model.json'}: {exc}") from exc
        split = meta.get("split") or (meta.get("fit_info") or {}).get("split")
    if not isinstance(split, dict) or "fractions" not in split or "seed" not in split:
        raise ConfigError(f"{model_dir / 'model.json'} records no data split (fractions and seed); "
                          "fit the model with `koopman-uq fit`, which records it, or pass --split-seed")
    return tuple(float(f) for f in split["fractions"]), int(split["seed"])


def parse_method_options(items) -> dict[str, dict]:
    """``--option METHOD.NAME=VALUE`` items as ``{method: {name: value}}`` (VALUE read as TOML)."""
    import tomllib

    out: dict[str, dict] = {}
    for item in items:
        key, eq, text = item.partition("=")
        method, dot, name = key.strip().rpartition(".")
        if not eq or not dot or not method or not name.strip():
            raise ConfigError(f"--option {item!r}: expected METHOD.NAME=VALUE, e.g. "
                              "reach-kd.axis_margins=true")
        try:
            value = tomllib.loads(f"v = {text.strip()}")["v"]
        except tomllib.TOMLDecodeError:
            value = text.strip()
        out.setdefault(method, {})[name.strip()] = value
    return out


@click.command("certify")
@click.option("--model", "model_dir", required=True, type=click.Path(file_okay=False),
              help="Model folder written by `koopman-uq fit`.")
@click.option("--data", "data_path", required=True, type=click.Path(dir_okay=False),
              help="The data file the model was fitted on (the recorded split is recreated).")
@click.option("--method", "methods", multiple=True,
              help="Tube method to fit (repeatable; default: every registered method, the grid tube "
                   "reach on 2 states only).")
@click.option("--solver", type=click.Choice(["auto", "clarabel", "scs", "barrier"]), default="auto",
              show_default=True, help="Solver of the Lipschitz SDP.")
@click.option("--calibration", "calibration_path", type=click.Path(dir_okay=False), default=None,
              help="Held-out trajectories that calibrate the calibrated tubes and validate the reach "
                   "tube's margins (default: see --calibration-source).")
@click.option("--calibration-source", type=click.Choice(["auto", "simulated", "heldout"]), default="auto",
              show_default=True,
              help="Without --calibration: 'simulated' = fresh trajectories of the system the data came "
                   "from, drawn like the data (same x0 box and input signal, another seed), 'heldout' = "
                   "the data's validation and test trajectories; "
                   "'auto' simulates where the data name a system that can be rebuilt.")
@click.option("--calibration-trajectories", type=click.IntRange(min=2), default=2000, show_default=True,
              help="Number of simulated calibration trajectories (the path tube scores half of them).")
@click.option("--calibration-seed", type=int, default=2024, show_default=True,
              help="Seed of the simulated calibration trajectories.")
@click.option("--max-steps", type=click.IntRange(min=1), default=None,
              help="Horizon (steps) the tubes precompute and the simulated calibration trajectories "
                   "cover (default: the data's trajectory length, at least 700).")
@click.option("--split-seed", type=int, default=None,
              help="Override the split seed recorded in model.json (fractions 0.7/0.2/0.1 if none).")
@click.option("--noise-std", "noise_std", default=None,
              help="Declare Gaussian measurement noise (std, one value or one per state): the calibrated "
                   "tubes then cover the true state from a noisy x0.")
@click.option("--noise-bound", "noise_bound", default=None,
              help="Declare uniform measurement noise in [-B, B] (one value or one per state).")
@click.option("--confidence", type=click.FloatRange(0, 1, max_open=True), default=0.9, show_default=True,
              help="Calibrated tubes: probability over the calibration draw that the coverage given it is "
                   "at least the level (0 = the marginal guarantee only).")
@click.option("--option", "options", multiple=True, metavar="METHOD.NAME=VALUE",
              help="An option of a tube method's constructor (repeatable), e.g. reach-kd.axis_margins=true; "
                   "VALUE is read as TOML (true, 3, 0.5, [0.1, 0.2]), else as text.")
@click.option("--tube-trajectories", type=click.IntRange(min=0), default=4000,
              show_default=True,
              help="Where calibration is simulated: trajectories of the data's length (square waves and "
                   "i.i.d. inputs), and half as many more under slow square waves, whose pairs join the "
                   "reach-kd tube's leaf models (0: none).")
@click.option("--progress/--no-progress", default=True, show_default=True, help="Progress bar on stderr.")
def command(model_dir, data_path, methods, solver, calibration_path, calibration_source,
            calibration_trajectories, calibration_seed, max_steps, split_seed, noise_std, noise_bound,
            confidence, options, tube_trajectories, progress) -> None:
    """Certify MODEL: Lipschitz constant, residual set W, invariant set, tubes; writes certificate.json."""
    from koopman_uq.certify import calibration as calib
    from koopman_uq.certify.certificate import CERTIFICATE_JSON, certify
    from koopman_uq.cli._common import parse_levels, progress_bar
    from koopman_uq.data import TrajectorySet
    from koopman_uq.models import load_model
    from koopman_uq.noise import measurement_noise

    method_options = parse_method_options(options)
    model_dir = Path(model_dir)
    model = load_model(model_dir)
    noise = measurement_noise(std=parse_levels(noise_std, "--noise-std"),
                              bound=parse_levels(noise_bound, "--noise-bound"), n_states=model.n_states_)
    data = TrajectorySet.load(data_path)
    if split_seed is None:
        fractions, seed = recorded_split(model, model_dir)
    else:
        fractions, seed = (0.7, 0.2, 0.1), split_seed
    parts = data.split(fractions, seed=seed)
    train, validation = parts[0], (parts[1] if len(parts) > 1 else None)
    max_steps = calib.default_steps(data.n_steps) if max_steps is None else max_steps
    # only reach-kd fits on the tube data: none to draw where it is not among the methods
    n_tube = tube_trajectories if not methods or "reach-kd" in methods else 0
    if calibration_path:
        cal = calib.file_calibration(TrajectorySet.load(calibration_path), str(calibration_path))
    else:
        record = ((model.fit_info_ or {}).get("data") or {}).get("system") or data.system
        cal = calib.calibration_for(record, data, fractions, seed, max_steps, source=calibration_source,
                                    seed=calibration_seed, n_trajectories=calibration_trajectories,
                                    data_name=str(data_path), n_tube_trajectories=n_tube)

    with progress_bar(progress, "certify", "step") as callback:
        cert = certify(model, train, validation=validation, calibration=cal.calibrated_on,
                       methods=list(methods) or None, lipschitz_solver=solver, max_steps=max_steps,
                       progress=callback, calibration_record=cal.record, noise=noise,
                       confidence=confidence, margin_calibration=cal.margins,
                       method_options=method_options, tube_data=cal.tube_data,
                       excursion_data=cal.excursions, true_step=cal.true_step)
    failed = [n for n in method_options if n in cert.method_errors]
    if failed:  # what the user asked for did not work: say so, and keep the previous certificate
        raise ConfigError(f"tube method {failed[0]!r} failed with the given options: "
                          f"{cert.method_errors[failed[0]].splitlines()[0]}; nothing was written")
    cert.save(model_dir)
    click.echo(summary(cert, model_dir / CERTIFICATE_JSON))


def summary(cert, path) -> str:
    from koopman_uq.certify.certificate import LEFT_OUT
    from koopman_uq.certify.invariant import stability_text

    inv = cert.invariant
    lines = [
        f"certificate written to {path}",
        f"  spectral radius of Phi : {cert.spectral_radius:.12g} ({stability_text(cert.spectral_radius)})",
        f"  w_max (train)          : {cert.residual.w_max:.4g}"
        + ("" if cert.residual.check is None else
           f"  (validation: {cert.residual.check.fraction_outside:.2%} of residuals outside)"),
        f"  r_max (train)          : {cert.r_max:.4g}",
        "  invariant set R(a, s)  : " + (f"exists, s = {inv.s}, alpha = {inv.alpha:.4g}" if inv.exists
                                         else f"none ({inv.status}; best alpha {inv.best_alpha:.4g} "
                                              f"at s = {inv.best_s})"),
        "  Lipschitz L            : " + (f"{cert.lipschitz['value']:.6g} ({cert.lipschitz['status']}, "
                                         f"lower bound {cert.lipschitz['lower']:.4g})" if cert.lipschitz
                                         else f"failed: {cert.lipschitz_error}"),
        f"  methods fitted         : {', '.join(cert.methods) or 'none'}",
        "  measurement noise      : " + (cert.noise["model"] if cert.noise else
                                         "none declared (calibrated tubes cover the recorded states, or "
                                         "x_true where the calibration data have it)"),
    ]
    cal = (cert.splits or {}).get("calibration_data")
    if cal:
        what = cal["source"] + (f" ({cal['system']}, seed {cal['seed']})" if cal["source"] == "simulated"
                                else "")
        lines.append(f"  held-out trajectories  : {what}: {cal['n_trajectories']} x {cal['n_steps']} steps")
        if "why_not_simulated" in cal:
            lines.append(f"    (not simulated: {cal['why_not_simulated']})")
        if "tube_data" in cal:
            t = cal["tube_data"]
            lines.append(f"  tube data              : simulated (seed {t['seed']}): {t['n_trajectories']} x "
                         f"{t['n_steps']} steps, square waves and i.i.d. inputs"
                         + (f" ({t['n_slow']} of them slow square waves)" if t.get("n_slow") else ""))
        excursions = (cal.get("margins") or {}).get("excursions")
        if excursions:
            lines.append(f"  excursions             : {excursions['n_trajectories']} x "
                         f"{excursions['n_steps']} steps of the slow square waves ("
                         f"{'family' if len(excursions['of_families']) == 1 else 'families'} "
                         f"{' and '.join(map(str, excursions['of_families']))}) raise the margins where "
                         "they go")
    for name, info in cert.method_info.items():
        if "held_out" in info:
            h = info["held_out"]
            lines.append(f"  {name:<22} : {h['role']} on {h['n_trajectories']} trajectories x "
                         f"{h['n_steps']} steps")
        if "tube_pairs" in info:
            lines.append(f"  {name:<22} : leaf models also fit on {info['tube_pairs']} pairs of the "
                         "tube data")
        if "leaf_samples" in info:
            lines.append(f"  {name:<22} : and on {info['leaf_samples']} pairs of the system's step from "
                         "states drawn uniformly in its leaves")
        if "options" in info:
            given = ", ".join(f"{k}={v!r}" for k, v in info["options"].items())
            lines.append(f"  {name:<22} : options {given}")
    for name, err in cert.method_errors.items():
        label = "method left out" if err.startswith(LEFT_OUT) else "method failed"
        lines.append(f"  {label:<22} : {name}: {err.splitlines()[0][:160]}")
    lines.append(f"  default sound method   : {cert.default_method}")
    ref = cert.reference or {}
    m = (ref.get("methods") or {}).get(cert.default_method or "", {})
    if "horizon_s" in m:
        whole = m["radius_final"] <= ref["threshold"]
        lines.append(f"  horizon (radius <= {ref['threshold']:g}) : "
                     + (f">= {m['horizon_s']:.3g} s (the whole" if whole
                        else f"{m['horizon_s']:.3g} s (of the")
                     + f" {ref['n_steps']}-step {ref['split']} trajectory 0)")
    return "\n".join(lines)
