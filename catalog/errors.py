"""Exceptions from the catalog.  The CLI turns each into one line and `exit_code`."""


class CatalogError(Exception):
    """Base for catalog problems caused by input or state, not by bugs."""

    exit_code = 3


class UnknownRevision(CatalogError):
    """The database is at an Alembic revision this version of UMat-AL does not know."""


class NotInitialised(CatalogError):
    """The database has no UMat-AL schema yet: run `umat-al init`."""


class CatalogConflict(CatalogError):
    """A write would contradict what the catalog holds (e.g. same code, different content)."""


class UnknownFamily(CatalogError):
    """A family name that is not in the catalog."""


class UnknownMaterial(CatalogError):
    """A material code that is not in the catalog."""


class MaterialInUse(CatalogConflict):
    """An edit of a material that would change what a round that used it means (catalog.material_edits)."""


class StoreCorrupt(CatalogError):
    """A stored file is missing or its bytes do not match its sha256 name."""


class StoreWriteFailed(CatalogError):
    """The store could not be written (disk full, quota, read-only, I/O error); nothing was kept."""

    exit_code = 74  # sysexits EX_IOERR


class CatalogUnavailable(CatalogError):
    """The database cannot be opened or reached (bad path, permissions, server down)."""


class BadName(CatalogError):
    """A code, family or campaign name outside the allowed set (catalog.names), or a path it would escape."""

    exit_code = 2


class CatalogReadOnly(CatalogError):
    """The catalog cannot be written: a read-only file, folder or mount, or a read-only database session."""


class CatalogLocked(CatalogError):
    """Another process held the catalog's write lock past the wait; nothing was changed."""


class CatalogWriteFailed(CatalogError):
    """The catalog's database could not be written for lack of space or an I/O error; nothing was changed."""

    exit_code = 74  # sysexits EX_IOERR, as StoreWriteFailed
