"""`umat-al scanner …`: which USB flatbed scanners this machine sees."""

from __future__ import annotations

import json

import typer

from umat_al.cli import app
from umat_al.cli._common import JsonOption, console, user_errors

scanner = typer.Typer(help="USB flatbed scanners connected to this machine.", no_args_is_help=True)
app.add_typer(scanner, name="scanner")


@scanner.command("list")
@user_errors
def list_cmd(as_json: JsonOption = False) -> None:
    """List connected USB scanners (vendor, product, serial, bus/address).

    Example: umat-al scanner list --json
    """
    from dataclasses import asdict

    from rich.table import Table

    from umat_al.scanner import list_scanners

    found = list_scanners()
    if as_json:
        typer.echo(json.dumps([asdict(s) | {"identity": s.identity} for s in found], indent=2))
        return
    if not found:
        console.print("no scanners found")
        return
    table = Table("vendor", "product", "id", "serial", "bus:address")
    for s in found:
        table.add_row(s.vendor or "?", s.product or "?", f"{s.vendor_id:04x}:{s.product_id:04x}", s.serial or "",
                      f"{s.bus}:{s.address}")
    console.print(table)
    if any(s.product is None for s in found):
        console.print("some USB strings could not be read (permission?): add a udev rule for the scanner "
                      "to see its name and serial", style="dim")
