"""A curator's corrections: `umat-al material set-family / rename / retire`, the history they leave in
the event log, the pool a retired material leaves, and the edits refused (one line, non-zero exit,
nothing changed) where a round used the material, or where the input is bad."""

from __future__ import annotations

import hashlib
import json

import pytest
from sqlalchemy import func, select
from typer.testing import CliRunner

from catalog.models import Campaign, Event, Family, Material, Round, Scan, Score, Selection
from catalog.errors import BadName
from pipelines import material_edits as edit_pipeline
from pipelines.campaigns import create_campaign, pool
from pipelines.jobs import test_split as split_of_round
from pipelines.workspace import round_dir
from umat_al.cli import app

pytestmark = pytest.mark.both_backends
runner = CliRunner()


def cli(catalog, *args):
    return runner.invoke(app, [*args, "--db", catalog.url.removeprefix("sqlite:///"),
                               "--store", str(catalog.store.root)], catch_exceptions=False)


def _sha(text: str) -> str:
    return hashlib.sha256(text.encode()).hexdigest()


def add_material(s, code, family="satin", *, split="pool"):
    m = Material(code=code, family_id=s.scalar(select(Family.id).where(Family.name == family)), split=split)
    s.add(m)
    s.flush()
    s.add(Scan(material_id=m.id, sha256=_sha(code), filename=f"{code}.tif", width=8, height=8, channels=3,
               bit_depth=16, color_space="linear"))
    s.flush()
    return m


@pytest.fixture
def lab(catalog):
    """Materials A, B, C (satin, pool) and T (satin, test); campaign `lab` with round 0 awaiting labels."""
    with catalog.session() as s:
        for code in "ABC":
            add_material(s, code)
        add_material(s, "T", split="test")
    camp = create_campaign(catalog, "lab", preset="tiny", steps=5)
    with catalog.session() as s:
        s.add(Round(campaign_id=camp.id, index=0, budget=10, strategy="sigma_brdf", state="awaiting_labels"))
    return catalog


def round0(s) -> Round:
    return s.scalar(select(Round).where(Round.index == 0))


def material_id(s, code) -> int:
    return s.scalar(select(Material.id).where(Material.code == code))


def snapshot(catalog):
    """Everything an edit could change: the materials, the selections and the event log's length."""
    with catalog.session() as s:
        mats = s.execute(select(Material.code, Family.name, Material.split, Material.retired_at).join(Family)
                         .order_by(Material.id)).all()
        sels = s.execute(select(Selection.material_id, Selection.status).order_by(Selection.id)).all()
        return mats, sels, s.scalar(select(func.count()).select_from(Event))


def events(catalog, kind):
    with catalog.session() as s:
        return [(e.subject, e.details) for e in s.scalars(select(Event).where(Event.kind == kind).order_by(Event.id))]


def refused(catalog, args, exit_code, *needles):
    before = snapshot(catalog)
    r = cli(catalog, *args)
    assert r.exit_code == exit_code, r.output
    assert len(r.output.strip().splitlines()) == 1, r.output
    for needle in needles:
        assert needle in r.output, r.output
    assert snapshot(catalog) == before
    return r.output


# --- what a curator can correct ----------------------------------------------------------------

def test_set_family_moves_an_unused_material_and_logs_it(lab):
    r = cli(lab, "material", "set-family", "A", "twill")
    assert r.exit_code == 0, r.output
    assert "A: family satin -> twill" in r.output
    with lab.session() as s:
        assert s.scalar(select(Family.name).join(Material).where(Material.code == "A")) == "twill"
        assert pool(s, s.scalar(select(Campaign))).family[material_id(s, "A")] == "twill"
    assert [(subj, d["before"], d["after"]) for subj, d in events(lab, "material.set_family")] == \
        [("A", "satin", "twill")]


def test_set_family_to_the_family_it_is_in_changes_nothing(lab):
    before = snapshot(lab)
    r = cli(lab, "material", "set-family", "A", "satin")
    assert r.exit_code == 0 and "nothing changed" in r.output, r.output
    assert snapshot(lab) == before


def test_rename_keeps_the_materials_rows_and_logs_the_old_code(lab):
    with lab.session() as s:
        old_id = material_id(s, "A")
    r = cli(lab, "material", "rename", "A", "A-0100")
    assert r.exit_code == 0 and "renamed A -> A-0100" in r.output, r.output
    with lab.session() as s:
        assert material_id(s, "A-0100") == old_id and material_id(s, "A") is None
        assert s.scalar(select(Scan.filename).where(Scan.material_id == old_id)) == "A.tif"
    assert [(subj, d["after"], d["material_id"]) for subj, d in events(lab, "material.rename")] == \
        [("A", "A-0100", old_id)]


