"""The catalog's per-map columns, read and written through the map registry (`umat_al.maps.MAPS`).

A map's mean σ lives in the `scores` table's `MapKind.score_column`, its stored file's sha256 in
the `measurements` table's `MapKind.file_column`; nothing else in the pipelines spells those
column names.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

from catalog.models import Measurement, Score
from umat_al.maps import MAPS


def score_columns(sigma: Mapping[str, float]) -> dict[str, float]:
    """{map name: mean σ} → the Score row's keyword arguments."""
    return {m.score_column: sigma[m.name] for m in MAPS}


def score_sigmas(score: Score) -> dict[str, float]:
    """A Score row's per-map mean σ, keyed by map name."""
    return {m.name: getattr(score, m.score_column) for m in MAPS}


def measurement_columns(hashes: Sequence[str]) -> dict[str, str]:
    """The sha256 of each map's file (registry order) → the Measurement row's keyword arguments."""
    return {m.file_column: sha for m, sha in zip(MAPS, hashes, strict=True)}


def measurement_hashes(measurement: Measurement) -> tuple[str, ...]:
    """A Measurement row's map-file hashes, in registry order (all equal for one EXR)."""
    return tuple(getattr(measurement, m.file_column) for m in MAPS)
