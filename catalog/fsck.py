"""Check that the catalog's rows and the store's files agree.  Read-only: it changes nothing."""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from sqlalchemy import select

from catalog.errors import StoreCorrupt
from catalog.models import Checkpoint, Measurement, Scan, Score

if TYPE_CHECKING:
    from catalog.db import Catalog

#: (model, hash column) pairs: every column holding a store hash.
REFERENCES = (
    (Scan, "sha256"),
    (Measurement, "normals_sha256"),
    (Measurement, "roughness_sha256"),
    (Measurement, "specular_sha256"),
    (Score, "map_sha256"),
    (Checkpoint, "sha256"),
)


@dataclass
class FsckReport:
    """What `fsck` found.  `missing`/`corrupt` hold (sha256, where) with where = "table.column id=N"."""

    checked: int = 0
    missing: list[tuple[str, str]] = field(default_factory=list)
    corrupt: list[tuple[str, str]] = field(default_factory=list)
    orphans: list[str] = field(default_factory=list)
    temp_files: list[Path] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        """No referenced file is missing or corrupt (orphans and temp files are harmless)."""
        return not self.missing and not self.corrupt


def referenced_hashes(catalog: Catalog) -> dict[str, list[str]]:
    """Every hash the catalog points at, with where each is referenced from."""
    where: dict[str, list[str]] = defaultdict(list)
    with catalog.session() as session:
        for model, column in REFERENCES:
            attr = getattr(model, column)
            rows = session.execute(select(model.id, attr).where(attr.is_not(None)).order_by(model.id))
            for row_id, sha in rows:
                where[sha].append(f"{model.__tablename__}.{column} id={row_id}")
    return dict(where)


def fsck(catalog: Catalog) -> FsckReport:
    """Verify every referenced file exists with the right bytes; list unreferenced files.

    Each distinct hash is read (streamed) once; `checked` counts distinct hashes.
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
    report.orphans = [sha for sha in catalog.store.hashes() if sha not in references]
    report.temp_files = catalog.store.temp_files()
    return report
