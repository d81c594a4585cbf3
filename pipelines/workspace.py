"""Where campaign artifacts live on disk, and stored files under names the readers understand.

    runs_dir(cat)/<campaign>/round-<index>/
        model/              the training run directory (checkpoints, log)
        data/               links to the stored scans and maps this round read, named by code
        thumbs/{code}.png   scan | σ_BRDF map of each pick
        previews/{code}.png each pick rendered by Mitsuba as the round's model predicts it (| as
                            measured, where it is measured), where Mitsuba is installed
        report.html, report.json

A round's Checkpoint row points at its `model/` folder, recorded relative to the runs folder
(`stored_run`), as the store and runs folders are to the catalog, so a copied or moved catalog
folder uses its own models; rows from before, recorded absolute, are still read (`run_folder`).
`model_weights` says which file in it holds the weights the row's sha256 names, and
`report_pages` which report files must exist (what `umat-al fsck` checks, beside the store).

A round's report is written report.html first, then report.json: the JSON says the pair is
whole (`report_written`), so a write killed between the two is written again by the next
`round run`, never left without its page.

`runs_dir` is the catalog's runs folder (`Catalog.runs`: UMAT_AL_RUNS, else the folder recorded
at `umat-al init`, else `X.runs/` beside the SQLite file `X.db`, else `./umat-al.runs`).  The store names files by hash without a suffix, so the
image readers (which go by suffix) get symbolic links `data/scans/{code}.tif` → store file.
Every name built from a campaign name or a code goes through `catalog.names.safe_child`, so
none lands outside its folder.
"""

from __future__ import annotations

import io
import os
from pathlib import Path

import numpy as np
from matplotlib import colormaps
from sqlalchemy import select

from catalog.db import Catalog
from catalog.fsck import Outside
from catalog.models import Campaign, Checkpoint, Measurement, Round, Scan
from catalog.names import safe_child
from pipelines.map_columns import measurement_hashes
from umat_al import io as images
from umat_al.errors import UmatError
from umat_al.maps import MAP_TAGS

MODEL = "model"
THUMBS = "thumbs"
PREVIEWS = "previews"
DATA = "data"
REPORT_HTML = "report.html"
REPORT_JSON = "report.json"  # written after the page: the report is whole once it exists
#: The states in which an evaluated round has written its report (`round run` writes it on the way there).
REPORTED_STATES = ("awaiting_labels", "done")


def runs_dir(cat: Catalog) -> Path:
    """The folder that holds every campaign's round directories."""
    return cat.runs


def round_dir(cat: Catalog, campaign: str, index: int) -> Path:
    return safe_child(runs_dir(cat), campaign) / f"round-{index}"


def model_dir(cat: Catalog, campaign: str, index: int) -> Path:
    return round_dir(cat, campaign, index) / MODEL


def thumb_path(cat: Catalog, campaign: str, index: int, code: str) -> Path:
    return safe_child(round_dir(cat, campaign, index) / THUMBS, f"{code}.png")


def preview_path(cat: Catalog, campaign: str, index: int, code: str) -> Path:
    """`previews/{code}.png`: a folder of its own, since any suffix added to a code is another code's name."""
    return safe_child(round_dir(cat, campaign, index) / PREVIEWS, f"{code}.png")


def stored_run(cat: Catalog, run: Path) -> str:
    """How a Checkpoint row records the run folder `run`: relative to the runs folder where it is
    in it (POSIX form), else absolute."""
    full, root = run.resolve(), runs_dir(cat).resolve()
    return full.relative_to(root).as_posix() if full.is_relative_to(root) else str(full)


