"""A test split small catalogs get: import and campaign create say how many test materials each
family has and name the families with none; the lab chooses a share, a minimum per family, or
names its test swatches, until a round has used the split."""

from __future__ import annotations

import json

import numpy as np
import pytest
from sqlalchemy import select
from typer.testing import CliRunner

from catalog.db import open_catalog
from catalog.models import Campaign, Event, Family, Material, Round, Setting
from catalog.splits import SplitRule, assign_splits, check_rule
from umat_al import io
from umat_al.cli import app

runner = CliRunner()
pytestmark = pytest.mark.both_backends


def cli(*args, db):
    return runner.invoke(app, [*args, "--db", str(db)], catch_exceptions=False)


@pytest.fixture
def db(db_url, tmp_path):
    r = cli("init", "--store", str(tmp_path / "lab.store"), "--runs", str(tmp_path / "lab.runs"), db=db_url)
    assert r.exit_code == 0, r.output
    return db_url


def scans(tmp_path, family: str, n: int, start: int = 0):
    """A folder of n small scans, codes FAMILY-0000…"""
    folder = tmp_path / f"{family}-{start}"
    folder.mkdir()
    rng = np.random.default_rng(start + len(family))
    for i in range(start, start + n):
        io.write_scan(folder / f"{family}-{i:04d}.png", rng.random((3, 16, 16)).astype(np.float32),
                      datetime="2026:01:01 00:00:00")
    return folder


def import_family(tmp_path, family, n, *options, db, start=0):
    r = cli("import", "scans", str(scans(tmp_path, family, n, start)), "--family", family, *options, db=db)
    assert r.exit_code == 0, r.output
    return r


def family_tests(db) -> dict[str, int]:
    with open_catalog(str(db)) as cat, cat.session() as s:
        rows = s.execute(select(Family.name, Material.split).join(Material.family)).all()
    out: dict[str, int] = {}
    for name, split in rows:
        out[name] = out.get(name, 0) + (split == "test")
    return out


def snapshot(db):
    """Everything a refused command must leave as it was."""
    with open_catalog(str(db)) as cat, cat.session() as s:
        return (sorted(s.execute(select(Material.code, Material.split)).all()),
                sorted(s.execute(select(Setting.name, Setting.value)).all()),
                s.scalar(select(Event.id).order_by(Event.id.desc()).limit(1)))


def start_a_round(db):
    cli("campaign", "create", "lab", db=db)
    with open_catalog(str(db)) as cat, cat.transaction(actor="test") as tx:
        camp = tx.session.scalar(select(Campaign))
        tx.session.add(Round(campaign_id=camp.id, index=0, budget=10.0, strategy=camp.strategy))


# --- the rule ------------------------------------------------------------------------------

@pytest.mark.parametrize("n,share,minimum,expected", [
    (5, 0.1, 0, 0), (5, 0.1, 1, 1), (1, 0.1, 1, 0), (2, 0.1, 3, 1), (40, 0.1, 1, 4), (5, 0.4, 0, 2)])
def test_the_rule_keeps_one_material_in_the_pool(n, share, minimum, expected):
    assert SplitRule(share, minimum).target(n) == expected


def test_a_minimum_gives_a_small_family_its_test_material(catalog):
    with catalog.session() as s:
        fam = s.scalar(select(Family).where(Family.name == "leather"))
        new = [Material(code=f"L{i}", family=fam) for i in range(5)]
        s.add_all(new)
        assign_splits(s, new, rule=SplitRule(0.1, 1))
        s.commit()
        assert sum(m.split == "test" for m in new) == 1


@pytest.mark.parametrize("share,minimum", [(1.5, None), (-0.1, None), (float("nan"), None), (None, -1)])
def test_a_rule_outside_its_range_is_refused(share, minimum):
    with pytest.raises(ValueError, match="test share|test minimum"):
        check_rule(share, minimum)


# --- saying it -----------------------------------------------------------------------------

def test_import_says_how_many_test_materials_each_family_has(db, tmp_path):
    import_family(tmp_path, "jersey", 12, db=db)
    r = import_family(tmp_path, "leather", 5, db=db)
    assert "test split: 1 of 17 materials" in r.output
    assert "jersey 1/12" in r.output and "leather 0/5" in r.output
    assert "warning: no test materials in leather (5 materials)" in r.output
    assert "--test-min 1" in r.output  # what to do about it


def test_import_json_holds_the_split(db, tmp_path):
    r = cli("import", "scans", str(scans(tmp_path, "pile", 3)), "--family", "pile", "--json", db=db)
    assert r.exit_code == 0, r.output
    doc = json.loads(r.stdout)
    assert doc["test_split"]["families"] == {"pile": {"materials": 3, "test": 0}}
    assert doc["test_split"]["families_without_test"] == ["pile"]


