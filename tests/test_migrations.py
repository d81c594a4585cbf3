"""Alembic: one chain of revisions, models in agreement, safe upgrades, revision checks."""

from __future__ import annotations

import io
import shutil
import sqlite3
import subprocess
import sys
import threading
from pathlib import Path

import pytest
from alembic import command
from alembic.autogenerate import compare_metadata
from alembic.config import Config
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from sqlalchemy import Column, Integer, MetaData, insert, inspect, select, text
from sqlalchemy.orm import Session

from catalog.db import (MIGRATIONS, _check_schema, alembic_config, init_catalog, make_engine,
                        open_catalog, upgrade)
from catalog.errors import CatalogUnavailable, NotInitialised, UnknownRevision
from catalog.models import Base, Family, Material

REPO = Path(__file__).resolve().parents[1]
HEAD = ScriptDirectory.from_config(alembic_config()).get_current_head()
pytestmark = pytest.mark.both_backends

PG_SCHEMA = """
SELECT 'column', table_name || '.' || column_name, data_type || ' ' || is_nullable
  FROM information_schema.columns WHERE table_schema = 'public'
UNION ALL SELECT 'index', indexname, indexdef FROM pg_indexes WHERE schemaname = 'public'
UNION ALL SELECT 'constraint', conname, pg_get_constraintdef(oid) FROM pg_constraint
  WHERE connamespace = 'public'::regnamespace
UNION ALL SELECT 'trigger', tgname, pg_get_triggerdef(oid) FROM pg_trigger WHERE NOT tgisinternal
UNION ALL SELECT 'function', proname, prosrc FROM pg_proc WHERE pronamespace = 'public'::regnamespace
"""


def _schema(url: str) -> list[tuple]:
    """Every table, column, index, constraint and trigger of the database, as sortable rows."""
    engine = make_engine(url)
    try:
        with engine.connect() as conn:
            sql = "SELECT type, name, sql FROM sqlite_master" if conn.dialect.name == "sqlite" else PG_SCHEMA
            return sorted((tuple(row) for row in conn.execute(text(sql))), key=str)
    finally:
        engine.dispose()


def _init(url: str, folder: Path, name: str = "catalog"):
    """init_catalog with the store and runs in `folder` (on PostgreSQL the default is the cwd)."""
    return init_catalog(url, folder / f"{name}.store", folder / f"{name}.runs")


def test_revisions_form_one_chain():
    script = ScriptDirectory.from_config(alembic_config())
    revisions = list(script.walk_revisions())
    ids = {r.revision for r in revisions}
    assert len(script.get_heads()) == 1
    assert len(script.get_bases()) == 1
    for rev in revisions:
        downs = rev.down_revision if isinstance(rev.down_revision, tuple) else (rev.down_revision,)
        for down in downs:
            assert down is None or down in ids, f"{rev.revision} revises unknown {down}"
    # walking from head reaches every revision exactly once
    assert len(revisions) == len(ids)


def test_upgrade_on_empty_database_creates_every_table(catalog):
    tables = set(inspect(catalog.engine).get_table_names())
    assert tables == set(Base.metadata.tables) | {"alembic_version"}
    assert catalog.revision() == ScriptDirectory.from_config(alembic_config()).get_current_head()


def test_models_and_migrations_agree(catalog):
    with catalog.engine.connect() as conn:
        context = MigrationContext.configure(conn, opts={"compare_type": True})
        assert compare_metadata(context, Base.metadata) == []


def test_comparison_would_notice_a_drift(catalog):
    drifted = MetaData(naming_convention=Base.metadata.naming_convention)
    for table in Base.metadata.tables.values():
        table.to_metadata(drifted)
    drifted.tables["scans"].append_column(Column("exposure", Integer))
    with catalog.engine.connect() as conn:
        diffs = compare_metadata(MigrationContext.configure(conn), drifted)
    assert [d[0] for d in diffs] == ["add_column"] and diffs[0][3].name == "exposure"


def test_alembic_check_finds_no_pending_operations(catalog):
    with catalog.engine.connect() as conn:
        command.check(alembic_config(conn))


def test_upgrade_is_idempotent(db_url, tmp_path):
    _init(db_url, tmp_path).close()
    before = _schema(db_url)
    cat = _init(db_url, tmp_path)
    with cat.session() as s:
        assert len(s.scalars(select(Family)).all()) == 14
    cat.close()
    assert _schema(db_url) == before


def test_downgrade_to_base_then_upgrade(catalog):
    with catalog.engine.begin() as conn:
        command.downgrade(alembic_config(conn), "base")
    assert set(inspect(catalog.engine).get_table_names()) <= {"alembic_version"}
    with catalog.engine.begin() as conn:
        command.upgrade(alembic_config(conn), "head")
    assert set(inspect(catalog.engine).get_table_names()) == set(Base.metadata.tables) | {"alembic_version"}


