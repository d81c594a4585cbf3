"""`umat-al export`: digitised swatches as files a render engine reads, with Mitsuba previews.

Which maps a material exports: its measurement where it has one (the first, the one rounds train
on), else the maps a model predicts from its scan: `--model RUN`, else the latest trained round of
`--campaign`.  Which materials: the codes named; without codes, `--campaign C` exports what that
campaign picked (every round's selections, requested or measured, not the skipped ones: the
swatches the lab is working through), and `--all` every material with a scan.

Everything is checked before anything is written (formats, the output folder, every code, a model
for every unmeasured material, Mitsuba for --preview), and the folder is filled under a temp
name beside --out and renamed into place at the end (`umat_al.io.atomic_dir`): an error at any
point leaves nothing behind.
"""

from __future__ import annotations

import json
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Optional

import typer

from umat_al.cli import app
from umat_al.cli._common import DbOption, JsonOption, StoreOption, console, err_console, user_errors
from umat_al.preview import SIZE

#: Tiling of a prediction made with --model (a campaign's own settings say it for its model).
TILE, OVERLAP = 512, 64
SUMMARY = "export.json"


@dataclass
class Item:
    """One material to export: its scan and (maybe) measurement, linked where the readers find them."""

    code: str
    family: str
    scan: Path
    maps: Path | None
    measured: dict[str, Any] | None


@dataclass
class Model:
    """The generator that predicts unmeasured maps, how to tile its input, and what it is."""

    generator: Any
    tile: int
    overlap: int
    source: dict[str, Any]
    folder: Path | None = None  # the run, where its calibration of σ_BRDF lies (CALIBRATION)


def _calibration(model: Model | None):
    """(the run's Calibration or None, how its round measured σ_BRDF or None): `calibration.load`."""
    from umat_al import calibration
    from umat_al.checkpoint import CALIBRATION

    if model is None or model.folder is None:
        return None, None
    return calibration.load(model.folder / CALIBRATION)


def _check_out(out: Path) -> None:
    from umat_al.errors import OutputNotEmpty, UmatError

    if out.exists() and not out.is_dir():
        raise UmatError(f"--out {out}: is a file; export writes a folder")
    if out.is_dir() and any(out.iterdir()):
        raise OutputNotEmpty(f"--out {out}: the folder is not empty ({sum(1 for _ in out.iterdir())} entries); "
                             f"export writes into a new or empty folder only: pick another --out")


def _materials(s, codes: list[str], campaign, every: bool) -> list:
    """The Material rows to export, in code order; unknown codes are one error naming them all."""
    from sqlalchemy import select

    from catalog.models import Material, Round, Scan, Selection
    from umat_al.errors import UmatError

    if codes:
        found = {m.code: m for m in s.scalars(select(Material).where(Material.code.in_(codes)))}
        unknown = [c for c in codes if c not in found]
        if unknown:
            raise UmatError(f"no material with code {', '.join(map(repr, unknown))} in the catalog "
                            f"(`umat-al materials` lists them)")
        return [found[c] for c in sorted(set(codes))]
    if every:
        return list(s.scalars(select(Material).where(Material.id.in_(select(Scan.material_id)))
                              .order_by(Material.code)))
    picked = (select(Selection.material_id).join(Round, Selection.round_id == Round.id)
              .where(Round.campaign_id == campaign.id, Selection.status != "skipped"))
    rows = list(s.scalars(select(Material).where(Material.id.in_(picked)).order_by(Material.code)))
    if not rows:
        raise UmatError(f"campaign {campaign.name} has picked nothing yet; name the codes to export, or --all")
    return rows


def _items(cat, s, materials: list, links: Path) -> list[Item]:
    """Each material's first scan and first measurement, linked under `links` (the store has no suffixes)."""
    from pipelines.workspace import link_measurement, link_scan
    from umat_al.errors import UmatError

    bare = [m.code for m in materials if not m.scans]
    if bare:
        raise UmatError(f"{', '.join(bare)}: no scan in the catalog, so nothing to export "
                        f"(`umat-al import scans` first)")
    items = []
    for m in materials:
        me = m.measurements[0] if m.measurements else None
        measured = None if me is None else {
            "kind": "measured", "instrument": me.instrument, "file": me.filename, "measurement_id": me.id,
            "measured_at": me.measured_at.isoformat() if me.measured_at else None}
        items.append(Item(m.code, m.family.name, link_scan(cat, m.scans[0], m.code, links),
                          None if me is None else link_measurement(cat, me, m.code, links), measured))
    return items


