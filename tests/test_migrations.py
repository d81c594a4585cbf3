"""Alembic: one chain of revisions, models in agreement, safe upgrades, revision checks."""

from __future__ import annotations

import io
import shutil
import sqlite3
import threading
from pathlib import Path

import pytest
from alembic import command
from alembic.autogenerate import compare_metadata
from alembic.config import Config
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from sqlalchemy import Column, Integer, MetaData, inspect, select, text

from catalog.db import (MIGRATIONS, _check_schema, alembic_config, init_catalog, open_catalog,
                        upgrade)
from catalog.errors import CatalogUnavailable, NotInitialised, UnknownRevision
from catalog.models import Base, Family

REPO = Path(__file__).resolve().parents[1]


def _schema(url_path: Path) -> list[tuple]:
    con = sqlite3.connect(url_path)
    try:
        return sorted(con.execute("SELECT type, name, sql FROM sqlite_master").fetchall(), key=str)
    finally:
        con.close()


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


def test_upgrade_is_idempotent(tmp_path):
    db = tmp_path / "c.db"
    init_catalog(str(db)).close()
    before = _schema(db)
    cat = init_catalog(str(db))
    with cat.session() as s:
        assert len(s.scalars(select(Family)).all()) == 14
    cat.close()
    assert _schema(db) == before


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


def _scripts_with_second_revision(tmp_path: Path, body: str = "pass") -> Path:
    scripts = tmp_path / "migrations"
    shutil.copytree(MIGRATIONS, scripts, ignore=shutil.ignore_patterns("__pycache__"))
    (scripts / "versions" / "0002_next.py").write_text(
        'import sqlalchemy as sa\nfrom alembic import op\n\n'
        'revision = "0002"\ndown_revision = "0001"\nbranch_labels = None\ndepends_on = None\n\n'
        f"def upgrade():\n    {body}\n\n\ndef downgrade():\n    pass\n")
    return scripts


def test_database_behind_head_asks_for_init(catalog, tmp_path):
    scripts = _scripts_with_second_revision(tmp_path)
    with pytest.raises(UnknownRevision, match=r"0001.*behind.*0002.*umat-al init"):
        _check_schema(catalog.engine, catalog.url, script_location=scripts)
    _check_schema(catalog.engine, catalog.url, script_location=scripts, behind_ok=True)


def test_database_from_newer_code_is_unknown(catalog, tmp_path):
    scripts = _scripts_with_second_revision(tmp_path)
    with catalog.engine.begin() as conn:
        command.upgrade(alembic_config(conn, script_location=scripts), "head")
    db = catalog.url.removeprefix("sqlite:///")
    catalog.close()
    with pytest.raises(UnknownRevision, match="'0002'.*does not know"):
        open_catalog(db)


def test_failed_upgrade_changes_nothing(catalog, tmp_path):
    scripts = _scripts_with_second_revision(
        tmp_path, 'op.create_table("half", sa.Column("id", sa.Integer)); '
                  'op.add_column("materials", sa.Column("colour", sa.Text)); raise RuntimeError("mid-way")')
    before = _schema(Path(catalog.url.removeprefix("sqlite:///")))
    with pytest.raises(RuntimeError, match="mid-way"):
        upgrade(catalog.url, script_location=scripts)
    assert _schema(Path(catalog.url.removeprefix("sqlite:///"))) == before
    assert catalog.revision() == "0001"


def test_first_init_is_atomic(tmp_path):
    scripts = _scripts_with_second_revision(tmp_path, 'raise RuntimeError("mid-way")')
    url = f"sqlite:///{tmp_path / 'fresh.db'}"
    with pytest.raises(RuntimeError, match="mid-way"):
        upgrade(url, script_location=scripts)
    assert [row[1] for row in _schema(tmp_path / "fresh.db")] == []  # not even 0001 stayed


def test_concurrent_inits_both_succeed(tmp_path):
    db = str(tmp_path / "race.db")
    errors: list[BaseException] = []

    def init():
        try:
            init_catalog(db).close()
        except BaseException as e:  # noqa: BLE001 - collected and asserted below
            errors.append(e)

    threads = [threading.Thread(target=init) for _ in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == []
    cat = open_catalog(db)
    with cat.session() as s:
        assert len(s.scalars(select(Family)).all()) == 14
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


def test_repo_alembic_ini_drives_the_same_migrations(tmp_path):
    config = Config(REPO / "alembic.ini")
    config.attributes["configure_logger"] = False
    config.set_main_option("sqlalchemy.url", f"sqlite:///{tmp_path / 'cli.db'}")
    assert Path(ScriptDirectory.from_config(config).dir).resolve() == MIGRATIONS.resolve()
    command.upgrade(config, "head")
    command.check(config)
    open_catalog(str(tmp_path / "cli.db")).close()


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