def run_folder(cat: Catalog, stored: str | None) -> Path | None:
    """The run folder a Checkpoint row's `path` names: a relative one under the catalog's runs
    folder.  An absolute one (rows from before) as recorded, unless it lies outside the runs folder
    and the runs folder holds the same round's model (`CAMPAIGN/round-N/model`): a copied catalog
    folder then reads its own model, not the original's."""
    if not stored:
        return None
    path = Path(stored)
    if not path.is_absolute():
        return runs_dir(cat) / path
    tail = path.parts[-3:]
    if len(tail) == 3 and tail[2] == MODEL and tail[1].startswith("round-"):
        own = runs_dir(cat).joinpath(*tail)
        if own.is_dir() and not path.resolve().is_relative_to(runs_dir(cat).resolve()):
            return own
    return path


def report_written(cat: Catalog, campaign: str, index: int) -> bool:
    """Whether the round's report is whole: report.json (written last) and report.html."""
    folder = round_dir(cat, campaign, index)
    return (folder / REPORT_JSON).is_file() and (folder / REPORT_HTML).is_file()


def drop_report(cat: Catalog, campaign: str, index: int) -> None:
    """Mark the round's report as to be written again (its report.json goes; the page stays until then)."""
    (round_dir(cat, campaign, index) / REPORT_JSON).unlink(missing_ok=True)


def report_pages(cat: Catalog) -> list[Outside]:
    """The report files that must exist because the other of the pair does (no hash: reports are
    rewritten): the page of every report.json, and the report.json of every page of an evaluated
    round awaiting labels or done (a write killed between the two).  A round with neither file has
    no report yet (`round run` or `umat-al report` writes it); one whose report was dropped to be
    written again (a page, no JSON, while it picks anew) is not yet due."""
    pages = []
    with cat.session() as s:
        rows = s.execute(select(Round.id, Round.index, Round.state, Campaign.name)
                         .join(Campaign, Round.campaign_id == Campaign.id).order_by(Round.id)).all()
        for rid, index, state, campaign in rows:
            folder = round_dir(cat, campaign, index)
            page, data = (folder / REPORT_HTML).is_file(), (folder / REPORT_JSON).is_file()
            where = (f"rounds id={rid} report of {campaign} round {index} "
                     f"(`umat-al report --campaign {campaign} --round {index}` writes it)")
            if data and not page:
                pages.append(Outside(folder / REPORT_HTML, None, where))
            elif page and not data and state in REPORTED_STATES and s.get(Round, rid).metrics:
                pages.append(Outside(folder / REPORT_JSON, None, where))
    return pages


def outside_files(cat: Catalog) -> list[Outside]:
    """Every file outside the store that the catalog's rows stand for: the rounds' model weights and report files."""
    return model_weights(cat) + report_pages(cat)


def model_weights(cat: Catalog) -> list[Outside]:
    """Where the generator weights of every round's model live, and their sha256 (what `fsck` checks):
    `RUN/checkpoints/NAME/generator.safetensors`, NAME the checkpoint the round loaded."""
    with cat.session() as s:
        used = select(Round.checkpoint_id).where(Round.checkpoint_id.is_not(None))
        rows = s.execute(select(Checkpoint.id, Checkpoint.path, Checkpoint.sha256, Checkpoint.config)
                         .where(Checkpoint.id.in_(used), Checkpoint.sha256.is_not(None))
                         .order_by(Checkpoint.id)).all()
    if not rows:
        return []
    from umat_al.checkpoint import BEST, CHECKPOINTS, GENERATOR_FILE, LATEST

    def pointer(root: Path, name: str) -> str | None:
        try:
            return (root / name).read_text().strip() or None
        except OSError:
            return None

    weights = []
    for ck_id, run, sha, config in rows:
        root = run_folder(cat, run) / CHECKPOINTS
        name = (config or {}).get("checkpoint") or pointer(root, BEST) or pointer(root, LATEST) or LATEST
        weights.append(Outside(root / name / GENERATOR_FILE, sha, f"checkpoints.sha256 id={ck_id}"))
    return weights


