"""Manifest CSVs (a library's, an import's): the checks of a header that every reader shares."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from umat_al.errors import BadManifest


def check_columns(manifest: Path, fieldnames: Sequence[str] | None) -> None:
    """BadManifest naming a column that the header of `manifest` holds twice: a CSV reader would
    keep the last of them and silently drop the other (a row read under another row's code).
    Names are compared without surrounding spaces; unnamed columns (trailing commas) are ignored."""
    seen: set[str] = set()
    for name in fieldnames or ():
        key = name.strip()
        if not key:
            continue
        if key in seen:
            raise BadManifest(f"{manifest}: the header has the column {key!r} twice; give each column once")
        seen.add(key)
