"""The front door: `umat-al …` (typer).  Commands parse, then call pipelines/catalog.

Each command module registers its commands on `app`; heavy imports (torch) happen inside
the commands so `umat-al --help` stays fast.  The app's callback takes the options every command
shares (-q, -v, --log-file: umat_al.cli._options, also accepted after the command) and
`--version`, and configures the log (umat_al.cli._logging) before any command runs.
"""

from pathlib import Path
from typing import Annotated, Optional

import typer

from umat_al.cli._logging import Settings
from umat_al.cli._options import (LOG_FILE_HELP, QUIET_HELP, VERBOSE_HELP, CommandsTakeLogOptions, apply,
                                  show_version)

app = typer.Typer(
    name="umat-al",
    help="Digitise textile swatches from flatbed scans and decide what to measure next.",
    cls=CommandsTakeLogOptions,
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


@app.callback()
def _global_options(
    ctx: typer.Context,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help=QUIET_HELP)] = False,
    verbose: Annotated[bool, typer.Option("--verbose", "-v", help=VERBOSE_HELP)] = False,
    log_file: Annotated[Optional[Path], typer.Option("--log-file", help=LOG_FILE_HELP)] = None,
    version: Annotated[bool, typer.Option("--version", help="Print the version and exit.", is_eager=True,
                                          callback=show_version)] = False,
) -> None:
    """The options before the command: how much it logs and where (the same ones after it add up)."""
    apply(ctx, Settings(quiet=quiet, verbose=verbose, log_file=log_file))


from umat_al.cli import catalog_cmds, model_cmds, report_cmds, round_cmds, scanner_cmds, synth_cmds  # noqa: E402,F401
from umat_al.cli import experiment_cmds, export_cmds, material_cmds  # noqa: E402,F401
from umat_al.cli import split_cmds  # noqa: E402,F401
from umat_al.cli import serve_cmds  # noqa: E402,F401


def main() -> None:
    app(prog_name="umat-al")