def _stamp(catalog, revision: str) -> None:
    with catalog.engine.begin() as conn:
        conn.execute(text("UPDATE alembic_version SET version_num = :r"), {"r": revision})


def test_unknown_revision_is_refused_by_open_and_init(catalog):
    _stamp(catalog, "f00dfeed9999")
    db = catalog.url.removeprefix("sqlite:///")
    catalog.close()
    for entry in (open_catalog, init_catalog):
        with pytest.raises(UnknownRevision, match="f00dfeed9999") as info:
            entry(db)
        assert "upgrade UMat-AL" in str(info.value)


def _scripts_with_next_revision(tmp_path: Path, body: str = "pass") -> Path:
    """A copy of the migrations with one more revision, 9999, after HEAD."""
    scripts = tmp_path / "migrations"
    shutil.copytree(MIGRATIONS, scripts, ignore=shutil.ignore_patterns("__pycache__"))
    (scripts / "versions" / "9999_next.py").write_text(
        'import sqlalchemy as sa\nfrom alembic import op\n\n'
        f'revision = "9999"\ndown_revision = "{HEAD}"\nbranch_labels = None\ndepends_on = None\n\n'
        f"def upgrade():\n    {body}\n\n\ndef downgrade():\n    pass\n")
    return scripts


def test_database_behind_head_asks_for_init(catalog, tmp_path):
    scripts = _scripts_with_next_revision(tmp_path)
    with pytest.raises(UnknownRevision, match=rf"{HEAD}.*behind.*9999.*umat-al init"):
        _check_schema(catalog.engine, catalog.url, script_location=scripts)
    _check_schema(catalog.engine, catalog.url, script_location=scripts, behind_ok=True)


def test_database_from_newer_code_is_unknown(catalog, tmp_path):
    scripts = _scripts_with_next_revision(tmp_path)
    with catalog.engine.begin() as conn:
        command.upgrade(alembic_config(conn, script_location=scripts), "head")
    db = catalog.url.removeprefix("sqlite:///")
    catalog.close()
    with pytest.raises(UnknownRevision, match="'9999'.*does not know"):
        open_catalog(db)


def test_failed_upgrade_changes_nothing(catalog, tmp_path):
    scripts = _scripts_with_next_revision(
        tmp_path, 'op.create_table("half", sa.Column("id", sa.Integer)); '
                  'op.add_column("materials", sa.Column("colour", sa.Text)); raise RuntimeError("mid-way")')
    before = _schema(catalog.url)
    with pytest.raises(RuntimeError, match="mid-way"):
        upgrade(catalog.url, script_location=scripts)
    assert _schema(catalog.url) == before
    assert catalog.revision() == HEAD


def test_first_init_is_atomic(db_url, tmp_path):
    scripts = _scripts_with_next_revision(tmp_path, 'raise RuntimeError("mid-way")')
    with pytest.raises(RuntimeError, match="mid-way"):
        upgrade(db_url, script_location=scripts)
    assert [row[1] for row in _schema(db_url)] == []  # not even 0001 stayed


def test_concurrent_inits_all_succeed(db_url, tmp_path):
    """Three inits of one empty database at once: the migration runs once, the others wait for it
    (without the migration lock, PostgreSQL's losers die on a UniqueViolation)."""
    errors: list[BaseException] = []
    start = threading.Barrier(3)

    def init():
        try:
            start.wait()
            _init(db_url, tmp_path).close()
        except BaseException as e:  # noqa: BLE001 - collected and asserted below
            errors.append(e)

    threads = [threading.Thread(target=init, daemon=True) for _ in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=60)
    assert not any(t.is_alive() for t in threads), "an init is stuck"
    assert errors == []
    cat = open_catalog(db_url)
    with cat.session() as s:
        assert len(s.scalars(select(Family)).all()) == 14
    assert cat.revision() == HEAD and cat.store.root == tmp_path / "catalog.store"
    cat.close()


