"""`umat-al material set-family / rename / retire`: a curator's corrections, with the history kept.

Each is refused, in one line and changing nothing, where it would change what a round that used the
material means (pipelines.material_edits says exactly when).
"""

from __future__ import annotations

from typing import Annotated

import typer

from umat_al.cli import app
from umat_al.cli._common import DbOption, StoreOption, console, user_errors

material = typer.Typer(help="Correct a material: its family, its code, or retire it.", no_args_is_help=True)
app.add_typer(material, name="material")

Code = Annotated[str, typer.Argument(help="The material's code.", show_default=False)]


@material.command("set-family")
@user_errors
def set_family(code: Code, family: Annotated[str, typer.Argument(help="The family it belongs to.")],
               db: DbOption = None, store: StoreOption = None) -> None:
    """Move a material to another family (refused once a round trained on, scored, picked or tested it).

    Example: umat-al material set-family satin-0004 twill
    """
    from catalog.db import open_catalog
    from pipelines.material_edits import set_family as run

    with open_catalog(db, store) as cat:
        console.print(run(cat, code, family))


@material.command("rename")
@user_errors
def rename(old: Code, new: Annotated[str, typer.Argument(help="The new code.")],
           db: DbOption = None, store: StoreOption = None) -> None:
    """Give a material another code (refused once a round trained on, scored, picked or tested it).

    Example: umat-al material rename satin-0004 satin-0104
    """
    from catalog.db import open_catalog
    from pipelines.material_edits import rename as run

    with open_catalog(db, store) as cat:
        console.print(run(cat, old, new))


@material.command("retire")
@user_errors
def retire(code: Code,
           reason: Annotated[str, typer.Option("--reason", help="Why; kept in the event log.")] = "",
           db: DbOption = None, store: StoreOption = None) -> None:
    """Retire a material: it leaves every campaign's pool from the next round on (not for a tested test material).

    Its open requests are skipped; the rounds that used it keep their records.  Refused for a test
    material a round was evaluated on.

    Example: umat-al material retire satin-0004 --reason "imported under the wrong family"
    """
    from catalog.db import open_catalog
    from pipelines.material_edits import retire as run

    with open_catalog(db, store) as cat:
        console.print(run(cat, code, reason=reason), soft_wrap=True)
