"""`umat-al report`: (re)write a round's report and say where it is."""

from __future__ import annotations

import json
from typing import Annotated, Optional

import typer

from umat_al.cli import app
from umat_al.cli._common import DbOption, JsonOption, StoreOption, console, err_console, user_errors, writes_into


@app.command()
@user_errors
def report(
    campaign: Annotated[Optional[str], typer.Option("--campaign", "-c", help="Campaign name (default: the only one).")] = None,
    round_index: Annotated[Optional[int], typer.Option("--round", "-r", help="Round index (default: the latest evaluated).")] = None,
    open_it: Annotated[bool, typer.Option("--open", help="Open the report in a web browser.")] = False,
    as_json: JsonOption = False,
    db: DbOption = None,
    store: StoreOption = None,
) -> None:
    """(Re)write a round's report (report.html + report.json) and print where it is.

    Example: umat-al report --campaign lab --round 2 --open
    """
    from catalog.db import open_catalog
    from pipelines.report import find_round, write_round_report

    with open_catalog(db, store) as cat, writes_into(cat.runs):
        path = write_round_report(cat, find_round(cat, campaign=campaign, index=round_index))
    if as_json:
        console.print_json(json.dumps({"html": str(path), "json": str(path.with_suffix(".json"))}))
    else:
        console.print(str(path), highlight=False, soft_wrap=True)
    if open_it:
        import webbrowser

        if not webbrowser.open(path.resolve().as_uri()):
            err_console.print("no web browser found; open the file above yourself")
