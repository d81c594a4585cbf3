"""The front door: `umat-al …` (typer).  Commands parse, then call pipelines/catalog.

Each command module registers its commands on `app`; heavy imports (torch) happen inside
the commands so `umat-al --help` stays fast.
"""

import typer

app = typer.Typer(
    name="umat-al",
    help="Digitise textile swatches from flatbed scans and decide what to measure next.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)

from umat_al.cli import catalog_cmds, model_cmds, report_cmds, round_cmds, scanner_cmds, synth_cmds  # noqa: E402,F401
from umat_al.cli import experiment_cmds, export_cmds, material_cmds  # noqa: E402,F401
from umat_al.cli import split_cmds  # noqa: E402,F401


def main() -> None:
    app(prog_name="umat-al")
