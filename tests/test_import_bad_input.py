"""Bad input to `umat-al import`: a clear message naming the file or row, a non-zero exit, and the
catalog and the store exactly as they were."""

from __future__ import annotations

import csv
import errno
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
from sqlalchemy import func, select, text
from typer.testing import CliRunner

from catalog.db import open_catalog
from catalog.models import Event, Material, Measurement, Scan
from umat_al import io
from umat_al import mapio
from umat_al.cli import app
from umat_al.maps import MapStack
from test_io_bad_input import oiio_write

runner = CliRunner()
pytestmark = pytest.mark.both_backends


@pytest.fixture(scope="module")
def library(synth_library):
    """This module's library: its manifest's path."""
    return synth_library(14, 64, 5) / "manifest.csv"


@pytest.fixture
def lab(tmp_path, library, db_url):
    """A catalog holding the library's scans (no measurements), and a copy of the library to damage."""
    lib = tmp_path / "lib"
    shutil.copytree(library.parent, lib)
    db = db_url
    init = ["init", "--db", db, "--store", str(tmp_path / "lab.store"), "--runs", str(tmp_path / "lab.runs")]
    assert runner.invoke(app, init).exit_code == 0
    rows = list(csv.DictReader(open(lib / "manifest.csv")))
    first = rows[:7]
    write_manifest(lib / "first.csv", first)
    r = runner.invoke(app, ["import", "scans", "--manifest", str(lib / "first.csv"), "--db", str(db)])
    assert r.exit_code == 0, r.output
    return db, lib, rows


def write_manifest(path, rows, fields=("code", "family", "scan", "maps")):
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(fields), extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)
    return path


def store_of(db) -> Path:
    """The store folder that the catalog at `db` records (init put it at tmp_path/lab.store)."""
    with open_catalog(str(db)) as cat:
        return cat.store.root


def snapshot(db):
    with open_catalog(str(db)) as cat, cat.session() as s:
        rows = {m.__name__: s.scalar(select(func.count()).select_from(m)) for m in (Material, Scan, Measurement, Event)}
        splits = sorted(s.execute(select(Material.code, Material.split)).all())
        root = cat.store.root
    store = sorted((p.relative_to(root), p.read_bytes()) for p in root.rglob("*") if p.is_file())
    return rows, splits, store


def rgb(h=64, w=64):
    return np.random.default_rng(0).uniform(0.1, 0.9, (3, h, w)).astype(np.float32)


# Each case builds its input in the library copy and returns (command args, text the message must contain).
def scan_garbage(lib, rows):
    p = lib / "scans" / "bad-0001.tif"
    p.write_bytes(b"II*\x00 this is not really a tiff")
    return ["scans", str(p), "--family", "plain"], "bad-0001.tif"


