"""Catalog commands: init, import, materials, status, fsck, family."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Optional

import typer
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn
from rich.table import Table

from umat_al.cli import app
from umat_al.cli._common import DbOption, JsonOption, StoreOption, console, err_console, user_errors
from umat_al.cli.split_cmds import TestMinOption, TestShareOption, print_split, split_summary

imports = typer.Typer(help="Import scans and measured map stacks into the catalog.", no_args_is_help=True)
families = typer.Typer(help="List or add material families.", no_args_is_help=True)
app.add_typer(imports, name="import")
app.add_typer(families, name="family")

Paths = Annotated[Optional[list[Path]], typer.Argument(help="Files or folders.", show_default=False)]
Manifest = Annotated[Optional[Path], typer.Option("--manifest", help="CSV with code,family,scan,maps columns.")]


@app.command()
@user_errors
def init(db: DbOption = None,
         store: Annotated[Optional[str], typer.Option(
             "--store", envvar="UMAT_AL_STORE",
             help="File store directory, recorded in the catalog for every user (default: the one recorded, "
                  "else NAME.store/ beside the SQLite file, else ./umat-al.store).")] = None,
         runs: Annotated[Optional[str], typer.Option(
             "--runs", envvar="UMAT_AL_RUNS",
             help="Folder of the rounds' models and reports, recorded like --store (default: the one "
                  "recorded, else NAME.runs/ beside the SQLite file, else ./umat-al.runs).")] = None,
         ) -> None:
    """Create the catalog, or upgrade it to the latest schema; record where its store and runs folder are.

    Every later command of every user uses the recorded folders (absolute paths) unless told
    otherwise (--store, UMAT_AL_STORE, UMAT_AL_RUNS); run init again with --store/--runs to move them.

    Example: umat-al init --db postgresql://lab@db/umat --store /srv/umat-al/store --runs /srv/umat-al/runs
    """
    from catalog.db import init_catalog, shown

    with init_catalog(db, store, runs) as cat:
        console.print(f"catalog ready: {shown(cat.url)}  (store: {cat.store.root.absolute()}, "
                      f"runs: {cat.runs.absolute()})", highlight=False, soft_wrap=True)


def _progress(total: int, what: str) -> Progress:
    return Progress(TextColumn(f"importing {what}"), BarColumn(), MofNCompleteColumn(),
                    TimeRemainingColumn(), console=err_console, transient=True, disable=total < 20)


def _print_summary(summary, as_json: bool, **extra) -> None:
    d = {**summary.as_dict(), **extra}
    if as_json:
        console.print_json(json.dumps(d))
        return
    console.print(f"{summary.kind}: {d['added']} added, {d['already_present']} already present, 0 rejected")
    if summary.marked_measured:
        console.print(f"  {len(summary.marked_measured)} requested selections marked measured")
    if summary.not_requested:
        console.print(f"  note: {len(summary.not_requested)} pool materials measured without a request: "
                      + ", ".join(summary.not_requested[:10]) + (" …" if len(summary.not_requested) > 10 else ""))


def _count(paths, manifest) -> int:
    if manifest is not None:
        try:
            return max(sum(1 for _ in open(manifest, encoding="utf-8", errors="replace")) - 1, 0)
        except OSError:
            return 0
    return len(paths or [])


@imports.command("scans")
@user_errors
def import_scans(paths: Paths = None,
                 family: Annotated[Optional[str], typer.Option("--family", help="Family of every file.")] = None,
                 manifest: Manifest = None,
                 device: Annotated[Optional[str], typer.Option(
                     "--device", help="'auto' records the connected USB scanner; or any text.")] = None,
                 test_share: TestShareOption = None, test_min: TestMinOption = None,
                 db: DbOption = None, store: StoreOption = None, as_json: JsonOption = False) -> None:
    """Import flatbed scans (TIFF/PNG/JPEG/EXR); all of them or none.  New materials are split by the
    catalog's rule (--test-share, --test-min: recorded as the rule from now on); the test
    materials each family has are printed, and the families with none are named.

    Example: umat-al import scans scans/*.tif --family satin --device auto --test-min 1
    """
    from catalog.db import open_catalog
    from catalog.splits import check_rule, read_rule
    from pipelines.importing import import_scans as run

    rule = None
    if test_share is not None or test_min is not None:
        check_rule(test_share, test_min)  # the values themselves, before any file is read
    if device == "auto":
        from umat_al.scanner import detect_device

        device = detect_device()
        if device is None:
            from umat_al.errors import ScannerError

            raise ScannerError("--device auto: no USB scanner is connected (see `umat-al scanner list`); "
                               "pass --device 'NAME' to record one by hand")
    with open_catalog(db, store) as cat:
        if test_share is not None or test_min is not None:
            with cat.session() as s:
                rule = check_rule(test_share, test_min, read_rule(s))
        with _progress(_count(paths, manifest), "scans") as bar:
            task = bar.add_task("", total=_count(paths, manifest) or None)
            summary = run(cat, paths or [], family=family, manifest=manifest, device=device,
                          progress=lambda k: bar.advance(task, k), split_rule=rule)
        with cat.session() as s:
            split = split_summary(s)
    _print_summary(summary, as_json, test_split=split)
    print_split(split, counts=not as_json)


@imports.command("measurements")
@user_errors
def import_measurements(paths: Paths = None, manifest: Manifest = None,
                        instrument: Annotated[Optional[str], typer.Option(
                            "--instrument", help="The gonioreflectometer that measured them.")] = None,
                        db: DbOption = None, store: StoreOption = None, as_json: JsonOption = False) -> None:
    """Import measured map stacks (EXR, or *_normal/_roughness/_specular PNG/TIFF), matched by code.

    Example: umat-al import measurements maps/ --instrument "TAC7"
    """
    from catalog.db import open_catalog
    from pipelines.importing import import_measurements as run

    with open_catalog(db, store) as cat, _progress(_count(paths, manifest), "measurements") as bar:
        task = bar.add_task("", total=_count(paths, manifest) or None)
        summary = run(cat, paths or [], manifest=manifest, instrument=instrument,
                      progress=lambda k: bar.advance(task, k))
    _print_summary(summary, as_json)


@app.command()
@user_errors
def materials(family: Annotated[Optional[str], typer.Option("--family")] = None,
              labeled: Annotated[Optional[bool], typer.Option("--labeled/--unlabeled",
                                                              help="Only measured / unmeasured.")] = None,
              split: Annotated[Optional[str], typer.Option("--split", help="pool or test")] = None,
              db: DbOption = None, store: StoreOption = None, as_json: JsonOption = False) -> None:
    """List materials.

    Example: umat-al materials --family satin --unlabeled --json
    """
    from catalog import queries
    from catalog.db import open_catalog
    from umat_al.errors import UmatError

    if split not in (None, "pool", "test"):
        raise UmatError(f"--split must be 'pool' or 'test', not {split!r}")
    with open_catalog(db, store).session() as s:
        rows = queries.materials(s, family=family, labeled=labeled, split=split)
    if as_json:
        console.print_json(json.dumps([r.as_dict() for r in rows]))
        return
    table = Table("code", "family", "split", "scans", "labeled", "retired", title=f"{len(rows)} materials")
    for r in rows:
        table.add_row(r.code, r.family, r.split, str(r.scans), "yes" if r.labeled else "", "yes" if r.retired else "")
    console.print(table)


@app.command()
@user_errors
def status(db: DbOption = None, store: StoreOption = None, as_json: JsonOption = False) -> None:
    """Materials, scans and measurements per family.

    Example: umat-al status
    """
    from dataclasses import asdict

    from catalog import queries
    from catalog.db import open_catalog, shown

    with open_catalog(db, store) as cat, cat.session() as s:
        rows = queries.status(s)
    if as_json:
        console.print_json(json.dumps([asdict(r) for r in rows]))
        return
    cols = ("materials", "pool", "test", "scans", "labeled", "unlabeled", "retired")
    table = Table("family", "group", *cols, title=f"catalog {shown(cat.url)}")
    for r in rows:
        table.add_row(r.family, r.group, *(str(getattr(r, c)) for c in cols))
    table.add_section()
    table.add_row("total", "", *(str(sum(getattr(r, c) for r in rows)) for c in cols))
    console.print(table)


@app.command()
@user_errors
def fsck(repair: Annotated[bool, typer.Option(
             "--repair", help="Remove the temp files that killed writes left in the store.")] = False,
         db: DbOption = None, store: StoreOption = None, as_json: JsonOption = False) -> None:
    """Check that every file the catalog points to exists with the right hash: stored scans, maps and
    σ maps, and the rounds' model weights and reports in the runs folder.  Changes nothing, unless --repair.

    Exits 1 when a file is missing or corrupt.
    Example: umat-al fsck
    """
    from catalog.db import open_catalog
    from catalog.fsck import fsck as run
    from catalog.store import TEMP_DIR
    from pipelines.workspace import outside_files

    with open_catalog(db, store) as cat:
        report = run(cat, outside=outside_files(cat), repair=repair)
    problems = len(report.missing) + len(report.corrupt)
    if as_json:
        console.print_json(json.dumps({"checked": report.checked, "missing": report.missing,
                                       "corrupt": report.corrupt, "orphans": report.orphans,
                                       "temp_files": [str(p) for p in report.temp_files],
                                       "stale_temp_files": [str(p) for p in report.stale_temp_files],
                                       "removed": [str(p) for p in report.removed]}))
    else:
        console.print(f"checked {report.checked} files: {len(report.missing)} missing, "
                      f"{len(report.corrupt)} corrupt, {len(report.orphans)} orphans")
        for label, items in (("missing", report.missing), ("corrupt", report.corrupt)):
            for item in items:
                console.print(f"  {label}: {item}", markup=False)
        for sha in report.orphans:
            console.print(f"  orphan (not referenced, left in place): {sha}")
        stale, live = len(report.stale_temp_files), len(report.temp_files) - len(report.stale_temp_files)
        if report.removed:
            console.print(f"  removed {len(report.removed)} temp files left by interrupted writes")
        elif stale:
            console.print(f"  {stale} temp files left by interrupted writes in {cat.store.root / TEMP_DIR} "
                          f"(`umat-al fsck --repair` removes them)", markup=False)
        if live:
            console.print(f"  {live} temp files of a write in progress (left alone)")
    if problems:
        raise typer.Exit(1)


@families.command("list")
@user_errors
def family_list(db: DbOption = None, store: StoreOption = None, as_json: JsonOption = False) -> None:
    """List the families.

    Example: umat-al family list
    """
    from catalog import queries
    from catalog.db import open_catalog

    with open_catalog(db, store).session() as s:
        rows = [(r.family, r.group) for r in queries.status(s)]
    if as_json:
        console.print_json(json.dumps([{"family": f, "group": g} for f, g in rows]))
        return
    table = Table("family", "group")
    for f, g in rows:
        table.add_row(f, g)
    console.print(table)


@families.command("add")
@user_errors
def family_add(name: str, group: Annotated[str, typer.Option("--group", help="woven, knit, leather, …")],
               db: DbOption = None, store: StoreOption = None) -> None:
    """Add a material family.

    Example: umat-al family add denim --group woven
    """
    from catalog.db import open_catalog
    from catalog.models import add_family

    with open_catalog(db, store) as cat, cat.transaction(actor="cli") as tx:
        add_family(tx.session, name, group)
        tx.event("family.add", name, group=group)
    console.print(f"added family {name} ({group})")
