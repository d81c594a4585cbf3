"""The catalog handle: URLs, SQLite settings, families, sessions, transactions, the event log."""

from __future__ import annotations

import os
import subprocess
import sys
from datetime import datetime, timedelta, timezone
from pathlib import Path

import pytest
from sqlalchemy import func, select, text, update
from sqlalchemy.exc import DBAPIError, IntegrityError
from sqlalchemy.orm import Session

from catalog.db import Catalog, default_store_dir, resolve_url
from catalog.errors import BadName, CatalogConflict, UnknownFamily
from catalog.models import (FAMILIES, Base, Campaign, Checkpoint, Event, Family, Material, Round,
                            Scan, add_family, get_family)

REPO = Path(__file__).resolve().parents[1]


def _counts(catalog: Catalog) -> dict[str, int]:
    with catalog.engine.connect() as conn:
        return {t: conn.execute(text(f'SELECT count(*) FROM "{t}"')).scalar_one()
                for t in Base.metadata.tables}


def _store_listing(catalog: Catalog) -> list[tuple[str, bytes]]:
    root = catalog.store.root
    return sorted((str(p.relative_to(root)), p.read_bytes()) for p in root.rglob("*") if p.is_file())


def _material(session: Session, code: str, family: str = "jersey") -> Material:
    m = Material(code=code, family=get_family(session, family))
    session.add(m)
    session.flush()
    return m


@pytest.mark.parametrize("db, env, expected", [
    (None, None, "sqlite:///./umat-al.db"),
    (None, "/data/lab.db", "sqlite:////data/lab.db"),
    ("rel/x.db", "/data/lab.db", "sqlite:///rel/x.db"),
    ("postgresql://lab@db/umat", None, "postgresql://lab@db/umat"),
    (None, "postgresql+psycopg://u@h/d", "postgresql+psycopg://u@h/d"),
])
def test_resolve_url(monkeypatch, db, env, expected):
    if env is None:
        monkeypatch.delenv("UMAT_AL_DB", raising=False)
    else:
        monkeypatch.setenv("UMAT_AL_DB", env)
    assert resolve_url(db) == expected


@pytest.mark.parametrize("url, expected", [
    ("sqlite:////data/lab.db", Path("/data/lab.store")),
    ("sqlite:///./umat-al.db", Path("umat-al.store")),
    ("sqlite:///swatches", Path("swatches.store")),
    ("postgresql://lab@db/umat", Path("umat-al.store")),
    ("sqlite://", Path("umat-al.store")),
])
def test_default_store_dir(url, expected):
    assert default_store_dir(url) == expected


def test_store_from_environment(tmp_path, monkeypatch):
    monkeypatch.setenv("UMAT_AL_STORE", str(tmp_path / "elsewhere"))
    cat = Catalog(f"sqlite:///{tmp_path / 'x.db'}")
    assert cat.store.root == tmp_path / "elsewhere"
    cat.close()


def test_nothing_happens_at_import(tmp_path):
    code = "import catalog.db, catalog.models, catalog.store, catalog.splits, catalog.fsck"
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env, check=True)
    assert list(tmp_path.iterdir()) == []


def test_sqlite_runs_in_wal_with_foreign_keys_and_busy_timeout(catalog):
    with catalog.engine.connect() as conn:
        assert conn.execute(text("PRAGMA journal_mode")).scalar_one() == "wal"
        assert conn.execute(text("PRAGMA foreign_keys")).scalar_one() == 1
        assert conn.execute(text("PRAGMA busy_timeout")).scalar_one() >= 30_000


def test_foreign_keys_are_enforced(catalog):
    with pytest.raises(IntegrityError, match="FOREIGN KEY"):
        with catalog.session() as s:
            s.add(Material(code="orphan", family_id=9999))
    assert _counts(catalog)["materials"] == 0


@pytest.mark.parametrize("column, value", [("split", "train"), ("notes", None)])
def test_material_columns_are_constrained(catalog, column, value):
    with pytest.raises(IntegrityError):
        with catalog.session() as s:
            m = _material(s, "M1")
            setattr(m, column, value)