def scan_truncated(lib, rows):
    src = lib / rows[8]["scan"]
    p = lib / "scans" / "trunc-0001.tif"
    p.write_bytes(src.read_bytes()[: src.stat().st_size // 3])
    return ["scans", str(p), "--family", "plain"], "trunc-0001.tif"


def scan_missing(lib, rows):
    return ["scans", str(lib / "scans" / "nope.tif"), "--family", "plain"], "nope.tif"


def scan_empty(lib, rows):
    p = lib / "scans" / "empty-0001.png"
    p.write_bytes(b"")
    return ["scans", str(p), "--family", "plain"], "empty-0001.png"


def scan_grayscale(lib, rows):
    import OpenImageIO as oiio

    p = lib / "scans" / "gray-0001.png"
    out = oiio.ImageOutput.create(str(p))
    out.open(str(p), oiio.ImageSpec(16, 16, 1, "uint8"))
    out.write_image(np.full((16, 16, 1), 128, np.uint8))
    out.close()
    return ["scans", str(p), "--family", "plain"], "gray-0001.png"


def scan_nan_exr(lib, rows):
    a = rgb()
    a[1, 3, 4] = np.nan
    p = lib / "scans" / "nan-0001.exr"
    try:
        io.write_scan(p, a, bits=32)
    except Exception:  # a careful writer may refuse NaN; write it raw then
        import OpenEXR

        hdr = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
        OpenEXR.File(hdr, {"RGB": np.ascontiguousarray(a.transpose(1, 2, 0))}).write(str(p))
    return ["scans", str(p), "--family", "plain"], "nan-0001.exr"


def scan_unknown_family(lib, rows):
    return ["scans", str(lib / rows[8]["scan"]), "--family", "denim"], "denim"


def scan_good_and_bad_mixed(lib, rows):
    bad = lib / "scans" / "zzz-0001.tif"
    bad.write_bytes(b"garbage")
    return ["scans", str(lib / rows[8]["scan"]), str(bad), "--family", rows[8]["family"]], "zzz-0001.tif"


def manifest_missing_column(lib, rows):
    p = write_manifest(lib / "nocol.csv", rows[8:], fields=("code", "scan"))
    return ["scans", "--manifest", str(p)], "nocol.csv"


def manifest_empty_code(lib, rows):
    bad = [dict(rows[8]), dict(rows[9], code="")]
    return ["scans", "--manifest", str(write_manifest(lib / "empty.csv", bad))], "empty.csv:3"


def manifest_path_escapes(lib, rows):
    (lib.parent / "outside.tif").write_bytes((lib / rows[8]["scan"]).read_bytes())
    bad = [dict(rows[8]), dict(rows[9], scan="../outside.tif")]
    return ["scans", "--manifest", str(write_manifest(lib / "escape.csv", bad))], "escapes"


def manifest_not_text(lib, rows):
    p = lib / "binary.csv"
    p.write_bytes(b"\xff\xfe\x00\x00garbage\x00\x81")
    return ["scans", "--manifest", str(p)], "binary.csv"


def symlink_escapes_folder(lib, rows):
    folder = lib / "incoming"
    folder.mkdir()
    (lib.parent / "secret.tif").write_bytes((lib / rows[8]["scan"]).read_bytes())
    (folder / "sneaky-0001.tif").symlink_to(lib.parent / "secret.tif")
    return ["scans", str(folder), "--family", "plain"], "outside"


def duplicate_code_in_batch(lib, rows):
    bad = [dict(rows[8]), dict(rows[8], scan=rows[9]["scan"])]
    return ["scans", "--manifest", str(write_manifest(lib / "dup.csv", bad))], rows[8]["code"]


def existing_code_other_content(lib, rows):
    bad = [dict(rows[0], scan=rows[9]["scan"])]  # rows[0] is already imported with another scan
    return ["scans", "--manifest", str(write_manifest(lib / "other.csv", bad))], rows[0]["code"]


def existing_code_other_family(lib, rows):
    other = "leather" if rows[0]["family"] != "leather" else "satin"
    bad = [dict(rows[0], family=other)]
    return ["scans", "--manifest", str(write_manifest(lib / "fam.csv", bad))], rows[0]["code"]


def measurement_unknown_code(lib, rows):
    p = lib / "maps" / "ghost-0001.exr"
    shutil.copy(lib / rows[0]["maps"], p)
    return ["measurements", str(p)], "ghost-0001"


def measurement_size_mismatch(lib, rows):
    stack = mapio.read_maps(lib / rows[0]["maps"])
    small = MapStack(stack.normals[:, :32, :32], stack.roughness[:, :32, :32], stack.specular[:, :32, :32])
    p = lib / "small" / f"{rows[0]['code']}.exr"
    p.parent.mkdir()
    mapio.write_maps(p, small)
    return ["measurements", str(p)], "32x32"


def _raw_exr(path, arr):
    import OpenEXR

    names = ("normal.X", "normal.Y", "normal.Z", "roughness.Y", "specular.Y")
    hdr = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    OpenEXR.File(hdr, {n: np.ascontiguousarray(arr[i]) for i, n in enumerate(names)}).write(str(path))


def measurement_not_unit(lib, rows):
    arr = mapio.read_maps(lib / rows[0]["maps"]).to_array()
    arr[0:3] *= 0.5
    p = lib / "bad_n" / f"{rows[0]['code']}.exr"
    p.parent.mkdir()
    _raw_exr(p, arr)
    return ["measurements", str(p)], "unit"


def measurement_out_of_range(lib, rows):
    arr = mapio.read_maps(lib / rows[1]["maps"]).to_array()
    arr[3, 0, 0] = 1.7
    p = lib / "bad_r" / f"{rows[1]['code']}.exr"
    p.parent.mkdir()
    _raw_exr(p, arr)
    return ["measurements", str(p)], "roughness"


def measurement_missing_channel(lib, rows):
    import OpenEXR

    arr = mapio.read_maps(lib / rows[2]["maps"]).to_array()
    p = lib / "bad_c" / f"{rows[2]['code']}.exr"
    p.parent.mkdir()
    hdr = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    OpenEXR.File(hdr, {"normal.X": arr[0].copy(), "normal.Y": arr[1].copy()}).write(str(p))
    return ["measurements", str(p)], f"{rows[2]['code']}.exr"


def measurement_missing_sibling(lib, rows):
    stack = mapio.read_maps(lib / rows[3]["maps"])
    (lib / "pngs").mkdir()
    written = mapio.write_maps(lib / "pngs" / f"{rows[3]['code']}.png", stack)
    spec = next(p for p in written if p.stem.endswith("_specular"))
    spec.unlink()
    return ["measurements", str(written[0])], "specular"


# Codes, families: they become file names (catalog.names), so only a safe set is taken.
TRAVERSAL = "../../../../../outside/pwned"


def _bad_code(lib, rows, code, name):
    bad = [dict(rows[8]), dict(rows[9], code=code)]
    return ["scans", "--manifest", str(write_manifest(lib / name, bad))]


def manifest_code_traversal(lib, rows):
    return _bad_code(lib, rows, TRAVERSAL, "pwned.csv"), ("pwned.csv:3", repr(TRAVERSAL), "contains '/'")


def manifest_code_tab(lib, rows):
    return _bad_code(lib, rows, "ab\tcd", "tab.csv"), ("tab.csv:3", "'ab\\tcd'", "control character")


def manifest_code_newline(lib, rows):
    return _bad_code(lib, rows, "ab\ncd", "newline.csv"), ("newline.csv:3", "'ab\\ncd'", "control character")


def manifest_code_control(lib, rows):
    return _bad_code(lib, rows, "ab\x1b[31mcd", "esc.csv"), ("esc.csv:3", "\\x1b", "control character")


def manifest_code_too_long(lib, rows):
    # accepted by SQLite's String(200) column without complaint, a traceback on PostgreSQL
    return _bad_code(lib, rows, "c" * 300, "long.csv"), ("long.csv:3", "'" + "c" * 40, "300 characters")


def manifest_code_option_like(lib, rows):
    return _bad_code(lib, rows, "-rf", "dash.csv"), ("dash.csv:3", "'-rf'", "starts with '-'")


def manifest_code_dot_dot(lib, rows):
    return _bad_code(lib, rows, "..", "dots.csv"), ("dots.csv:3", "'..'", "starts with '.'")


def manifest_code_markup(lib, rows):  # shown as it is, not as rich markup
    return _bad_code(lib, rows, "[bold]x y", "markup.csv"), ("markup.csv:3", "'[bold]x y'", "contains '['")


def manifest_family_traversal(lib, rows):
    bad = [dict(rows[8], family="../plain")]
    return ["scans", "--manifest", str(write_manifest(lib / "famdir.csv", bad))], ("famdir.csv:2", "'../plain'")


def scan_file_name_with_space(lib, rows):
    p = lib / "scans" / "S 01.tif"
    shutil.copy(lib / rows[8]["scan"], p)
    return ["scans", str(p), "--family", rows[8]["family"]], ("S 01.tif", "'S 01'", "a space")


def scan_family_option_bad(lib, rows):
    return ["scans", str(lib / rows[8]["scan"]), "--family", "pl/ain"], ("'pl/ain'", "contains '/'")


def measurement_manifest_code_traversal(lib, rows):
    p = write_manifest(lib / "mpwned.csv", [dict(rows[0], code=TRAVERSAL)], fields=("code", "maps"))
    return ["measurements", "--manifest", str(p)], ("mpwned.csv:2", repr(TRAVERSAL))


def measurement_file_code_too_long(lib, rows):
    p = lib / "maps" / f"{'m' * 130}.exr"
    shutil.copy(lib / rows[0]["maps"], p)
    return ["measurements", str(p)], ("130 characters", "the most is 128")


# -- more scans: damaged files, wrong formats, channels and values the importer refuses -----------

def _cut(path, keep: float = 0.5):
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep)])
    return path


