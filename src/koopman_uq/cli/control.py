"""`koopman-uq control`: closed-loop Koopman MPC on a true system, optionally with tube-tightened
constraints; writes one CSV per episode, summary.json and figures into a run folder (atomically)."""

from __future__ import annotations

from pathlib import Path

import click
import numpy as np

from koopman_uq.cli._common import parse_box, parse_levels, parse_params, progress_bar

RUN_TOOL = "koopman-uq control"


def _levels(text: str, name: str) -> tuple[float, ...]:
    return tuple(np.atleast_1d(parse_levels(text, name)).tolist())


@click.command("control")
@click.option("--model", "model_dir", required=True, type=click.Path(file_okay=False),
              help="Model folder written by `koopman-uq fit` (with certificate.json for --tube).")
@click.option("--system", default="vanderpol", show_default=True,
              help="The true system in the loop: a built-in or package.module:function (as in simulate).")
@click.option("--param", "param_items", multiple=True, metavar="NAME=VALUE",
              help="A parameter of the system (repeatable), as in simulate.")
@click.option("--input-sign", type=float, default=None,
              help="Van der Pol's input sign (default -1, the paper's; must match the model's data).")
@click.option("--reference", required=True,
              help="square:AMPLITUDE,PERIOD (seconds) or a CSV (one row per step, one column per "
                   "tracked state).")
@click.option("--track", "track", required=True, multiple=True, help="Tracked state (repeatable).")
@click.option("--q", type=float, default=1.0, show_default=True, help="Weight on the tracking error.")
@click.option("--r", type=float, default=0.01, show_default=True, help="Weight on u^2.")
@click.option("--constraint", "constraints", multiple=True,
              help='State constraint, e.g. "x2>=-0.4" or "x1+0.5*x2<=1" (repeatable).')
@click.option("--horizon", type=click.IntRange(min=1), default=30, show_default=True,
              help="MPC horizon (steps).")
@click.option("--tube", default="none", show_default=True,
              help="Tube method of the certificate that tightens the constraints, or none (plain MPC).")
@click.option("--level", type=click.FloatRange(0, 1, min_open=True, max_open=True), default=0.95,
              show_default=True,
              help="Coverage level of a calibrated tube (and of the closed-loop calibration).")
@click.option("--tighten-steps", type=click.IntRange(min=1), default=10, show_default=True,
              help="Horizon steps the tube covers (K); later steps hold the step-K margin.")
@click.option("--calibrate-episodes", type=click.IntRange(min=0), default=50, show_default=True,
              help="Closed-loop calibration: scale the tube by the split-conformal factor (at --level) from "
                   "this many extra episodes of their own seed stream (0: the tube as certified).")
@click.option("--episodes", type=click.IntRange(min=1), default=200, show_default=True)
@click.option("--seconds", type=click.FloatRange(min=0, min_open=True), default=12.0, show_default=True,
              help="Length of each episode.")
@click.option("--process-noise", default="0", show_default=True,
              help="Uniform process noise half-width per step: one value or one per state.")
@click.option("--noise-states", default=None, help="Comma-separated states a scalar --process-noise acts on "
                                                   "(default: all).")
@click.option("--noise-std", default="0", show_default=True,
              help="Gaussian measurement noise std (one value or one per state).")
@click.option("--noise-bound", default="0", show_default=True,
              help="Uniform measurement noise half-width (one value or one per state).")
@click.option("--x0-box", default=None, metavar="L1:H1,L2:H2,...",
              help="Initial states uniform in this box, one low:high per state or one for all "
                   "(default -0.1:0.1).")
@click.option("--input-box", default=None, metavar="L1:H1,...",
              help="Input bounds of the MPC, one low:high per input (default: the system's input box).")
@click.option("--soft/--hard", default=True, show_default=True,
              help="Soft constraints (exact L1 penalty) or hard ones (infeasible solves fall back).")
@click.option("--penalty", type=click.FloatRange(min=0, min_open=True), default=1e3, show_default=True,
              help="L1 penalty weight of the soft constraints.")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--compare-plain", is_flag=True, help="Also run the plain controller on the same episodes.")
