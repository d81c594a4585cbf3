"""What curators type: `next`, `skip`, `simulate-lab`, `round status`, on a cold-started campaign."""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path

import pytest
from sqlalchemy import func, select

from catalog.models import Material, Measurement, Selection
from pipelines.campaigns import create_campaign
from test_rounds import cli, counts, make_lab, manifest_rows, selections

pytestmark = pytest.mark.slow  # trains models: `./run test -m "not slow"` leaves it out


@pytest.fixture
def lab(tmp_path, library):
    cat = make_lab(tmp_path, library)
    r = cli(cat, "round", "run")
    assert r.exit_code == 0, r.output
    yield cat
    cat.close()


def worklist(cat, *args):
    r = cli(cat, "next", "--format", "json", *args)
    assert r.exit_code == 0, r.output
    return json.loads(r.output)


def test_next_lists_the_requests_with_reasons_and_thumbnails(lab):
    items = worklist(lab)
    assert [i["rank"] for i in items] == [1, 2, 3, 4, 5, 6]
    assert [i["code"] for i in items] == [code for _, code, _, _ in selections(lab, 0)]
    for i in items:
        assert set(i) == {"code", "family", "rank", "sigma_brdf", "reason", "thumbnail", "round", "expected_l_brdf",
                          "expected_low", "expected_high"}
        assert i["sigma_brdf"] is None and i["reason"].startswith("cold start: seeded random pick")
        assert i["expected_l_brdf"] is None  # no model yet: nothing to read σ_BRDF with
        assert Path(i["thumbnail"]).is_file() and i["thumbnail"].endswith(f"round-0/thumbs/{i['code']}.png")


def test_next_as_csv_and_table(lab):
    r = cli(lab, "next", "--format", "csv", "--k", "3")
    assert r.exit_code == 0
    rows = list(csv.DictReader(io.StringIO(r.output)))
    assert [row["rank"] for row in rows] == ["1", "2", "3"]
    assert set(rows[0]) == {"code", "family", "rank", "sigma_brdf", "expected_l_brdf", "expected_low", "expected_high",
                            "reason", "thumbnail", "round"}
    table = cli(lab, "next")
    assert table.exit_code == 0 and rows[0]["code"] in table.output and "measure next" in table.output
    folder = str(Path(rows[0]["thumbnail"]).parent)
    flat = table.output.replace("\n", "").replace(" ", "")
    assert "thumbnails(scan|σ_BRDFmap):" in flat and folder.replace(" ", "") in flat  # named once, below
    assert table.output.count("round-0/thumbs") <= 1
    assert "expected L_BRDF" not in table.output  # the cold start has no model whose σ_BRDF to read


@pytest.mark.parametrize("args, message", [
    (["--k", "25"], "--k 25 is more than the 24 unmeasured pool materials"),
    (["--k", "0"], "at least 1"),
    (["--format", "xml"], "expected table, csv or json"),
])
def test_next_refuses_bad_requests(lab, args, message):
    r = cli(lab, "next", *args)
    assert r.exit_code == 2 and message in r.output


def test_skip_marks_a_request_and_keeps_the_reason(lab):
    code = worklist(lab)[2]["code"]
    r = cli(lab, "skip", code, "--reason", "swatch too small")
    assert r.exit_code == 0 and "picks a replacement" in r.output
    assert code not in [i["code"] for i in worklist(lab)]
    with lab.session() as s:
        sel = s.scalar(select(Selection).join(Material).where(Material.code == code))
        assert (sel.status, sel.status_reason) == ("skipped", "swatch too small")
    again = cli(lab, "skip", code, "--reason", "again")
    assert again.exit_code == 2 and "already skipped" in again.output


@pytest.mark.parametrize("code, message", [("nope-9999", "no material with code"),
                                           (None, "never requested")])
def test_skip_refuses_what_is_not_on_the_worklist(lab, library, code, message):
    if code is None:
        asked = {c for _, c, _, _ in selections(lab)}
        code = next(c for c in sorted(manifest_rows(library)) if c not in asked)
    before = counts(lab)
    r = cli(lab, "skip", code, "--reason", "x")
    assert r.exit_code == 2 and message in r.output
    assert counts(lab) == before


def test_simulate_lab_imports_exactly_the_requested(lab, library):
    skipped = worklist(lab)[0]["code"]
    assert cli(lab, "skip", skipped, "--reason", "lost").exit_code == 0
    wanted = {i["code"] for i in worklist(lab)}
    with lab.session() as s:
        before = set(s.scalars(select(Material.code).join(Measurement)))
    r = cli(lab, "simulate-lab", "--library", str(library))
    assert r.exit_code == 0 and "measured 5 requested material(s)" in r.output
    with lab.session() as s:
        after = set(s.scalars(select(Material.code).join(Measurement)))
        statuses = dict(s.execute(select(Material.code, Selection.status).join(Selection)).all())
    assert after - before == wanted
    assert statuses[skipped] == "skipped" and all(statuses[c] == "measured" for c in wanted)
    assert worklist(lab) == []
    assert "nothing requested" in cli(lab, "simulate-lab", "--library", str(library)).output


def test_simulate_lab_refuses_a_library_without_the_requested_maps(lab, library, tmp_path):
    rows = manifest_rows(library)
    missing = worklist(lab)[0]["code"]
    partial = tmp_path / "partial"
    partial.mkdir()
    (partial / "maps").symlink_to(library / "maps")
    with open(partial / "manifest.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=["code", "family", "scan", "maps"])
        w.writeheader()
        w.writerows({k: rows[c][k] for k in ("code", "family", "scan", "maps")} for c in rows if c != missing)
    before = counts(lab)
    r = cli(lab, "simulate-lab", "--library", str(partial))
    assert r.exit_code == 2 and missing in r.output and "nothing was imported" in r.output
    assert counts(lab) == before
    r = cli(lab, "simulate-lab", "--library", str(tmp_path / "nowhere"))
    assert r.exit_code == 2 and "manifest" in r.output


def test_round_status_says_what_it_waits_for(lab):
    st = json.loads(cli(lab, "round", "status", "--json").output)
    assert (st["campaign"], st["round"], st["state"], st["campaign_done"]) == ("lab", 0, "awaiting_labels", False)
    assert st["selections"] == {"requested": 6, "measured": 0, "skipped": 0}
    assert st["waiting_for"] == [i["code"] for i in worklist(lab)]
    assert st["lease"]["holder"] is None and st["labeled"] == 0 and st["pool"] == 24
    text = cli(lab, "round", "status").output
    assert "awaiting_labels" in text and "requests 6 open" in text


def test_a_second_campaign_needs_naming(lab):
    create_campaign(lab, "other", preset="tiny", steps=5)
    r = cli(lab, "next")
    assert r.exit_code == 2 and "say which with --campaign" in r.output
    assert cli(lab, "next", "--campaign", "lab", "--format", "json").exit_code == 0
    with lab.session() as s:
        assert s.scalar(select(func.count()).select_from(Selection)) == 6


def test_training_with_nothing_measured_is_a_clear_error(lab):
    for item in worklist(lab):
        assert cli(lab, "skip", item["code"], "--reason", "lab closed").exit_code == 0
    r = cli(lab, "round", "run")
    assert r.exit_code == 2
    assert "no measured pool material to train on" in r.output and "umat-al import measurements" in r.output
    st = json.loads(cli(lab, "round", "status", "--json").output)
    assert (st["round"], st["state"]) == (1, "training") and "NothingToTrain" in st["error"]