def test_retire_leaves_the_pool_from_the_next_round_on_and_skips_its_requests(lab):
    with lab.session() as s:
        rnd, a = round0(s), material_id(s, "A")
        s.add(Selection(round_id=rnd.id, material_id=a, rank=1, score=1.0, status="requested"))
        s.add(Score(round_id=rnd.id, scan_id=s.scalar(select(Scan.id).where(Scan.material_id == a)),
                    sigma_brdf=-2.0, sigma_normals=0.1, sigma_rough=0.1, sigma_spec=0.1))
    r = cli(lab, "material", "retire", "A", "--reason", "imported under the wrong family")
    assert r.exit_code == 0, r.output
    assert "retired A" in r.output and "lab round 0" in r.output
    with lab.session() as s:
        camp = s.scalar(select(Campaign))
        now = pool(s, camp)
        assert a in now.family and a not in now.candidates()  # the round in progress keeps it, never picks it
        sel = s.scalar(select(Selection).where(Selection.material_id == a))
        assert (sel.status, sel.status_reason) == ("skipped", "retired: imported under the wrong family")
        assert s.scalar(select(func.count()).select_from(Score)) == 1  # the round's records stay
        s.add(Round(campaign_id=camp.id, index=1, budget=20, strategy="sigma_brdf", state="training"))
    with lab.session() as s:
        assert set(pool(s, s.scalar(select(Campaign))).code.values()) == {"B", "C"}
        assert s.scalar(select(Material.retired_reason).where(Material.id == a)) == "imported under the wrong family"
    [(subject, details)] = events(lab, "material.retire")
    assert subject == "A" and details["reason"] == "imported under the wrong family"
    assert details["requests_skipped"] == ["lab/0"]


def test_a_retired_material_is_not_in_a_new_campaigns_pool_and_is_listed_as_retired(lab):
    assert cli(lab, "material", "retire", "B").exit_code == 0
    listed = {r["code"]: r["retired"] for r in json.loads(cli(lab, "materials", "--json").output)}
    assert listed == {"A": False, "B": True, "C": False, "T": False}
    camp = create_campaign(lab, "later", preset="tiny", steps=5)
    with lab.session() as s:
        assert set(pool(s, s.get(Campaign, camp.id)).code.values()) == {"A", "C"}


def test_status_and_the_split_count_no_retired_material(lab):
    """`status` counts the materials in use and says how many are retired; the split's targets
    (new imports, `split show`) count only materials in use."""
    from catalog.splits import assign_splits, check_rule

    for code in "ABC":
        assert cli(lab, "material", "retire", code).exit_code == 0
    with lab.session() as s:  # 5 new satins: 6 in use with T at 20%, one test material (T): none more
        new = [add_material(s, code) for code in "DEFGH"]
        assign_splits(s, new, rule=check_rule(0.2, 0))  # counting the 3 retired: 9, two, one more
        s.commit()
        assert sorted(m.split for m in new) == ["pool"] * 5
    satin = next(r for r in json.loads(cli(lab, "status", "--json").output) if r["family"] == "satin")
    assert (satin["materials"], satin["pool"], satin["test"], satin["scans"], satin["retired"]) == (6, 5, 1, 6, 3)
    assert json.loads(cli(lab, "split", "show", "--json").output)["families"]["satin"] == {"materials": 6, "test": 1}


def test_an_untested_test_material_may_be_retired_and_leaves_the_test_split(lab, tmp_path):
    assert cli(lab, "material", "retire", "T", "--reason", "torn").exit_code == 0
    with lab.session() as s:
        ids, measured = split_of_round(lab, s, tmp_path)
    assert ids == set() and measured == []


# --- refused where a round used the material ---------------------------------------------------

def _scored(s, code):
    s.add(Score(round_id=round0(s).id, scan_id=s.scalar(select(Scan.id).join(Material).where(Material.code == code)),
                sigma_brdf=-2.0, sigma_normals=0.1, sigma_rough=0.1, sigma_spec=0.1))


def _picked(s, code):
    s.add(Selection(round_id=round0(s).id, material_id=material_id(s, code), rank=1, score=1.0, status="skipped",
                    status_reason="torn"))


def _evaluated(s, code):
    round0(s).metrics = {"test": {"l_brdf": 0.1}, "per_material": [{"code": code, "l_brdf": 0.1}]}


USES = {"scored": _scored, "picked": _picked, "was evaluated on": _evaluated}


@pytest.mark.parametrize("how", [*USES, "trained on"])
@pytest.mark.parametrize("edit", [("set-family", "twill"), ("rename", "NEW-1")])
def test_rename_and_set_family_are_refused_once_a_round_used_the_material(lab, how, edit):
    code = "T" if how == "was evaluated on" else "A"
    if how == "trained on":
        frozen = round_dir(lab, "lab", 0) / "data" / "train.json"
        frozen.parent.mkdir(parents=True)
        frozen.write_text(json.dumps({"codes": [code, "B"]}))
    else:
        with lab.session() as s:
            USES[how](s, code)
    out = refused(lab, ["material", edit[0], code, edit[1]], 3, "refused:", f"campaign lab round 0 {how} it",
                  "nothing was changed")
    assert "retire" in out