def _scan(p, *extra):
    return ["scans", str(p), "--family", "plain", *extra]


def scan_truncated_png(lib, rows):
    return _scan(_cut(io.write_scan(lib / "scans" / "cut-0001.png", rgb()))), ("cut-0001.png", "truncated")


def scan_truncated_exr(lib, rows):
    return _scan(_cut(io.write_scan(lib / "scans" / "cut-0002.exr", rgb(), bits=32))), ("cut-0002.exr", "truncated")


def scan_truncated_tiff_strips(lib, rows):  # its directory comes first: it opens, its pixels do not read
    p = oiio_write(lib / "scans" / "cut-0003.tif", np.zeros((64, 64, 3), np.uint16), "uint16", compression="none")
    return _scan(_cut(p)), ("cut-0003.tif", "truncated")


def header_only_tiff(path, w: int, h: int):
    """An uncompressed RGB TIFF, one row per strip, whose strips all lie past the end of the file."""
    import struct

    offsets_at, counts_at = 140, 140 + 4 * h
    data_at = counts_at + 4 * h
    tags = [(256, 4, 1, w), (257, 4, 1, h), (258, 3, 3, 134), (259, 3, 1, 1), (262, 3, 1, 2),
            (273, 4, h, offsets_at), (277, 3, 1, 3), (278, 4, 1, 1), (279, 4, h, counts_at), (284, 3, 1, 1)]
    ifd = struct.pack("<H", len(tags)) + b"".join(struct.pack("<HHII", *t) for t in tags) + struct.pack("<I", 0)
    body = (b"II*\x00" + struct.pack("<I", 8) + ifd + struct.pack("<3H", 8, 8, 8)
            + struct.pack(f"<{h}I", *(data_at + 3 * w * i for i in range(h))) + struct.pack(f"<{h}I", *[3 * w] * h))
    path.write_bytes(body)
    return path


