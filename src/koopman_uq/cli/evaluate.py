"""`koopman-uq evaluate`: coverage and tightness of a model's tubes on a file of (noisy) trajectories."""

from __future__ import annotations

from pathlib import Path

import click


def _split_names(values: tuple[str, ...]) -> list[str]:
    """``--methods a --methods b`` and ``--methods a,b`` alike."""
    return [n.strip() for v in values for n in v.split(",") if n.strip()]


@click.command("evaluate")
@click.option("--model", "model_dir", required=True, type=click.Path(file_okay=False),
              help="Model folder with a certificate (`koopman-uq fit` then `certify`).")
@click.option("--data", "data_path", required=True, type=click.Path(dir_okay=False),
              help="Measured trajectories (.npz); one prediction per trajectory from its first state.")
@click.option("--truth", "truth_path", type=click.Path(dir_okay=False), default=None,
              help="Clean states of the same trajectories (.npz, same shape); default: the data's x_true, "
                   "else the data themselves.")
@click.option("--x0-bound", "x0_bound", default=None,
              help="Half-width of the box of true initial states around each measured x0 (one value or "
                   "one per state); sound tubes then bound every trajectory from the box.")
@click.option("--methods", "methods", multiple=True,
              help="Tube methods to evaluate (repeatable or comma-separated; default: every fitted one).")
@click.option("--level", type=float, default=0.95, show_default=True,
              help="Coverage level of the calibrated tubes.")
@click.option("--threshold", type=click.FloatRange(min=0, min_open=True), default=1.0, show_default=True,
              help="Radius that ends the certified horizon.")
@click.option("--out", "out_path", required=True, type=click.Path(dir_okay=False),
              help="JSON file to write (eval.json).")
@click.option("--progress/--no-progress", default=True, show_default=True, help="Progress bar on stderr.")
def command(model_dir, data_path, truth_path, x0_bound, methods, level, threshold, out_path,
            progress) -> None:
    """Evaluate the certified tubes of MODEL on DATA against the true states; write OUT (JSON)."""
    from koopman_uq.certify.certificate import load_certificate
    from koopman_uq.cli._common import parse_x0_bound, progress_bar
    from koopman_uq.data import TrajectorySet
    from koopman_uq.evaluation import evaluate_tubes
    from koopman_uq.exceptions import ConfigError, DimensionError
    from koopman_uq.io import write_json
    from koopman_uq.models import load_model
    from koopman_uq.noise import noise_from_data
    from koopman_uq.tubes._common import check_level

    check_level(level)
    model_dir = Path(model_dir)
    model = load_model(model_dir)
    cert = load_certificate(model_dir)
    if cert is None:
        raise ConfigError(f"{model_dir} has no certificate; run `koopman-uq certify --model {model_dir} "
                          "--data DATA` first")
    cert.check_model(model)
    data = TrajectorySet.load(data_path)
    if (data.n_states, data.n_inputs) != (model.n_states_, model.n_inputs_):
        raise DimensionError(f"{data_path} has n={data.n_states}, m={data.n_inputs}; the model expects "
                             f"n={model.n_states_}, m={model.n_inputs_}")
    truth = TrajectorySet.load(truth_path) if truth_path else None
    bound = None
    if x0_bound is not None:
        bound = parse_x0_bound(x0_bound, data.n_states)
    names = _split_names(methods) or list(cert.methods)
    unknown = [n for n in names if n not in cert.methods]
    if unknown:
        raise ConfigError(f"method(s) {unknown} are not in the certificate (fitted: {sorted(cert.methods)}); "
                          "choose from those or re-run `koopman-uq certify --method NAME`")

    with progress_bar(progress, "evaluate", "traj") as callback:
        table = evaluate_tubes(model, {n: cert.methods[n] for n in names}, data, truth=truth,
                               x0_bound=bound, level=level, threshold=threshold, progress=callback,
                               model_name=model_dir.name)
    doc = table.summary()
    data_noise = noise_from_data(data)
    doc.update(model=str(model_dir), data=str(data_path), level=level,
               declared_noise=cert.noise, data_noise=None if data_noise is None else data_noise.to_dict())
    write_json(out_path, doc)
    click.echo(render(doc, Path(out_path)))


def render(doc: dict, path: Path) -> str:
    """The printed table of an eval.json document."""
    def f(v, spec=".3g"):
        if v is None:
            return "-"
        if isinstance(v, str):
            return v
        return format(v, spec)

    lines = [f"coverage against {doc['truth']} states"
             + ("" if doc.get("x0_bound") is None else f", initial box half-widths {list(doc['x0_bound'])}")
             + f"; wrote {path}",
             f"{'method':<16} {'guarantee':<14} {'path cov':>8} {'min step':>8} {'med ratio':>9} "
             f"{'max ratio':>9} {'horizon med/min s':>18} {'check viol.':>11} {'cov. clean':>10}"]
    for name, m in doc["methods"].items():
        if m.get("error"):
            lines.append(f"{name:<16} failed: {m['error'].splitlines()[0][:150]}")
            continue
        g = m["guarantee"] + ("" if m["level"] is None else f" {m['level']:g}")
        lines.append(f"{name:<16} {g:<14} {f(m['path_coverage'], '.3f'):>8} "
                     f"{f(m['step_coverage_min'], '.3f'):>8} {f(m['median_ratio']):>9} "
                     f"{f(m['max_ratio']):>9} "
                     f"{f(m['horizon_median_s'], '.2f') + ' / ' + f(m['horizon_min_s'], '.2f'):>18} "
                     f"{f(m['check_violations'], 'd'):>11} {f(m['coverage_where_check_clean'], '.4f'):>10}")
    n = next(iter(doc["methods"].values()), {})
    lines.append(f"{n.get('n_trajectories', 0)} trajectories x {n.get('n_steps', 0)} steps")
    return "\n".join(lines)
