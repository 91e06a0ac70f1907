"""`koopman-uq predict`: multi-step prediction with its uncertainty radius, as CSV."""

from __future__ import annotations

import csv
import io
from pathlib import Path

import click
import numpy as np

from koopman_uq.cli._common import parse_vector, parse_x0_bound


@click.command("predict")
@click.option("--model", "model_dir", required=True, type=click.Path(file_okay=False),
              help="Model folder written by `koopman-uq fit` (and `certify`, for radii).")
@click.option("--x0", "x0_text", default=None,
              help="Initial state, comma-separated (e.g. -0.1,-0.5); default: the first state of --truth.")
@click.option("--inputs", "inputs_path", type=click.Path(dir_okay=False), default=None,
              help="CSV of inputs: one row per step, one column per input (a header row is allowed).")
@click.option("--signal", type=click.Choice(["square", "square-period"]), default=None,
              help="Built-in input: Korda's square wave switching every 0.3 s, or a 0.3 s period, on every "
                   "input alike, between the corners of the data's input box (default [-1, 1]).")
@click.option("--steps", type=click.IntRange(min=1), default=None,
              help="Prediction steps (default: the rows of --inputs, or the steps of --truth).")
@click.option("--truth", "truth_path", type=click.Path(dir_okay=False), default=None,
              help="Data file (.npz) with the true trajectory: adds <state>_true and inside columns.")
@click.option("--x0-bound", "x0_bound_text", default=None,
              help="Half-width of the box of possible true initial states around --x0, one number or one "
                   "per state (e.g. 0.02 or 0.02,0.05): the sound radius then bounds every truth from it.")
@click.option("--method", default=None, help="Tube method of the certificate (default: its default).")
@click.option("--level", type=click.FloatRange(0, 1, min_open=True, max_open=True), default=0.95,
              show_default=True, help="Level of the calibrated radius.")
@click.option("--out", "out_path", required=True, type=click.Path(dir_okay=False),
              help="Output CSV.")