def scan_header_only_tiff(lib, rows):  # libtiff says "read error" once per strip: 4000 lines
    return _scan(header_only_tiff(lib / "scans" / "hdr-0001.tif", 4000, 4000)), ("hdr-0001.tif", "more like it")


def huge_png(path, side: int, pad: int = 2_600_000):
    """A PNG whose header claims side² 16-bit RGB pixels, `pad` bytes on disk (OIIO itself refuses
    a claim too far beyond the file's size), with one row of pixel data."""
    import struct
    import zlib

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", side, side, 16, 2, 0, 0, 0))
                     + chunk(b"umPd", bytes(pad)) + chunk(b"IDAT", zlib.compress(bytes(1 + 6 * side)))
                     + chunk(b"IEND", b""))
    return path


def scan_huge_dimensions_png(lib, rows):  # 2.6 MB on disk, 30000² pixels: 10.8 GB decoded
    return _scan(huge_png(lib / "scans" / "bomb-0001.png", 30000)), ("bomb-0001.png", "decoded", "UMAT_AL_MAX_BYTES")


def scan_text_file(lib, rows):
    p = lib / "scans" / "notes-0001.txt"
    p.write_text("not an image\n" * 10)
    return _scan(p), ("notes-0001.txt", "not a readable image")


def scan_bmp_named_png(lib, rows):
    bmp = oiio_write(lib / "real.bmp", np.zeros((16, 16, 3), np.uint8), "uint8")
    p = lib / "scans" / "fake-0001.png"
    p.write_bytes(bmp.read_bytes())
    return _scan(p), ("fake-0001.png", "bmp images are not supported")


def scan_two_channels(lib, rows):
    p = oiio_write(lib / "scans" / "ya-0001.tif", np.zeros((16, 16, 2), np.uint16), "uint16")
    return _scan(p), ("ya-0001.tif", "2 channels")


def scan_float_above_one(lib, rows):
    p = oiio_write(lib / "scans" / "hdr-0002.exr", 3 * rgb().transpose(1, 2, 0).copy(), "float")
    return _scan(p), ("hdr-0002.exr", "expected [0, 1]")


