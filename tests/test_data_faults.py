"""Data that was lost or silently wrong: a report page lost between its two files, one odd-sized
scan shrinking every model's crops, an EXR read out of its display window, a manifest's repeated
column, a scan's code cut at `_roughness`, an 8-bit roughness where 16 bits are promised, model
paths that a copied catalog shares with the original, and a file of several images read from its
first.  Each is refused with one line naming the file (the catalog and store unchanged), or kept
right."""

from __future__ import annotations

import json
import shutil
import struct
import zlib
from pathlib import Path

import numpy as np
import OpenEXR
import OpenImageIO as oiio
import pytest
from sqlalchemy import select
from typer.testing import CliRunner

from catalog.fsck import fsck
from catalog.models import Campaign, Checkpoint, Material, Round
from pipelines import rounds
from pipelines.workspace import (REPORT_HTML, REPORT_JSON, model_weights, outside_files, round_dir, run_folder,
                                 stored_run)
from test_import_bad_input import lab, library, rgb, snapshot  # noqa: F401 (lab, library: fixtures)
from test_io_bad_input import good_stack, oiio_write
from umat_al import io, mapio
from umat_al.cli import app
from umat_al.data import Pair, read_library
from umat_al.errors import BadManifest, UnreadableImage
from umat_al.maps import CHANNELS

runner = CliRunner()
pytestmark = pytest.mark.both_backends


def refused(db, args: list[str], *names: str, exit_code: int = 4) -> str:
    """Run `umat-al import ARGS`: refused with `exit_code`, one line per problem naming `names`,
    and the catalog and store as they were.  Returns the output."""
    before = snapshot(db)
    r = runner.invoke(app, ["import", *args, "--db", str(db)])
    assert r.exit_code == exit_code, r.output
    assert r.exception is None or isinstance(r.exception, SystemExit), repr(r.exception)
    for name in names:
        assert name in r.output, (name, r.output)
    assert "Traceback" not in r.output and max(map(len, r.output.splitlines())) < 600
    assert snapshot(db) == before
    return r.output


# --- 6. the report page and its JSON as one unit -------------------------------------------------

def _evaluated_round(cat) -> int:
    """Campaign `lab` whose one (final) round is done and evaluated, its report not yet written."""
    with cat.session() as s:
        camp = Campaign(name="lab", strategy="random", budgets=[100], preset="tiny", steps=1, seed=0)
        s.add(camp)
        s.flush()
        rnd = Round(campaign_id=camp.id, index=0, budget=100.0, strategy="random", state="done",
                    metrics={"n_train": 2, "n_validation": 0, "budget": 100.0, "test": {}, "per_material": []},
                    timings={})
        s.add(rnd)
        s.commit()
        return rnd.id


def test_a_report_killed_between_its_two_files_is_written_again(catalog, monkeypatch):
    """A write killed after the first of the two files: the next `round run` writes the pair whole."""
    _evaluated_round(catalog)
    import pipelines.report as report

    real, calls = report.atomic_bytes, []

    def killed_at_the_second(path, data, **kw):
        calls.append(Path(path).name)
        if len(calls) == 2:
            raise KeyboardInterrupt("killed between the two files")
        return real(path, data, **kw)

    monkeypatch.setattr(report, "atomic_bytes", killed_at_the_second)
    with pytest.raises(KeyboardInterrupt):
        rounds.run(catalog, "lab")
    monkeypatch.setattr(report, "atomic_bytes", real)
    assert not fsck(catalog, outside=outside_files(catalog)).ok  # fsck sees the pair is not whole
    rounds.run(catalog, "lab")
    folder = round_dir(catalog, "lab", 0)
    assert (folder / REPORT_HTML).is_file() and (folder / REPORT_JSON).is_file()
    assert json.loads((folder / REPORT_JSON).read_text())["round"]["index"] == 0
    assert fsck(catalog, outside=outside_files(catalog)).ok