def test_fourteen_families_seeded_with_groups(catalog):
    with catalog.session() as s:
        seeded = {f.name: f.group for f in s.scalars(select(Family))}
    assert seeded == FAMILIES
    assert sorted(set(seeded.values())) == ["knit", "leather", "woven"]
    assert sum(g == "woven" for g in seeded.values()) == 6
    assert sum(g == "knit" for g in seeded.values()) == 7


def test_add_family_adds_once_and_refuses_a_conflict(catalog):
    with catalog.session() as s:
        boucle = add_family(s, "boucle", "woven")
        assert add_family(s, "boucle", "woven").id == boucle.id
        with pytest.raises(CatalogConflict, match="boucle.*woven.*knit"):
            add_family(s, "boucle", "knit")
        with pytest.raises(BadName, match="family 'Bad Name' contains 'B'.*lower-case"):
            add_family(s, "Bad Name", "woven")
        with pytest.raises(BadName, match="is 65 characters long, the most is 64"):
            add_family(s, "f" * 65, "woven")  # families.name is String(64)
        with pytest.raises(BadName, match="group 'woven fabric' contains a space"):
            add_family(s, "denim", "woven fabric")
    with catalog.session() as s:
        assert get_family(s, "boucle").group == "woven"
        assert s.scalar(select(func.count()).select_from(Family)) == 15


def test_unknown_family_lists_the_known_ones(catalog):
    with catalog.session() as s, pytest.raises(UnknownFamily, match=r"'tweed'.*crepe.*twill"):
        get_family(s, "tweed")


def test_timestamps_come_back_aware_utc(catalog):
    local = timezone(timedelta(hours=2))
    with catalog.session() as s:
        m = _material(s, "M1")
        s.add(Scan(material=m, sha256="0" * 64, filename="a.tif", width=64, height=64, channels=3,
                   bit_depth=16, color_space="linear",
                   captured_at=datetime(2024, 5, 1, 12, 0, tzinfo=local)))
    with catalog.session() as s:
        scan = s.scalars(select(Scan)).one()
        assert scan.captured_at == datetime(2024, 5, 1, 10, 0, tzinfo=timezone.utc)
        assert scan.captured_at.tzinfo is not None and scan.imported_at.tzinfo is not None


def test_session_commits_or_rolls_back(catalog):
    with catalog.session() as s:
        _material(s, "kept")
    with pytest.raises(RuntimeError):
        with catalog.session() as s:
            _material(s, "dropped")
            raise RuntimeError("boom")
    with catalog.session() as s:
        assert s.scalars(select(Material.code)).all() == ["kept"]


def test_rounds_and_checkpoints_refer_to_each_other(catalog):
    with catalog.session() as s:
        camp = Campaign(name="lab", strategy="sigma_brdf", budgets=[10, 20], preset="tiny", steps=5)
        rnd = Round(campaign=camp, index=0, budget=10, strategy="sigma_brdf")
        ckpt = Checkpoint(campaign=camp, round=rnd, path="runs/0", preset="tiny", step=5)
        rnd.checkpoint = ckpt
        s.add_all([camp, rnd, ckpt])
    with catalog.session() as s:
        rnd = s.scalars(select(Round)).one()
        assert rnd.checkpoint.round_id == rnd.id and rnd.state == "training"
        assert s.scalars(select(Campaign)).one().settings == {}


def test_transaction_publishes_files_and_commits_rows(catalog, tmp_path):
    scan = tmp_path / "scan.tif"
    scan.write_bytes(b"scan bytes" * 1000)
    with catalog.transaction("curator") as tx:
        sha = tx.put_file(scan)
        extra = tx.put_bytes(b"sigma map")
        assert not catalog.store.has(sha) and not catalog.store.has(extra)  # staged, not visible
        m = _material(tx.session, "M1")
        tx.session.add(Scan(material=m, sha256=sha, filename=scan.name, width=64, height=64,
                            channels=3, bit_depth=16, color_space="linear"))
        tx.event("import.scan", "M1", sha256=sha, filename=scan.name)
    assert catalog.store.read(sha) == scan.read_bytes() and catalog.store.has(extra)
    assert catalog.store.temp_files() == []
    with catalog.session() as s:
        ev = s.scalars(select(Event)).one()
        assert (ev.actor, ev.kind, ev.subject, ev.details) == ("curator", "import.scan", "M1",
                                                               {"sha256": sha, "filename": "scan.tif"})