def scan_inf_exr(lib, rows):
    a = rgb().transpose(1, 2, 0).copy()
    a[0, 0, 0] = np.inf
    return _scan(oiio_write(lib / "scans" / "inf-0001.exr", a, "float")), ("inf-0001.exr", "NaN/Inf")


def scan_gamma22_png(lib, rows):
    p = oiio_write(lib / "scans" / "g22-0001.png", np.zeros((16, 16, 3), np.uint8), "uint8",
              **{"oiio:ColorSpace": "Gamma2.2"})
    return _scan(p), ("g22-0001.png", "colour space")


def scan_is_a_map_stack(lib, rows):
    p = lib / "scans" / "maps-0001.exr"
    shutil.copy(lib / rows[8]["maps"], p)
    return _scan(p), ("maps-0001.exr", "looks like a map stack")


def scan_empty_folder(lib, rows):
    (lib / "nothing").mkdir()
    return _scan(lib / "nothing"), "no scan files found"


# -- more measurements --------------------------------------------------------------------------

def _bad_exr(lib, rows, i, name, damage):
    arr = mapio.read_maps(lib / rows[i]["maps"]).to_array()
    damage(arr)
    p = lib / name / f"{rows[i]['code']}.exr"
    p.parent.mkdir()
    _raw_exr(p, arr)
    return ["measurements", str(p)], (f"{name}/{rows[i]['code']}.exr",)


def measurement_nan(lib, rows):
    args, named = _bad_exr(lib, rows, 0, "nan", lambda a: a.__setitem__((4, 2, 2), np.nan))
    return args, (*named, "NaN/Inf")


def measurement_inf(lib, rows):
    args, named = _bad_exr(lib, rows, 1, "inf", lambda a: a.__setitem__((3, 0, 0), np.inf))
    return args, (*named, "NaN/Inf")


def measurement_normals_inward(lib, rows):
    def inward(a):
        a[0:2, :8] = 0.0
        a[2, :8] = -1.0

    args, named = _bad_exr(lib, rows, 2, "inward", inward)
    return args, (*named, "point into the surface")


def measurement_specular_negative(lib, rows):
    args, named = _bad_exr(lib, rows, 3, "negspec", lambda a: a.__setitem__((4, 5, 5), -0.2))
    return args, (*named, "specular")


def _per_map(lib, rows, i, folder):
    (lib / folder).mkdir()
    return mapio.write_maps(lib / folder / f"{rows[i]['code']}.png", mapio.read_maps(lib / rows[i]["maps"]))


def measurement_colour_roughness(lib, rows):
    written = _per_map(lib, rows, 4, "colour")
    io.write_scan(written[1], rgb())
    return ["measurements", str(written[0])], (written[1].name, "channels that differ")


def measurement_normals_not_encoded(lib, rows):
    written = _per_map(lib, rows, 5, "raw_n")
    flat = np.zeros((64, 64, 3), np.uint16)
    flat[..., 2] = 65535  # n = (0,0,1) written raw instead of (n+1)/2
    oiio_write(written[0], flat, "uint16")
    return ["measurements", str(written[0])], (written[0].name, "(n+1)/2")


def measurement_maps_differ_in_size(lib, rows):
    written = _per_map(lib, rows, 6, "sizes")
    oiio_write(written[2], np.full((32, 32, 1), 30000, np.uint16), "uint16")
    return ["measurements", str(written[0])], (written[2].name, "is 32x32 but")


def measurement_truncated_exr(lib, rows):
    p = lib / "cut" / f"{rows[0]['code']}.exr"
    p.parent.mkdir()
    shutil.copy(lib / rows[0]["maps"], p)
    return ["measurements", str(_cut(p))], (f"cut/{rows[0]['code']}.exr",)


def measurement_jpeg(lib, rows):
    p = io.write_scan(lib / "maps" / f"{rows[0]['code']}.jpg", rgb(), bits=8)
    return ["measurements", str(p)], (p.name, "not '.jpg'")


def measurement_duplicate_code(lib, rows):
    other = lib / "other" / f"{rows[0]['code']}.exr"
    other.parent.mkdir()
    shutil.copy(lib / rows[1]["maps"], other)
    return ["measurements", str(lib / rows[0]["maps"]), str(other)], (rows[0]["code"], "also given for")


# -- more manifests -----------------------------------------------------------------------------

