"""Check that the catalog's rows and the files they point to agree.

Store files are checked by their hash name; files the catalog points to outside the store (a
round's model weights and report in the runs folder) are handed in by the caller as `Outside`
entries, since where they live is the pipelines' business.  Read-only unless `repair`: then the temp
files that killed writes left in the store are removed (nothing else is ever changed).
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from sqlalchemy import select

from catalog.errors import StoreCorrupt
from catalog.models import Measurement, Scan, Score
from catalog.store import sha256_file

if TYPE_CHECKING:
    from catalog.db import Catalog

#: (model, hash column) pairs: every column holding a store hash.
REFERENCES = (
    (Scan, "sha256"),
    (Measurement, "normals_sha256"),
    (Measurement, "roughness_sha256"),
    (Measurement, "specular_sha256"),
    (Score, "map_sha256"),
)


@dataclass(frozen=True)
class Outside:
    """A file the catalog points to outside the store, the sha256 it must have (None: it must only
    exist, a file that is rewritten such as a round's report), and which row says so."""

    path: Path
    sha256: str | None
    where: str  # "checkpoints.sha256 id=3"


@dataclass
class FsckReport:
    """What `fsck` found.  `missing`/`corrupt` hold (sha256, where) with where = "table.column id=N"
    (and the file's path, for files outside the store).  `temp_files` are all the store's temp files;
    `stale_temp_files` those no live write holds, removed by `fsck(..., repair=True)` (`removed`)."""

    checked: int = 0
    missing: list[tuple[str, str]] = field(default_factory=list)
    corrupt: list[tuple[str, str]] = field(default_factory=list)
    orphans: list[str] = field(default_factory=list)
    temp_files: list[Path] = field(default_factory=list)
    stale_temp_files: list[Path] = field(default_factory=list)
    removed: list[Path] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        """No referenced file is missing or corrupt (orphans and temp files are harmless)."""
        return not self.missing and not self.corrupt


def referenced_hashes(catalog: Catalog) -> dict[str, list[str]]:
    """Every store hash the catalog points at, with where each is referenced from."""
    where: dict[str, list[str]] = defaultdict(list)
    with catalog.session() as session:
        for model, column in REFERENCES:
            attr = getattr(model, column)
            rows = session.execute(select(model.id, attr).where(attr.is_not(None)).order_by(model.id))
            for row_id, sha in rows:
                where[sha].append(f"{model.__tablename__}.{column} id={row_id}")
    return dict(where)


def _hash_of(path: Path) -> str | None:
    """The sha256 of the file at `path`; None if it cannot be read."""
    try:
        return sha256_file(path)
    except OSError:
        return None


def fsck(catalog: Catalog, *, outside: Iterable[Outside] = (), repair: bool = False) -> FsckReport:
    """Verify every referenced file exists with the right bytes, in the store and `outside` it;
    list unreferenced store files and temp files.  With `repair`, remove the stale temp files.

    Each distinct hash is read (streamed) once; `checked` counts distinct store hashes and outside files.
    """
    report = FsckReport()
    references = referenced_hashes(catalog)
    for sha in sorted(references):
        report.checked += 1
        try:
            if not catalog.store.has(sha):
                report.missing.extend((sha, w) for w in references[sha])
                continue
            catalog.store.verify(sha)
        except (StoreCorrupt, ValueError):
            report.corrupt.extend((sha, w) for w in references[sha])
    for ref in outside:
        report.checked += 1
        where = f"{ref.where} ({ref.path})"
        if not ref.path.is_file():
            report.missing.append((ref.sha256, where))
        elif ref.sha256 is not None and _hash_of(ref.path) != ref.sha256:
            report.corrupt.append((ref.sha256, where))
    report.orphans = [sha for sha in catalog.store.hashes() if sha not in references]
    report.temp_files = catalog.store.temp_files()
    report.stale_temp_files = catalog.store.sweep(dry_run=True)
    if repair:
        report.removed = catalog.store.sweep()
    return report
