"""`umat-al synth`: write a synthetic textile library (scans, maps, manifest, contact sheet)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Literal, Optional

import typer
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

from umat_al.cli import app
from umat_al.cli._common import console, err_console, user_errors


@app.command()
@user_errors
def synth(out: Annotated[Path, typer.Option("--out", help="Folder to write (new, empty, or a previous "
                                                           "synth library made with the same settings).")],
          n: Annotated[int, typer.Option("--n", min=1, help="Materials, over the 14 families as --mix says.")] = 280,
          size: Annotated[int, typer.Option("--size", min=8, help="Side of each square image, px at 1000 PPI.")] = 256,
          seed: Annotated[int, typer.Option("--seed", min=0, help="Same seed and settings: the same images.")] = 0,
          mix: Annotated[Literal["balanced", "lab"], typer.Option(
              "--mix", help="balanced: families round-robin. lab: unequal, like a lab's archive (4 common "
                            "families half the materials, 6 rare ones a handful each), with hard ones "
                            "(5% sequined, a third of the satins glossy); needs --n of at least 28.")] = "balanced",
          ood_fraction: Annotated[Optional[float], typer.Option(
              "--ood-fraction", min=0.0, max=1.0, show_default=False,
              help="Share of materials with out-of-distribution sequins; by default 0 (balanced) "
                   "or 0.05 (lab).")] = None,
          workers: Annotated[int, typer.Option(
              "--workers", min=0, help="Processes to generate with; 0: one per CPU, at most 4 "
                                      "(1 below 48 materials).")] = 0) -> None:
    """Write a synthetic textile library: 16-bit scans, EXR maps, manifest.csv, contact_sheet.png.

    Example: umat-al synth --out library --n 280 --size 256 --seed 0 --mix lab
    """
    import os

    from umat_al.synth import write_library
    from umat_al.synth.library import CONTACT_SHEET
    from umat_al.synth.mix import check_mix

    try:
        check_mix(mix, n)
    except ValueError as e:
        raise typer.BadParameter(str(e), param_hint="'--mix'") from None

    if workers == 0:  # a small library is faster in one process than after spawning others
        workers = 1 if n < 48 else min(len(os.sched_getaffinity(0)), 4)

    with Progress(TextColumn("synthesising"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(),
                  console=err_console, transient=True) as bar:
        task = bar.add_task("synth", total=n)
        manifest = write_library(out, n=n, size=size, seed=seed, mix=mix, ood_fraction=ood_fraction,
                                 workers=workers, progress=lambda done, total: bar.update(task, completed=done))
    console.print(f"manifest: {manifest}", soft_wrap=True, highlight=False)
    console.print(f"contact sheet: {manifest.parent / CONTACT_SHEET}", soft_wrap=True, highlight=False)