def test_a_report_json_without_its_page_is_reported_by_fsck_and_written_again(catalog):
    """What a killed write of today's order left: report.json, no report.html, for good."""
    rid = _evaluated_round(catalog)
    assert fsck(catalog, outside=outside_files(catalog)).ok  # no report yet: nothing lost
    rounds.run(catalog, "lab")
    folder = round_dir(catalog, "lab", 0)
    (folder / REPORT_HTML).unlink()
    report = fsck(catalog, outside=outside_files(catalog))
    assert [(sha, where) for sha, where in report.missing] == [
        (None, f"rounds id={rid} report of lab round 0 (`umat-al report --campaign lab --round 0` writes it) "
               f"({folder / REPORT_HTML})")]
    rounds.run(catalog, "lab")
    assert (folder / REPORT_HTML).is_file()
    assert fsck(catalog, outside=outside_files(catalog)).ok


def test_fsck_exits_1_naming_a_lost_report_page(catalog):
    _evaluated_round(catalog)
    rounds.run(catalog, "lab")
    page = round_dir(catalog, "lab", 0) / REPORT_HTML
    page.unlink()
    r = runner.invoke(app, ["fsck", "--db", catalog.url, "--store", str(catalog.store.root)])
    assert r.exit_code == 1 and "1 missing" in r.output, r.output
    assert str(page) in r.output.replace("\n", "")


# --- 7. a minimum scan size, and small materials handled one by one ---------------------------

def test_a_scan_below_the_minimum_size_is_refused_with_its_size(lab):
    db, lib, rows = lab
    p = io.write_scan(lib / "scans" / "strip-0001.tif", rgb(4, 200))
    out = refused(db, ["scans", str(p), "--family", "plain"], "strip-0001.tif", "200x4 pixels", "at least 16")
    assert len([line for line in out.splitlines() if "strip-0001.tif" in line]) == 1


def _pair(tmp_path: Path, code: str, h: int, w: int) -> Pair:
    scan = io.write_scan(tmp_path / f"{code}.tif", rgb(h, w))
    maps = mapio.write_maps(tmp_path / f"{code}.exr", good_stack(h, w))[0]
    return Pair(code, "plain", scan, maps)


@pytest.mark.parametrize("augment", [True, False], ids=["augmented", "plain-crops"])
def test_one_small_material_does_not_shrink_every_crop(tmp_path, augment):
    from umat_al.train import TrainConfig, train

    pairs = [_pair(tmp_path, "big", 48, 48), _pair(tmp_path, "strip", 4, 40)]
    config = TrainConfig(preset="tiny", steps=2, batch=4, patch=32, ckpt_every=2, log_every=1, val_every=2,
                         augment=augment, adversarial=False)
    result = train(pairs, tmp_path / "run", config)
    history = json.loads((tmp_path / "run" / "history.json").read_text())
    assert history["patch"] == 32 and result.step == 2
    (warning,) = result.warnings
    assert warning.startswith("warning: 1 of 2 training materials") and "strip (40x4)" in warning
    assert "big" not in warning and history["warnings"] == result.warnings


def test_crops_are_never_larger_than_the_largest_material(tmp_path):
    """A library whose scans are all smaller than the crop trains on crops of their size (padding
    every material to a crop larger than all of them would only add work)."""
    from umat_al.data import PairDataset

    data = PairDataset([_pair(tmp_path, "a", 16, 24), _pair(tmp_path, "b", 20, 20)])
    assert data.crop_side(64) == 20 and data.smaller_than(20) == ["a (24x16)"]


# --- 8. EXR data windows ------------------------------------------------------------------------

def _windowed_exr(path: Path, arr: np.ndarray, *, data_at: tuple[int, int], display: tuple[int, int, int, int],
                  channels=CHANNELS) -> Path:
    """(H,W,C) float pixels as an EXR whose data window starts at `data_at`, its display window `display`."""
    h, w, c = arr.shape
    spec = oiio.ImageSpec(w, h, c, "float")
    spec.channelnames = tuple(channels)
    spec.x, spec.y = data_at
    spec.full_x, spec.full_y, spec.full_width, spec.full_height = display
    return oiio_write_spec(path, spec, arr)


