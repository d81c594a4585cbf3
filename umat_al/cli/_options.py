"""The options every command takes: -q/--quiet, -v/--verbose, --log-file PATH, and `umat-al --version`.

They are the app's global options (`umat-al -q round run …`) and, the same options again, each
command's (`umat-al round run -q …`): `CommandsTakeLogOptions`, the app's click group, adds them to
every command below it.  Given in both places they add up (a global --log-file and a command's
-v); -q and -v together are refused.  Whatever is given is applied before the command runs, so a
log file that cannot be opened stops it before any work (exit code 74, `_common.EXIT_WRITE`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer
from typer.core import TyperGroup

from umat_al.cli._common import EXIT_WRITE, _fail
from umat_al.cli._logging import LogFileError, Settings, configure

_SETTINGS = "umat_al.logging"  # where the root context keeps the Settings of this command line

QUIET_HELP = "Log only warnings and errors on stderr (a --log-file still gets every line)."
VERBOSE_HELP = "Log debug lines too."
LOG_FILE_HELP = "Also append the log lines, each with its UTC time and level, to this file."


def apply(ctx: typer.Context, settings: Settings) -> None:
    """Keep `settings` for this command line and configure logging with them (one `error:` line
    and its exit code where they cannot work)."""
    if settings.quiet and settings.verbose:
        raise _fail("-q/--quiet and -v/--verbose: give one of them", 2)
    ctx.find_root().meta[_SETTINGS] = settings
    try:
        configure(settings)
    except LogFileError as e:
        raise _fail(str(e), EXIT_WRITE) from None


def _given_after_the_command(ctx: typer.Context, param, value):
    """A command's -q, -v or --log-file, added to the global ones (a default changes nothing)."""
    source = ctx.get_parameter_source(param.name)
    if source is None or source.name not in ("COMMANDLINE", "ENVIRONMENT") or ctx.resilient_parsing:
        return value
    now = ctx.find_root().meta.get(_SETTINGS) or Settings()
    apply(ctx, Settings(**{**now.__dict__, param.name: Path(value) if param.name == "log_file" else value}))
    return value


def _command_options(quiet: Annotated[bool, typer.Option(
                         "--quiet", "-q", help=QUIET_HELP, callback=_given_after_the_command,
                         expose_value=False)] = False,
                     verbose: Annotated[bool, typer.Option(
                         "--verbose", "-v", help=VERBOSE_HELP, callback=_given_after_the_command,
                         expose_value=False)] = False,
                     log_file: Annotated[Optional[Path], typer.Option(
                         "--log-file", help=LOG_FILE_HELP, callback=_given_after_the_command,
                         expose_value=False)] = None) -> None:
    """The logging options as a command's parameters (typer builds them from this signature)."""


def command_params() -> list:
    """Fresh click parameters for -q, -v and --log-file, as typer builds them."""
    holder = typer.Typer(add_completion=False)
    holder.command()(_command_options)
    return list(typer.main.get_command(holder).params)


class CommandsTakeLogOptions(TyperGroup):
    """The app's group: every command below it also takes -q, -v and --log-file after its name."""

    def __init__(self, **attrs) -> None:
        super().__init__(**attrs)
        folders = list(self.commands.values())
        while folders:
            command = folders.pop()
            if hasattr(command, "commands"):  # a group: `campaign`, `round`, …
                folders.extend(command.commands.values())
            elif not any(p.name == "log_file" for p in command.params):
                command.params.extend(command_params())


def show_version(value: bool) -> None:
    """--version: the installed package's version, then exit."""
    if value:
        from importlib.metadata import version

        typer.echo(f"umat-al {version('umat-al')}")
        raise typer.Exit()
