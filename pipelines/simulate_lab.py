"""A simulated gonioreflectometer: reveal, from a library folder, exactly the requested measurements.

A library folder (as `umat-al synth` writes it, or any folder whose manifest lists the maps
of every material) holds every material's measured maps.  `simulate_lab` imports the maps of
the materials the campaign currently requests (and of no other), through the same
`pipelines.importing.import_measurements` a curator uses, so its requests become measured
and the next `umat-al round run` can train on them.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass, field
from pathlib import Path

from sqlalchemy import select

from catalog.db import Catalog
from catalog.models import Material, Round, Selection
from pipelines.campaigns import get_campaign
from pipelines.importing import import_measurements
from umat_al.errors import BadManifest, UmatError

INSTRUMENT = "simulated gonioreflectometer"


@dataclass
class LabSummary:
    campaign: str
    requested: list[str] = field(default_factory=list)
    imported: list[str] = field(default_factory=list)
    already_measured: list[str] = field(default_factory=list)

    def as_dict(self) -> dict:
        return dict(self.__dict__)


def requested_codes(cat: Catalog, campaign: str | None) -> tuple[str, list[str]]:
    """(campaign name, codes of its requested selections, by round then rank)."""
    with cat.session() as s:
        camp = get_campaign(s, campaign)
        codes = list(s.scalars(select(Material.code).join(Selection, Selection.material_id == Material.id)
                               .join(Round, Selection.round_id == Round.id)
                               .where(Round.campaign_id == camp.id, Selection.status == "requested")
                               .order_by(Round.index, Selection.rank)))
        return camp.name, list(dict.fromkeys(codes))


def simulate_lab(cat: Catalog, library: str | Path, *, campaign: str | None = None,
                 actor: str = "simulate-lab") -> LabSummary:
    """Import the library's measurements of the campaign's requested materials (all or none)."""
    library = Path(library)
    manifest = library / "manifest.csv" if library.is_dir() else library
    if not manifest.is_file():
        raise BadManifest(f"{manifest}: no such manifest; --library is a folder with manifest.csv "
                          f"(make one with `umat-al synth --out DIR`)")
    name, codes = requested_codes(cat, campaign)
    summary = LabSummary(campaign=name, requested=codes)
    if not codes:
        return summary
    with open(manifest, newline="", encoding="utf-8-sig") as fh:
        rows = {(r.get("code") or "").strip(): r for r in csv.DictReader(fh)}
    missing = [c for c in codes if c not in rows or not (rows[c].get("maps") or "").strip()]
    if missing:
        raise UmatError(f"{manifest}: no maps for {len(missing)} requested material(s): {', '.join(missing)}; "
                        f"nothing was imported")
    paths = [manifest.parent / rows[c]["maps"].strip() for c in codes]
    result = import_measurements(cat, paths, manifest=manifest, codes=codes, instrument=INSTRUMENT, actor=actor)
    summary.imported = list(result.added)
    summary.already_measured = list(result.present)
    return summary