def oiio_write_spec(path: Path, spec: oiio.ImageSpec, arr: np.ndarray) -> Path:
    out = oiio.ImageOutput.create(str(path))
    assert out.open(str(path), spec), oiio.geterror()
    assert out.write_image(np.ascontiguousarray(arr, dtype=np.float32))
    out.close()
    return path


def test_an_exr_map_offset_from_its_display_window_is_refused(lab):
    db, lib, rows = lab
    code = rows[1]["code"]
    stack = mapio.read_maps(lib / rows[1]["maps"]).to_array().transpose(1, 2, 0)
    (lib / "shifted").mkdir()
    p = _windowed_exr(lib / "shifted" / f"{code}.exr", stack, data_at=(10, 0), display=(0, 0, 64, 64))
    refused(db, ["measurements", str(p)], f"{code}.exr", "data window (10,0)-(73,63)",
            "display window (0,0)-(63,63)", "misaligned by (10, 0)")


def test_an_exr_whose_data_window_covers_its_display_window_is_read_in_display_space(tmp_path):
    arr = np.random.default_rng(3).uniform(0.1, 0.9, (22, 20, 3)).astype(np.float32)
    p = _windowed_exr(tmp_path / "scan.exr", arr, data_at=(-2, -3), display=(0, 0, 16, 16), channels="RGB")
    scan = io.read_scan(p)
    assert scan.size == (16, 16)
    assert np.array_equal(scan.rgb, arr[3:19, 2:18].transpose(2, 0, 1))


# --- 9. a manifest's repeated column ----------------------------------------------------------

def test_a_manifest_with_a_repeated_column_is_refused(lab):
    db, lib, rows = lab
    p = lib / "twice.csv"
    p.write_text("code,family,scan,code\n" + "".join(f"{r['code']},{r['family']},{r['scan']},{o['code']}\n"
                                                     for r, o in zip(rows[8:10], rows[10:12])))
    refused(db, ["scans", "--manifest", str(p)], "twice.csv", "'code' twice", exit_code=2)


def test_a_library_manifest_with_a_repeated_column_is_refused(tmp_path):
    p = tmp_path / "manifest.csv"
    p.write_text("code,family,scan,maps,maps\nA,plain,a.tif,a.exr,b.exr\n")
    with pytest.raises(BadManifest, match=r"manifest.csv: the header has the column 'maps' twice"):
        read_library(p)


def test_unnamed_trailing_columns_are_not_repeats(lab):
    db, lib, rows = lab
    p = lib / "trailing.csv"
    p.write_text("code,family,scan,maps,,\n" + "".join(f"{r['code']},{r['family']},{r['scan']},{r['maps']},,\n"
                                                      for r in rows[8:10]))
    r = runner.invoke(app, ["import", "scans", "--manifest", str(p), "--db", str(db)])
    assert r.exit_code == 0 and "2 added" in r.output, r.output


# --- 10. a scan's code is its whole stem ------------------------------------------------------

def test_a_scan_named_like_a_per_map_file_keeps_its_whole_stem(lab):
    db, lib, rows = lab
    p = lib / "scans" / "tagged_roughness.tif"
    shutil.copy(lib / rows[8]["scan"], p)
    r = runner.invoke(app, ["import", "scans", str(p), "--family", rows[8]["family"], "--db", str(db)])
    assert r.exit_code == 0, r.output
    from catalog.db import open_catalog

    with open_catalog(str(db)) as cat, cat.session() as s:
        codes = set(s.scalars(select(Material.code)))
    assert "tagged_roughness" in codes and "tagged" not in codes


# --- 11. 8-bit or palette per-map files -------------------------------------------------------

def _png_chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)