def _campaign_model(cat, s, campaign) -> Model | None:
    """The campaign's latest trained round's generator, checked against its Checkpoint row; None if none."""
    from sqlalchemy import select

    from catalog.models import Checkpoint, Round
    from pipelines.recipe import maps_tiles
    from pipelines.workspace import run_folder
    from umat_al.checkpoint import load_generator
    from umat_al.errors import BadCheckpoint

    rnd = s.scalar(select(Round).where(Round.campaign_id == campaign.id, Round.checkpoint_id.is_not(None))
                   .order_by(Round.index.desc()).limit(1))
    if rnd is None:
        return None
    ck = s.get(Checkpoint, rnd.checkpoint_id)
    run = run_folder(cat, ck.path)
    generator = load_generator(run)
    if ck.sha256 and generator.checkpoint["generator_sha256"] != ck.sha256:
        raise BadCheckpoint(f"{run}: generator weights differ from the ones round {rnd.index} of campaign "
                            f"{campaign.name} was trained to (sha256 {ck.sha256[:12]}…); `umat-al fsck` checks them")
    return Model(generator, *maps_tiles(campaign),
                 {"kind": "predicted", "campaign": campaign.name, "round": rnd.index, **generator.checkpoint},
                 run)


def _run_model(run: Path) -> Model:
    from umat_al.checkpoint import load_generator

    generator = load_generator(run)
    return Model(generator, TILE, OVERLAP, {"kind": "predicted", **generator.checkpoint}, Path(run))


def _plan(db, store, codes, campaign_name, model_run, every, want_model: bool, links: Path):
    """(items, model or None), or the error that stops the export before it writes anything."""
    from catalog.db import open_catalog
    from pipelines.campaigns import get_campaign
    from umat_al.errors import UmatError

    with open_catalog(db, store) as cat, cat.session() as s:
        campaign = get_campaign(s, campaign_name) if campaign_name is not None else None
        items = _items(cat, s, _materials(s, codes, campaign, every), links)
        unmeasured = [i.code for i in items if i.maps is None]
        model = None
        if unmeasured or want_model:
            model = _run_model(model_run) if model_run is not None else (
                _campaign_model(cat, s, campaign) if campaign is not None else None)
    if unmeasured and model is None:
        why = (f"campaign {campaign.name} has no trained model yet (`umat-al round run` trains one)"
               if campaign is not None else "no model was named to predict them")
        raise UmatError(f"{', '.join(unmeasured)}: no measurement and no prediction: {why}; pass --campaign C "
                        f"(its latest round's model) or --model RUN (a `umat-al train` run)")
    return items, model


def _predict(model: Model, rgb, samples: int = 0):
    """(the maps, normalised; the TiledPrediction, σ in it where `samples` > 0)."""
    from umat_al.infer import predict_tiled
    from umat_al.maps import MapStack

    pred = predict_tiled(model.generator, rgb, tile=model.tile, overlap=model.overlap, samples=samples)
    return MapStack.from_array(pred.maps).normalised(), pred


@dataclass
class Sigma:
    """How σ is measured for predicted maps (`calibration.sigma_measure`), and what reads σ_BRDF as
    an expected L_BRDF: the run's calibration, or why there is none."""

    how: dict[str, int]
    calibration: Any = None
    why_not: str | None = None


def _sigma(model: Model | None, samples: int | None) -> Sigma:
    from umat_al import calibration
    from umat_al.checkpoint import CALIBRATION

    cal, recorded = _calibration(model)
    how, differ = calibration.sigma_measure(recorded, samples=samples, tile=model.tile if model else None,
                                            overlap=model.overlap if model else None)
    where = model.folder / CALIBRATION if model is not None and model.folder is not None else CALIBRATION
    if cal is None:
        return Sigma(how, None, f"{where}: no calibration of sigma_BRDF (a round's model has one once it is "
                                f"evaluated)")
    if differ:
        return Sigma(how, None, "its round calibrated sigma_BRDF measured with " + ", ".join(
            f"{k} {v} (here {how[k]})" for k, v in differ.items()))
    return Sigma(how, cal)


