"""pipelines.api against the commands: the same numbers as their `--json` on the same catalog, the
same errors with the same messages, and its examples (the module's doctests, docs/api.md) run.

The rounds and the worklist are read from one module-scoped lab whose second round trains a tiny
model for 10 steps at 32 px (test_rounds.FAST), so that σ_BRDF and the expected L_BRDF are numbers;
the tests that write (skip, import) work on copies of it, or on catalogs of their own.
"""

from __future__ import annotations

import doctest
import json
import re
import shlex
from pathlib import Path

import pytest
from sqlalchemy import select

import pipelines.api
from catalog.db import init_catalog
from catalog.errors import CatalogError, NotInitialised, UnknownFamily, UnknownMaterial
from catalog.models import Checkpoint, Event, Round
from pipelines import api
from pipelines.campaigns import UnknownCampaign
from pipelines.importing import ImportRejected
from test_rounds import cli, clone, make_lab, manifest_rows
from umat_al.cli import app
from umat_al.errors import UmatError

DOCS = Path(__file__).parent.parent / "docs" / "api.md"
FLAGS = doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE


def cli_json(cat, *args):
    r = cli(cat, *args)
    assert r.exit_code == 0, r.output
    return json.loads(r.output)


def plain(value):
    """`value` as JSON data, as the commands print it (tuples become lists)."""
    return json.loads(json.dumps(value))


def same_error(cat, error: Exception, *args: str) -> None:
    """The command `args` fails with `error`'s message and exit code."""
    r = cli(cat, *args)
    line = " ".join(r.output.split())
    assert r.exit_code == error.exit_code and " ".join(str(error).split()) in line, (r.output, str(error))


@pytest.fixture(scope="module")
def lab_dir(tmp_path_factory, library):
    """A lab whose round 0 (cold start) is measured and whose round 1 is trained, scored and waits
    for its picks; 4 validation materials, so that round 1 calibrates σ_BRDF."""
    folder = tmp_path_factory.mktemp("api-lab")
    cat = make_lab(folder, library, settings={"val_min": 4})
    try:
        for args in (["round", "run"], ["simulate-lab", "--library", str(library)], ["round", "run"]):
            r = cli(cat, *args)
            assert r.exit_code == 0, r.output
    finally:
        cat.close()
    return folder


@pytest.fixture
def cat(lab_dir, tmp_path):
    """A copy of the module's lab, opened (a test may write to it)."""
    copy = clone(lab_dir, tmp_path)
    yield copy
    copy.close()


@pytest.fixture
def lab(cat):
    with api.open(cat.url, cat.store.root) as opened:
        yield opened


# --- the examples ------------------------------------------------------------------------------

def test_the_module_examples_run():
    failed, tried = doctest.testmod(pipelines.api, optionflags=FLAGS)
    assert tried >= 8 and failed == 0


def blocks(text: str) -> list[tuple[str, int, str]]:
    """(language, line, body) of each fenced block of a markdown page."""
    found = re.finditer(r"^```(\w*)\n(.*?)^```$", text, flags=re.MULTILINE | re.DOTALL)
    return [(m[1], text.count("\n", 0, m.start()) + 2, m[2]) for m in found]


def test_the_docs_page_runs(tmp_path, monkeypatch):
    """docs/api.md in an empty folder: its pycon blocks as doctests sharing one namespace, the
    `umat-al` lines of its sh blocks as commands."""
    from typer.testing import CliRunner

    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("UMAT_AL_DB", raising=False)
    namespace: dict = {}
    parser, runner = doctest.DocTestParser(), doctest.DocTestRunner(optionflags=FLAGS)
    ran = {"pycon": 0, "sh": 0}
    for lang, line, body in blocks(DOCS.read_text()):
        if lang == "pycon":
            test = parser.get_doctest(body, namespace, f"docs/api.md:{line}", str(DOCS), line)
            runner.run(test, clear_globs=False)
            namespace = test.globs
        elif lang == "sh":
            for command in body.splitlines():
                args = shlex.split(command, comments=True)
                if args[:1] == ["umat-al"]:
                    r = CliRunner().invoke(app, args[1:], catch_exceptions=False)
                    assert r.exit_code == 0, f"docs/api.md:{line}: {command}\n{r.output}"
        ran[lang] = ran.get(lang, 0) + 1
    assert runner.failures == 0 and runner.tries >= 20
    assert ran["pycon"] >= 8 and ran["sh"] >= 2


def test_the_docs_page_names_every_method():
    text = DOCS.read_text()
    methods = [name for name in vars(api.Lab) if not name.startswith("_") and callable(getattr(api.Lab, name))]
    assert [m for m in methods if f"lab.{m}(" not in text and m != "close"] == []
    assert "api.open(" in text


# --- reading: the same numbers as the commands' --json -------------------------------------------

def test_campaigns_are_campaign_list_json(cat, lab):
    assert plain([c.as_dict() for c in lab.campaigns()]) == cli_json(cat, "campaign", "list", "--json")
    assert plain(lab.campaign("lab").as_dict()) == cli_json(cat, "campaign", "list", "--json")[0]
    assert lab.campaign() == lab.campaigns()[0]  # the only campaign, as without --campaign
    info = lab.campaign("lab")
    assert (info.round, info.state, info.budget) == (1, "awaiting_labels", 25.0)
    assert api.headline(info.last_metrics).startswith("L_BRDF ")