def palette_png(path: Path, grey: np.ndarray) -> Path:
    """(H,W) values in [0,1] as an 8-bit palette PNG of 256 grey entries (OIIO writes none)."""
    h, w = grey.shape
    index = np.round(grey * 255).astype(np.uint8)
    raw = b"".join(b"\x00" + row.tobytes() for row in index)
    png = (b"\x89PNG\r\n\x1a\n" + _png_chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 3, 0, 0, 0))
           + _png_chunk(b"PLTE", bytes(v for i in range(256) for v in (i, i, i)))
           + _png_chunk(b"IDAT", zlib.compress(raw)) + _png_chunk(b"IEND", b""))
    path.write_bytes(png)
    return path


@pytest.mark.parametrize("kind", ["palette", "grey"])
def test_an_8_bit_per_map_roughness_is_refused_with_the_precision_lost(lab, kind):
    db, lib, rows = lab
    code = rows[2]["code"]
    stack = mapio.read_maps(lib / rows[2]["maps"])
    (lib / kind).mkdir()
    written = mapio.write_maps(lib / kind / f"{code}.png", stack)
    if kind == "palette":
        palette_png(written[1], stack.roughness[0])
    else:
        oiio_write(written[1], np.round(stack.roughness.transpose(1, 2, 0) * 255).astype(np.uint8), "uint8")
    words = "8-bit palette PNG" if kind == "palette" else "8-bit PNG"
    refused(db, ["measurements", str(written[0])], f"{code}_roughness.png", words, "per-map files are 16-bit",
            "256 levels", "0.0039")


# --- 12. checkpoint paths relative to the runs folder -------------------------------------------

def test_a_checkpoint_inside_the_runs_folder_is_recorded_relative_to_it(catalog, tmp_path):
    run = round_dir(catalog, "lab", 3) / "model"
    run.mkdir(parents=True)
    assert stored_run(catalog, run) == "lab/round-3/model"
    assert run_folder(catalog, "lab/round-3/model") == catalog.runs / "lab" / "round-3" / "model"
    elsewhere = tmp_path / "elsewhere" / "model"
    assert stored_run(catalog, elsewhere) == str(elsewhere.resolve())


def test_an_old_absolute_checkpoint_row_is_still_read(catalog, tmp_path):
    """As recorded, unless the catalog's own runs folder holds that round's model (a copied catalog)."""
    original = tmp_path / "original.runs" / "lab" / "round-0" / "model"
    assert run_folder(catalog, str(original)) == original
    own = round_dir(catalog, "lab", 0) / "model"
    own.mkdir(parents=True)
    assert run_folder(catalog, str(original)) == own
    assert run_folder(catalog, str(tmp_path / "a-run")) == tmp_path / "a-run"


def _weights(folder: Path, data: bytes) -> str:
    import hashlib

    f = folder / "checkpoints" / "step-0000001" / "generator.safetensors"
    f.parent.mkdir(parents=True)
    f.write_bytes(data)
    (folder / "checkpoints" / "LATEST").write_text("step-0000001\n")
    return hashlib.sha256(data).hexdigest()


@pytest.mark.sqlite_only  # a copied catalog folder: the SQLite file with its store and runs beside it
def test_a_copied_catalog_folder_checks_its_own_models(tmp_path):
    from catalog.db import init_catalog, open_catalog

    (tmp_path / "lab").mkdir()
    cat = init_catalog(f"sqlite:///{tmp_path / 'lab' / 'lab.db'}")
    run = round_dir(cat, "lab", 0) / "model"
    sha = _weights(run, b"weights")
    with cat.session() as s:
        camp = Campaign(name="lab", strategy="random", budgets=[100], preset="tiny", steps=1)
        rnd = Round(campaign=camp, index=0, budget=100.0, strategy="random", state="scoring")
        ck = Checkpoint(campaign=camp, round=rnd, path=stored_run(cat, run), preset="tiny", sha256=sha)
        s.add_all([camp, rnd, ck])
        s.flush()
        rnd.checkpoint_id = ck.id
        s.commit()
    cat.close()
    shutil.copytree(tmp_path / "lab", tmp_path / "copy")
    with open_catalog(str(tmp_path / "copy" / "lab.db")) as copy:
        (weights,) = model_weights(copy)
        assert weights.path.is_relative_to(tmp_path / "copy")
        weights.path.unlink()
        assert [w for _, w in fsck(copy, outside=outside_files(copy)).missing] == [
            f"checkpoints.sha256 id=1 ({weights.path})"]
    with open_catalog(str(tmp_path / "lab" / "lab.db")) as original:
        assert fsck(original, outside=outside_files(original)).ok