def manifest_header_only(lib, rows):
    return ["scans", "--manifest", str(write_manifest(lib / "header.csv", []))], ("header.csv", "no rows")


def manifest_missing(lib, rows):
    return ["scans", "--manifest", str(lib / "nowhere.csv")], ("nowhere.csv", "cannot read the manifest")


def manifest_is_a_folder(lib, rows):
    return ["scans", "--manifest", str(lib / "scans")], ("scans", "cannot read the manifest")


def manifest_scan_not_there(lib, rows):
    bad = [dict(rows[8]), dict(rows[9], scan="scans/gone.tif")]
    return ["scans", "--manifest", str(write_manifest(lib / "gone.csv", bad))], ("gone.csv:3", "no such file")


def manifest_scan_is_a_folder(lib, rows):
    bad = [dict(rows[8], scan="scans")]
    return ["scans", "--manifest", str(write_manifest(lib / "dir.csv", bad))], ("dir.csv:2", "is a directory")


def manifest_unknown_family(lib, rows):
    bad = [dict(rows[8]), dict(rows[9], family="denim")]
    return ["scans", "--manifest", str(write_manifest(lib / "denim.csv", bad))], ("denim.csv:3", "unknown family")


def manifest_short_row(lib, rows):
    p = lib / "short.csv"
    p.write_text(f"code,family,scan,maps\n{rows[8]['code']},{rows[8]['family']}\n")
    return ["scans", "--manifest", str(p)], ("short.csv:2", "empty 'code' or 'scan'")


def measurement_manifest_missing_column(lib, rows):
    p = write_manifest(lib / "nomaps.csv", rows[:3], fields=("code", "family", "scan"))
    return ["measurements", "--manifest", str(p)], ("nomaps.csv", "'maps'")


CASES = [scan_garbage, scan_truncated, scan_missing, scan_empty, scan_grayscale, scan_nan_exr, scan_unknown_family,
         scan_good_and_bad_mixed, manifest_missing_column, manifest_empty_code, manifest_path_escapes,
         manifest_not_text, symlink_escapes_folder, duplicate_code_in_batch, existing_code_other_content,
         existing_code_other_family, measurement_unknown_code, measurement_size_mismatch, measurement_not_unit,
         measurement_out_of_range, measurement_missing_channel, measurement_missing_sibling,
         manifest_code_traversal, manifest_code_tab, manifest_code_newline, manifest_code_control,
         manifest_code_too_long, manifest_code_option_like, manifest_code_dot_dot, manifest_code_markup,
         manifest_family_traversal, scan_file_name_with_space, scan_family_option_bad,
         measurement_manifest_code_traversal, measurement_file_code_too_long,
         scan_truncated_png, scan_truncated_exr, scan_truncated_tiff_strips, scan_header_only_tiff,
         scan_huge_dimensions_png, scan_text_file, scan_bmp_named_png, scan_two_channels, scan_float_above_one,
         scan_inf_exr, scan_gamma22_png, scan_is_a_map_stack, scan_empty_folder,
         measurement_nan, measurement_inf, measurement_normals_inward, measurement_specular_negative,
         measurement_colour_roughness, measurement_normals_not_encoded, measurement_maps_differ_in_size,
         measurement_truncated_exr, measurement_jpeg, measurement_duplicate_code,
         manifest_header_only, manifest_missing, manifest_is_a_folder, manifest_scan_not_there,
         manifest_scan_is_a_folder, manifest_unknown_family, manifest_short_row,
         measurement_manifest_missing_column]

#: Cases refused as a whole (exit 2: a manifest that cannot be read, nothing to import); every other
#: case is a batch with rejected files or rows (exit 4, ImportRejected).
EXIT_2 = {manifest_missing_column, manifest_not_text, scan_empty_folder, manifest_header_only, manifest_missing,
          manifest_is_a_folder, measurement_manifest_missing_column}

#: The most bytes a corpus case may decode (a decompression bomb must be refused from its header).
DECODE_BUDGET = 256 << 20