def _link(target: Path, link: Path) -> Path:
    """`link` → `target` (absolute), replacing a link that points elsewhere; atomic."""
    target = target.resolve()
    if not target.is_file():
        raise UmatError(f"{target}: stored file is missing; run `umat-al fsck` to check the store")
    if link.is_symlink() and Path(os.readlink(link)) == target:
        return link
    link.parent.mkdir(parents=True, exist_ok=True)
    tmp = link.with_name(f".{link.name}.{os.getpid()}.tmp")
    tmp.unlink(missing_ok=True)
    os.symlink(target, tmp)
    os.replace(tmp, link)
    return link


def _suffix(filename: str, default: str) -> str:
    suffix = Path(filename).suffix.lower()
    return suffix or default


def link_scan(cat: Catalog, scan: Scan, code: str, folder: Path) -> Path:
    """`folder/scans/{code}{suffix}` → the stored scan file."""
    name = f"{code}{_suffix(scan.filename, '.tif')}"
    return _link(cat.store.path(scan.sha256), safe_child(folder / "scans", name))


def link_measurement(cat: Catalog, m: Measurement, code: str, folder: Path) -> Path:
    """The path to read a stored measurement from: `{code}.exr`, or `{code}_normal.png` and siblings."""
    maps = folder / "maps"
    suffix = _suffix(m.filename, ".exr")
    hashes = measurement_hashes(m)
    if len(set(hashes)) == 1:
        return _link(cat.store.path(hashes[0]), safe_child(maps, f"{code}{suffix}"))
    links = [_link(cat.store.path(sha), safe_child(maps, f"{code}_{tag}{suffix}"))
             for sha, tag in zip(hashes, MAP_TAGS)]
    return links[0]


# --- small images the curators look at -----------------------------------------------------------

def shrink(arr, side: int):
    """(C,H,W) → at most `side` pixels on the long side, by block means (no new dependency)."""
    c, h, w = arr.shape
    f = max(1, -(-max(h, w) // side))
    if f == 1:
        return arr
    hh, ww = h // f * f, w // f * f
    return arr[:, :hh, :ww].reshape(c, hh // f, f, ww // f, f).mean(axis=(2, 4))


def npy_bytes(arr) -> bytes:
    """An array as .npy bytes (float16: a σ map for display, not for arithmetic)."""
    buf = io.BytesIO()
    np.save(buf, np.asarray(arr, dtype=np.float16), allow_pickle=False)
    return buf.getvalue()


def thumbnail(path: Path, scan_path: Path, sigma_npy: bytes | None, *, side: int = 128) -> Path:
    """`path`: the scan (sRGB) beside its σ_BRDF pixel map (magma, min→max of that map)."""
    rgb = shrink(images.read_scan(scan_path).rgb, side)
    panels = [np.clip(images.linear_to_srgb(np.clip(rgb, 0, 1)), 0, 1)]
    if sigma_npy is not None:
        sigma = np.load(io.BytesIO(sigma_npy), allow_pickle=False).astype(np.float32)
        sigma = shrink(sigma.reshape(-1, *sigma.shape[-2:])[:1], side)[0]
        lo, hi = np.nanmin(sigma), np.nanmax(sigma)
        unit = (sigma - lo) / (hi - lo) if hi > lo else np.zeros_like(sigma)
        heat = colormaps["magma"](np.nan_to_num(unit))[..., :3].transpose(2, 0, 1)
        h, w = panels[0].shape[1:]
        if heat.shape[1:] != (h, w):  # a σ map stored smaller than the scan: nearest-neighbour up
            yi = np.minimum(np.arange(h) * heat.shape[1] // h, heat.shape[1] - 1)
            xi = np.minimum(np.arange(w) * heat.shape[2] // w, heat.shape[2] - 1)
            heat = heat[:, yi][:, :, xi]
        gap = np.ones((3, h, max(2, w // 32)), dtype=np.float32)
        panels += [gap, heat.astype(np.float32)]
    path.parent.mkdir(parents=True, exist_ok=True)
    return images.write_preview(path, np.concatenate(panels, axis=2), srgb=False)
