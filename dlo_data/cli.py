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


def _flags_show_no_type() -> None:
    """typer 0.29 prints every flag as `--json <bool>` in --help, which invites `--json true`
    (then refused as "unexpected extra argument"). A flag takes no value: show none. (typer is
    pinned below 0.30; tests/test_first_hour.py checks the help text.)"""
    try:
        from typer.core import TyperOption
    except ImportError:  # pragma: no cover - another typer layout: leave its help as it is
        return
    shown = TyperOption.display_type_rich

    def display_type_rich(self: TyperOption, ctx: object) -> str | None:
        if getattr(self, "is_flag", False) and self.metavar is None:
            return None
        return shown(self, ctx)  # type: ignore[arg-type]

    TyperOption.display_type_rich = display_type_rich  # type: ignore[method-assign]
    try:
        from typer.core import TyperArgument
    except ImportError:  # pragma: no cover
        return
    shown_arg = TyperArgument.display_type_rich

    def argument_type_rich(self: TyperArgument, ctx: object) -> str | None:
        """`serve PATH <list[Path]>` is Python's annotation, not a user's word: `<path...>`."""
        text = shown_arg(self, ctx)  # type: ignore[arg-type]
        if isinstance(text, str) and text.startswith("<list[") and text.endswith("]>"):
            return "<" + text[6:-2].lower() + "...>"
        return text

    TyperArgument.display_type_rich = argument_type_rich  # type: ignore[method-assign]


_flags_show_no_type()

app = typer.Typer(
    name="dlo-data",
    help="Generate, ingest, validate, load and publish rope (DLO) dynamics datasets.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


def _register_all() -> None:
    """Every command module registers itself; a missing one is an installation error, never a
    silently absent command."""
    for name in COMMAND_MODULES:
        importlib.import_module(f"dlo_data.commands.{name}").register(app)


_register_all()


def _version(value: bool) -> None:
    if value:
        from importlib.metadata import PackageNotFoundError, version

        try:
            typer.echo(f"dlo-data {version('dlo-data')}")
        except PackageNotFoundError:
            typer.echo("dlo-data (not installed as a package)")
        raise typer.Exit(0)


@app.callback()
def _root(
    show_version: bool = typer.Option(
        False, "--version", callback=_version, is_eager=True, help="Print the version and exit."
    ),
) -> None:
    """Generate, ingest, validate, load and publish rope (DLO) dynamics datasets."""


def _command_name(argv: list[str]) -> str:
    """The sub-command a command line runs (for messages): its first word not an option."""
    return next((a for a in argv if not a.startswith("-")), "")


# Commands whose PATH arguments are local folders: typer's Path type turns `s3://b/x` into
# `s3:/b/x`, which then "does not exist". A URL is refused as a URL, naming where URLs work.
LOCAL_ONLY = frozenset({"info", "validate", "stats", "upgrade", "verify", "export", "view",
                        "plot", "release", "serve", "train", "eval"})


def refuse_urls(argv: list[str]) -> None:
    """One line for a URL given to a command that reads and writes local folders only
    (generate and ingest check their own: generate takes a URL --out with --ray)."""
    from dlo_data.urls import is_url

    command = _command_name(argv)
    if command not in LOCAL_ONLY:
        return
    for arg in argv:
        value = arg.split("=", 1)[1] if arg.startswith("--") and "=" in arg else arg
        if is_url(value):
            raise DloDataError(
                f"{value}: dlo-data {command} works on local folders, not URLs; from Python "
                f"dlo_data.open_dataset({value!r}) reads a URL dataset, and "
                "dlo_data.remote.resolve_dataset_path mirrors it into a local folder")


def main() -> None:
    try:
        refuse_urls(sys.argv[1:])
        rc = app(standalone_mode=False)
        if isinstance(rc, int) and rc:
            sys.exit(rc)
    except ImportError as exc:  # an optional extra a command did not check for itself
        from dlo_data.commands.extras import from_import_error

        err = from_import_error(_command_name(sys.argv[1:]), exc)
        if err is None:
            raise
        typer.secho(f"error: {err}", fg="red", err=True)
        sys.exit(err.exit_code)
    except DloDataError as exc:
        typer.secho(f"error: {exc}", fg="red", err=True)
        sys.exit(exc.exit_code)
    except OSError as exc:  # a full disk, an I/O error: one line naming file and errno
        from dlo_data.store.oserrors import storage_error

        err = storage_error(exc)
        typer.secho(f"error: {err}", fg="red", err=True)
        sys.exit(err.exit_code)
    except KeyboardInterrupt:
        typer.secho("interrupted", fg="yellow", err=True)
        sys.exit(130)
    except typer.Exit as exc:
        sys.exit(exc.exit_code)
    except SystemExit:
        raise
    except Exception as exc:  # click usage errors and the like
        usage, abort = _click_exception_types()
        if type(exc).__name__ == "NoArgsIsHelpError":  # `dlo-data` alone: the help, no error
            message = str(getattr(exc, "message", "") or "").strip()
            if message:  # click prints the help into the message; typer's rich help is shown
                typer.echo(message, err=True)
            sys.exit(exc.exit_code)  # type: ignore[attr-defined]
        if isinstance(exc, usage):
            typer.secho(f"error: {_usage_line(exc)}", fg="red", err=True)
            sys.exit(exc.exit_code)
        if isinstance(exc, abort):
            sys.exit(130)
        raise


def _usage_line(exc: Exception) -> str:
    """A usage error as one line: click's message and where the options are listed (click's
    own form is four lines: usage, a hint, a blank line and the message)."""
    message = " ".join(str(exc.format_message()).split())  # type: ignore[attr-defined]
    ctx = getattr(exc, "ctx", None)
    path = getattr(ctx, "command_path", None) or "dlo-data"
    return f"{message} (`{path} --help` lists the options)"


def _click_exception_types() -> tuple[tuple[type, ...], tuple[type, ...]]:
    """Usage-error and abort classes of click and of the click copy typer >= 0.22 bundles
    (`typer._click`), whose exceptions do not subclass click's own."""
    usage: list[type] = []
    abort: list[type] = [typer.Abort]
    for name in ("click.exceptions", "typer._click.exceptions"):
        try:
            mod = importlib.import_module(name)
        except ImportError:
            continue
        usage.append(mod.ClickException)
        if hasattr(mod, "Abort"):
            abort.append(mod.Abort)
    return tuple(usage), tuple(abort)


if __name__ == "__main__":
    main()