@pytest.fixture(autouse=True)
def no_bomb_is_decoded(monkeypatch):
    """Fail a test, instead of filling the machine's memory, where an image over DECODE_BUDGET
    gets as far as decoding."""
    real = io.pixels

    def pixels(inp, path, kind="float"):
        spec = inp.spec()
        assert spec.width * spec.height * spec.nchannels * 4 <= DECODE_BUDGET, f"{path}: decoded a bomb"
        return real(inp, path, kind)

    monkeypatch.setattr(io, "pixels", pixels)
    monkeypatch.setattr(mapio, "pixels", pixels)


@pytest.mark.parametrize("case", CASES, ids=[c.__name__ for c in CASES])
def test_bad_input_changes_nothing(lab, case):
    db, lib, rows = lab
    before = snapshot(db)
    args, must_name = case(lib, rows)
    r = runner.invoke(app, ["import", *args, "--db", str(db)])
    assert r.exit_code == (2 if case in EXIT_2 else 4), r.output
    assert r.exception is None or isinstance(r.exception, SystemExit), repr(r.exception)  # no crash
    for text in [must_name] if isinstance(must_name, str) else must_name:
        assert text in r.output, (text, r.output)
    assert "Traceback" not in r.output
    assert max(map(len, r.output.splitlines())) < 600, "a message line of %d characters" % len(r.output)
    assert snapshot(db) == before


def test_disk_full_during_import(lab, monkeypatch):
    """ENOSPC at the third of seven new scans: one line naming the file, exit 74, nothing changed."""
    db, lib, rows = lab
    before = snapshot(db)
    real_fsync, calls = os.fsync, []

    def fsync(fd):
        calls.append(fd)
        if len(calls) == 3:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real_fsync(fd)

    monkeypatch.setattr(os, "fsync", fsync)
    r = runner.invoke(app, ["import", "scans", "--manifest", str(lib / "manifest.csv"), "--db", str(db)])
    monkeypatch.undo()
    assert r.exit_code == 74, r.output
    assert r.exception is None or isinstance(r.exception, SystemExit), repr(r.exception)
    (line,) = r.output.strip().splitlines()
    assert line.startswith("error: ") and "no space left on device" in line
    assert f"storing {lib / rows[9]['scan']}" in line and str(store_of(db) / ".tmp") in line
    assert "nothing was imported" in line
    assert snapshot(db) == before


def test_manifest_with_bom_and_crlf_is_read(lab):
    """What a spreadsheet saves ("CSV UTF-8" in Excel): a byte-order mark and CRLF line ends."""
    db, lib, rows = lab
    p = lib / "excel.csv"
    lines = ["code,family,scan,maps", *(",".join(r[k] for k in ("code", "family", "scan", "maps")) for r in rows[7:9])]
    p.write_bytes(b"\xef\xbb\xbf" + "\r\n".join(lines).encode() + b"\r\n")
    r = runner.invoke(app, ["import", "scans", "--manifest", str(p), "--db", str(db)])
    assert r.exit_code == 0 and "2 added" in r.output, r.output


def test_image_over_pixel_limit(lab, monkeypatch):
    db, lib, rows = lab
    before = snapshot(db)
    monkeypatch.setenv("UMAT_AL_MAX_PIXELS", "1000")
    r = runner.invoke(app, ["import", "scans", str(lib / rows[8]["scan"]), "--family", rows[8]["family"],
                            "--db", str(db)])
    assert r.exit_code != 0 and rows[8]["code"] in r.output and "pixel" in r.output.lower(), r.output
    assert snapshot(db) == before


def test_database_at_unknown_revision(lab, library):
    db, lib, rows = lab
    with open_catalog(str(db)) as cat, cat.engine.begin() as conn:
        conn.execute(text("UPDATE alembic_version SET version_num = 'ffffdeadbeef'"))
    r = runner.invoke(app, ["import", "scans", "--manifest", str(library), "--db", str(db)])
    assert r.exit_code != 0 and "ffffdeadbeef" in r.output, r.output
    r = runner.invoke(app, ["status", "--db", str(db)])
    assert r.exit_code != 0 and "ffffdeadbeef" in r.output


def test_uninitialised_database_is_not_created_by_import(tmp_path, library):
    db = tmp_path / "none.db"
    r = runner.invoke(app, ["import", "scans", "--manifest", str(library), "--db", str(db)])
    assert r.exit_code != 0 and "umat-al init" in r.output, r.output
