"""`koopman-uq sweep`: a grid of fits, certifications and evaluations, one row per cell and method."""

from __future__ import annotations

import sys

import click

from koopman_uq.cli._common import engine_options


@click.command("sweep")
@click.option("--config", "config_path", type=click.Path(dir_okay=False), default=None,
              help="Sweep TOML ([sweep] settings, [grid] axes, [models.KIND] options); default: the sample "
                   "shipped as koopman_uq/experiments/sweep.toml.")
@click.option("--out", "out", type=click.Path(file_okay=False), required=True,
              help="Folder for results.csv (and results.parquet with pyarrow) and sweep.json; a rerun on "
                   "it skips the cells already finished.")
@click.option("--progress/--no-progress", default=True, show_default=True, help="Progress bar on stderr.")
@engine_options
def command(config_path, out, progress, workers, scheduler) -> None:
    """Run every cell of the grid (system x model x size x seed x noise level; each certified with every
    tube method of the grid and evaluated on fresh trajectories) not yet in OUT/results.csv."""
    from tqdm import tqdm

    from koopman_uq.experiments.sweep import load_sweep, run_sweep

    cfg = load_sweep(config_path)
    bar: dict[str, tqdm] = {}

    def report(n_done: int, n_total: int, message: str) -> None:
        if not progress:
            return
        if "bar" not in bar:
            bar["bar"] = tqdm(total=n_total, desc="sweep", unit="cell", file=sys.stderr, dynamic_ncols=True)
        bar["bar"].n = n_done
        bar["bar"].set_postfix_str(message[:40])
        bar["bar"].refresh()

    try:
        result = run_sweep(cfg, out, workers=workers, scheduler=scheduler, progress=report)
    finally:
        if "bar" in bar:
            bar["bar"].close()
    click.echo(f"{result.path / 'results.csv'}: {result.n_rows} rows ({result.n_run} cells run, "
               f"{result.n_skipped} already finished) in {result.wall_s:.1f} s"
               + ("; results.parquet written" if result.parquet else ""))
    if result.n_failed_rows:
        click.echo(f"{result.n_failed_rows} row(s) failed: see the error column", err=True)
        raise click.exceptions.Exit(1)
