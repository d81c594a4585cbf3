"""Engines, sessions and the catalog handle: where the database is, and how to write to it.

The URL comes from `--db` (a SQLAlchemy URL, or a path meaning a SQLite file), else the
`UMAT_AL_DB` environment variable, else `./umat-al.db`.  The store directory comes from
`--store`, else `UMAT_AL_STORE`, else `NAME.store/` beside the SQLite file `NAME.db`.
Nothing happens at import: engines are built when a Catalog is.
"""

from __future__ import annotations

import json
import os
import re
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Iterator

from alembic import command
from alembic.config import Config
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from sqlalchemy import Engine, create_engine, event
from sqlalchemy.engine import make_url
from sqlalchemy.exc import DBAPIError, OperationalError
from sqlalchemy.orm import Session

from catalog.errors import CatalogUnavailable, NotInitialised, UnknownRevision
from catalog.models import Event
from catalog.store import Staged, Store

DEFAULT_DB = "umat-al.db"
DEFAULT_STORE = "umat-al.store"
MIGRATIONS = Path(__file__).parent / "migrations"
SQLITE_BUSY_TIMEOUT_MS = 30_000


def resolve_url(db: str | None = None) -> str:
    """`db`, else $UMAT_AL_DB, else ./umat-al.db; a value without "://" is a SQLite file path."""
    value = db or os.environ.get("UMAT_AL_DB") or f"./{DEFAULT_DB}"
    if "://" in value:
        return value
    return f"sqlite:///{value}"


def _sqlite_file(url: str) -> Path | None:
    """The file behind a SQLite URL; None for other backends and in-memory databases."""
    parsed = make_url(url)
    if parsed.get_backend_name() != "sqlite":
        return None
    database = parsed.database or ""
    if database in ("", ":memory:") or database.startswith("file:"):
        return None
    return Path(database)


def default_store_dir(url: str) -> Path:
    """`X.store/` beside the SQLite file `X.db`; `./umat-al.store` for any other database."""
    path = _sqlite_file(url)
    return path.with_suffix(".store") if path is not None else Path(DEFAULT_STORE)


def shown(url: str) -> str:
    """The URL as it may be printed or logged: the password hidden (`postgresql://user:***@host/db`).

    Every message, table and report that names a catalog's URL goes through here; a URL that
    SQLAlchemy cannot parse is masked by pattern (whatever sits between `user:` and `@`)."""
    try:
        return make_url(url).render_as_string(hide_password=True)
    except Exception:  # ArgumentError and friends: not a URL SQLAlchemy reads, mask it anyway
        return re.sub(r"(://[^/@:]*:).*@", r"\1***@", str(url))  # to the last "@": hides more, never less


def _sqlite_on_connect(dbapi_connection: Any, _record: Any) -> None:
    cursor = dbapi_connection.cursor()
    cursor.execute("PRAGMA journal_mode=WAL")
    cursor.execute("PRAGMA foreign_keys=ON")
    cursor.execute(f"PRAGMA busy_timeout={SQLITE_BUSY_TIMEOUT_MS}")
    cursor.close()


def _sqlite_driver_transactions_off(dbapi_connection: Any, _record: Any) -> None:
    dbapi_connection.isolation_level = None  # the "begin" listener below issues BEGIN itself


def _sqlite_begin_immediate(connection: Any) -> None:
    connection.exec_driver_sql("BEGIN IMMEDIATE")


def make_engine(url: str, *, atomic_ddl: bool = False) -> Engine:
    """An engine for `url`; SQLite connections get WAL, foreign keys and a 30 s busy timeout.

    `atomic_ddl` (SQLite only; what migrations use): every transaction starts with
    BEGIN IMMEDIATE and includes DDL, so an upgrade applies entirely or not at all, and two
    concurrent upgrades queue on the write lock instead of racing.
    """
    engine = create_engine(url)
    if engine.dialect.name == "sqlite":
        event.listen(engine, "connect", _sqlite_on_connect)
        if atomic_ddl:
            event.listen(engine, "connect", _sqlite_driver_transactions_off)
            event.listen(engine, "begin", _sqlite_begin_immediate)
    return engine