def test_campaign_create_names_the_families_without_test_materials(db, tmp_path):
    import_family(tmp_path, "satin", 20, db=db)
    import_family(tmp_path, "rib", 4, db=db)
    r = cli("campaign", "create", "lab", db=db)
    assert r.exit_code == 0, r.output
    assert "test split: 2 of 24 materials" in r.output and "satin 2/20" in r.output
    assert "warning: no test materials in rib (4 materials)" in r.output


def test_no_warning_where_every_family_has_test_materials(db, tmp_path):
    r = import_family(tmp_path, "twill", 10, db=db)
    assert "twill 1/10" in r.output and "warning" not in r.output


# --- choosing it ---------------------------------------------------------------------------

def test_test_min_at_import_is_recorded_for_later_imports(db, tmp_path):
    r = import_family(tmp_path, "leather", 5, "--test-min", "1", db=db)
    assert "leather 1/5" in r.output and "warning" not in r.output
    import_family(tmp_path, "pile", 3, db=db)  # no option: the recorded rule
    assert family_tests(db) == {"leather": 1, "pile": 1}


def test_test_share_at_import(db, tmp_path):
    import_family(tmp_path, "crepe", 10, "--test-share", "0.3", db=db)
    assert family_tests(db) == {"crepe": 3}


def test_split_rule_tops_up_the_families_already_imported(db, tmp_path):
    import_family(tmp_path, "leather", 5, db=db)
    import_family(tmp_path, "jersey", 30, db=db)
    r = cli("split", "rule", "--test-min", "2", db=db)
    assert r.exit_code == 0, r.output
    assert family_tests(db) == {"leather": 2, "jersey": 3}  # never fewer than before
    r = cli("split", "show", "--json", db=db)
    assert json.loads(r.stdout)["rule"] == {"share": 0.1, "minimum": 2}


def test_split_set_names_the_test_swatches(db, tmp_path):
    import_family(tmp_path, "leather", 5, db=db)
    r = cli("split", "set", "leather-0001", "leather-0003", "--test", db=db)
    assert r.exit_code == 0, r.output
    assert "2 materials moved to test" in r.output and "warning" not in r.output
    assert family_tests(db) == {"leather": 2}
    assert cli("split", "set", "leather-0003", "--pool", db=db).exit_code == 0
    assert family_tests(db) == {"leather": 1}
    with open_catalog(str(db)) as cat, cat.session() as s:
        assert s.scalar(select(Event.subject).where(Event.kind == "split.set").order_by(Event.id.desc())
                        .limit(1)) == "leather-0003"


def test_split_set_is_refused_once_a_round_has_used_the_split(db, tmp_path):
    import_family(tmp_path, "leather", 5, db=db)
    start_a_round(db)
    before = snapshot(db)
    r = cli("split", "set", "leather-0001", "--test", db=db)
    assert r.exit_code == 3
    line, = r.output.strip().splitlines()
    assert "round 0 of campaign 'lab' has used the split" in line and "nothing was changed" in line
    assert cli("split", "rule", "--test-min", "1", db=db).exit_code == 3
    assert snapshot(db) == before


def test_after_a_round_the_warning_says_the_split_is_fixed(db, tmp_path):
    import_family(tmp_path, "leather", 5, db=db)
    start_a_round(db)
    r = cli("split", "show", db=db)
    assert r.exit_code == 0, r.output
    assert "the split is fixed: round 0 of campaign 'lab'" in r.output


# --- bad input: one line, non-zero exit, nothing changed -----------------------------------

@pytest.mark.parametrize("args,says", [
    (["import", "scans", "{scans}", "--family", "pile", "--test-share", "1.5"], "test share 1.5 must be within [0, 1]"),
    (["import", "scans", "{scans}", "--family", "pile", "--test-share", "nan"], "test share nan"),
    (["import", "scans", "{scans}", "--family", "pile", "--test-min", "-1"], "test minimum -1"),
    (["split", "rule", "--test-share", "-0.2"], "test share -0.2"),
    (["split", "rule"], "give --test-share, --test-min or both"),
    (["split", "set", "leather-0001", "nope-1", "--test"], "no material with code 'nope-1'"),
    (["split", "set", "leather-0001"], "--test or --pool"),
])
def test_bad_input_is_one_line_and_changes_nothing(db, tmp_path, args, says):
    import_family(tmp_path, "leather", 5, db=db)
    before = snapshot(db)
    folder = str(scans(tmp_path, "pile", 3))
    r = cli(*[folder if a == "{scans}" else a for a in args], db=db)
    assert r.exit_code != 0
    line, = r.output.strip().splitlines()
    assert line.startswith("error:") and says in line, r.output
    assert snapshot(db) == before
