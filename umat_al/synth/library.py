"""A synthetic library on disk: scans, map stacks, a manifest and a contact sheet.

Layout of `out/`:
    scans/{code}.tif     16-bit linear RGB, 1000 PPI (umat_al.io.write_scan)
    maps/{code}.exr      normals, roughness, specular (umat_al.io.write_maps)
    manifest.csv         code,family,scan,maps (paths relative to out/)
    contact_sheet.png    per family one row: scan, normals, roughness, specular
    synth.json           what made it (settings with the mix, the codes with sequins and the glossy
                         satins); marks the folder as a synth library

Codes are f"{family}-{i:04d}", the family of each index i set by the mix (umat_al.synth.mix:
round-robin over FAMILIES, or the lab's unequal, seeded one).  Same settings -> same files.
A non-empty folder is written into only if it is a synth library made with the same settings.
"""

from __future__ import annotations

import json
import multiprocessing
import os
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from umat_al import io, mapio
from umat_al.errors import OutputNotEmpty
from umat_al.io import atomic, atomic_bytes, linear_to_srgb
from umat_al.synth.heightfields import FAMILIES
from umat_al.synth.materials import SynthMaterial, generate_material
from umat_al.synth.mix import check_mix, default_ood_fraction, family_order, glossy_indices

MANIFEST = "manifest.csv"
#: Fixed DateTime tag so a library regenerated from the same seed has byte-identical scans.
SCAN_DATETIME = "2023:06:18 00:00:00"
MARKER = "synth.json"
CONTACT_SHEET = "contact_sheet.png"
GENERATOR = "umat-al synth"
FORMAT_VERSION = 1


def material_seed(seed: int, index: int) -> int:
    """The seed of material `index` in a library of `seed` (independent streams per index)."""
    return int(np.random.SeedSequence([int(seed), int(index)]).generate_state(1, np.uint64)[0] >> 1)


def ood_indices(n: int, ood_fraction: float, seed: int) -> list[int]:
    """Which of the n materials get out-of-distribution effects (round(n * fraction), seeded)."""
    k = int(round(n * ood_fraction))
    return sorted(int(i) for i in np.random.default_rng([int(seed), 7]).choice(n, size=k, replace=False))


def _check_out(out: Path, settings: dict) -> None:
    """Refuse a non-empty folder unless it is a synth library made with the same settings."""
    if out.exists() and not out.is_dir():
        raise OutputNotEmpty(f"{out}: is a file, not a folder; choose a new folder for the library")
    if not out.exists() or not any(out.iterdir()):
        return
    marker = out / MARKER
    try:
        previous = json.loads(marker.read_text())
    except (OSError, ValueError):
        previous = None
    if not isinstance(previous, dict) or previous.get("generator") != GENERATOR:
        raise OutputNotEmpty(f"{out}: is not empty and is not a synthetic library (no valid {MARKER}); "
                             f"nothing was written. Choose an empty or new folder.")
    old = {"mix": "balanced", **previous.get("settings", {})}  # libraries from before --mix were balanced
    diff = [f"{k}={old.get(k)!r} (now {v!r})" for k, v in settings.items() if old.get(k) != v]
    if diff:
        raise OutputNotEmpty(f"{out}: holds a synthetic library made with other settings "
                             f"({', '.join(diff)}); nothing was written. Choose a new folder, or rerun "
                             f"with the same settings.")


def _make(job: tuple) -> tuple[int, SynthMaterial | None]:
    """Generate and write material i; return it if the contact sheet needs it (a worker's task)."""
    out, i, code, family, size, seed, ood, glossy, keep = job
    m = generate_material(family, size=size, seed=material_seed(seed, i), ood=ood, glossy=glossy)
    io.write_scan(out / "scans" / f"{code}.tif", m.scan, bits=16, ppi=1000.0, datetime=SCAN_DATETIME)
    mapio.write_maps(out / "maps" / f"{code}.exr", m.maps)
    return i, (m if keep else None)