@pytest.mark.slow
@pytest.mark.sqlite_only
def test_a_real_rounds_checkpoint_is_relative_and_a_copy_checks_its_own(tmp_path, synth_library):
    from test_rounds import TEST_FAMILIES, cli, clone, make_lab, manifest_rows

    library = synth_library()  # the round tests' library (this module's `library` is a manifest)
    rows = manifest_rows(library)
    test = {next(c for c in sorted(rows) if rows[c]["family"] == f) for f in TEST_FAMILIES}
    cat = make_lab(tmp_path / "orig", library, budgets=(100,), steps=2, measured_pool=tuple(sorted(set(rows) - test)))
    assert cli(cat, "round", "run").exit_code == 0
    with cat.session() as s:
        (path,) = s.scalars(select(Checkpoint.path))
    assert path == "lab/round-0/model"
    (tmp_path / "copy").mkdir()
    copy = clone(tmp_path / "orig", tmp_path / "copy")
    (weights,) = model_weights(copy)
    assert weights.path.is_relative_to(tmp_path / "copy")
    weights.path.unlink()
    bad = cli(copy, "fsck")
    assert bad.exit_code == 1 and "1 missing" in bad.output and str(weights.path) in bad.output.replace("\n", "")
    assert cli(cat, "fsck").exit_code == 0


# --- 13. files of several images -----------------------------------------------------------------

def _two_page_tiff(path: Path) -> Path:
    out = oiio.ImageOutput.create(str(path))
    specs = [oiio.ImageSpec(64, 64, 3, "uint16"), oiio.ImageSpec(32, 32, 1, "uint16")]
    assert out.open(str(path), specs), oiio.geterror()
    assert out.write_image(np.full((64, 64, 3), 30000, np.uint16))
    assert out.open(str(path), specs[1], "AppendSubimage")
    assert out.write_image(np.zeros((32, 32, 1), np.uint16))
    out.close()
    return path


def _two_part_exr(path: Path) -> Path:
    header = {"type": OpenEXR.scanlineimage, "compression": OpenEXR.ZIP_COMPRESSION}
    grey = OpenEXR.Part(dict(header), {"Y": np.full((64, 64), 0.5, np.float32)}, name="mask")
    colour = OpenEXR.Part(dict(header), {"RGB": np.full((64, 64, 3), 0.5, np.float32)}, name="beauty")
    OpenEXR.File([grey, colour]).write(str(path))
    return path


def test_a_multi_page_tiff_scan_is_refused_saying_what_it_holds(lab):
    db, lib, rows = lab
    p = _two_page_tiff(lib / "scans" / "pages-0001.tif")
    refused(db, ["scans", str(p), "--family", "plain"], "pages-0001.tif", "holds 2 images (TIFF pages)",
            "1: 64x64, 3 channels (R, G, B)", "2: 32x32, 1 channel")


def test_a_multi_part_exr_with_rgb_in_its_second_part_says_what_it_holds(lab):
    db, lib, rows = lab
    p = _two_part_exr(lib / "scans" / "parts-0001.exr")
    out = refused(db, ["scans", str(p), "--family", "plain"], "parts-0001.exr", "holds 2 images (OpenEXR parts)",
                  "1 'mask': 64x64, 1 channel (Y)", "2 'beauty': 64x64, 3 channels (R, G, B)")
    assert "grayscale" not in out


def test_a_multi_page_tiff_map_is_refused_too(tmp_path):
    written = mapio.write_maps(tmp_path / "M1.tif", good_stack(64, 64))
    _two_page_tiff(written[1])
    with pytest.raises(UnreadableImage, match=r"M1_roughness.tif: holds 2 images \(TIFF pages\)"):
        mapio.read_maps(written[0])
