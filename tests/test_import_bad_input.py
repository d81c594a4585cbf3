"""Bad input to `umat-al import`: a clear message naming the file or row, a non-zero exit, and the
catalog and the store exactly as they were."""

from __future__ import annotations

import csv
import shutil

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

runner = CliRunner()


@pytest.fixture(scope="module")
def library(tmp_path_factory):
    from umat_al.synth import write_library

    return write_library(tmp_path_factory.mktemp("lib"), n=14, size=64, seed=5)


@pytest.fixture
def lab(tmp_path, library):
    """A catalog holding the library's scans (no measurements), and a copy of the library to damage."""
    lib = tmp_path / "lib"
    shutil.copytree(library.parent, lib)
    db = tmp_path / "lab.db"
    assert runner.invoke(app, ["init", "--db", str(db)]).exit_code == 0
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


def snapshot(db):
    with open_catalog(str(db)).session() as s:
        rows = {m.__name__: s.scalar(select(func.count()).select_from(m)) for m in (Material, Scan, Measurement, Event)}
        splits = sorted(s.execute(select(Material.code, Material.split)).all())
    store = sorted((p.relative_to(db.parent), p.read_bytes()) for p in (db.parent / "lab.store").rglob("*")
                   if p.is_file())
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


CASES = [scan_garbage, scan_truncated, scan_missing, scan_empty, scan_grayscale, scan_nan_exr, scan_unknown_family,
         scan_good_and_bad_mixed, manifest_missing_column, manifest_empty_code, manifest_path_escapes,
         manifest_not_text, symlink_escapes_folder, duplicate_code_in_batch, existing_code_other_content,
         existing_code_other_family, measurement_unknown_code, measurement_size_mismatch, measurement_not_unit,
         measurement_out_of_range, measurement_missing_channel, measurement_missing_sibling,
         manifest_code_traversal, manifest_code_tab, manifest_code_newline, manifest_code_control,
         manifest_code_too_long, manifest_code_option_like, manifest_code_dot_dot, manifest_code_markup,
         manifest_family_traversal, scan_file_name_with_space, scan_family_option_bad,
         measurement_manifest_code_traversal, measurement_file_code_too_long]


@pytest.mark.parametrize("case", CASES, ids=[c.__name__ for c in CASES])
def test_bad_input_changes_nothing(lab, case):
    db, lib, rows = lab
    before = snapshot(db)
    args, must_name = case(lib, rows)
    r = runner.invoke(app, ["import", *args, "--db", str(db)])
    assert r.exit_code != 0, r.output
    assert r.exception is None or isinstance(r.exception, SystemExit), repr(r.exception)  # no crash
    for text in [must_name] if isinstance(must_name, str) else must_name:
        assert text in r.output, (text, r.output)
    assert "Traceback" not in r.output
    assert snapshot(db) == before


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
    with open_catalog(str(db)).engine.begin() as conn:
        conn.execute(text("UPDATE alembic_version SET version_num = 'ffffdeadbeef'"))
    r = runner.invoke(app, ["import", "scans", "--manifest", str(library), "--db", str(db)])
    assert r.exit_code != 0 and "ffffdeadbeef" in r.output, r.output
    r = runner.invoke(app, ["status", "--db", str(db)])
    assert r.exit_code != 0 and "ffffdeadbeef" in r.output


def test_uninitialised_database_is_not_created_by_import(tmp_path, library):
    db = tmp_path / "none.db"
    r = runner.invoke(app, ["import", "scans", "--manifest", str(library), "--db", str(db)])
    assert r.exit_code != 0 and "umat-al init" in r.output, r.output
