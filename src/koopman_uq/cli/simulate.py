"""`koopman-uq simulate`: write a data file (SPEC §3 .npz) of simulated trajectories."""

from __future__ import annotations

import click

from koopman_uq.cli._common import parse_vector
from koopman_uq.systems import SYSTEMS

SIGNALS = ("random", "square", "square-period")


@click.command("simulate")
@click.option("--system", default="vanderpol", show_default=True,
              type=click.Choice(sorted(SYSTEMS)), help="The system to simulate.")
@click.option("--trajectories", type=click.IntRange(min=1), default=None,
              help="Number of trajectories from random initial states (default 1000; 1 with --x0).")
@click.option("--steps", type=click.IntRange(min=1), default=200, show_default=True,
              help="Steps per trajectory.")
@click.option("--seed", type=int, default=0, show_default=True,
              help="Seed of the initial states and random inputs.")
@click.option("--dt", type=click.FloatRange(min=0, min_open=True), default=0.01, show_default=True,
              help="Sampling period (s), also the RK4 step.")
@click.option("--x0", "x0_text", default=None,
              help="One initial state, comma-separated (e.g. -0.1,-0.5): a test/truth trajectory.")
@click.option("--signal", type=click.Choice(SIGNALS), default=None,
              help="Input: i.i.d. uniform in [-1, 1] (random; default without --x0), Korda's square "
                   "wave switching every 0.3 s (square; default with --x0) or a 0.3 s-period square "
                   "wave (square-period).")
@click.option("--input-sign", type=float, default=-1.0, show_default=True,
              help="Van der Pol's input sign (-1: the paper's -u; Korda & Mezic use +1).")
@click.option("--out", "out_path", required=True, type=click.Path(dir_okay=False),
              help="Output .npz data file.")
def command(system, trajectories, steps, seed, dt, x0_text, signal, input_sign, out_path) -> None:
    """Simulate trajectories (RK4, input held over each step) and write them to OUT."""
    import numpy as np

    from koopman_uq.exceptions import ConfigError
    from koopman_uq.systems import simulate, square_wave
    from koopman_uq.systems.datasets import random_dataset

    sys_ = SYSTEMS[system](input_sign=input_sign)
    n, m = sys_.n_states, sys_.n_inputs
    if signal is None:
        signal = "square" if x0_text is not None else "random"
    if x0_text is not None:
        if trajectories not in (None, 1):
            raise ConfigError(f"--x0 simulates one trajectory, but --trajectories is {trajectories}; "
                              "drop one of them")
        x0 = parse_vector(x0_text, "--x0", n)[None]
        trajectories = 1
    else:
        trajectories = 1000 if trajectories is None else trajectories
    if signal == "random":
        if x0_text is None:
            data = random_dataset(sys_, seed, trajectories, steps, dt)
        else:
            rng = np.random.default_rng(np.random.SeedSequence(seed).spawn(2)[1])
            data = simulate(sys_, x0, rng.uniform(-1.0, 1.0, size=(1, steps, m)), dt)
    else:
        if m != 1:
            raise ConfigError(f"--signal {signal} is a scalar input, but {system} has {m} inputs")
        u = square_wave(steps, dt, kind="korda" if signal == "square" else "period")
        if x0_text is None:
            seq_x = np.random.SeedSequence(seed).spawn(2)[0]
            x0 = np.random.default_rng(seq_x).uniform(-1.0, 1.0, size=(trajectories, n))
        data = simulate(sys_, x0, np.broadcast_to(u, (x0.shape[0],) + u.shape), dt)
    data.save(out_path)
    noun = "trajectory" if data.n_trajectories == 1 else "trajectories"
    click.echo(f"wrote {out_path}: {data.n_trajectories} {noun} x {data.n_steps} steps of "
               f"{data.dt:g} s ({system}, input {signal}, input_sign {input_sign:g}, seed {seed})")
