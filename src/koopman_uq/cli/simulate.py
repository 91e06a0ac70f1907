"""`koopman-uq simulate`: write a data file (SPEC §3 .npz) of simulated trajectories."""

from __future__ import annotations

import time

import click

from koopman_uq.cli._common import parse_box, parse_levels, parse_params, parse_vector
from koopman_uq.systems.datasets import DATA_SIGNALS

_BUILTINS = "vanderpol, lorenz, cartpole, quadrotor"


@click.command("simulate")
@click.option("--system", default="vanderpol", show_default=True,
              help=f"A built-in system ({_BUILTINS}) or a user's package.module:function taking "
                   "f(t, x, u, params) (needs --x0-box and --input-box).")
@click.option("--param", "param_items", multiple=True, metavar="NAME=VALUE",
              help="A parameter of the system (repeatable), e.g. --param rho=1.5; a user's function gets "
                   "them as its params dict.")
@click.option("--x0-box", "x0_box_text", default=None, metavar="L1:H1,L2:H2,...",
              help="Box of the random initial states, one low:high per state (a single low:high applies to "
                   "every state of a built-in). Default: the system's domain.")
@click.option("--input-box", "input_box_text", default=None, metavar="L1:H1,...",
              help="Box of the inputs, one low:high per input: random inputs are uniform in it and square "
                   "waves switch between its corners. Default: the system's domain.")
@click.option("--trajectories", type=click.IntRange(min=1), default=None,
              help="Number of trajectories from random initial states (default 1000; 1 with --x0).")
@click.option("--steps", type=click.IntRange(min=1), default=200, show_default=True,
              help="Steps per trajectory.")
@click.option("--seed", type=int, default=0, show_default=True,
              help="Seed of the initial states, random inputs and noise (independent streams).")
@click.option("--dt", type=click.FloatRange(min=0, min_open=True), default=0.01, show_default=True,
              help="Sampling period (s), also the RK4 step.")
@click.option("--x0", "x0_text", default=None,
              help="One initial state, comma-separated (e.g. -0.1,-0.5): a test/truth trajectory.")
@click.option("--signal", type=click.Choice(DATA_SIGNALS), default=None,
              help="Input: i.i.d. uniform in the input box (random; default without --x0), Korda's square "
                   "wave switching every 0.3 s (square; default with --x0) or a 0.3 s-period square "
                   "wave (square-period), on every input alike.")
@click.option("--input-sign", type=float, default=None,
              help="Van der Pol's input sign (-1, the default: the paper's -u; Korda & Mezic use +1).")
@click.option("--noise-std", "noise_std_text", default=None, metavar="SIGMA",
              help="Gaussian measurement noise on every recorded state: one standard deviation or one per "
                   "state (comma list). The clean states are kept as x_true.")
@click.option("--noise-bound", "noise_bound_text", default=None, metavar="B",
              help="Uniform measurement noise in [-B, B] on every recorded state (scalar or per state).")
@click.option("--process-noise", "process_noise_text", default=None, metavar="W",
              help="Process noise: uniform in [-W, W] added to every state after each RK4 step (scalar "
                   "or per state).")
@click.option("--out", "out_path", required=True, type=click.Path(dir_okay=False),
              help="Output .npz data file.")
def command(system, param_items, x0_box_text, input_box_text, trajectories, steps, seed, dt, x0_text,
            signal, input_sign, noise_std_text, noise_bound_text, process_noise_text, out_path) -> None:
    """Simulate trajectories (RK4, input held over each step) and write them to OUT."""
    import numpy as np

    from koopman_uq.exceptions import ConfigError
    from koopman_uq.systems import SYSTEMS, make_system, simulate, system_record
    from koopman_uq.systems.datasets import signal_dataset
    from koopman_uq.systems.noise import add_measurement_noise, noise_rng
    from koopman_uq.systems.signals import box_square_wave
    from koopman_uq.systems.user import looped_note

    params = parse_params(param_items)
    if input_sign is not None:
        if system != "vanderpol":
            raise ConfigError(f"--input-sign is Van der Pol's; for --system {system} use --param")
        params["input_sign"] = input_sign
    dims = SYSTEMS[system] if system in SYSTEMS else None
    x0_box = None if x0_box_text is None else parse_box(x0_box_text, "--x0-box",
                                                        None if dims is None else len(dims.state_names))
    input_box = None if input_box_text is None else parse_box(input_box_text, "--input-box",
                                                              None if dims is None else len(dims.input_names))
    sys_ = make_system(system, params, x0_box, input_box)
    noise_std = parse_levels(noise_std_text, "--noise-std")
    noise_bound = parse_levels(noise_bound_text, "--noise-bound")
    process_noise = parse_levels(process_noise_text, "--process-noise")
    if noise_std is not None and noise_bound is not None:
        raise ConfigError("give one measurement noise model: --noise-std or --noise-bound, not both")
    n, m = sys_.n_states, sys_.n_inputs
    if signal is None:
        signal = "square" if x0_text is not None else "random"
    start = time.perf_counter()
    if x0_text is None:
        trajectories = 1000 if trajectories is None else trajectories
        data = signal_dataset(sys_, signal, seed, trajectories, steps, dt, process_noise=process_noise)
    else:  # one test/truth trajectory from the given x0
        if trajectories not in (None, 1):
            raise ConfigError(f"--x0 simulates one trajectory, but --trajectories is {trajectories}; "
                              "drop one of them")
        x0 = parse_vector(x0_text, "--x0", n)[None]
        if signal == "random":
            rng = np.random.default_rng(np.random.SeedSequence(seed).spawn(2)[1])
            u = rng.uniform(sys_.input_box[0], sys_.input_box[1], size=(1, steps, m))
        else:
            kind = "korda" if signal == "square" else "period"
            u = box_square_wave(steps, dt, sys_.input_box, kind=kind)[None]
        rng_w = None if process_noise is None else noise_rng(seed, "process")
        data = simulate(sys_, x0, u, dt, process_noise=process_noise, rng=rng_w)
        data = data._replace(system=system_record(sys_, dt, signal=signal, seed=seed, x0=x0[0].tolist()))
    per_call = (time.perf_counter() - start) / (4 * data.n_trajectories * data.n_steps)  # RK4: 4 a step
    if noise_std is not None or noise_bound is not None:
        data = add_measurement_noise(data, noise_rng(seed, "measurement"), noise_std, noise_bound)
    data.save(out_path)
    noun = "trajectory" if data.n_trajectories == 1 else "trajectories"
    noise = "".join(f", {k} {np.array2string(v, precision=3, separator=',')}" for k, v in data.noise.items())
    click.echo(f"wrote {out_path}: {data.n_trajectories} {noun} x {data.n_steps} steps of "
               f"{data.dt:g} s ({system}, {n} states, {m} inputs, input {signal}, seed {seed}{noise})")
    if sys_.batching == "looped":  # certify evaluates it some 1e8 times
        click.echo(f"koopman-uq: note: {looped_note(sys_, per_call)}", err=True)
