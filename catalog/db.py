"""Engines, sessions and the catalog handle: where the database is, and how to write to it.

The URL comes from `--db` (a SQLAlchemy URL, or a path meaning a SQLite file), else the
`UMAT_AL_DB` environment variable, else `./umat-al.db`; `postgresql://` means psycopg 3
(`pip install -e .[postgres]`).  Where the store and the runs folder are is recorded in the
catalog at `init` (catalog.locations).  Nothing happens at import: engines are built when a
Catalog is.

Write transactions (`Catalog.transaction`, migrations) on SQLite begin with BEGIN IMMEDIATE:
they hold the write lock from their first statement, so what they read cannot change before
they write; a second writer waits (up to 30 s).  On PostgreSQL (READ COMMITTED), a read that a
write depends on takes its row lock: `select(...).with_for_update()` (a no-op on SQLite).
Migrations run one at a time (an advisory lock on PostgreSQL, the write lock on SQLite).
"""

from __future__ import annotations

import functools
import json
import os
import re
import sqlite3
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Callable, Iterator, TypeVar
from urllib.parse import quote

from alembic import command
from alembic.config import Config
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from sqlalchemy import Connection, Engine, create_engine, event, text
from sqlalchemy.engine import URL, make_url
from sqlalchemy.exc import ArgumentError, DBAPIError, NoSuchModuleError, OperationalError
from sqlalchemy.orm import Session

from catalog import faults, locations
from catalog.errors import CatalogError, CatalogUnavailable, NotInitialised, UnknownRevision
from catalog.locations import RUNS, STORE, sqlite_file
from catalog.models import Event
from catalog.store import Staged, Store

DEFAULT_DB = "umat-al.db"
MIGRATIONS = Path(__file__).parent / "migrations"
SQLITE_BUSY_TIMEOUT_MS = 30_000
#: pg_advisory_xact_lock key that serialises migrations ("umat-alm" as a big-endian int64).
MIGRATION_LOCK = int.from_bytes(b"umat-alm", "big")
POSTGRES_HINT = "pip install -e '.[postgres]' (psycopg 3), and use postgresql://USER@HOST/DB"

T = TypeVar("T")


def resolve_url(db: str | None = None) -> str:
    """`db`, else $UMAT_AL_DB, else ./umat-al.db; a value without "://" is a SQLite file path."""
    value = db or os.environ.get("UMAT_AL_DB") or f"./{DEFAULT_DB}"
    if "://" in value:
        return value
    return f"sqlite:///{value}"


def default_store_dir(url: str) -> Path:
    """`X.store/` beside the SQLite file `X.db`; `./umat-al.store` for any other database."""
    return locations.default(url, STORE)


def where(url: str) -> str:
    """How a message names the database: the SQLite file's path, else the URL (password hidden)."""
    path = sqlite_file(url)
    return str(path) if path is not None else shown(url)


#: scheme://user:PASSWORD@host…: the password runs to the authority's LAST "@" (a host holds none;
#: a raw "@" in a password is common), the authority ending at the first "/", "?" or "#".
_USERINFO = re.compile(r"(?P<head>[A-Za-z][A-Za-z0-9+.-]*://[^:/?#@]*:)[^/?#]*(?P<tail>@[^/?#@]*(?:[/?#].*)?)\Z",
                       re.DOTALL)


def shown(url: str) -> str:
    """The URL as it may be printed or logged: the password hidden (`postgresql://user:***@host/db`).

    Every message, table and report that names a catalog's URL goes through here.  Everything
    between `//user:` and the last `@` of the authority is masked, so a password with a raw `@`
    (`lab:S3cret@PW@host`) is hidden whole, while an `@` in the path or query is not taken for the
    end of one.  A URL whose password holds a raw `/`, `?` or `#` (where SQLAlchemy, reading up to
    the first `@`, still finds one) is masked to its last `@`: more hidden, never less.  A password
    given as a query parameter (`?password=…`, which libpq reads too) is masked as well."""
    text = re.sub(r"([?&][^=&#]*password=)[^&#]*", r"\1***", str(url), flags=re.IGNORECASE)
    m = _USERINFO.match(text)
    if m:
        return f"{m['head']}***{m['tail']}"
    return re.sub(r"(://[^:/?#@]*:).*@", r"\1***@", text, flags=re.DOTALL)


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