@click.option("--out", "out_dir", required=True, type=click.Path(file_okay=False), help="Run folder.")
@click.option("--progress/--no-progress", default=True, show_default=True, help="Progress bar on stderr.")
def command(model_dir, system, param_items, input_sign, reference, track, q, r, constraints, horizon,
            tube, level, tighten_steps, calibrate_episodes, episodes, seconds, process_noise, noise_states,
            noise_std, noise_bound, x0_box, input_box, soft, penalty, seed, compare_plain, out_dir,
            progress) -> None:
    """Closed-loop Koopman MPC of SYSTEM with MODEL; writes episodes, summary.json and figures to OUT."""
    from koopman_uq.certify.certificate import load_certificate
    from koopman_uq.control.run import ControlSetup, run_control
    from koopman_uq.models import load_model
    from koopman_uq.systems import make_system
    from koopman_uq.tubes.base import TUBE_METHODS

    tube_name = None if tube.lower() == "none" else tube
    if tube_name is not None and tube_name not in TUBE_METHODS:
        from koopman_uq.exceptions import ConfigError

        raise ConfigError(f"--tube {tube!r} is not a tube method; choose none or one of "
                          f"{sorted(TUBE_METHODS)}")
    model = load_model(Path(model_dir))
    cert = load_certificate(Path(model_dir)) if tube_name is not None else None
    n, m = int(model.n_states_), int(model.n_inputs_)
    x0 = parse_box(x0_box, "--x0-box", n) if x0_box else None
    ubox = parse_box(input_box, "--input-box", m) if input_box else None
    params = parse_params(param_items)
    if input_sign is not None:
        params["input_sign"] = input_sign
    sys_ = make_system(system, params, x0, ubox)
    setup = ControlSetup(
        track=tuple(track), reference=reference, constraints=tuple(constraints), horizon=horizon, q=q, r=r,
        tube=tube_name, level=level, tighten_steps=tighten_steps, calibrate_episodes=calibrate_episodes,
        episodes=episodes, seconds=seconds, process_noise=_levels(process_noise, "--process-noise"),
        noise_states=tuple(s.strip() for s in noise_states.split(",")) if noise_states else (),
        noise_std=_levels(noise_std, "--noise-std"), noise_bound=_levels(noise_bound, "--noise-bound"),
        x0_box=x0, input_box=ubox, soft=soft,
        penalty=penalty, seed=seed, compare_plain=compare_plain)

    with progress_bar(progress, "control", "episode") as callback:
        run = run_control(model, cert, sys_, setup, progress=callback)
    from koopman_uq.control.artifacts import write_run

    write_run(run, out_dir, setup, command_line=None, tool=RUN_TOOL)
    click.echo(_summary_text(run.summary, out_dir))


def _summary_text(s: dict, out_dir) -> str:
    def line(name, d):
        return (f"  {name:6s}: {d['episodes_violating']}/{d['episodes']} episodes violate "
                f"({100 * d['steps_violating_fraction']:.2f}% of steps, worst {d['worst_violation']:.3g}), "
                f"RMSE {d['rmse']:.4g}, solve median {d['solve_time_median_ms']:.3f} ms / p99 "
                f"{d['solve_time_p99_ms']:.3f} ms (CPU {d['solve_cpu_time_median_ms']:.3f} / "
                f"{d['solve_cpu_time_p99_ms']:.3f} ms), infeasible {d['infeasible_steps']}, "
                f"fallback {d['fallback_steps']}")
    lines = [f"wrote {out_dir}", line("tube" if "tighten_steps" in s else "plain", s)]
    if "plain" in s:
        lines.append(line("plain", s["plain"]))
        lines.append(f"  RMSE ratio tube / plain: {s['rmse_ratio_vs_plain']:.3f}")
    if "closed_loop_coverage" in s:
        c = s["closed_loop_coverage"]
        lines.append(f"  tube coverage on these closed-loop episodes: "
                     f"{100 * c['windows_covered_fraction']:.2f}% of {c['window_steps']}-step windows, "
                     f"{100 * c['one_step_covered_fraction']:.2f}% of steps "
                     f"(one-step), gamma = {s.get('scale', 1.0):.4g}")
    return "\n".join(lines)