def alembic_config(connection: Any = None, *, script_location: Path = MIGRATIONS) -> Config:
    """An Alembic Config built in code (works installed, not only from the repo root)."""
    config = Config()
    config.set_main_option("script_location", str(script_location).replace("%", "%%"))
    if connection is not None:
        config.attributes["connection"] = connection
    return config


class Transaction:
    """What `Catalog.transaction` yields: a session, staged store writes, and the event log."""

    def __init__(self, session: Session, store: Store, actor: str) -> None:
        self.session = session
        self.store = store
        self.actor = actor
        self.staged: dict[str, Staged] = {}

    def put_file(self, path: str | os.PathLike[str]) -> str:
        """Stage the file at `path` for the store; visible under its sha256 once committed."""
        return self._keep(self.store.stage_file(path))

    def put_bytes(self, data: bytes) -> str:
        """Stage `data` for the store; return its sha256."""
        return self._keep(self.store.stage_bytes(data))

    def event(self, kind: str, subject: str, **details: Any) -> Event:
        """Append an event (`import.scan`, `round.state`, …) by this transaction's actor."""
        try:
            json.dumps(details)
        except TypeError as e:
            raise TypeError(f"event {kind!r} on {subject!r}: details must be JSON-serialisable: {e}") from None
        entry = Event(actor=self.actor, kind=kind, subject=str(subject), details=details)
        self.session.add(entry)
        return entry

    def _keep(self, staged: Staged) -> str:
        if staged.sha256 in self.staged:
            self.store.discard(staged)
        else:
            self.staged[staged.sha256] = staged
        return staged.sha256


class Catalog:
    """An open catalog: `.url`, `.engine`, `.store`; sessions and transactions from here.

    Build it with `init_catalog` (create/upgrade) or `open_catalog` (must exist, must be current).
    """

    def __init__(self, url: str, *, store: Store | str | os.PathLike[str] | None = None) -> None:
        self.url = url
        self.engine = make_engine(url)
        if not isinstance(store, Store):
            store = Store(store or os.environ.get("UMAT_AL_STORE") or default_store_dir(url))
        self.store = store

    def __repr__(self) -> str:
        return f"Catalog({shown(self.url)!r}, store={str(self.store.root)!r})"

    def __enter__(self) -> Catalog:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Release the engine's connections."""
        self.engine.dispose()

    @contextmanager
    def session(self) -> Iterator[Session]:
        """A session that commits when the block ends and rolls back if it raises.

        Objects stay readable after the block (expire_on_commit=False).
        """
        with Session(self.engine, expire_on_commit=False) as session:
            try:
                yield session
                session.commit()
            except BaseException:
                session.rollback()
                raise

    @contextmanager
    def transaction(self, actor: str) -> Iterator[Transaction]:
        """Database rows and store files that land together, or not at all.

        Inside the block, `put_file`/`put_bytes` write to temp files under the store (not yet
        visible) and `event` appends to the log.  When the block ends, in this order:
          1. flush the session (constraint errors surface before any file is published);
          2. publish the staged files (link/rename to their hash names);
          3. commit.
        If anything raises, the session rolls back, staged temp files are removed, and files
        that this transaction newly published (not ones already stored) are removed, so the
        catalog and the store are exactly as before.  A crash between 2 and 3 can only leave
        orphan files, never a row pointing at a missing file; `fsck` reports them.
        Do not call `tx.session.commit()` inside the block: that would commit rows before
        their files are published.
        (Two writers storing the same new bytes at once, one of which then fails at commit,
        could remove a file the other just relied on; a hard-link publish keeps the first
        writer as the only "new" one, which makes this window tiny.)
        """
        session = Session(self.engine, expire_on_commit=False)
        tx = Transaction(session, self.store, actor)
        published: list[str] = []
        try:
            yield tx
            session.flush()
            for staged in tx.staged.values():
                if self.store.publish(staged):
                    published.append(staged.sha256)
            session.commit()
        except BaseException:
            session.rollback()
            for staged in tx.staged.values():
                self.store.discard(staged)
            for sha in published:
                self.store.unpublish(sha)
            raise
        finally:
            session.close()

    def revision(self) -> str | None:
        """The Alembic revision the database is at (None if it has no schema)."""
        heads = _current_heads(self.engine, self.url)
        return heads[0] if len(heads) == 1 else (",".join(heads) or None)


