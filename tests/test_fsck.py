"""fsck: every file the catalog points to (store files, the rounds' model weights in the runs folder)
exists with the right bytes; orphans and temp files listed; nothing changed unless --repair."""

from __future__ import annotations

import hashlib
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
from sqlalchemy import inspect, text

from catalog.fsck import fsck
from catalog.models import (Campaign, Checkpoint, Material, Measurement, Round, Scan, Score,
                            get_family)
from catalog.store import Store
from pipelines.workspace import model_weights
from test_rounds import TEST_FAMILIES, cli, make_lab, manifest_rows


def _populate(catalog, runs: Path) -> dict[str, str]:
    """A material with a scan, a single-EXR measurement, a score map, a round's model whose weights
    live in `runs` (as `round run` leaves them), and a checkpoint row without a hash."""
    weights_file = runs / "lab" / "round-0" / "model" / "checkpoints" / "best-000010" / "generator.safetensors"
    weights_file.parent.mkdir(parents=True)
    weights_file.write_bytes(b"weights")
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
        weights = Checkpoint(campaign=camp, round=rnd, path=str(weights_file.parents[2]), preset="tiny",
                             sha256=hashlib.sha256(b"weights").hexdigest(), config={"checkpoint": "best-000010"})
        unhashed = Checkpoint(campaign=camp, path="runs/x", preset="tiny")
        s.add_all([m, scan, meas, camp, rnd, score, weights, unhashed])
        s.flush()
        rnd.checkpoint_id = weights.id
    return {"scan": scan.sha256, "exr": exr, "map": score.map_sha256, "weights": weights.sha256,
            "weights_file": str(weights_file)}


def _snapshot(catalog):
    root = catalog.store.root
    files = sorted((str(p.relative_to(root)), p.read_bytes(), p.stat().st_mode)
                   for p in root.rglob("*") if p.is_file())
    with catalog.engine.connect() as conn:
        rows = {t: conn.execute(text(f'SELECT * FROM "{t}"')).all() for t in inspect(conn).get_table_names()}
    return files, rows


def _check(catalog, **kw):
    return fsck(catalog, outside=model_weights(catalog), **kw)


def test_clean_catalog_passes(catalog, tmp_path):
    _populate(catalog, tmp_path / "runs")
    report = _check(catalog)
    assert report.ok and report.checked == 4  # scan, exr, σ map in the store; the weights in the runs folder
    assert report.missing == report.corrupt == report.orphans == [] and report.temp_files == []


def test_missing_corrupt_and_orphan_files_are_reported(catalog, tmp_path):
    shas = _populate(catalog, tmp_path / "runs")
    catalog.store.path(shas["scan"]).unlink()
    corrupted = catalog.store.path(shas["exr"])
    os.chmod(corrupted, 0o644)
    corrupted.write_bytes(b"bit rot")
    orphan = catalog.store.put_bytes(b"nobody points here")
    report = _check(catalog)
    assert not report.ok and report.checked == 4
    assert report.missing == [(shas["scan"], "scans.sha256 id=1")]
    assert sorted(report.corrupt) == sorted(
        (shas["exr"], f"measurements.{c}_sha256 id=1") for c in ("normals", "roughness", "specular"))
    assert report.orphans == [orphan]


def test_score_maps_and_model_weights_are_checked_where_they_live(catalog, tmp_path):
    shas = _populate(catalog, tmp_path / "runs")
    catalog.store.path(shas["map"]).unlink()
    Path(shas["weights_file"]).unlink()
    report = _check(catalog)
    assert sorted(report.missing) == sorted([(shas["map"], "scores.map_sha256 id=1"),
                                             (shas["weights"], f"checkpoints.sha256 id=1 ({shas['weights_file']})")])


def test_changed_model_weights_are_corrupt(catalog, tmp_path):
    shas = _populate(catalog, tmp_path / "runs")
    Path(shas["weights_file"]).write_bytes(b"other weights")
    assert _check(catalog).corrupt == [(shas["weights"], f"checkpoints.sha256 id=1 ({shas['weights_file']})")]