def test_transaction_rollback_leaves_catalog_and_store_as_before(catalog, tmp_path):
    with catalog.transaction("setup") as tx:
        tx.put_bytes(b"already stored")
        _material(tx.session, "M0")
    counts, files = _counts(catalog), _store_listing(catalog)
    big = tmp_path / "big.tif"
    big.write_bytes(os.urandom(3 << 20))
    with pytest.raises(ValueError, match="late failure"):
        with catalog.transaction("curator") as tx:
            tx.put_file(big)
            tx.put_bytes(b"already stored")
            tx.put_bytes(b"new bytes")
            _material(tx.session, "M1")
            tx.event("import.scan", "M1")
            raise ValueError("late failure")
    assert _counts(catalog) == counts
    assert _store_listing(catalog) == files


def test_commit_failure_after_publish_removes_only_new_files(catalog, monkeypatch):
    with catalog.transaction("setup") as tx:
        old = tx.put_bytes(b"already stored")
    counts, files = _counts(catalog), _store_listing(catalog)

    def failing_commit(self):
        raise RuntimeError("disk full at commit")

    with pytest.raises(RuntimeError, match="disk full"):
        with catalog.transaction("curator") as tx:
            tx.put_bytes(b"already stored")
            new = tx.put_bytes(b"new bytes")
            _material(tx.session, "M1")
            monkeypatch.setattr(Session, "commit", failing_commit)
    monkeypatch.undo()
    assert not catalog.store.has(new) and catalog.store.read(old) == b"already stored"
    assert _counts(catalog) == counts
    assert _store_listing(catalog) == files


def test_event_details_must_be_json(catalog):
    with pytest.raises(TypeError, match="import.scan.*JSON"):
        with catalog.transaction("curator") as tx:
            tx.event("import.scan", "M1", when=datetime.now())
    assert _counts(catalog)["events"] == 0


@pytest.mark.parametrize("statement", ["UPDATE events SET kind = 'forged'", "DELETE FROM events"])
def test_events_cannot_be_updated_or_deleted(catalog, statement):
    with catalog.transaction("curator") as tx:
        tx.event("split.assign", "M1", split="test")
    with pytest.raises(DBAPIError, match="append-only"):
        with catalog.engine.begin() as conn:
            conn.execute(text(statement))
    with pytest.raises(DBAPIError, match="append-only"):
        with catalog.session() as s:
            s.execute(update(Event).values(actor="someone else"))
    with pytest.raises(DBAPIError, match="append-only"):
        with catalog.session() as s:
            s.delete(s.scalars(select(Event)).one())
    with catalog.session() as s:
        ev = s.scalars(select(Event)).one()
        assert (ev.kind, ev.actor, ev.details) == ("split.assign", "curator", {"split": "test"})


def test_aware_datetimes_compare_in_sql_across_timezones(catalog):
    expires = datetime(2024, 5, 1, 12, 0, tzinfo=timezone.utc)
    with catalog.session() as s:
        s.add(Campaign(name="lab", strategy="random", budgets=[10], preset="tiny", steps=1,
                       lease_holder="host:1", lease_expires_at=expires))
    paris = timezone(timedelta(hours=2))
    with catalog.session() as s:
        expired = select(Campaign.name).where(Campaign.lease_expires_at < datetime(2024, 5, 1, 14, 1, tzinfo=paris))
        live = select(Campaign.name).where(Campaign.lease_expires_at < datetime(2024, 5, 1, 13, 59, tzinfo=paris))
        assert s.scalars(expired).all() == ["lab"] and s.scalars(live).all() == []