def _current_heads(engine: Engine, url: str) -> tuple[str, ...]:
    try:
        with engine.connect() as connection:
            return tuple(MigrationContext.configure(connection).get_current_heads())
    except DBAPIError as e:  # unreachable server, unreadable file, not a database, …
        raise CatalogUnavailable(f"{shown(url)}: cannot open the database: {e.orig}") from None


def _check_schema(engine: Engine, url: str, *, script_location: Path = MIGRATIONS,
                  behind_ok: bool = False) -> None:
    """NotInitialised if there is no schema; UnknownRevision if unknown (or behind head)."""
    script = ScriptDirectory.from_config(alembic_config(script_location=script_location))
    known = {rev.revision for rev in script.walk_revisions()}
    heads = _current_heads(engine, url)
    if not heads:
        raise NotInitialised(f"{shown(url)}: no UMat-AL catalog here; run `umat-al init` to create it")
    for rev in heads:
        if rev not in known:
            raise UnknownRevision(
                f"{shown(url)}: the database is at revision {rev!r}, which this version of UMat-AL "
                "does not know (written by a newer UMat-AL?); upgrade UMat-AL, or use another --db")
    head = script.get_current_head()
    if not behind_ok and set(heads) != {head}:
        raise UnknownRevision(
            f"{shown(url)}: the database is at revision {', '.join(heads)}, behind this "
            f"UMat-AL's {head}; run `umat-al init` to upgrade it")


def upgrade(url: str, *, script_location: Path = MIGRATIONS, revision: str = "head") -> None:
    """Run the migrations up to `revision` in one transaction (atomic on SQLite too)."""
    engine = make_engine(url, atomic_ddl=True)
    try:
        with engine.begin() as connection:
            command.upgrade(alembic_config(connection, script_location=script_location), revision)
    except OperationalError as e:  # read-only file, disk full, locked past the timeout
        raise CatalogUnavailable(f"{shown(url)}: cannot upgrade the database: {e.orig}") from None
    finally:
        engine.dispose()


def init_catalog(db: str | None = None, store: str | os.PathLike[str] | None = None) -> Catalog:
    """Create the catalog, or upgrade it to the newest schema (safe to run again)."""
    url = resolve_url(db)
    path = _sqlite_file(url)
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
    catalog = Catalog(url, store=store)
    try:
        try:
            _check_schema(catalog.engine, url, behind_ok=True)
        except NotInitialised:
            pass
        upgrade(url)
        catalog.store.root.mkdir(parents=True, exist_ok=True)
    except BaseException:
        catalog.close()
        raise
    return catalog


def open_catalog(db: str | None = None, store: str | os.PathLike[str] | None = None) -> Catalog:
    """Open an existing catalog at the current schema; NotInitialised / UnknownRevision if not."""
    url = resolve_url(db)
    path = _sqlite_file(url)
    if path is not None and not path.is_file():
        raise NotInitialised(f"{path}: no catalog here; run `umat-al init` to create it (or pass --db)")
    catalog = Catalog(url, store=store)
    try:
        _check_schema(catalog.engine, url)
    except BaseException:
        catalog.close()
        raise
    return catalog