def test_two_init_commands_at_once_both_succeed(db_url, tmp_path):
    """Two processes: the loser of the race waits for the winner's migration (it used to die on
    a UniqueViolation traceback on PostgreSQL)."""
    exe = Path(sys.executable).with_name("umat-al")
    args = [str(exe), "init", "--db", db_url, "--store", str(tmp_path / "s"), "--runs", str(tmp_path / "r")]
    procs = [subprocess.Popen(args, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for _ in range(2)]
    outs = [p.communicate(timeout=120) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], outs
    assert all(out.startswith("catalog ready: ") and not err for out, err in outs), outs
    with open_catalog(db_url) as cat:
        assert cat.revision() == HEAD


def test_a_0001_catalog_upgrades_keeping_its_rows_and_records_its_folders(db_url, tmp_path, monkeypatch):
    """A catalog from before the record (revision 0001) is asked to upgrade; `init` upgrades it
    and records the folders it used until then: the defaults, beside the SQLite file or in the
    directory init runs in."""
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("UMAT_AL_STORE", raising=False)
    monkeypatch.delenv("UMAT_AL_RUNS", raising=False)
    upgrade(db_url, revision="0001")
    engine = make_engine(db_url)
    with Session(engine) as s, s.begin():
        family = s.scalar(select(Family).where(Family.name == "satin"))
        # Core, naming 0001's columns only: the model holds columns later revisions add
        s.execute(insert(Material.__table__).values(code="S0001", family_id=family.id, split="test"))
    engine.dispose()
    with pytest.raises(UnknownRevision, match=rf"0001, behind this UMat-AL's {HEAD}; run `umat-al init`"):
        open_catalog(db_url)
    init_catalog(db_url).close()
    cat = open_catalog(db_url)
    sqlite = db_url.startswith("sqlite")
    assert cat.revision() == HEAD
    assert cat.store.root == tmp_path / ("catalog.store" if sqlite else "umat-al.store")
    assert cat.runs == tmp_path / ("catalog.runs" if sqlite else "umat-al.runs")
    assert cat.store.root.is_absolute() and cat.store.root.is_dir()
    with cat.session() as s:
        assert s.execute(select(Material.code, Material.split)).all() == [("S0001", "test")]
    cat.close()


def test_a_0003_catalog_upgrades_to_materials_in_use(db_url):
    """0004 adds when and why a material was retired; the materials already there are in use."""
    upgrade(db_url, revision="0003")
    engine = make_engine(db_url)
    with Session(engine) as s, s.begin():
        family = s.scalar(select(Family).where(Family.name == "satin"))
        s.execute(insert(Material.__table__).values(code="S0001", family_id=family.id, split="pool"))
    engine.dispose()
    init_catalog(db_url).close()
    with open_catalog(db_url) as cat, cat.session() as s:
        assert cat.revision() == HEAD
        assert s.execute(select(Material.code, Material.retired_at, Material.retired_reason)).all() == \
            [("S0001", None, None)]
    engine = make_engine(db_url)
    with engine.begin() as conn:
        command.downgrade(alembic_config(conn), "0003")
        assert "retired_at" not in {c["name"] for c in inspect(conn).get_columns("materials")}
    engine.dispose()


def test_a_catalog_that_records_no_folders_uses_the_defaults(db_url, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("UMAT_AL_STORE", raising=False)
    monkeypatch.delenv("UMAT_AL_RUNS", raising=False)
    upgrade(db_url)  # the schema as the alembic command line makes it: no folders recorded
    cat = open_catalog(db_url)
    sqlite = db_url.startswith("sqlite")
    assert cat.recorded == {}
    assert cat.store.root.absolute() == tmp_path / ("catalog.store" if sqlite else "umat-al.store")
    assert cat.runs.absolute() == tmp_path / ("catalog.runs" if sqlite else "umat-al.runs")
    cat.close()


def test_open_without_schema_is_not_initialised(tmp_path):
    missing = tmp_path / "nothing.db"
    with pytest.raises(NotInitialised, match="umat-al init"):
        open_catalog(str(missing))
    assert not missing.exists()  # opening never creates a database file
    empty = tmp_path / "empty.db"
    sqlite3.connect(empty).close()
    with pytest.raises(NotInitialised, match="umat-al init"):
        open_catalog(str(empty))


def test_init_creates_parent_directories_and_store(tmp_path):
    db = tmp_path / "lab" / "2024" / "swatches.db"
    cat = init_catalog(str(db))
    cat.close()
    assert db.is_file() and (tmp_path / "lab" / "2024" / "swatches.store").is_dir()
    open_catalog(str(db)).close()


def test_repo_alembic_ini_drives_the_same_migrations(db_url):
    config = Config(REPO / "alembic.ini")
    config.attributes["configure_logger"] = False
    config.set_main_option("sqlalchemy.url", db_url.replace("%", "%%"))
    assert Path(ScriptDirectory.from_config(config).dir).resolve() == MIGRATIONS.resolve()
    command.upgrade(config, "head")
    command.check(config)
    open_catalog(db_url).close()


def test_offline_sql_includes_triggers_and_seeds():
    buffer = io.StringIO()
    config = alembic_config()
    config.output_buffer = buffer
    config.attributes["url"] = "sqlite:///unused.db"
    command.upgrade(config, "head", sql=True)
    sql = buffer.getvalue()
    assert sql.count("CREATE TRIGGER") == 2
    assert sql.count("INSERT INTO families") == 14
    assert "CREATE TABLE events" in sql


def test_a_file_that_is_not_a_database_is_unavailable(tmp_path):
    junk = tmp_path / "photo.db"
    junk.write_bytes(b"\x89PNG not sqlite at all" * 100)
    for entry in (open_catalog, init_catalog):
        with pytest.raises(CatalogUnavailable, match="photo.db.*not a database"):
            entry(str(junk))
