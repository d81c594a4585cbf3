"""`umat-al synth`: write a synthetic textile library (scans, maps, manifest, contact sheet)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

from umat_al.cli import app
from umat_al.cli._common import console, err_console, user_errors


@app.command()
@user_errors
def synth(out: Annotated[Path, typer.Option("--out", help="Folder to write (new, empty, or a previous "
                                                           "synth library made with the same settings).")],
          n: Annotated[int, typer.Option("--n", min=1, help="Materials, round-robin over the 14 families.")] = 280,
          size: Annotated[int, typer.Option("--size", min=8, help="Side of each square image, px at 1000 PPI.")] = 256,
          seed: Annotated[int, typer.Option("--seed", min=0, help="Same seed and settings: the same images.")] = 0,
          ood_fraction: Annotated[float, typer.Option(
              "--ood-fraction", min=0.0, max=1.0,
              help="Share of materials with out-of-distribution sequins.")] = 0.0,
          workers: Annotated[int, typer.Option(
              "--workers", min=0, help="Processes to generate with; 0: one per CPU, at most 4 "
                                      "(1 below 48 materials).")] = 0) -> None:
    """Write a synthetic textile library: 16-bit scans, EXR maps, manifest.csv, contact_sheet.png.

    Example: umat-al synth --out library --n 280 --size 256 --seed 0
    """
    import os

    from umat_al.synth import write_library
    from umat_al.synth.library import CONTACT_SHEET

    if workers == 0:  # a small library is faster in one process than after spawning others
        workers = 1 if n < 48 else min(len(os.sched_getaffinity(0)), 4)

    with Progress(TextColumn("synthesising"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(),
                  console=err_console, transient=True) as bar:
        task = bar.add_task("synth", total=n)
        manifest = write_library(out, n=n, size=size, seed=seed, ood_fraction=ood_fraction, workers=workers,
                                 progress=lambda done, total: bar.update(task, completed=done))
    console.print(f"manifest: {manifest}", soft_wrap=True, highlight=False)
    console.print(f"contact sheet: {manifest.parent / CONTACT_SHEET}", soft_wrap=True, highlight=False)
