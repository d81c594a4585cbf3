"""What every command shares: the --db/--store options and the error-to-exit-code mapping."""

from __future__ import annotations

import functools
from typing import Annotated, Optional

import typer
from rich.console import Console
from rich.markup import escape

from catalog.errors import CatalogError
from umat_al.errors import UmatError
from umat_al.sizes import PRESETS


def listed(names) -> str:
    """'a, b or c': the choices a help text offers, from their registry."""
    names = list(names)
    return names[0] if len(names) == 1 else f"{', '.join(names[:-1])} or {names[-1]}"


def budget_text(budgets) -> str:
    """(10.0, 20.0) -> '10,20': budgets as --budgets takes them."""
    return ",".join(f"{b:g}" for b in budgets)


PRESET_HELP = f"Model size: {listed(PRESETS)}."

console = Console()
err_console = Console(stderr=True)

DbOption = Annotated[
    Optional[str],
    typer.Option("--db", envvar="UMAT_AL_DB",
                 help="SQLite file path, or a URL: postgresql://USER@HOST/DB (default: ./umat-al.db)."),
]
StoreOption = Annotated[
    Optional[str],
    typer.Option("--store", envvar="UMAT_AL_STORE",
                 help="File store directory (default: the one `umat-al init` recorded)."),
]
JsonOption = Annotated[bool, typer.Option("--json", help="Print JSON for scripts.")]


def user_errors(fn):
    """Turn library errors into one red line on stderr and the error's exit code.

    The message is printed as text, never as rich markup: it quotes file names and codes,
    and a hostile one (`[bold]…`) must not restyle or hide what is said."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except (UmatError, CatalogError) as e:
            err_console.print(f"[red]error:[/red] {escape(str(e))}", highlight=False, soft_wrap=True)
            raise typer.Exit(e.exit_code) from None

    return wrapper