def test_fsck_changes_nothing(catalog, tmp_path):
    shas = _populate(catalog, tmp_path / "runs")
    catalog.store.path(shas["scan"]).unlink()
    os.chmod(catalog.store.path(shas["map"]), 0o644)
    catalog.store.path(shas["map"]).write_bytes(b"bit rot")
    catalog.store.put_bytes(b"orphan")
    leftover = catalog.store.stage_bytes(b"interrupted write")
    before = _snapshot(catalog)
    report = _check(catalog)
    assert report.temp_files == [leftover.temp]
    assert report.stale_temp_files == []  # its writer (this process) is alive
    assert _snapshot(catalog) == before


# --- temp files of a killed write ----------------------------------------------------------------

KILLED_WRITER = textwrap.dedent("""
    import os, sys
    from catalog.store import Store
    store = Store(sys.argv[1])
    for i in range(5):
        store.stage_bytes(b"staged %d" % i)
    print("staged", flush=True)
    os.kill(os.getpid(), 9)
""")


def _killed_write(root: Path) -> None:
    """Five files staged in the store at `root` by a process then killed (SIGKILL) before publishing."""
    p = subprocess.run([sys.executable, "-c", KILLED_WRITER, str(root)], capture_output=True, text=True,
                       cwd=Path(__file__).parent.parent)
    assert p.returncode == -signal.SIGKILL and "staged" in p.stdout, p.stderr


def test_a_killed_writes_temp_files_are_reported_and_repaired(catalog, tmp_path):
    _populate(catalog, tmp_path / "runs")
    _killed_write(catalog.store.root)
    report = _check(catalog)
    assert len(report.temp_files) == 5 and report.stale_temp_files == report.temp_files
    assert report.ok and report.removed == []  # harmless, and left in place without --repair
    repaired = _check(catalog, repair=True)
    assert repaired.removed == report.temp_files
    assert catalog.store.temp_files() == [] and list((catalog.store.root / ".tmp").iterdir()) == []


def test_the_next_write_sweeps_a_killed_writes_temp_files_but_not_a_live_ones(tmp_path):
    root = tmp_path / "store"
    live = Store(root)
    in_flight = live.stage_bytes(b"a concurrent import, not committed yet")
    _killed_write(root)
    assert len(Store(root).temp_files()) == 6
    Store(root).put_bytes(b"the next import")  # its first write sweeps
    assert Store(root).temp_files() == [in_flight.temp]
    assert live.publish(in_flight) is True  # the live import still commits
    assert Store(root).temp_files() == [] and list((root / ".tmp").iterdir()) == []


def test_temp_files_no_writer_claims_are_left_until_old(tmp_path, monkeypatch):
    import catalog.store as store_module

    root = tmp_path / "store"
    (root / ".tmp").mkdir(parents=True)
    legacy = root / ".tmp" / "put-0123456789abcdef"  # an older version's name: no writer token
    legacy.write_bytes(b"old")
    assert Store(root).sweep() == []
    monkeypatch.setattr(store_module, "UNOWNED_AFTER_S", 0)
    os.utime(legacy, (0, 0))
    assert Store(root).sweep() == [legacy] and not legacy.exists()


# --- the CLI on a catalog that has trained a round -----------------------------------------------

@pytest.mark.slow
def test_fsck_passes_after_a_real_round_and_reports_a_deleted_checkpoint(tmp_path, library):
    rows = manifest_rows(library)
    test = {next(c for c in sorted(rows) if rows[c]["family"] == f) for f in TEST_FAMILIES}
    cat = make_lab(tmp_path, library, budgets=(100,), steps=2, measured_pool=tuple(sorted(set(rows) - test)))
    r = cli(cat, "round", "run")
    assert r.exit_code == 0 and "finished" in r.output, r.output
    ok = cli(cat, "fsck")
    assert ok.exit_code == 0, ok.output
    assert "0 missing, 0 corrupt" in ok.output
    (weights,) = model_weights(cat)
    assert weights.path.is_file() and weights.path.parent.parent.parent.name == "model"
    weights.path.unlink()
    bad = cli(cat, "fsck")
    assert bad.exit_code == 1 and "1 missing" in bad.output and str(weights.path) in bad.output.replace("\n", "")
