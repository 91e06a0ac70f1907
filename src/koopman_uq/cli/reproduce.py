"""`koopman-uq reproduce`: the paper's whole experiment in one command (SPEC §1-3)."""

from __future__ import annotations

import sys
import time

import click

from koopman_uq.cli._common import engine_options


@click.command("reproduce")
@click.option("--config", "config_path", type=click.Path(dir_okay=False), default=None,
              help="TOML file merged over the packaged defaults (koopman_uq/experiments/paper.toml): a key "
                   "it sets replaces the default, a key it omits keeps it, an unknown key is an error.")
@click.option("--out", "out", type=click.Path(file_okay=False), default=None,
              help="Run folder to write (default runs/<run.name>, e.g. runs/paper). Built in "
                   "<out>.partial-<pid> and moved into place only when complete.")
@click.option("--quick", is_flag=True, default=False,
              help="The same pipeline on reduced sizes (the [quick] sections of the config): a smoke test.")
@click.option("--progress/--no-progress", default=True, show_default=True,
              help="Progress bars (tqdm) on stderr.")
@engine_options
def command(config_path, out, quick, progress, workers, scheduler) -> None:
    """Run data, EDMD, autoencoders, certification, test trajectory and evaluation; write the run folder
    (config.json, manifest.json, results.json, models/, figures/, tables/, report.md).

    Exit code 0 when every stage succeeded, 1 when some stage failed (recorded in results.json and
    report.md), 2 on bad input."""
    from tqdm import tqdm

    from koopman_uq.experiments import load_config, run_reproduction

    config = load_config(config_path, quick=quick)
    out = out or f"runs/{config['run']['name']}"
    bars: dict[str, tqdm] = {}

    def overall(n_done: int, n_total: int, message: str) -> None:
        if not progress:
            return
        bar = bars.get("overall")
        if bar is None:
            bar = bars["overall"] = tqdm(total=n_total, desc="reproduce", unit="stage", position=0,
                                         file=sys.stderr, leave=True, dynamic_ncols=True)
        bar.total = n_total
        bar.n = n_done
        bar.set_postfix_str(message[:40])
        bar.refresh()

    def on_stage(name: str, status: str, seconds: float, error: str | None) -> None:
        line = f"  {name}: {status} ({seconds:.1f} s)" + (f" - {error}" if error else "")
        if progress and "overall" in bars:
            tqdm.write(line, file=sys.stderr)
        else:
            click.echo(line, err=True)

    def fit_progress(label: str):
        if not progress:
            return None
        state: dict[str, tqdm] = {}

        def report(n_done: int, n_total: int, message: str) -> None:
            bar = state.get("bar")
            if bar is None:
                bar = state["bar"] = tqdm(total=n_total, desc=f"  fit {label}", position=1, leave=False,
                                          file=sys.stderr, dynamic_ncols=True)
            bar.total = n_total
            bar.n = min(n_done, n_total)
            bar.set_postfix_str(str(message)[:30])
            bar.refresh()
            if n_done >= n_total:
                bar.close()

        return report

    t0 = time.perf_counter()
    try:
        result = run_reproduction(config, out, progress=overall, on_stage=on_stage, fit_progress=fit_progress,
                                  command=["koopman-uq", "reproduce", *sys.argv[2:]], workers=workers,
                                  scheduler=scheduler)
    finally:
        for bar in bars.values():
            bar.close()
    click.echo(f"run folder {result.path} complete in {time.perf_counter() - t0:.1f} s; "
               f"report: {result.path / 'report.md'}")
    if not result.ok:
        click.echo(f"{len(result.failures)} stage(s) failed: "
                   + "; ".join(f["stage"] for f in result.failures[:8])
                   + (" ..." if len(result.failures) > 8 else ""), err=True)
        raise click.exceptions.Exit(1)
