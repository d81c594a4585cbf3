"""Test-split commands: show, rule, set; and the split's summary that import and campaign create print."""

from __future__ import annotations

import json
from typing import Annotated, Optional

import typer
from rich.table import Table

from umat_al.cli import app
from umat_al.cli._common import DbOption, JsonOption, StoreOption, console, err_console, labelled, user_errors

splits = typer.Typer(help="Show and choose the test split (the materials every round is evaluated on).",
                     no_args_is_help=True)
app.add_typer(splits, name="split")

TestShareOption = Annotated[Optional[float], typer.Option(
    "--test-share", help="Share of each family in the test split (default 0.1, or what the catalog records).",
    show_default=False)]
TestMinOption = Annotated[Optional[int], typer.Option(
    "--test-min", help="At least this many test materials a family, while it keeps one in the pool "
                       "(default 0, or what the catalog records).", show_default=False)]


def split_summary(session) -> dict:
    """The split as import and campaign create report it: the rule, test materials per family,
    the families with none, and why it can no longer change (None while it can)."""
    from catalog.splits import family_splits, read_rule, split_in_use

    rows = family_splits(session)
    rule = read_rule(session)
    return {"rule": {"share": rule.share, "minimum": rule.minimum},
            "families": {r.family: {"materials": r.materials, "test": r.test} for r in rows},
            "families_without_test": [r.family for r in rows if r.test == 0],
            "fixed_by": split_in_use(session)}


def _counts(families: dict) -> str:
    return ", ".join(f"{name} {c['test']}/{c['materials']}" for name, c in families.items())


def print_split(summary: dict, *, counts: bool = True) -> None:
    """One line of test materials per family (with `counts`), and a warning line (stderr) naming
    the families without any."""
    fams = summary["families"]
    if counts:
        total = sum(c["test"] for c in fams.values())
        console.print(f"test split: {total} of {sum(c['materials'] for c in fams.values())} materials "
                      f"(test/materials per family: {_counts(fams) or 'none yet'})", soft_wrap=True)
    missing = summary["families_without_test"]
    if missing:
        err_console.print(labelled("warning:", "yellow", _missing_line(missing, fams, summary["fixed_by"])),
                          soft_wrap=True)


def _missing_line(missing: list[str], fams: dict, fixed_by: str | None) -> str:
    named = ", ".join(f"{f} ({fams[f]['materials']} materials)" for f in missing)
    line = f"no test materials in {named}: rounds will have no test number for them"
    if fixed_by:
        return f"{line}; the split is fixed: {fixed_by}"
    return (f"{line}; before the first round, choose some: `umat-al split rule --test-min 1`, "
            f"or `umat-al split set CODE... --test`")


@splits.command("show")
@user_errors
def split_show(db: DbOption = None, store: StoreOption = None, as_json: JsonOption = False) -> None:
    """The split's rule, test materials per family, the families with none, and whether it may still change.

    Example: umat-al split show
    """
    from catalog.db import open_catalog

    with open_catalog(db, store) as cat, cat.session() as s:
        summary = split_summary(s)
    if as_json:
        console.print_json(json.dumps(summary))
        return
    rule = summary["rule"]
    if not summary["families"]:
        console.print(f"no materials yet; new ones are split by share {rule['share']:g}, at least "
                      f"{rule['minimum']} a family", soft_wrap=True)
        return
    table = Table("family", "materials", "test",
                  title=f"test split: share {rule['share']:g}, at least {rule['minimum']} a family")
    for name, c in summary["families"].items():
        table.add_row(name, str(c["materials"]), str(c["test"]))
    console.print(table)
    console.print(f"fixed: {summary['fixed_by']}" if summary["fixed_by"] else
                  "may still change (no round has used it)", soft_wrap=True)
    print_split(summary, counts=False)


@splits.command("rule")
@user_errors
def split_rule(test_share: TestShareOption = None, test_min: TestMinOption = None,
               db: DbOption = None, store: StoreOption = None, as_json: JsonOption = False) -> None:
    """Record the catalog's split rule and top every family up to it (pool materials move to test,
    never back); refused, changing nothing, once a round has used the split and a material would move.

    Example: umat-al split rule --test-share 0.2 --test-min 1
    """
    from catalog.db import open_catalog
    from catalog.splits import apply_rule, check_rule, read_rule

    if test_share is None and test_min is None:
        from umat_al.errors import UmatError

        raise UmatError("give --test-share, --test-min or both (`umat-al split show` shows the rule now)")
    with open_catalog(db, store) as cat:
        with cat.transaction(actor="cli") as tx:
            rule = check_rule(test_share, test_min, read_rule(tx.session))
            moved = apply_rule(tx.session, rule)
            tx.event("split.rule", "catalog", share=rule.share, minimum=rule.minimum, moved_to_test=moved)
        with cat.session() as s:
            summary = split_summary(s)
    if as_json:
        console.print_json(json.dumps({**summary, "moved_to_test": moved}))
    else:
        console.print(f"split rule: {rule.words()}; {len(moved)} materials moved to the test split"
                      + (f": {', '.join(moved)}" if moved else ""), soft_wrap=True)
    print_split(summary, counts=not as_json)


@splits.command("set")
@user_errors
def split_set(codes: Annotated[list[str], typer.Argument(help="Material codes.", show_default=False)],
              test: Annotated[Optional[bool], typer.Option(
                  "--test/--pool", help="Put them in the test split, or back in the pool.",
                  show_default=False)] = None,
              db: DbOption = None, store: StoreOption = None, as_json: JsonOption = False) -> None:
    """Name the swatches of the test split (or put some back in the pool); refused, changing nothing,
    once a round has used the split.

    Example: umat-al split set leather-0003 pile-0001 --test
    """
    from catalog.db import open_catalog
    from catalog.splits import set_split

    if test is None:
        from umat_al.errors import UmatError

        raise UmatError("say where they go: --test or --pool")
    split = "test" if test else "pool"
    with open_catalog(db, store) as cat:
        with cat.transaction(actor="cli") as tx:
            changed = set_split(tx.session, codes, split)
            for code in changed:
                tx.event("split.set", code, split=split)
        with cat.session() as s:
            summary = split_summary(s)
    if as_json:
        console.print_json(json.dumps({**summary, "changed": changed}))
    else:
        console.print(f"{len(changed)} materials moved to {split}" + (f": {', '.join(changed)}" if changed else
                                                                       " (all were there already)"),
                      soft_wrap=True)
    print_split(summary, counts=not as_json)