def test_status_is_round_status_json(cat, lab):
    """The same dict as `round status --json`, the trainer's progress of a round in training included."""
    st = plain(lab.status("lab"))
    assert "training_progress" in st and st == cli_json(cat, "round", "status", "--json")


def test_rounds_are_the_recorded_rounds(cat, lab):
    records = lab.rounds("lab")
    brief = cli_json(cat, "round", "status", "--json")["rounds"]
    assert [r.index for r in records] == [b["index"] for b in brief] == [0, 1]
    for record, b in zip(records, brief):
        assert (record.budget, record.strategy, record.state, record.n_train, record.error) \
            == (b["budget"], b["strategy"], b["state"], b["n_train"], b["error"])
        assert (record.test.get("l_brdf"), record.test.get("angular_deg")) == (b["l_brdf"], b["angular_deg"])
        assert plain(record.timings) == b["timings"]
    cold, trained = records
    assert (cold.strategy, cold.test, cold.checkpoint, cold.headline) == ("cold_start", {}, None, "")
    with cat.session() as s:
        rnd = s.scalar(select(Round).where(Round.index == 1))
        ck = s.get(Checkpoint, rnd.checkpoint_id)
        assert trained.test == rnd.metrics["test"] and trained.n_validation == rnd.metrics["n_validation"] == 4
        assert (trained.checkpoint.sha256, trained.checkpoint.step, trained.checkpoint.preset) \
            == (ck.sha256, ck.step, "tiny")
    assert {"trivial_l_brdf", "skill_l_brdf", "trivial_angular_deg"} <= set(trained.test)
    assert Path(trained.checkpoint.path).is_dir() and trained.headline.startswith("L_BRDF ")
    assert trained.timings["train_s"] > 0 and trained.started_at and trained.finished_at is None  # awaits labels
    assert plain(trained.as_dict())["checkpoint"]["path"] == trained.checkpoint.path


def test_the_worklist_is_next_json(cat, lab):
    items = lab.worklist("lab")
    assert plain([i.as_dict() for i in items]) == cli_json(cat, "next", "--format", "json")
    assert plain([i.as_dict() for i in lab.worklist(k=3)]) == cli_json(cat, "next", "--format", "json", "--k", "3")
    assert len(items) == 6 and {i.round for i in items} == {1}
    for i in items:  # round 1 has a model and a calibration: numbers, each inside its interval
        assert i.sigma_brdf is not None and i.expected_low <= i.expected_l_brdf <= i.expected_high


@pytest.mark.parametrize("k", [0, 99])
def test_a_bad_k_is_the_commands_error(cat, lab, k):
    with pytest.raises(UmatError) as e:
        lab.worklist("lab", k=k)
    same_error(cat, e.value, "next", "--k", str(k))


def test_materials_are_materials_json(cat, lab):
    assert plain([m.as_dict() for m in lab.materials()]) == cli_json(cat, "materials", "--json")
    for kw, args in [({"family": "satin"}, ["--family", "satin"]), ({"labeled": True}, ["--labeled"]),
                     ({"labeled": False, "split": "pool"}, ["--unlabeled", "--split", "pool"]),
                     ({"split": "test"}, ["--split", "test"])]:
        assert plain([m.as_dict() for m in lab.materials(**kw)]) == cli_json(cat, "materials", "--json", *args)


def test_a_material_is_its_rows_and_its_rounds(cat, lab):
    rows = {r["code"]: r for r in cli_json(cat, "materials", "--json")}
    for code, row in rows.items():
        m = lab.material(code)
        assert (m.code, m.family, m.group, m.split, m.labeled, m.retired, len(m.scans)) \
            == (code, row["family"], row["group"], row["split"], row["labeled"], row["retired"], row["scans"])
        assert len(m.measurements) == row["labeled"] and m.retired_reason is None
        assert all(set(ms.maps) == {"normals", "roughness", "specular"} for ms in m.measurements)
    worklist = cli_json(cat, "next", "--format", "json")
    for item in worklist:
        (scored,) = [r for r in lab.material(item["code"]).rounds if r.round == 1]
        assert (scored.campaign, scored.sigma_brdf, scored.picked, scored.rank, scored.status, scored.reason) \
            == ("lab", item["sigma_brdf"], True, item["rank"], "requested", item["reason"])
        assert set(scored.sigma) == {"normals", "roughness", "specular"}
    scored_only = [c for c in rows if rows[c]["split"] == "pool" and not rows[c]["labeled"]
                   and c not in {i["code"] for i in worklist}]
    for code in scored_only:  # scored by round 1, not picked
        assert [(r.round, r.picked, r.status, r.sigma_brdf is not None) for r in lab.material(code).rounds] \
            == [(1, False, None, True)]
    picked = [c for c in rows if any(r.round == 0 and r.picked for r in lab.material(c).rounds)]
    assert len(picked) == 6 and len(scored_only) == 12
    for code in picked:  # measured by simulate-lab; round 1 trained on them: not scored by it
        assert [(r.round, r.status, r.sigma_brdf) for r in lab.material(code).rounds] == [(0, "measured", None)]


