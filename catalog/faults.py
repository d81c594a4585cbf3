"""What a database error means to whoever ran the command: one line, for the faults they can fix.

`explain` turns a driver's error into a CatalogError naming the catalog and what to do, or
None where it is not one of these (the error then goes on as it was).  catalog.db calls it
from every engine's `handle_error` event, so every command, reading or writing, says the same:

- SQLite: not a database; damaged; read-only (the file, its folder, or a read-only mount);
  locked by another writer past the busy timeout; disk full or failing; not openable (a
  directory, or a folder this user cannot write, where WAL mode must create `NAME-shm` to read);
- PostgreSQL: a read-only session (`default_transaction_read_only`, a standby); disk full; a
  lock not granted within `lock_timeout`.
"""

from __future__ import annotations

import os
from pathlib import Path

from catalog.errors import CatalogError, CatalogLocked, CatalogReadOnly, CatalogUnavailable, CatalogWriteFailed

#: PostgreSQL's SQLSTATEs of the faults above.
PG_READ_ONLY, PG_DISK_FULL, PG_LOCK_NOT_AVAILABLE = "25006", "53100", "55P03"
READS_STILL_WORK = "commands that only read it still work"


def mounted_read_only(folder: Path) -> bool:
    """Whether `folder` lies on a file system mounted read-only (no one can write there)."""
    try:
        return bool(os.statvfs(folder).f_flag & os.ST_RDONLY)
    except OSError:
        return False


def explain(orig: BaseException | None, where: str, path: Path | None, *, wait_s: float) -> CatalogError | None:
    """The CatalogError that driver error `orig` means for the catalog named `where` (its SQLite
    file `path`, None on PostgreSQL; `wait_s`, how long SQLite waits for a lock), or None."""
    code = getattr(orig, "sqlite_errorname", None)
    if code is not None:
        return _sqlite(code, orig, where, path, wait_s)
    state = getattr(orig, "sqlstate", None)
    if state == PG_READ_ONLY:
        return CatalogReadOnly(f"{where}: the database session is read-only (default_transaction_read_only, or a "
                               f"standby server); nothing was changed; {READS_STILL_WORK}: to change it, connect to "
                               f"the primary server as a user who may write")
    if state == PG_DISK_FULL:
        return CatalogWriteFailed(f"{where}: the database server's disk is full; nothing was changed: free some "
                                  f"space there and run it again")
    if state == PG_LOCK_NOT_AVAILABLE:
        return CatalogLocked(f"{where}: another session held a lock past lock_timeout; nothing was changed; "
                             f"try again when it is done")
    return None


def _sqlite(code: str, orig: BaseException, where: str, path: Path | None, wait_s: float) -> CatalogError | None:
    if code == "SQLITE_NOTADB":
        return CatalogUnavailable(f"{where}: not a SQLite database ({orig}); pass the catalog's file with --db")
    if code.startswith("SQLITE_CORRUPT"):
        return CatalogUnavailable(f"{where}: the database file is damaged ({orig}); restore it from a backup "
                                  "(or pass another --db)")
    if code.startswith("SQLITE_READONLY"):
        return CatalogReadOnly(f"{where}: the catalog is read-only here ({_read_only_why(path)}); nothing was "
                               f"changed; {READS_STILL_WORK}: to change it, get write access or use a writable copy")
    if code.startswith(("SQLITE_BUSY", "SQLITE_LOCKED")):
        return CatalogLocked(f"{where}: another process held the catalog's write lock (waited up to {wait_s:g} s); "
                             f"nothing was changed; try again when it is done")
    if code == "SQLITE_FULL" or code.startswith("SQLITE_IOERR"):
        return CatalogWriteFailed(f"{where}: {orig} (the disk is full, over a limit, or failing); nothing was "
                                  f"changed: free some space there and run it again")
    if code.startswith("SQLITE_CANTOPEN") and path is not None:
        return _cannot_open(where, path)
    return None


def _read_only_why(path: Path | None) -> str:
    if path is None:
        return "SQLite opened it read-only"
    folder = path.absolute().parent
    if mounted_read_only(folder):
        return f"{folder} is on a read-only mount"
    if path.exists() and not os.access(path, os.W_OK):
        return "the file is read-only for this user"
    if not os.access(folder, os.W_OK):
        return f"its folder {folder} is read-only for this user, and SQLite writes {path.name}-wal beside it"
    return "SQLite opened it read-only"


def _cannot_open(where: str, path: Path) -> CatalogError | None:
    folder = path.absolute().parent
    if path.is_dir():
        return is_a_directory(path)
    if not folder.is_dir():
        return CatalogUnavailable(f"{where}: its folder {folder} does not exist; pass the catalog's file with --db")
    if path.exists() and not os.access(path, os.R_OK):
        return CatalogUnavailable(f"{where}: this user may not read the catalog file (permissions)")
    if path.exists() and not os.access(folder, os.W_OK):
        return CatalogReadOnly(f"{where}: cannot be read here: the catalog is in WAL mode, and SQLite must create "
                               f"{path.name}-shm beside it to read it, but its folder {folder} is read-only for this "
                               f"user; get write access to the folder (as the catalog's writers have), or read a copy")
    return None


def is_a_directory(path: Path) -> CatalogUnavailable:
    """The error for a --db / UMAT_AL_DB that names a directory."""
    return CatalogUnavailable(f"{path}: is a directory, not a catalog file; pass the catalog's file (for example "
                              f"{path / 'umat-al.db'}) with --db or UMAT_AL_DB")
