"""The ``gaptrack`` command line: parses, calls the library, reports.

Errors derived from :class:`gaptrack.errors.GaptrackError` are printed as one line with
a hint and exit non-zero; ``--debug`` shows the traceback instead.
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from functools import wraps
from typing import Annotated, Any

import typer

from gaptrack import __version__
from gaptrack.errors import GaptrackError

app = typer.Typer(
    name="gaptrack",
    help="Multi-camera BEEtag motion capture and gap-traversal analysis.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)
tags_app = typer.Typer(help="BEEtag code lists and printable sheets.", no_args_is_help=True)
app.add_typer(tags_app, name="tags")

_state = {"debug": False}


def _version(value: bool) -> None:
    if value:
        typer.echo(f"gaptrack {__version__}")
        raise typer.Exit()


@app.callback()
def main(
    debug: Annotated[bool, typer.Option("--debug", help="Show tracebacks on errors.")] = False,
    version: Annotated[
        bool,
        typer.Option("--version", callback=_version, is_eager=True, help="Print the version."),
    ] = False,
) -> None:
    """gaptrack: detect BEEtags, calibrate cameras, reconstruct and analyse gap trials."""
    _state["debug"] = debug


def reports_errors(func: Callable[..., Any]) -> Callable[..., Any]:
    """Turn a GaptrackError into a one-line message, a hint and exit code 1."""

    @wraps(func)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return func(*args, **kwargs)
        except GaptrackError as err:
            if _state["debug"]:
                raise
            typer.secho(f"error: {err}", err=True, fg=typer.colors.RED)
            if err.hint:
                typer.echo(f"hint: {err.hint}", err=True)
            sys.exit(err.exit_code)

    return wrapper


@tags_app.command("list")
@reports_errors
def tags_list(
    list_name: Annotated[
        str, typer.Option("--list", help="Code list: master, rotation-safe or robust.")
    ] = "master",
) -> None:
    """Print the IDs of a BEEtag code list, one per line."""
    from gaptrack.tags import code_list

    typer.echo("\n".join(map(str, code_list(list_name))))
