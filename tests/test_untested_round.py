"""A library too small for a test split (2 materials per family): every round is evaluated on 0
test materials, and `round run` and the round report say so instead of showing numbers of nothing."""

from __future__ import annotations

import json

import pytest

from sqlalchemy import update

from catalog.models import Material
from test_rounds import TEST_FAMILIES, cli, make_lab, manifest_rows

pytestmark = pytest.mark.slow  # trains models: `./run test -m "not slow"` leaves it out


def test_a_round_without_test_materials_warns_and_its_report_says_so(tmp_path, library):
    rows = manifest_rows(library)
    test = {next(c for c in sorted(rows) if rows[c]["family"] == f) for f in TEST_FAMILIES}
    cat = make_lab(tmp_path, library, budgets=(100,), steps=2, measured_pool=tuple(sorted(set(rows) - test)))
    with cat.session() as s:  # what the split gives 28 materials over 14 families: no test material
        s.execute(update(Material).values(split="pool"))
    r = cli(cat, "round", "run")
    assert r.exit_code == 0, r.output
    flat = " ".join(r.output.split())
    assert "evaluated on 0 test materials" in flat
    assert "warning: round 0 was evaluated on 0 test materials" in flat and "no metric says how good" in flat
    report = cli(cat, "report")
    assert report.exit_code == 0, report.output
    (html_path,) = tmp_path.rglob("report.html")
    html = html_path.read_text()
    assert 'id="untested-banner"' in html and "evaluated on 0 test materials" in " ".join(html.split())
    data = json.loads(html_path.with_name("report.json").read_text())
    assert data["untested"] is True and "L_BRDF on 0 test materials" in data["summary"]
