"""The `dlo-data` command: a thin typer app over the library API.

User errors (`DloDataError`) are printed as one line without a traceback; exit 2 for bad input,
1 for internal failures.
"""

from __future__ import annotations

import importlib
import sys

import typer

from dlo_data.commands import COMMAND_MODULES
from dlo_data.errors import DloDataError

app = typer.Typer(
    name="dlo-data",
    help="Generate, ingest, validate, load and publish rope (DLO) dynamics datasets.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


def _register_all() -> None:
    for name in COMMAND_MODULES:
        try:
            module = importlib.import_module(f"dlo_data.commands.{name}")
        except ModuleNotFoundError as exc:
            if exc.name == f"dlo_data.commands.{name}":
                continue  # that command is not part of this build yet
            raise
        module.register(app)


_register_all()


def main() -> None:
    try:
        rc = app(standalone_mode=False)
        if isinstance(rc, int) and rc:
            sys.exit(rc)
    except DloDataError as exc:
        typer.secho(f"error: {exc}", fg="red", err=True)
        sys.exit(exc.exit_code)
    except KeyboardInterrupt:
        typer.secho("interrupted", fg="yellow", err=True)
        sys.exit(130)
    except typer.Exit as exc:
        sys.exit(exc.exit_code)
    except SystemExit:
        raise
    except Exception as exc:  # click usage errors and the like
        import click

        if isinstance(exc, click.exceptions.ClickException):
            exc.show()
            sys.exit(exc.exit_code)
        if isinstance(exc, click.exceptions.Abort):
            sys.exit(130)
        raise


if __name__ == "__main__":
    main()