def command(model_dir, x0_text, inputs_path, signal, steps, truth_path, x0_bound_text, method, level,
            out_path) -> None:
    """Predict from X0 under the inputs and write t, states, radius (and truth) to OUT."""
    from koopman_uq.data import TrajectorySet
    from koopman_uq.exceptions import ConfigError, DataError, DimensionError
    from koopman_uq.io import write_text
    from koopman_uq.models import load_model
    from koopman_uq.systems.signals import box_square_wave

    model_dir = Path(model_dir)
    model = load_model(model_dir)
    n, m, dt = model.n_states_, model.n_inputs_, model.dt_
    truth = None
    if truth_path is not None:
        truth = TrajectorySet.load(truth_path)
        if truth.n_trajectories != 1:
            raise DataError(f"--truth {truth_path} holds {truth.n_trajectories} trajectories; give a file "
                            "with one (e.g. from `koopman-uq simulate --x0 ...`)")
        if (truth.n_states, truth.n_inputs) != (n, m):
            raise DimensionError(f"--truth has n={truth.n_states}, m={truth.n_inputs}; the model has "
                                 f"n={n}, m={m}")
        if not np.isclose(truth.dt, dt, rtol=1e-9, atol=0):
            raise DataError(f"--truth has dt={truth.dt:g} s but the model was fitted at dt={dt:g} s")
    if inputs_path is not None and signal is not None:
        raise ConfigError("give either --inputs or --signal, not both")
    if inputs_path is not None:
        u = read_inputs(inputs_path, m)
        if steps is not None and steps != u.shape[0]:
            raise DataError(f"--inputs {inputs_path} has {u.shape[0]} rows but --steps is {steps}; "
                            "they must match (drop --steps to use every row)")
    elif signal is not None:
        if steps is None:
            if truth is None:
                raise ConfigError("--signal needs --steps (e.g. --steps 700 for 7 s at dt = 0.01 s)")
            steps = truth.n_steps
        record = ((model.fit_info_ or {}).get("data") or {}).get("system") or {}
        box = record.get("input_box") or (np.full(m, -1.0), np.full(m, 1.0))
        u = box_square_wave(steps, dt, box, kind="korda" if signal == "square" else "period")
    elif truth is not None:
        u = truth.u[0] if steps is None else truth.u[0, :steps]
    else:
        raise ConfigError("give the inputs: --inputs u.csv, --signal square, or --truth traj.npz")
    T = u.shape[0]
    if x0_text is not None:
        x0 = parse_vector(x0_text, "--x0", n)
    elif truth is not None:
        x0 = truth.x[0, 0]
    else:
        raise ConfigError("give the initial state with --x0 (e.g. --x0 -0.1,-0.5) or --truth")
    x0_set = None
    if x0_bound_text is not None:
        from koopman_uq.sets import Box

        x0_set = Box(x0, parse_x0_bound(x0_bound_text, n))
    x_true = None
    if truth is not None:
        if truth.n_steps < T:
            raise DataError(f"--truth has {truth.n_steps} steps, fewer than the {T} predicted")
        if x0_set is not None:
            if not x0_set.contains(truth.x[0, 0], tol=1e-12):
                raise DataError(f"the first state {truth.x[0, 0].tolist()} of --truth is outside the box "
                                f"--x0 {x0.tolist()} +- --x0-bound {x0_set.half_widths.tolist()}")
        elif not np.allclose(truth.x[0, 0], x0, rtol=0, atol=1e-9):
            raise DataError(f"--x0 {x0.tolist()} is not the first state {truth.x[0, 0].tolist()} of --truth")
        if not np.allclose(truth.u[0, :T], u, rtol=0, atol=1e-9):
            raise DataError("the inputs differ from those of --truth over the prediction; predict with "
                            "the truth's inputs (omit --inputs/--signal to use them)")
        x_true = truth.x[0, : T + 1]
    rollout = model.predict(x0, u)
    radii = {}
    if (model_dir / "certificate.json").is_file():
        try:
            from koopman_uq.certify.certificate import prediction_radii
        except ImportError as exc:
            raise ConfigError(f"{model_dir} has a certificate but the certification module cannot be "
                              f"imported ({exc})") from exc
        radii = prediction_radii(model_dir, model, x0, u, rollout, method=method, level=level,
                                 x0_set=x0_set, x_true=x_true)
    elif method is not None:
        raise ConfigError(f"--method {method} needs a certificate: run `koopman-uq certify --model "
                          f"{model_dir} --data DATA` first")
    check = radii.pop("check", None)
    text, summary = prediction_csv(rollout.t, rollout.x, model.state_names_, radii, x_true)
    write_text(out_path, text)
    click.echo(f"wrote {out_path}: {T + 1} rows ({T * dt:g} s){summary}")
    if check is not None and check.first_failure is not None:
        k = check.first_failure
        why = ("its residual is outside the assumed set" if k == check.first_violation
               else "the state is outside the partition, so it cannot be checked")
        click.echo(f"koopman-uq: warning: the {check.method} assumption fails along --truth at step {k} "
                   f"(t = {k * dt:g} s: {why}); the sound radius is not certified from step {k + 1} on "
                   f"and is left empty there ({check.n_violations} of {check.n_checked} checked steps "
                   f"failed, {check.n_unchecked} unchecked)", err=True)
    cal = radii.get("radius_calibrated")
    if cal is not None and np.isfinite(cal[0]) and not np.all(np.isfinite(cal)):
        k = int(np.argmax(~np.isfinite(cal)))
        click.echo(f"koopman-uq: warning: radius_calibrated is calibrated only up to step {k - 1} "
                   f"({(k - 1) * dt:g} s; the calibration trajectories' length) and empty beyond: re-run "
                   f"`koopman-uq certify --max-steps {T}` (simulated calibration) or pass --calibration "
                   f"with trajectories of {T} steps", err=True)
    if x0_set is not None and radii:
        note = (f"note: radius bounds ||x_k - x_hat_k|| for every true initial state in the box --x0 +- "
                f"{x0_set.half_widths.tolist()} (the prediction starts from --x0)")
        if "radius_calibrated" not in radii:
            note += "; no radius_calibrated: the calibrated tubes do not take an initial set"
        click.echo(note, err=True)