def test_retiring_a_test_material_a_round_was_evaluated_on_is_refused(lab):
    with lab.session() as s:
        _evaluated(s, "T")
    refused(lab, ["material", "retire", "T"], 3, "refused:", "was evaluated on", "another test set")


def test_a_pool_material_a_round_used_may_still_be_retired(lab):
    with lab.session() as s:
        _scored(s, "A")
        _picked(s, "A")
    assert cli(lab, "material", "retire", "A").exit_code == 0
    with lab.session() as s:
        assert s.scalar(select(func.count()).select_from(Selection)) == 1


# --- bad input ---------------------------------------------------------------------------------

@pytest.mark.parametrize("args", [("set-family", "NOPE", "twill"), ("rename", "NOPE", "X"), ("retire", "NOPE")])
def test_an_unknown_code_is_refused(lab, args):
    refused(lab, ["material", *args], 3, "no material with code 'NOPE'")


def test_an_unknown_family_is_refused_listing_the_known_ones(lab):
    refused(lab, ["material", "set-family", "A", "denim"], 3, "unknown family 'denim'", "twill")


@pytest.mark.parametrize("family", ["Twill", "twill weave", "", "1twill"])
def test_a_family_name_the_rules_refuse_is_bad_input(lab, family):
    refused(lab, ["material", "set-family", "A", family], 2, "family")


def test_renaming_to_a_code_that_exists_is_refused(lab):
    refused(lab, ["material", "rename", "A", "B"], 3, "'B' already exists")


def test_renaming_to_its_own_code_is_refused(lab):
    refused(lab, ["material", "rename", "A", "A"], 3, "already this material's code")


@pytest.mark.parametrize("new", ["../../../../../outside/pwned", "../A", "a b", ".A", "A/B", "x" * 129, "", "naïve", "A\x1b[31m"])
def test_renaming_to_a_code_the_rules_refuse_is_bad_input(lab, new):
    out = refused(lab, ["material", "rename", "A", new], 2, "code")
    assert "\x1b" not in out


def test_a_code_starting_with_a_dash_is_refused_too(lab):
    """The command line reads `-A` as an option; `-- -A` (or the pipeline) gets to the code rules."""
    before = snapshot(lab)
    with pytest.raises(BadName, match="starts with '-'"):
        edit_pipeline.rename(lab, "A", "-A")
    assert snapshot(lab) == before


def test_retiring_twice_is_refused_saying_when_and_why(lab):
    assert cli(lab, "material", "retire", "A", "--reason", "torn").exit_code == 0
    refused(lab, ["material", "retire", "A"], 3, "retired already", "torn")


# --- with real rounds ----------------------------------------------------------------------------

@pytest.mark.sqlite_only  # the rounds' side; the catalog's side runs on both backends above
def test_a_material_retired_while_requested_leaves_the_next_rounds_and_its_round_records_stay(
        tmp_path, library, backend):
    from test_rounds import TEST_FAMILIES, make_lab, selections

    cat = make_lab(tmp_path, library, backend)
    assert cli(cat, "round", "run").exit_code == 0  # the cold start requests 6
    retired = selections(cat, 0)[0][1]
    with cat.session() as s:
        before = pool(s, s.scalar(select(Campaign))).size
    r = cli(cat, "material", "retire", retired, "--reason", "imported under the wrong family")
    assert r.exit_code == 0 and "lab round 0" in r.output, r.output
    assert cli(cat, "simulate-lab", "--library", str(library)).exit_code == 0
    r = cli(cat, "round", "run")  # round 0 is done; round 1 trains without it, scores, selects
    assert r.exit_code == 0, r.output
    with cat.session() as s:
        assert s.scalar(select(Round).where(Round.index == 1)).metrics["n_train"] == 5
        assert pool(s, s.scalar(select(Campaign))).size == before - 1
    assert (0, retired, selections(cat, 0)[0][2], "skipped") in selections(cat, 0)  # round 0's record stays
    assert retired not in {code for _, code, _, _ in selections(cat, 1)}
    trained = json.loads((round_dir(cat, "lab", 1) / "data" / "train.json").read_text())["codes"][0]
    refused(cat, ["material", "rename", trained, "NEW-1"], 3, "campaign lab round 0 picked it (and 1 more uses)")
    with cat.session() as s:
        found = edit_pipeline.uses(cat, s, s.scalar(select(Material).where(Material.code == trained)))
    assert [str(u) for u in found] == ["campaign lab round 0 picked it", "campaign lab round 1 trained on it"]
    with cat.session() as s:
        tested = s.scalar(select(Material.code).join(Family).where(Material.split == "test",
                                                                   Family.name == TEST_FAMILIES[0]))
    refused(cat, ["material", "set-family", tested, "twill"], 3, "round 1 was evaluated on it")
    refused(cat, ["material", "retire", tested], 3, "another test set")
    cat.close()
