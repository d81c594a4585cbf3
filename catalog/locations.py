"""Where a catalog's files live (the store, the runs folder), recorded in the catalog itself.

`umat-al init` records both in the `settings` table, so every user and every cron job of one
catalog uses the same folders, whatever directory they run in.  A command uses the first of:
what it was told (`--store`; `init --runs`), the environment (`UMAT_AL_STORE`, `UMAT_AL_RUNS`),
the record, the default (`NAME.store/`, `NAME.runs/` beside a SQLite file `NAME.db`, else
`./umat-al.store`, `./umat-al.runs`: what a catalog from before the record uses).

Recorded paths are absolute, except that a folder inside a SQLite file's own folder is recorded
relative to that folder, so a copied or moved catalog folder keeps using its own files.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path

from sqlalchemy import Connection, delete, inspect, select
from sqlalchemy.engine import make_url
from sqlalchemy.exc import ArgumentError

from catalog.models import Setting

STORE = "store"
RUNS = "runs"
KINDS = (STORE, RUNS)
ENV = {STORE: "UMAT_AL_STORE", RUNS: "UMAT_AL_RUNS"}

Locations = Mapping[str, Path]


def sqlite_file(url: str) -> Path | None:
    """The file behind a SQLite URL; None for other backends, in-memory databases and non-URLs."""
    try:
        parsed = make_url(url)
    except (ArgumentError, ValueError):  # catalog.db.make_engine says what is wrong with it
        return None
    if parsed.get_backend_name() != "sqlite":
        return None
    database = parsed.database or ""
    if database in ("", ":memory:") or database.startswith("file:"):
        return None
    return Path(database)


def default(url: str, kind: str) -> Path:
    """`X.store/` or `X.runs/` beside the SQLite file `X.db`; `umat-al.store` or `umat-al.runs` otherwise."""
    path = sqlite_file(url)
    return path.with_suffix(f".{kind}") if path is not None else Path(f"umat-al.{kind}")


def choose(url: str, kind: str, given: str | os.PathLike[str] | None, recorded: Locations) -> Path:
    """The folder of `kind` to use: `given`, else $UMAT_AL_STORE/$UMAT_AL_RUNS, else recorded, else the default."""
    if given:
        return Path(given)
    if os.environ.get(ENV[kind]):
        return Path(os.environ[ENV[kind]])
    return recorded.get(kind) or default(url, kind)


def _base(url: str) -> Path | None:
    path = sqlite_file(url)
    return Path(os.path.abspath(path)).parent if path is not None else None


def _as_recorded(url: str, path: Path) -> str:
    path = Path(os.path.abspath(path))
    base = _base(url)
    return str(path.relative_to(base)) if base is not None and path.is_relative_to(base) else str(path)


def _from_record(url: str, value: str) -> Path:
    path = Path(value)
    return path if path.is_absolute() else (_base(url) or Path.cwd()) / path


def read(connection: Connection, url: str) -> dict[str, Path]:
    """The recorded locations, as absolute paths; {} for a catalog that records none."""
    if not inspect(connection).has_table(Setting.__tablename__):
        return {}
    rows = connection.execute(select(Setting.name, Setting.value).where(Setting.name.in_(KINDS)))
    return {name: _from_record(url, value) for name, value in rows}


def record(connection: Connection, url: str, locations: Locations) -> None:
    """Record `locations` (run it in the transaction that holds the migration lock)."""
    values = {kind: _as_recorded(url, path) for kind, path in locations.items()}
    connection.execute(delete(Setting).where(Setting.name.in_(list(values))))
    connection.execute(Setting.__table__.insert(), [{"name": k, "value": v} for k, v in values.items()])
