"""simulate-lab imports exactly the requested measurements, however the library's manifest is laid out."""

from __future__ import annotations

import csv
import shutil

import pytest

from sqlalchemy import select

from catalog.models import Material, Measurement
from test_rounds import cli, make_lab, manifest_rows, selections

pytestmark = pytest.mark.slow  # trains models: `./run test -m "not slow"` leaves it out


def test_rows_sharing_a_maps_file_bring_only_the_requested_one(tmp_path, library):
    cat = make_lab(tmp_path, library)
    assert cli(cat, "round", "run").exit_code == 0  # the cold start requests 6
    requested = {code for _, code, _, status in selections(cat) if status == "requested"}
    with cat.session() as s:
        measured = set(s.scalars(select(Material.code).join(Measurement)))
    rows = manifest_rows(library)
    asked = sorted(requested)[0]
    bystander = next(c for c in sorted(rows) if c not in requested | measured)
    shared = tmp_path / "shared"
    shutil.copytree(library / "maps", shared / "maps")  # a copy: links out of the folder are refused
    with open(shared / "manifest.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=["code", "family", "scan", "maps"], extrasaction="ignore")
        w.writeheader()
        w.writerows(dict(rows[c], maps=rows[asked]["maps"]) if c == bystander else rows[c] for c in sorted(rows))
    r = cli(cat, "simulate-lab", "--library", str(shared))
    assert r.exit_code == 0, r.output
    with cat.session() as s:
        now = set(s.scalars(select(Material.code).join(Measurement)))
    assert now - measured == requested and bystander not in now