def write_library(out: str | os.PathLike, *, n: int = 280, size: int = 256, seed: int = 0,
                  mix: str = "balanced", ood_fraction: float | None = None,
                  progress: Callable[[int, int], None] | None = None, workers: int = 1) -> Path:
    """Generate n materials into `out` (see module docstring); return the manifest's path.

    `mix` is one of umat_al.synth.mix.MIXES; `ood_fraction` (the share with sequins) defaults to
    the mix's (0 balanced, LAB_OOD_FRACTION lab).  `progress(done, n)` is called after each
    material is written (done = 1..n).  With `workers` > 1, that many spawned processes generate
    in parallel (the files do not depend on it; a calling script needs the usual
    `if __name__ == "__main__":` guard)."""
    if n < 1:
        raise ValueError(f"n must be at least 1, got {n}")
    check_mix(mix, n)
    if ood_fraction is None:
        ood_fraction = default_ood_fraction(mix)
    if not 0.0 <= ood_fraction <= 1.0:
        raise ValueError(f"ood_fraction must be in [0, 1], got {ood_fraction}")
    if size < 8:
        raise ValueError(f"size must be at least 8 px, got {size}")
    if seed < 0:
        raise ValueError(f"seed must be >= 0, got {seed}")
    out = Path(out)
    settings = {"n": int(n), "size": int(size), "seed": int(seed), "mix": mix,
                "ood_fraction": float(ood_fraction), "version": FORMAT_VERSION}
    _check_out(out, settings)
    (out / "scans").mkdir(parents=True, exist_ok=True)
    (out / "maps").mkdir(exist_ok=True)
    families = family_order(n, mix=mix, seed=seed)
    codes = [f"{families[i]}-{i:04d}" for i in range(n)]
    ood = set(ood_indices(n, ood_fraction, seed))
    glossy = set(glossy_indices(families, ood, mix=mix, seed=seed))
    marker = {"generator": GENERATOR, "settings": settings, "ood_codes": [codes[i] for i in sorted(ood)],
              "glossy_codes": [codes[i] for i in sorted(glossy)]}
    atomic_bytes(out / MARKER, (json.dumps(marker, indent=2) + "\n").encode())
    first: dict[str, int] = {}  # the contact sheet shows each family's first ordinary material
    for i in sorted(range(n), key=lambda i: (i in ood or i in glossy, i)):
        first.setdefault(families[i], i)
    keep = set(first.values())
    jobs = [(out, i, codes[i], families[i], int(size), int(seed), i in ood, i in glossy, i in keep)
            for i in range(n)]
    examples: dict[int, SynthMaterial] = {}
    n_workers = max(1, min(int(workers), n))
    if n_workers == 1:
        results = map(_make, jobs)
        pool = None
    else:
        pool = ProcessPoolExecutor(n_workers, mp_context=multiprocessing.get_context("spawn"))
        results = pool.map(_make, jobs, chunksize=4)
    try:
        for done, (i, m) in enumerate(results, start=1):
            if m is not None:
                examples[i] = m
            if progress is not None:
                progress(done, n)
    finally:
        if pool is not None:
            pool.shutdown(cancel_futures=True)
    lines = ["code,family,scan,maps"] + [f"{c},{families[i]},scans/{c}.tif,maps/{c}.exr"
                                         for i, c in enumerate(codes)]
    atomic_bytes(out / MANIFEST, ("\n".join(lines) + "\n").encode())
    contact_sheet(out / CONTACT_SHEET, {examples[i].family: examples[i] for i in _sheet_order(examples, mix)})
    return out / MANIFEST


def _sheet_order(examples: dict[int, SynthMaterial], mix: str) -> list[int]:
    """The contact sheet's rows: by index (balanced: FAMILIES order), by FAMILIES order (lab: shuffled)."""
    if mix == "balanced":
        return sorted(examples)
    rank = {f: k for k, f in enumerate(FAMILIES)}
    return sorted(examples, key=lambda i: rank[examples[i].family])


def _shrink(img: np.ndarray, most: int = 160) -> np.ndarray:
    """(C,H,W) block-averaged by an integer factor so its side is at most `most` px."""
    k = max(1, -(-img.shape[1] // most))
    c, h, w = img.shape
    img = img[:, : h - h % k, : w - w % k]
    return img.reshape(c, h // k, k, w // k, k).mean(axis=(2, 4))


def contact_sheet(path: Path, examples: dict[str, SynthMaterial]) -> Path:
    """A PNG grid: per family (a row, labelled) its scan, normals, roughness and specular."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    titles = ("scan (sRGB)", "normals (n+1)/2", "roughness", "specular")
    gap = 6
    rows = []
    for m in examples.values():
        panels = [_shrink(p) for p in (np.clip(linear_to_srgb(m.scan), 0, 1), (m.maps.normals + 1) / 2,
                                       np.repeat(m.maps.roughness, 3, 0), np.repeat(m.maps.specular, 3, 0))]
        padded = [np.pad(p.transpose(1, 2, 0), ((gap // 2,) * 2, (gap // 2,) * 2, (0, 0)), constant_values=1)
                  for p in panels]
        rows.append(np.concatenate(padded, axis=1))
    grid = np.concatenate(rows, axis=0) if rows else np.ones((8, 32, 3))
    h, w = grid.shape[:2]
    label_px, title_px, dpi = 130, 30, 100
    fig = Figure(figsize=((w + label_px) / dpi, (h + title_px) / dpi), dpi=dpi)
    FigureCanvasAgg(fig)
    ax = fig.add_axes((label_px / (w + label_px), 0, w / (w + label_px), h / (h + title_px)))
    ax.imshow(np.clip(grid, 0, 1), interpolation="nearest", aspect="auto")
    ax.set_axis_off()
    cell_h, cell_w = h / max(len(rows), 1), w / 4
    for r, family in enumerate(examples):
        ax.text(-8, (r + 0.5) * cell_h, f"{family}\n({FAMILIES[family]})", ha="right", va="center", fontsize=11)
    for k, title in enumerate(titles):
        ax.text((k + 0.5) * cell_w, -6, title, ha="center", va="bottom", fontsize=11)
    return atomic(path, lambda tmp: fig.savefig(tmp, format="png"))