def _uncertainty(pred, sigma: Sigma) -> dict[str, Any]:
    """material.json's "uncertainty" of predicted maps: σ per map (means; the maps are textures),
    σ_BRDF, and the expected L_BRDF with its interval where the run's calibration reads it."""
    from umat_al.calibration import expected_error

    if pred.sigma is None:
        return {"samples": 0, "why": "--samples 0: no MC-Dropout sigma"}
    out = {"samples": sigma.how["samples"], "tile": sigma.how["tile"], "overlap": sigma.how["overlap"],
           "sigma_brdf": pred.sigma_brdf, "sigma": pred.sigma_means}
    if sigma.calibration is None:
        return {**out, "expected_l_brdf": None, "why": sigma.why_not}
    expected, low, high = expected_error(sigma.calibration, pred.sigma_brdf)
    return {**out, "expected_l_brdf": expected, "expected_low": low, "expected_high": high,
            "expected_level": sigma.calibration.level}


def _export_one(item: Item, folder: Path, model: Model | None, formats, preview: int | None,
                encoding=None, sigma: Sigma | None = None) -> dict:
    """The files of one material in `folder` (textures as `encoding` says; predicted maps with their
    σ as `sigma` says; its preview, `preview` px a side): its material.json record."""
    from umat_al import export, io, mapio

    scan = io.read_scan(item.scan)
    measured = mapio.read_maps(item.maps) if item.maps is not None else None
    samples = sigma.how["samples"] if sigma is not None and measured is None else 0
    wanted = measured is None or preview is not None
    predicted, pred = _predict(model, scan.rgb, samples) if model is not None and wanted else (None, None)
    chosen, source = (measured, item.measured) if measured is not None else (predicted, model.source)
    swatch = export.Swatch(item.code, scan.rgb, chosen, scan.ppi, {"family": item.family, **source})
    encoding = encoding or export.Encoding()
    uncertainty = None if measured is not None else _uncertainty(pred, sigma or Sigma({"samples": 0}))
    record = export.write_swatch(folder, swatch, formats, encoding, sigma=pred.sigma if measured is None else None,
                                 extra={"uncertainty": uncertainty})
    if preview is not None:
        record["preview"] = _preview(folder, swatch, predicted if measured is not None else None, model, preview,
                                     encoding)
        export.write_record(folder, record)
    return record


def _panel(folder: Path, swatch, encoding, size: int):
    """Mitsuba's render of the swatch's textures in `folder`; of OpenGL ones (in a temp folder)
    where those are DirectX, since the preview's normalmap reads +Y up."""
    from umat_al import export, preview

    if encoding.normals == "opengl":
        return preview.render(folder, swatch.code, size=size)
    with tempfile.TemporaryDirectory(prefix="umat-al-preview-") as tmp:
        export.write_textures(Path(tmp), swatch, export.Encoding(bits=encoding.bits))
        return preview.render(tmp, swatch.code, size=size)


def _preview(folder: Path, swatch, predicted, model: Model | None, size: int, encoding) -> dict:
    """preview.png: the exported maps rendered by Mitsuba, beside the prediction's where the
    exported maps are measured and a model predicted them too (its textures in predicted/)."""
    from umat_al import export, preview

    panels, labels = [], []
    if predicted is not None:
        other = export.Swatch(swatch.code, swatch.base_color, predicted, swatch.ppi, model.source)
        export.write_textures(folder / "predicted", other, encoding)
        panels.append(_panel(folder / "predicted", other, encoding, size))
        labels.append("predicted")
    panels.append(_panel(folder, swatch, encoding, size))
    labels.append(swatch.source["kind"])
    preview.write_preview(folder / "preview.png", panels, labels)
    return {"file": "preview.png", "panels": labels, "renderer": f"Mitsuba {preview.version()} {preview.VARIANT}"}