def _parse(url: str) -> URL:
    """`url` as SQLAlchemy reads it; `postgresql://` names psycopg 3, the driver of the extra."""
    try:
        parsed = make_url(url)
    except (ArgumentError, ValueError):  # ValueError: a port that is not a number (host:abc)
        raise CatalogUnavailable(f"{shown(url)}: not a database URL; give a SQLite file path, "
                                 "sqlite:///PATH or postgresql://USER@HOST/DB") from None
    return parsed.set(drivername="postgresql+psycopg") if parsed.drivername == "postgresql" else parsed


def make_engine(url: str, *, immediate: bool = False) -> Engine:
    """An engine for `url`; SQLite connections get WAL, foreign keys and a 30 s busy timeout.

    `immediate` (SQLite; what write transactions and migrations use): the driver's own
    transaction handling is off and every transaction starts with BEGIN IMMEDIATE, so it holds
    the write lock from its first statement and includes DDL (an upgrade applies entirely or
    not at all).  CatalogUnavailable, in one line, for an unknown scheme, a missing driver or
    connection arguments the driver cannot take (`?port=abc`).  A SQLite file on a read-only mount
    is opened read-only and immutable (SQLite cannot create the `-shm` file that WAL mode reads
    through, and no one can change the file there).  Every engine turns the database faults a
    user can fix into one-line CatalogErrors (catalog.faults), whatever command meets them.
    """
    parsed = _parse(url)
    try:
        engine = create_engine(parsed, **_read_only_mount(parsed))
    except NoSuchModuleError:
        raise CatalogUnavailable(f"{shown(url)}: unknown database type {parsed.drivername!r}; give a "
                                 "SQLite file path, sqlite:///PATH or postgresql://USER@HOST/DB") from None
    except ImportError as e:
        hint = POSTGRES_HINT if parsed.get_backend_name() == "postgresql" else \
            "install it, or use SQLite or PostgreSQL (the backends UMat-AL is tested on)"
        raise CatalogUnavailable(f"{shown(url)}: the database driver {e.name or parsed.drivername!r} "
                                 f"is not installed; {hint}") from None
    except (ArgumentError, ValueError) as e:  # connection arguments the driver cannot take (?port=abc)
        raise CatalogUnavailable(f"{shown(url)}: not a usable database URL ({_first_line(e)})") from None
    event.listen(engine, "handle_error", functools.partial(_explain, url=url))
    if engine.dialect.name == "sqlite":
        event.listen(engine, "connect", _sqlite_on_connect)
        if immediate:
            event.listen(engine, "connect", _sqlite_driver_transactions_off)
            event.listen(engine, "begin", _sqlite_begin_immediate)
    return engine


def _read_only_mount(parsed: URL) -> dict[str, Any]:
    """create_engine's arguments for a SQLite file on a read-only mount whose WAL holds nothing: a
    read-only, immutable connection (SQLite's URI form, the path quoted); none otherwise (an
    immutable connection would not read what a `-wal` file left there holds)."""
    path = Path(parsed.database or "") if parsed.get_backend_name() == "sqlite" else None
    if path is None or not path.is_file() or not faults.mounted_read_only(path.absolute().parent):
        return {}
    wal = Path(f"{path}-wal")
    if wal.exists() and wal.stat().st_size > 0:
        return {}
    uri = f"file:{quote(str(path.absolute()))}?mode=ro&immutable=1"
    return {"creator": lambda: sqlite3.connect(uri, uri=True, check_same_thread=False)}


