"""The `koopman-uq` command line. One module per subcommand; each exposes ``command``."""

from __future__ import annotations

import importlib
import sys

import click

from koopman_uq import __version__
from koopman_uq.exceptions import KoopmanUQError

SUBCOMMANDS = ("simulate", "fit", "certify", "predict", "evaluate", "control", "reproduce", "sweep")


class _LazyGroup(click.Group):
    """Imports a subcommand's module only when it runs (keeps `--help` and EDMD free of torch)."""

    def list_commands(self, ctx):
        return list(SUBCOMMANDS)

    def get_command(self, ctx, name):
        if name not in SUBCOMMANDS:
            return None
        try:
            return importlib.import_module(f"koopman_uq.cli.{name}").command
        except ModuleNotFoundError as exc:
            if exc.name == f"koopman_uq.cli.{name}":
                return None  # subcommand not built yet
            raise


@click.group(cls=_LazyGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="koopman-uq")
def cli() -> None:
    """Koopman-operator models with certified uncertainty sets."""


def main(argv: list[str] | None = None) -> int:
    """Entry point: bad input gives a one-line message on stderr and a non-zero exit code."""
    try:
        # with standalone_mode=False click returns (not raises) the code of a `click.exceptions.Exit`
        rv = cli.main(args=argv, prog_name="koopman-uq", standalone_mode=False)
    except click.exceptions.Abort:
        click.echo("koopman-uq: aborted", err=True)
        return 130
    except click.ClickException as exc:
        click.echo(f"koopman-uq: {exc.format_message()}", err=True)
        return exc.exit_code
    except KoopmanUQError as exc:
        click.echo(f"koopman-uq: error: {type(exc).__name__}: {exc}", err=True)
        return 2
    except click.exceptions.Exit as exc:
        return exc.exit_code
    return rv if isinstance(rv, int) and not isinstance(rv, bool) else 0



def run() -> None:
    """Console-script entry point."""
    sys.exit(main())