# --- bad input: the commands' errors -------------------------------------------------------------

def test_an_unknown_campaign_is_the_commands_error(cat, lab):
    for read in (lambda: lab.campaign("nope"), lambda: lab.rounds("nope"), lambda: lab.status("nope"),
                 lambda: lab.worklist("nope")):
        with pytest.raises(UnknownCampaign) as e:
            read()
        assert str(e.value) == "no campaign named 'nope' (campaigns: lab)"
    same_error(cat, e.value, "next", "--campaign", "nope")
    same_error(cat, e.value, "round", "status", "--campaign", "nope")


def test_an_unknown_material_or_family_is_the_commands_error(cat, lab):
    with pytest.raises(UnknownMaterial) as e:
        lab.material("nope-1")
    same_error(cat, e.value, "material", "retire", "nope-1", "--reason", "x")
    with pytest.raises(UnknownFamily) as e:
        lab.materials(family="denim")
    same_error(cat, e.value, "materials", "--family", "denim")
    with pytest.raises(UmatError, match="split must be 'pool' or 'test', not 'train'"):
        lab.materials(split="train")


def test_opening_what_is_not_a_catalog_is_the_commands_error(tmp_path):
    missing = tmp_path / "none.db"
    with pytest.raises(NotInitialised) as e:
        api.open(missing)
    r = command("materials", "--db", str(missing))
    assert r.exit_code == e.value.exit_code and str(e.value) in " ".join(r.output.split())
    assert isinstance(e.value, api.CatalogError) and api.CatalogError is CatalogError


def command(*args: str):
    """`umat-al ARGS` in this process, with no catalog options added."""
    from typer.testing import CliRunner

    return CliRunner().invoke(app, list(args), catch_exceptions=False)


# --- the writes ----------------------------------------------------------------------------------

def test_skip_is_the_commands_skip(cat, lab):
    code = lab.worklist("lab")[1].code
    assert lab.skip(code, "  too thick  ") == "lab"
    assert code not in [i["code"] for i in cli_json(cat, "next", "--format", "json")]
    (picked,) = [r for r in lab.material(code).rounds if r.round == 1]
    assert (picked.status, picked.status_reason) == ("skipped", "too thick")
    with cat.session() as s:
        event = s.scalar(select(Event).where(Event.kind == "selection.skipped"))
        assert (event.actor, event.subject) == (api.ACTOR, code)
    with pytest.raises(UmatError) as e:
        lab.skip(code, "again")
    assert "already skipped" in str(e.value)
    same_error(cat, e.value, "skip", code, "--reason", "again")
    for bad, reason in (("nope-1", "x"), (lab.worklist()[0].code, "  ")):
        with pytest.raises(UmatError) as e:
            lab.skip(bad, reason)
        same_error(cat, e.value, "skip", bad, "--reason", reason)


def test_imports_are_the_commands_imports(tmp_path, library):
    """The same manifests imported through the API and through the commands, into two catalogs:
    the same summaries; a bad manifest: the same rejection, nothing imported."""
    by_api, by_cli = (init_catalog(str(tmp_path / f"{name}.db")) for name in ("api", "cli"))
    manifest = library / "manifest.csv"
    codes = sorted(manifest_rows(library))[:5]
    with api.open(by_api.url) as lab:
        scans = lab.import_scans(manifest, test_share=0.5)
        maps = lab.import_measurements(manifest, codes=codes, instrument="goniometer-1")
        again = lab.import_scans(manifest)
        assert [m.code for m in lab.materials(labeled=True)] == codes
        assert {ms.instrument for c in codes for ms in lab.material(c).measurements} == {"goniometer-1"}
    shown = cli_json(by_cli, "import", "scans", "--manifest", str(manifest), "--test-share", "0.5", "--json")
    assert plain(scans.as_dict()) == {k: v for k, v in shown.items() if k != "test_split"}
    paths = [str(library / manifest_rows(library)[c]["maps"]) for c in codes]
    shown = cli_json(by_cli, "import", "measurements", *paths, "--manifest", str(manifest), "--json")
    assert plain(maps.as_dict()) == shown and len(maps.added) == 5
    assert again.as_dict()["already_present"] == 28 and again.added == []
    with api.open(by_api.url) as lab:
        assert [m.split for m in lab.materials()] == [m["split"] for m in cli_json(by_cli, "materials", "--json")]
    bad = tmp_path / "bad.csv"
    bad.write_text(f"code,family,scan,maps\nx-1,denim,{library / 'scans' / 'satin-0004.tif'},\n")
    with api.open(by_api.url) as lab:
        with pytest.raises(ImportRejected) as e:
            lab.import_scans(bad)
        assert len(lab.materials()) == 28
    same_error(by_cli, e.value, "import", "scans", "--manifest", str(bad))
    for c in (by_api, by_cli):
        c.close()
