"""Importing a synthetic library through the real CLI, and looking at it."""

from __future__ import annotations

import csv
import json
import threading
import time

import pytest
from sqlalchemy import func, select
from typer.testing import CliRunner

from catalog.db import open_catalog
from catalog.models import Event, Material, Measurement, Scan
from umat_al.cli import app

runner = CliRunner()
pytestmark = pytest.mark.both_backends


@pytest.fixture(scope="module")
def library(synth_library):
    """This module's library: its manifest's path."""
    return synth_library(28, 64, 3) / "manifest.csv"


def cli(*args, db):
    return runner.invoke(app, [*args, "--db", str(db)], catch_exceptions=False)


def counts(db):
    with open_catalog(str(db)) as cat, cat.session() as s:
        return {m.__name__: s.scalar(select(func.count()).select_from(m)) for m in (Material, Scan, Measurement, Event)}


@pytest.fixture
def db(db_url, tmp_path):
    """An initialised catalog's URL; its store is tmp_path/lab.store, recorded by init."""
    r = cli("init", "--store", str(tmp_path / "lab.store"), "--runs", str(tmp_path / "lab.runs"), db=db_url)
    assert r.exit_code == 0, r.output
    return db_url


@pytest.fixture
def store(db, tmp_path):
    return tmp_path / "lab.store"


def test_import_scans_from_manifest_then_status(db, library):
    r = cli("import", "scans", "--manifest", str(library), db=db)
    assert r.exit_code == 0, r.output
    assert "28 added, 0 already present, 0 rejected" in r.output
    c = counts(db)
    assert (c["Material"], c["Scan"], c["Measurement"]) == (28, 28, 0) and c["Event"] >= 28
    r = cli("status", "--json", db=db)
    rows = json.loads(r.output)
    assert len(rows) == 14 and all(row["materials"] == 2 and row["labeled"] == 0 for row in rows)


def test_reimport_is_a_no_op(db, store, library):
    assert cli("import", "scans", "--manifest", str(library), db=db).exit_code == 0
    before = counts(db)
    files = sorted(p.name for p in store.rglob("*") if p.is_file())
    r = cli("import", "scans", "--manifest", str(library), db=db)
    assert r.exit_code == 0 and "0 added, 28 already present" in r.output
    assert counts(db) == before
    assert sorted(p.name for p in store.rglob("*") if p.is_file()) == files


def test_import_measurements_marks_labeled(db, library):
    assert cli("import", "scans", "--manifest", str(library), db=db).exit_code == 0
    r = cli("import", "measurements", "--manifest", str(library), "--instrument", "goniometer-1", db=db)
    assert r.exit_code == 0, r.output
    assert "28 added" in r.output
    r = cli("materials", "--unlabeled", "--json", db=db)
    assert json.loads(r.output) == []
    r = cli("materials", "--family", "satin", "--json", db=db)
    rows = json.loads(r.output)
    assert [row["family"] for row in rows] == ["satin", "satin"] and all(row["labeled"] for row in rows)
    assert cli("import", "measurements", "--manifest", str(library), db=db).output.count("28 already present") == 1


def test_a_concurrent_import_of_the_same_measurement_is_not_an_error(db, library, monkeypatch):
    """Another process imports the same stack between this import's check and its commit (two
    strategies of an experiment measuring one material): this one retries and finds it there."""
    from pipelines import importing

    assert cli("import", "scans", "--manifest", str(library), db=db).exit_code == 0
    manifest = library.parent / "manifest.csv" if library.is_file() else library / "manifest.csv"
    rows = list(csv.DictReader(open(manifest, newline="")))
    maps = manifest.parent / rows[0]["maps"]
    real = importing._map_hashes
    calls = []

    def meanwhile(files):  # the other process commits while this one hashes
        if not calls:
            calls.append(1)
            with open_catalog(str(db)) as other:
                importing.import_measurements(other, [maps], instrument="other")
        return real(files)

    monkeypatch.setattr(importing, "_map_hashes", meanwhile)
    with open_catalog(str(db)) as cat:
        summary = importing.import_measurements(cat, [maps], instrument="mine")
    assert summary.present == [rows[0]["code"]] and summary.added == []
    assert counts(db)["Measurement"] == 1