def read_inputs(path, m: int) -> np.ndarray:
    """Inputs ``(T, m)`` from a CSV with one row per step and one column per input (header allowed)."""
    from koopman_uq.exceptions import DataError, DimensionError, ModelFileError

    try:
        text = Path(path).read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ModelFileError(f"inputs file {path} does not exist") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ModelFileError(f"cannot read inputs file {path} ({exc})") from exc
    rows = [r for r in csv.reader(io.StringIO(text)) if any(c.strip() for c in r)]
    if rows and not _numeric(rows[0]):
        rows = rows[1:]  # a header
    if not rows:
        raise DataError(f"inputs file {path} has no rows of numbers")
    widths = {len(r) for r in rows}
    if len(widths) != 1:
        raise DimensionError(f"inputs file {path}: rows have different numbers of columns {sorted(widths)}")
    bad = next((i for i, r in enumerate(rows) if not _numeric(r)), None)
    if bad is not None:
        raise DataError(f"inputs file {path}: data row {bad + 1} is not numeric: {rows[bad]}")
    u = np.array([[float(c) for c in r] for r in rows], dtype=float)
    if u.shape[1] != m:
        raise DimensionError(f"inputs file {path} has {u.shape[1]} columns; the model has {m} input(s)")
    if not np.all(np.isfinite(u)):
        raise DataError(f"inputs file {path} contains NaN or Inf")
    return u


def _numeric(row) -> bool:
    try:
        [float(c) for c in row]
    except ValueError:
        return False
    return True


def prediction_csv(t, x_hat, state_names, radii: dict, x_true=None) -> tuple[str, str]:
    """The CSV text (header + one row per step) and a one-line summary suffix.

    Columns: ``t``, the predicted states, ``radius`` (empty where none or infinite),
    ``radius_calibrated`` when given, and with ``x_true`` the ``<name>_true`` states and ``inside``
    (``||x_true - x_hat||_2 <= radius``; empty where no radius), plus ``inside_calibrated`` when both
    a truth and a calibrated radius are given.
    """
    T1 = len(t)
    radius = np.asarray(radii.get("radius", np.full(T1, np.inf)), dtype=float)
    cal = radii.get("radius_calibrated")
    cal = None if cal is None else np.asarray(cal, dtype=float)
    header = ["t", *state_names, "radius"]
    if cal is not None:
        header.append("radius_calibrated")
    err = None
    if x_true is not None:
        header += [f"{s}_true" for s in state_names] + ["inside"]
        if cal is not None:
            header.append("inside_calibrated")
        err = np.linalg.norm(x_true - x_hat, axis=-1)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)

    def num(v: float) -> str:
        return "" if not np.isfinite(v) else repr(float(v))

    def inside(e: float, r: float) -> str:
        return "" if not np.isfinite(r) else ("true" if e <= r else "false")

    for k in range(T1):
        row = [repr(float(t[k])), *(repr(float(v)) for v in x_hat[k]), num(radius[k])]
        if cal is not None:
            row.append(num(cal[k]))
        if err is not None:
            row += [repr(float(v)) for v in x_true[k]] + [inside(err[k], radius[k])]
            if cal is not None:
                row.append(inside(err[k], cal[k]))
        w.writerow(row)
    summary = ""
    finite = np.isfinite(radius)
    if radii:
        summary += f"; radius finite at {int(finite.sum())}/{T1} steps"
    if err is not None:
        summary += f"; max error {float(np.max(err)):.3g}"
        if finite.any():
            summary += f"; true state inside the radius at {int(np.sum(err[finite] <= radius[finite]))}/" \
                       f"{int(finite.sum())} steps"
        if cal is not None:
            fin = np.isfinite(cal)
            summary += f"; inside radius_calibrated at {int(np.sum(err[fin] <= cal[fin]))}/{T1} steps"
    return buf.getvalue(), summary