def _explain(context: Any, *, url: str) -> None:
    """handle_error: raise the one-line CatalogError that a database fault means (catalog.faults)."""
    error = faults.explain(context.original_exception, where(url), sqlite_file(url),
                           wait_s=SQLITE_BUSY_TIMEOUT_MS / 1000)
    if error is not None:
        raise error from None


def lock_migrations(connection: Connection) -> None:
    """Wait until no other process migrates this database; held until the transaction ends.

    PostgreSQL: a transaction-level advisory lock.  SQLite: the migration's transaction began
    with BEGIN IMMEDIATE (make_engine(immediate=True)), which already holds the write lock."""
    if connection.dialect.name == "postgresql":
        connection.execute(text("SELECT pg_advisory_xact_lock(:key)"), {"key": MIGRATION_LOCK})


def damaged(error: BaseException, url: str) -> CatalogError | None:
    """For a database error a user can fix (a damaged file, a read-only catalog, …): the one-line
    error to raise (catalog.faults); the engines' handle_error raises it already, this is for a
    DBAPIError that reaches a caller some other way."""
    if not isinstance(error, DBAPIError):
        return None
    return faults.explain(error.orig, where(url), sqlite_file(url), wait_s=SQLITE_BUSY_TIMEOUT_MS / 1000)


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
    """An open catalog: `.url`, `.engine`, `.store`, `.runs`; sessions and transactions from here.

    Build it with `init_catalog` (create/upgrade) or `open_catalog` (must exist, must be current):
    they read where the catalog records its store and runs folder (catalog.locations).
    """

    def __init__(self, url: str, *, store: Store | str | os.PathLike[str] | None = None,
                 runs: str | os.PathLike[str] | None = None) -> None:
        self.url = url
        self.engine = make_engine(url)
        self._writer: Engine | None = None
        self._store_given = store
        self._runs_given = runs
        self.recorded: dict[str, Path] = {}
        self.store = store if isinstance(store, Store) else Store(locations.choose(url, STORE, store, {}))

    def __repr__(self) -> str:
        return f"Catalog({shown(self.url)!r}, store={str(self.store.root)!r}, runs={str(self.runs)!r})"

    @property
    def runs(self) -> Path:
        """The folder of the campaigns' round folders: as given, $UMAT_AL_RUNS, recorded, or the default."""
        return locations.choose(self.url, RUNS, self._runs_given, self.recorded)

    def use_recorded(self, recorded: locations.Locations) -> None:
        """Take the store and runs folders the catalog records, where none was given."""
        self.recorded = dict(recorded)
        if self._store_given is None:
            self.store = Store(locations.choose(self.url, STORE, None, self.recorded))

    @property
    def writer(self) -> Engine:
        """The engine of write transactions: on SQLite one whose transactions BEGIN IMMEDIATE."""
        if self.engine.dialect.name != "sqlite":
            return self.engine
        if self._writer is None:
            self._writer = make_engine(self.url, immediate=True)
        return self._writer

    def __enter__(self) -> Catalog:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Release the engines' connections."""
        self.engine.dispose()
        if self._writer is not None:
            self._writer.dispose()

    @contextmanager
    def session(self) -> Iterator[Session]:
        """A session that commits when the block ends and rolls back if it raises.

        Objects stay readable after the block (expire_on_commit=False).
        """
        with Session(self.engine, expire_on_commit=False) as session:
            try:
                yield session
                session.commit()
            except BaseException as e:
                session.rollback()
                if (error := damaged(e, self.url)) is not None:
                    raise error from None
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
        On SQLite the transaction holds the write lock from its first statement (BEGIN
        IMMEDIATE): what it reads stays true until it commits.  On PostgreSQL, read the rows
        that a write depends on with `.with_for_update()`.
        (Two writers storing the same new bytes at once, one of which then fails at commit,
        could remove a file the other just relied on; a hard-link publish keeps the first
        writer as the only "new" one, which makes this window tiny.)
        """
        session = Session(self.writer, expire_on_commit=False)
        tx = Transaction(session, self.store, actor)
        published: list[str] = []
        try:
            yield tx
            session.flush()
            for staged in tx.staged.values():
                if self.store.publish(staged):
                    published.append(staged.sha256)
            session.commit()
        except BaseException as e:
            session.rollback()
            for staged in tx.staged.values():
                self.store.discard(staged)
            for sha in published:
                self.store.unpublish(sha)
            if (error := damaged(e, self.url)) is not None:
                raise error from None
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
        raise damaged(e, url) or CatalogUnavailable(
            f"{where(url)}: cannot open the database: {_first_line(e.orig)}") from None


def _first_line(error: BaseException | None) -> str:
    return str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__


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


def upgrade(url: str, *, script_location: Path = MIGRATIONS, revision: str = "head",
            then: Callable[[Connection], T] | None = None) -> T | None:
    """Run the migrations up to `revision` in one transaction (atomic on SQLite too), one at a
    time (lock_migrations; Alembic's own state is global, so also one thread at a time); then
    `then(connection)`, in the same transaction, under the same lock, and return what it returns."""
    engine = make_engine(url, immediate=True)
    try:
        with engine.begin() as connection:
            lock_migrations(connection)
            command.upgrade(alembic_config(connection, script_location=script_location), revision)
            return then(connection) if then is not None else None
    except OperationalError as e:  # read-only file, disk full, locked past the timeout
        if (error := damaged(e, url)) is not None:
            raise error from None
        raise CatalogUnavailable(f"{where(url)}: cannot upgrade the database: {_first_line(e.orig)}") from None
    finally:
        engine.dispose()


def init_catalog(db: str | None = None, store: str | os.PathLike[str] | None = None,
                 runs: str | os.PathLike[str] | None = None) -> Catalog:
    """Create the catalog, or upgrade it to the newest schema (safe to run again).

    Records where the store and the runs folder are: `store`/`runs` (or $UMAT_AL_STORE,
    $UMAT_AL_RUNS) where given, else what the catalog already records, else the defaults."""
    url = resolve_url(db)
    path = sqlite_file(url)
    if path is not None and path.is_dir():
        raise faults.is_a_directory(path)
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
    catalog = Catalog(url, store=store)  # runs: recorded below; $UMAT_AL_RUNS still overrides it
    try:
        try:
            _check_schema(catalog.engine, url, behind_ok=True)
        except NotInitialised:
            pass

        def record(connection: Connection) -> dict[str, Path]:
            before = locations.read(connection, url)
            chosen = {STORE: locations.choose(url, STORE, store, before),
                      RUNS: locations.choose(url, RUNS, runs, before)}
            locations.record(connection, url, chosen)
            return locations.read(connection, url)

        catalog.use_recorded(upgrade(url, then=record) or {})
        catalog.store.root.mkdir(parents=True, exist_ok=True)
    except BaseException:
        catalog.close()
        raise
    return catalog


def open_catalog(db: str | None = None, store: str | os.PathLike[str] | None = None) -> Catalog:
    """Open an existing catalog at the current schema; NotInitialised / UnknownRevision if not."""
    url = resolve_url(db)
    path = sqlite_file(url)
    if path is not None and path.is_dir():
        raise faults.is_a_directory(path)
    if path is not None and not path.is_file():
        raise NotInitialised(f"{path}: no catalog here; run `umat-al init` to create it (or pass --db)")
    catalog = Catalog(url, store=store)
    try:
        _check_schema(catalog.engine, url)
        with catalog.engine.connect() as connection:
            catalog.use_recorded(locations.read(connection, url))
    except BaseException as e:
        catalog.close()
        if (error := damaged(e, url)) is not None:
            raise error from None
        raise
    return catalog