def test_import_scans_by_family_from_folder(db, library, tmp_path):
    folder = tmp_path / "satins"
    folder.mkdir()
    rows = list(csv.DictReader(open(library)))
    for row in rows[:3]:
        (folder / f"{row['code']}.tif").write_bytes((library.parent / row["scan"]).read_bytes())
    r = cli("import", "scans", str(folder), "--family", "satin", db=db)
    assert r.exit_code == 0, r.output
    r = cli("materials", "--family", "satin", "--json", db=db)
    assert sorted(row["code"] for row in json.loads(r.output)) == sorted(row["code"] for row in rows[:3])


def test_per_map_png_measurements(db, library, tmp_path):
    from umat_al import mapio

    assert cli("import", "scans", "--manifest", str(library), db=db).exit_code == 0
    row = next(csv.DictReader(open(library)))
    stack = mapio.read_maps(library.parent / row["maps"])
    written = mapio.write_maps(tmp_path / f"{row['code']}.png", stack)
    assert len(written) == 3
    r = cli("import", "measurements", *map(str, written), db=db)
    assert r.exit_code == 0 and "1 added" in r.output, r.output
    with open_catalog(str(db)).session() as s:
        m = s.scalars(select(Measurement)).one()
        assert len({m.normals_sha256, m.roughness_sha256, m.specular_sha256}) == 3


def test_split_is_stable_across_imports(db, library):
    rows = list(csv.DictReader(open(library)))
    half = library.parent / "half.csv"
    with open(half, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=rows[0].keys())
        w.writeheader()
        w.writerows(rows[:14])
    assert cli("import", "scans", "--manifest", str(half), db=db).exit_code == 0
    first = {r["code"]: r["split"] for r in json.loads(cli("materials", "--json", db=db).output)}
    assert cli("import", "scans", "--manifest", str(library), db=db).exit_code == 0
    after = {r["code"]: r["split"] for r in json.loads(cli("materials", "--json", db=db).output)}
    assert all(after[c] == s for c, s in first.items())


def test_fsck_clean_then_detects_damage(db, store, library):
    assert cli("import", "scans", "--manifest", str(library), db=db).exit_code == 0
    r = cli("fsck", db=db)
    assert r.exit_code == 0 and "0 missing, 0 corrupt" in r.output
    victim = next(p for p in store.rglob("*") if p.is_file() and ".tmp" not in p.parts)
    victim.write_bytes(b"damaged")
    r = cli("fsck", db=db)
    assert r.exit_code == 1 and "1 corrupt" in r.output
    assert victim.read_bytes() == b"damaged"  # fsck changes nothing


def test_two_imports_of_one_folder_at_once_add_each_scan_once(db, library, tmp_path, monkeypatch):
    """B starts while A is inside its transaction (its rows flushed, not committed): B waits for
    A (SQLite: A's write lock; PostgreSQL: A's uncommitted codes), then finds every scan already
    present.  Before, B died on an IntegrityError."""
    from pipelines import importing

    folder = tmp_path / "satins"
    folder.mkdir()
    rows = list(csv.DictReader(open(library)))[:4]
    for row in rows:
        (folder / f"{row['code']}.tif").write_bytes((library.parent / row["scan"]).read_bytes())
    a_inside, b_at_its_transaction = threading.Event(), threading.Event()
    real_splits, real_stage = importing.assign_splits, importing._stage

    def splits(session, materials):  # A, between its flush and its commit
        if threading.current_thread().name == "A":
            a_inside.set()
            assert b_at_its_transaction.wait(120)
            time.sleep(0.5)  # B now waits on A
        return real_splits(session, materials)

    def stage(tx, files, kind):
        if threading.current_thread().name == "B":
            b_at_its_transaction.set()
        return real_stage(tx, files, kind)

    monkeypatch.setattr(importing, "assign_splits", splits)
    monkeypatch.setattr(importing, "_stage", stage)
    results: dict[str, object] = {}

    def run():
        try:
            with open_catalog(db) as cat:
                results[threading.current_thread().name] = importing.import_scans(cat, [folder], family="satin")
        except BaseException as e:  # noqa: BLE001 - asserted below
            results[threading.current_thread().name] = e

    a = threading.Thread(target=run, name="A")
    a.start()
    assert a_inside.wait(120)
    b = threading.Thread(target=run, name="B")
    b.start()
    a.join(300)
    b.join(300)
    codes = sorted(row["code"] for row in rows)
    assert sorted(results["A"].added) == codes, results
    assert (results["B"].added, sorted(results["B"].present)) == ([], codes), results
    c = counts(db)
    assert (c["Material"], c["Scan"]) == (4, 4)
    r = cli("import", "scans", str(folder), "--family", "satin", db=db)
    assert r.exit_code == 0 and "scans: 0 added, 4 already present, 0 rejected" in r.output
