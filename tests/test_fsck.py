"""fsck: referenced files exist with the right bytes; orphans listed; nothing changed."""

from __future__ import annotations

import os

from sqlalchemy import text

from catalog.fsck import fsck
from catalog.models import (Base, Campaign, Checkpoint, Material, Measurement, Round, Scan, Score,
                            get_family)


def _populate(catalog) -> dict[str, str]:
    """A material with a scan, a single-EXR measurement, a score map and two checkpoints."""
    with catalog.transaction("test") as tx:
        s = tx.session
        m = Material(code="M1", family=get_family(s, "jersey"))
        scan = Scan(material=m, sha256=tx.put_bytes(b"scan"), filename="m1.tif", width=64,
                    height=64, channels=3, bit_depth=16, color_space="linear")
        exr = tx.put_bytes(b"maps.exr")
        meas = Measurement(material=m, normals_sha256=exr, roughness_sha256=exr, specular_sha256=exr,
                           filename="m1.exr", width=64, height=64)
        camp = Campaign(name="lab", strategy="sigma_brdf", budgets=[10], preset="tiny", steps=1)
        rnd = Round(campaign=camp, index=0, budget=10, strategy="sigma_brdf")
        score = Score(round=rnd, scan=scan, sigma_brdf=-3.0, sigma_normals=0.1, sigma_rough=0.1,
                      sigma_spec=0.1, map_sha256=tx.put_bytes(b"sigma map"))
        weights = Checkpoint(campaign=camp, round=rnd, path="runs/0", preset="tiny",
                             sha256=tx.put_bytes(b"weights"))
        unhashed = Checkpoint(campaign=camp, path="runs/x", preset="tiny")
        s.add_all([m, scan, meas, camp, rnd, score, weights, unhashed])
    return {"scan": scan.sha256, "exr": exr, "map": score.map_sha256, "weights": weights.sha256}


def _snapshot(catalog):
    root = catalog.store.root
    files = sorted((str(p.relative_to(root)), p.read_bytes(), p.stat().st_mode)
                   for p in root.rglob("*") if p.is_file())
    with catalog.engine.connect() as conn:
        rows = {t: conn.execute(text(f'SELECT * FROM "{t}" ORDER BY id')).all()
                for t in Base.metadata.tables}
    return files, rows


def test_clean_catalog_passes(catalog):
    shas = _populate(catalog)
    report = fsck(catalog)
    assert report.ok and report.checked == len(set(shas.values())) == 4
    assert report.missing == report.corrupt == report.orphans == [] and report.temp_files == []


def test_missing_corrupt_and_orphan_files_are_reported(catalog):
    shas = _populate(catalog)
    catalog.store.path(shas["scan"]).unlink()
    corrupted = catalog.store.path(shas["exr"])
    os.chmod(corrupted, 0o644)
    corrupted.write_bytes(b"bit rot")
    orphan = catalog.store.put_bytes(b"nobody points here")
    report = fsck(catalog)
    assert not report.ok and report.checked == 4
    assert report.missing == [(shas["scan"], "scans.sha256 id=1")]
    assert sorted(report.corrupt) == sorted(
        (shas["exr"], f"measurements.{c}_sha256 id=1") for c in ("normals", "roughness", "specular"))
    assert report.orphans == [orphan]


def test_score_and_checkpoint_hashes_are_checked(catalog):
    shas = _populate(catalog)
    for key in ("map", "weights"):
        catalog.store.path(shas[key]).unlink()
    report = fsck(catalog)
    assert sorted(report.missing) == sorted([(shas["map"], "scores.map_sha256 id=1"),
                                             (shas["weights"], "checkpoints.sha256 id=1")])


def test_fsck_changes_nothing(catalog):
    shas = _populate(catalog)
    catalog.store.path(shas["scan"]).unlink()
    os.chmod(catalog.store.path(shas["map"]), 0o644)
    catalog.store.path(shas["map"]).write_bytes(b"bit rot")
    catalog.store.put_bytes(b"orphan")
    leftover = catalog.store.stage_bytes(b"interrupted write")
    before = _snapshot(catalog)
    report = fsck(catalog)
    assert report.temp_files == [leftover.temp]
    assert _snapshot(catalog) == before
