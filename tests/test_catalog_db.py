"""The catalog handle: URLs, SQLite settings, families, sessions, transactions, the event log."""

from __future__ import annotations

import os
import sqlite3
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
pytestmark = pytest.mark.both_backends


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


@pytest.mark.sqlite_only
def test_sqlite_runs_in_wal_with_foreign_keys_and_busy_timeout(catalog):
    with catalog.engine.connect() as conn:
        assert conn.execute(text("PRAGMA journal_mode")).scalar_one() == "wal"
        assert conn.execute(text("PRAGMA foreign_keys")).scalar_one() == 1
        assert conn.execute(text("PRAGMA busy_timeout")).scalar_one() >= 30_000


def test_foreign_keys_are_enforced(catalog):
    with pytest.raises(IntegrityError, match="(?i)foreign key"):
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


# --- two writers ------------------------------------------------------------------------------

WRITER = """
import sys, time
from pathlib import Path
from sqlalchemy import select
from catalog.db import open_catalog
from catalog.models import Family

url, mine, other = sys.argv[1], Path(sys.argv[2]), Path(sys.argv[3])
while sys.argv[4] == "second" and not other.exists():
    time.sleep(0.02)
with open_catalog(url) as cat, cat.transaction("writer") as tx:
    # read, check, write: the documented pattern (FOR UPDATE: PostgreSQL's row lock; on SQLite
    # the transaction holds the write lock from its first statement)
    family = tx.session.scalar(select(Family).where(Family.name == "satin").with_for_update())
    seen = family.group
    mine.write_text(seen)
    time.sleep(1.0 if sys.argv[4] == "first" else 0)
    family.group = seen + "+"
print(seen)
"""


def test_two_writers_that_read_check_and_write_the_same_row_lose_no_update(catalog, tmp_path):
    """The second writer starts while the first sits between its read and its write: it waits
    for the first to commit and reads what it wrote (before BEGIN IMMEDIATE, SQLite let it read
    the old value and overwrite the first writer's update)."""
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    marks = [tmp_path / "first.read", tmp_path / "second.read"]
    procs = [subprocess.Popen([sys.executable, "-c", WRITER, catalog.url, str(marks[i]), str(marks[0]), role],
                              env=env, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for i, role in enumerate(("first", "second"))]
    outs = [p.communicate(timeout=120) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], outs
    assert [out.strip() for out, _ in outs] == ["woven", "woven+"]
    with catalog.session() as s:
        assert s.scalar(select(Family.group).where(Family.name == "satin")) == "woven++"


# --- --db targets that cannot work: one line, a non-zero exit, nothing created ------------------

def _cli(*args: str):
    from typer.testing import CliRunner

    from umat_al.cli import app

    return CliRunner().invoke(app, list(args))


@pytest.mark.parametrize("url, says", [
    ("foo://lab:SECRET@db.example/umat", "unknown database type 'foo'"),
    ("postgresql+psycopg2://lab:SECRET@db.example/umat", "the database driver 'psycopg2' is not installed; "
                                                         "pip install -e '.[postgres]'"),
    ("mysql://lab:SECRET@db.example/umat", "the database driver 'MySQLdb' is not installed"),
    ("://lab:SECRET@db.example/umat", "not a database URL"),
])
@pytest.mark.parametrize("command", ["init", "status", "materials"])
def test_an_unusable_db_url_is_one_line_naming_it_without_its_password(url, says, command, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    r = _cli(command, "--db", url)
    assert r.exit_code == 3, r.output
    (line,) = r.output.strip().splitlines()
    assert line.startswith("error: ") and says in line, line
    assert "SECRET" not in line and "lab:***@db.example" in line
    assert list(tmp_path.iterdir()) == []


def test_postgresql_without_psycopg_says_what_to_install(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "psycopg", None)  # as if the [postgres] extra were not installed
    monkeypatch.chdir(tmp_path)
    r = _cli("status", "--db", "postgresql://lab:SECRET@db.example/umat")
    assert r.exit_code == 3, r.output
    assert r.output.strip() == ("error: postgresql://lab:***@db.example/umat: the database driver 'psycopg' "
                                "is not installed; pip install -e '.[postgres]' (psycopg 3), and use "
                                "postgresql://USER@HOST/DB")


def _damage(db: Path, tables: tuple[str, ...] | None) -> None:
    """Overwrite the root pages of `tables` (None: every page but the header's) with junk."""
    con = sqlite3.connect(db)
    con.execute("PRAGMA wal_checkpoint(TRUNCATE)")
    page = con.execute("PRAGMA page_size").fetchone()[0]
    roots = [r for (r,) in con.execute("SELECT rootpage FROM sqlite_master WHERE type = 'table' AND name IN "
                                       f"({', '.join('?' * len(tables))})", tables)] if tables else None
    con.close()
    data = bytearray(db.read_bytes())
    for number in roots or range(2, len(data) // page + 1):
        data[(number - 1) * page:number * page] = b"\xab" * page
    if roots is None:
        data[100:page] = b"\xab" * (page - 100)  # page 1 past the 100-byte header: the schema itself
    db.write_bytes(bytes(data))


@pytest.mark.sqlite_only
@pytest.mark.parametrize("tables", [("materials", "families"), None], ids=["tables", "all-but-header"])
@pytest.mark.parametrize("command", ["status", "materials"])
def test_a_damaged_sqlite_file_is_one_line_naming_it(catalog, tables, command):
    db = Path(catalog.url.removeprefix("sqlite:///"))
    with catalog.session() as s:
        for i in range(300):
            s.add(Material(code=f"M{i:04d}", family=get_family(s, "satin"), notes="x" * 200))
    catalog.close()
    _damage(db, tables)
    before = db.read_bytes()
    r = _cli(command, "--db", str(db))
    assert r.exit_code == 3, r.output
    (line,) = r.output.strip().splitlines()
    assert line.startswith(f"error: {db}: ") and "malformed" in line, line
    assert db.read_bytes() == before