@app.command("export")
@user_errors
def export_(out: Annotated[Path, typer.Option("--out", help="Folder to create (or an empty one): one sub-folder "
                                              "per material.", show_default=False)],
            codes: Annotated[Optional[list[str]], typer.Argument(help="Material codes.", show_default=False)] = None,
            fmt: Annotated[str, typer.Option("--format", help="materialx, gltf, glb (binary glTF, textures "
                                             "inside) and/or maps, comma-separated (PNG textures are always "
                                             "written).")] = "materialx,gltf",
            normal_convention: Annotated[str, typer.Option(
                "--normal-convention", help="The normal texture's convention: opengl (+Y up: glTF, MaterialX, "
                                            "Blender) or directx (+Y down, green inverted: Unreal, Substance). "
                                            "glTF assets always read an OpenGL one.")] = "opengl",
            bits: Annotated[int, typer.Option("--bits", help="Bits per channel of the PNG textures: 16 or 8.")] = 16,
            samples: Annotated[Optional[int], typer.Option(
                "--samples", min=0, help="MC-Dropout samples for the σ of predicted maps, 0 for none "
                                         "(default: the round's, else 20).")] = None,
            campaign: Annotated[Optional[str], typer.Option(
                "--campaign", "-c", help="Predict unmeasured maps with this campaign's latest round model; "
                                         "without codes, export the campaign's picks.")] = None,
            model: Annotated[Optional[Path], typer.Option(
                "--model", help="Predict with this training run (umat-al train --out) instead.")] = None,
            every: Annotated[bool, typer.Option("--all", help="Every material with a scan.")] = False,
            preview: Annotated[bool, typer.Option(
                "--preview", help="Render preview.png with Mitsuba 3 (the 'render' extra): predicted | measured "
                                  "where both exist.")] = False,
            preview_size: Annotated[int, typer.Option("--preview-size", min=16, max=2048,
                                                      help="Side of each preview panel, px.")] = SIZE,
            db: DbOption = None, store: StoreOption = None, as_json: JsonOption = False) -> None:
    """Write swatches for render engines: measured maps, else predicted ones, as textures, MaterialX, glTF.

    Example: umat-al export --campaign lab --out exports/lab --format materialx,gltf --preview
    (for Unreal: --format glb,materialx --normal-convention directx --bits 8)
    """
    from catalog.names import safe_child
    from umat_al import export, io
    from umat_al.errors import UmatError

    formats = export.parse_formats(fmt)
    encoding = export.Encoding(bits=bits, normals=export.parse_normal_convention(normal_convention))
    if codes and every:
        raise UmatError("name material codes or pass --all, not both")
    if not codes and not every and campaign is None:
        raise UmatError("say what to export: material codes, --campaign C (its picks) or --all")
    _check_out(out)
    if preview:
        from umat_al.preview import mitsuba

        mitsuba()
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="umat-al-export-") as links:
        items, predictor = _plan(db, store, codes or [], campaign, model, every, preview or model is not None,
                                 Path(links))
        if not items:
            raise UmatError("the catalog has no material with a scan to export")
        sigma = _sigma(predictor, samples) if any(i.maps is None for i in items) else None
        out.parent.mkdir(parents=True, exist_ok=True)
        records = []
        with io.atomic_dir(out) as tmp:
            for item in items:
                t1 = time.perf_counter()
                records.append(_export_one(item, safe_child(tmp, item.code), predictor, formats,
                                           preview_size if preview else None, encoding, sigma))
                if not as_json:
                    _say_one(records[-1], out, time.perf_counter() - t1)
            summary = {"out": str(out.resolve()), "formats": list(formats), "encoding": encoding.as_dict(),
                       "materials": records,
                       "seconds": round(time.perf_counter() - t0, 2)}
            io.atomic_bytes(tmp / SUMMARY, (json.dumps(summary, indent=1) + "\n").encode())
    if as_json:
        console.print_json(json.dumps(summary))
        return
    checked = sorted({v for r in records for v in r["validated"].values()})
    console.print(f"exported {len(records)} material(s) to {out} ({', '.join(formats)}; {encoding.bits}-bit "
                  f"textures, {encoding.normals} normals)"
                  + (f"; {'; '.join(checked)}" if checked else ""), highlight=False, soft_wrap=True)


def _say_one(record: dict, out: Path, seconds: float) -> None:
    source = record["source"]
    if source["kind"] == "measured":
        by = source.get("instrument") or ""
    else:
        by = f"round {source['round']} of campaign {source['campaign']}" if "campaign" in source else source["run"]
    shown = " | ".join(record["preview"]["panels"]) if "preview" in record else ""
    sure = record.get("uncertainty") or {}
    if sure.get("expected_l_brdf") is not None:
        by += (f", expected L_BRDF {sure['expected_l_brdf']:.3g} ({sure['expected_level']:.0%} interval "
               f"{sure['expected_low']:.3g}–{sure['expected_high']:.3g})")
    elif sure.get("sigma_brdf") is not None:
        by += f", sigma_BRDF {sure['sigma_brdf']:.4f}"
    err_console.print(f"{record['code']}: {source['kind']} maps{f' ({by})' if by else ''} -> "
                      f"{out / record['code']}{f', preview {shown}' if shown else ''} ({seconds:.1f} s)",
                      highlight=False, markup=False, soft_wrap=True)
