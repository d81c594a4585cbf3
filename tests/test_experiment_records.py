"""An experiment that outlives its machine: its records, and a fresh clone carrying it on from them.

A tiny experiment (2 strategies, budgets 30/60 of a 28-material 64² library, 5 steps a round) runs
through the real `umat-al experiment` command twice: once in one go, and once for two turns,
after which every file but its records folder is deleted (catalog, store, runs folder, library)
and the same command is run again.  Both must give the same numbers to the digit, the second
training only the rounds that were not recorded.  Then the refusals (another library, other
settings, other code), a record written half-way, and the tables rendered from the records.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import pytest
from sqlalchemy import select, update
from typer.testing import CliRunner

from catalog.db import init_catalog
from catalog.models import Campaign, Checkpoint, Event, Family, Material, Selection
from pipelines.experiment_records import MARKER, MODEL, PICKS, ROUND, Incomplete, Records, RoundRecord
from pipelines.experiment_sync import campaign_entry
from pipelines.formatting import fmt
from pipelines.provenance import code_digest, library_hash, numbers_modules
from umat_al.cli import app
from test_experiment import _sets

pytestmark = pytest.mark.slow  # trains models: `./run test -m "not slow"` leaves it out

runner = CliRunner()
FAST = {"samples": 2, "tile": 64, "overlap": 8, "score_batch": 8, "thumb_side": 32, "map_side": 32, "val_fraction": 0,
        "train": {"batch": 2, "patch": 32, "ckpt_every": 5, "log_every": 5, "cutmix_warmup": 5}}
#: 28 materials are 2 per family, too few for the catalog's own test split: one each of these, by hand.
TEST_FAMILIES = ("crepe", "jersey", "leather", "satin")
CAMPAIGNS = ("tiny-sigma_brdf", "tiny-random")



def _start(folder: Path) -> Path:
    """folder/lib (a synthetic library) and folder/exp.db with the test split set by hand; the library."""
    from pipelines.importing import import_scans
    from umat_al.synth import write_library

    library = folder / "lib"
    write_library(library, n=28, size=64, seed=5)
    cat = init_catalog(str(folder / "exp.db"))
    import_scans(cat, manifest=library / "manifest.csv")
    with cat.transaction(actor="test") as tx:
        rows = tx.session.execute(select(Material.code, Family.name).join(Family)).all()
        test = [min(c for c, f in rows if f == name) for name in TEST_FAMILIES]
        tx.session.execute(update(Material).where(Material.code.in_(test)).values(split="test"))
    cat.close()
    return library


def _run(folder: Path, *extra: str, records: Path | None = None, library: Path | None = None):
    return runner.invoke(app, ["experiment", "--library", str(library or folder / "lib"), "--strategies",
                               "sigma_brdf,random", "--budgets", "30,60", "--preset", "tiny", "--steps", "5",
                               "--seed", "1", "--name", "tiny", "--db", str(folder / "exp.db"),
                               "--records", str(records or folder / "records"), "--json", *_sets(FAST), *extra])


def _rounds(records: Path) -> dict[tuple[str, int], RoundRecord]:
    out = {}
    for name in Records(records).campaigns():
        for rec in Records(records).rounds(name):
            assert isinstance(rec, RoundRecord), rec
            out[name, rec.index] = rec
    return out


def _untimed(part: dict | None) -> dict | None:
    return None if part is None else {k: v for k, v in part.items() if k != "timings"}


def _events(db: Path, kind: str) -> set[str]:
    cat = init_catalog(str(db))
    try:
        with cat.session() as s:
            return set(s.scalars(select(Event.subject).where(Event.kind == kind)))
    finally:
        cat.close()


def _files(folder: Path) -> dict[str, str]:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def whole(tmp_path_factory):
    """The experiment in one go: (its folder, its records)."""
    folder = tmp_path_factory.mktemp("whole")
    _start(folder)
    result = _run(folder)
    assert result.exit_code == 0, result.output
    assert json.loads(result.stdout)["finished"] is True
    return folder, folder / "records"


@pytest.fixture(scope="module")
def resumed(tmp_path_factory):
    """Two turns; then everything but the records deleted, and the same command again."""
    folder = tmp_path_factory.mktemp("resumed")
    _start(folder)
    first = _run(folder, "--turns", "2")
    assert first.exit_code == 0, first.output
    assert (json.loads(first.stdout)["finished"], json.loads(first.stdout)["turns"]) == (False, 2)
    recorded = _rounds(folder / "records")
    for path in folder.iterdir():  # a fresh clone: only the records are left
        if path.name != "records":
            shutil.rmtree(path) if path.is_dir() else path.unlink()
    second = _run(folder)
    assert second.exit_code == 0, second.output
    return folder, folder / "records", recorded, second


# --- a fresh clone carries on -----------------------------------------------------------------------

def test_a_fresh_clone_carries_on_to_the_same_numbers_as_an_uninterrupted_run(whole, resumed):
    (folder_a, records_a), (folder_b, records_b, _, second) = whole, resumed
    a, b = _rounds(records_a), _rounds(records_b)
    assert sorted(a) == sorted(b) == [(c, i) for c in sorted(CAMPAIGNS) for i in range(3)]
    for key in a:
        assert b[key].data["metrics"] == a[key].data["metrics"], key  # to the digit, every metric
        assert b[key].data["train_codes"] == a[key].data["train_codes"]
        for part in ("picks", "done"):  # what the round did, but how long it took
            assert _untimed(getattr(b[key], part)) == _untimed(getattr(a[key], part)), (key, part)
        if a[key].weights is not None:
            assert b[key].weights.read_bytes() == a[key].weights.read_bytes()
    assert json.loads(second.stdout)["finished"] is True
    tests = []
    for folder in (folder_a, folder_b):
        cat = init_catalog(str(folder / "exp.db"))
        with cat.session() as s:
            tests.append({(c.name, r.index): r.metrics["test"] for c in s.scalars(select(Campaign))
                          for r in c.rounds if r.metrics})
        cat.close()
    assert tests[0] == tests[1] and len(tests[0]) == 4


def test_only_the_rounds_not_recorded_are_trained_again(resumed):
    folder, records, recorded, second = resumed
    trained_later = {f"{c}/{i}" for (c, i), rec in _rounds(records).items()
                     if rec.data["metrics"] and (c, i) not in recorded}
    assert trained_later  # the first run stopped with a round to go
    assert _events(folder / "exp.db", "round.trained") == trained_later
    assert _events(folder / "exp.db", "experiment.restored") == {f"{c}/{i}" for c, i in recorded}
    assert "nothing trained" in second.output


def test_the_library_is_written_again_from_its_recorded_synth_settings(whole, resumed):
    (folder_a, records_a), (folder_b, _, _, second) = whole, resumed
    exp = Records(records_a).experiment()
    assert exp["library"]["synth"] == {"n": 28, "size": 64, "seed": 5, "mix": "balanced", "ood_fraction": 0.0,
                                       "version": 1}
    assert library_hash(folder_b / "lib") == library_hash(folder_a / "lib") == exp["library"]["sha256"]
    assert "missing; writing it again from" in second.output


def test_each_round_records_its_picks_metrics_settings_code_library_and_weights(whole):
    folder, records = whole
    recs = _rounds(records)
    sha = library_hash(folder / "lib")
    cat = init_catalog(str(folder / "exp.db"))
    try:
        with cat.session() as s:
            for camp in s.scalars(select(Campaign)):
                for rnd in camp.rounds:
                    rec = recs[camp.name, rnd.index]
                    picks = list(s.scalars(select(Material.code).join(Selection).where(Selection.round_id == rnd.id)
                                           .order_by(Selection.rank)))
                    assert rec.picked == picks and (rec.done is not None) == (not picks)
                    assert rec.data["campaign_settings"] == campaign_entry(camp)
                    assert rec.data["library"] == {"synth": Records(records).experiment()["library"]["synth"],
                                                   "sha256": sha}
                    assert "umat_al/train.py" in rec.data["code"] and "torch" in rec.data["code"]
                    assert isinstance(rec.data["commit"], str) and rec.data["commit"]
                    if rnd.metrics is None:
                        assert rnd.index == 0 and rec.data["metrics"] is None and rec.weights is None
                        continue
                    assert rec.data["metrics"]["test"] == rnd.metrics["test"]
                    assert hashlib.sha256(rec.weights.read_bytes()).hexdigest() == \
                        s.get(Checkpoint, rnd.checkpoint_id).sha256
                    assert 400_000 < rec.weights.stat().st_size < 1_000_000  # a tiny round: ~0.5 MB
            test = sorted(s.scalars(select(Material.code).where(Material.split == "test")))
    finally:
        cat.close()
    assert Records(records).experiment()["library"]["test_split"] == test and len(test) == len(TEST_FAMILIES)


def test_the_tables_are_rendered_from_the_records(whole):
    _, records = whole
    result = runner.invoke(app, ["experiment-table", str(records), "--by-seed"])
    assert result.exit_code == 0, result.output
    last = _rounds(records)["tiny-sigma_brdf", 2].data["metrics"]["test"]
    assert f"| 60 | `sigma_brdf` | {fmt(last['l_brdf'])} (1) | {fmt(last['angular_deg'])} (1) |" in result.stdout
    assert "| `sigma_brdf` | 60 | L_BRDF (Eq. 3) |" in result.stdout  # against random
    assert "share it needs %" in result.stdout and "| `sigma_brdf` | 1 | 60 | 15 |" in result.stdout
    missing = runner.invoke(app, ["experiment-table", str(records / "nowhere")])
    assert missing.exit_code == 2 and "experiment.json: no such file" in missing.output


# --- refused before anything trains --------------------------------------------------------------------

def _copy(records: Path, tmp_path: Path) -> Path:
    dest = tmp_path / "records"
    shutil.copytree(records, dest)
    return dest


def _refused(result, tmp_path: Path, records: Path, before: dict[str, str], *said: str) -> None:
    assert result.exit_code == 2, result.output
    line = result.output.strip()
    assert "\n" not in line and all(s in line for s in said), line
    assert not (tmp_path / "exp.db").exists() and _files(records) == before  # nothing written


def test_records_of_another_library_are_refused(whole, tmp_path):
    from umat_al.synth import write_library

    records = _copy(whole[1], tmp_path)
    before = _files(records)
    other = tmp_path / "other"
    write_library(other, n=28, size=64, seed=6)
    _refused(_run(tmp_path, records=records, library=other), tmp_path, records, before,
             str(other), "the records are of another library", "experiment.json records")


@pytest.mark.parametrize("extra, said", [
    (["--steps", "6"], "campaign tiny-sigma_brdf is recorded with other settings: steps 5 (asked: 6)"),
    (["--set", "samples=3"], "is recorded with other settings: setting samples 2 (asked: 3)"),
    (["--budgets", "30,50"], "is recorded with other settings: budgets [30.0, 60.0] (asked: [30.0, 50.0])"),
    (["--seed", "2"], "experiment tiny is recorded with --seed 1 (asked: --seed 2)"),
])
def test_settings_that_differ_from_the_recorded_ones_are_refused(whole, tmp_path, extra, said):
    records = _copy(whole[1], tmp_path)
    before = _files(records)
    _refused(_run(tmp_path, *extra, records=records, library=whole[0] / "lib"), tmp_path, records, before,
             str(records / "experiment.json"), said)


def test_code_that_changes_a_rounds_numbers_is_refused(whole, tmp_path, monkeypatch):
    import pipelines.experiment
    from pipelines.provenance import numbers_code

    changed = {**numbers_code(), "umat_al/train.py": "0" * 16}
    monkeypatch.setattr(pipelines.experiment, "numbers_code", lambda: changed)
    records = _copy(whole[1], tmp_path)
    before = _files(records)
    commit = _rounds(records)["tiny-sigma_brdf", 0].data["commit"]
    _refused(_run(tmp_path, records=records, library=whole[0] / "lib"), tmp_path, records, before,
             f"round.json: made by code {commit} whose umat_al/train.py differ from this checkout's",
             "would not be comparable")


def test_the_code_fingerprint_changes_with_code_not_with_comments_or_docstrings(tmp_path):
    def digest(text: str) -> str:
        path = tmp_path / "m.py"
        path.write_text(text)
        return code_digest(path)

    base = digest('"""Module."""\ndef f(x):\n    """Doc."""\n    return x * 2\n')
    assert digest('"""Other words."""\n# a comment\ndef f(x):\n    return x * 2  # twice\n') == base
    assert digest('"""Module."""\ndef f(x):\n    return x * 3\n') != base
    modules = numbers_modules()
    assert {"umat_al.train", "umat_al.uncertainty", "umat_al.strategies", "pipelines.recipe",
            "pipelines.jobs", "catalog.splits"} <= set(modules)
    assert not any(m.startswith(("umat_al.cli", "pipelines.report", "pipelines.plots")) for m in modules)


def test_a_missing_library_the_records_cannot_make_again_is_refused(whole, tmp_path):
    records = _copy(whole[1], tmp_path)
    exp = json.loads((records / "experiment.json").read_text())
    exp["library"]["synth"] = None  # as for a lab's own library
    (records / "experiment.json").write_text(json.dumps(exp))
    before = _files(records)
    _refused(_run(tmp_path, records=records, library=tmp_path / "gone"), tmp_path, records, before,
             str(tmp_path / "gone"), "cannot make it again (not a synthetic library)")
    assert not (tmp_path / "gone").exists()


def test_round_records_without_their_experiment_json_are_refused(whole, tmp_path):
    records = _copy(whole[1], tmp_path)
    (records / "experiment.json").unlink()
    before = _files(records)
    _refused(_run(tmp_path, records=records, library=whole[0] / "lib"), tmp_path, records, before,
             "experiment.json: missing beside the round records")


# --- a record written half-way ---------------------------------------------------------------------------

def test_a_half_written_record_is_detected_and_its_round_done_again(whole, tmp_path):
    """Killed while writing round 2's record: the weights half there, no marker.  A new catalog
    rebuilds the rest from the records and trains that round again, to the same numbers."""
    records = _copy(whole[1], tmp_path)
    broken = records / "tiny-sigma_brdf" / "round-2"
    (broken / MARKER).unlink()
    (broken / MODEL).write_bytes((broken / MODEL).read_bytes()[:1000])
    assert isinstance(Records(records).read_round("tiny-sigma_brdf", 2), Incomplete)
    result = _run(tmp_path, records=records, library=whole[0] / "lib")
    assert result.exit_code == 0, result.output
    assert "incomplete record (no complete.json: the record was not finished)" in result.output
    aside = list(broken.parent.glob("round-2.incomplete-*"))
    assert len(aside) == 1 and (aside[0] / MODEL).stat().st_size == 1000  # kept, not deleted
    again, before = _rounds(records), _rounds(whole[1])
    assert again["tiny-sigma_brdf", 2].data["metrics"] == before["tiny-sigma_brdf", 2].data["metrics"]
    assert _events(tmp_path / "exp.db", "round.trained") == {"tiny-sigma_brdf/2"}


def test_a_round_killed_before_it_picked_is_scored_again_from_its_recorded_model(whole, tmp_path):
    """Round 1 recorded (evaluated), its picks not: rebuilt with its model and scored again, it picks
    the very same materials; only the round after it trains."""
    records = _copy(whole[1], tmp_path)
    (records / "tiny-sigma_brdf" / "round-1" / PICKS).unlink()
    result = _run(tmp_path, records=records, library=whole[0] / "lib")
    assert result.exit_code == 0, result.output
    assert "round 1 is scoring" in result.output
    again, before = _rounds(records), _rounds(whole[1])
    assert again["tiny-sigma_brdf", 1].picked == before["tiny-sigma_brdf", 1].picked
    assert again["tiny-sigma_brdf", 2].data["metrics"] == before["tiny-sigma_brdf", 2].data["metrics"]
    assert _events(tmp_path / "exp.db", "round.trained") == {"tiny-sigma_brdf/2"}


def test_a_record_counts_only_once_its_marker_lists_its_files(tmp_path):
    records = Records(tmp_path / "records")
    weights = tmp_path / "w.safetensors"
    weights.write_bytes(b"weights")
    rec = records.write_round("c", 1, {"round": 1, "budget": 30.0, "model": {"file": MODEL}}, weights)
    assert isinstance(records.read_round("c", 1), RoundRecord) and rec.weights.read_bytes() == b"weights"
    (rec.folder / MODEL).write_bytes(b"weightz")
    assert "model.safetensors differs from its sha256" in records.read_round("c", 1).why
    (rec.folder / MODEL).write_bytes(b"weights")
    marker = (rec.folder / MARKER).read_bytes()
    (rec.folder / MARKER).unlink()
    assert "the record was not finished" in records.read_round("c", 1).why
    (rec.folder / MARKER).write_bytes(marker)
    (rec.folder / PICKS).write_text('{"picks": [{"code": "a"')  # killed mid-write: not read as picks
    rec = records.read_round("c", 1)
    assert rec.picks is None and rec.data["budget"] == 30.0
    rec = records.write_part(rec, PICKS, {"picks": [{"code": "a", "rank": 1}]})
    assert records.read_round("c", 1).picked == ["a"] and len(list(rec.folder.glob(f"{PICKS}.incomplete-*"))) == 1
    with pytest.raises(Exception, match="never rewritten"):
        records.write_round("c", 1, {"round": 1}, None)
    assert records.read_round("c", 2) is None and (tmp_path / "records" / ROUND).exists() is False


def test_a_round_recorded_before_it_picked_is_scored_again_or_without_weights_trained_again(tmp_path):
    from pipelines.experiment_restore import plan

    records = Records(tmp_path / "records")
    weights = tmp_path / "w.safetensors"
    weights.write_bytes(b"weights")
    cold = records.write_round("c", 0, {"round": 0, "budget": 30.0, "model": None}, None)
    records.write_part(cold, PICKS, {"picks": [{"code": "a", "rank": 1}]})
    records.write_round("c", 1, {"round": 1, "budget": 30.0, "model": {"file": MODEL}}, weights)
    said = []
    assert [(r.index, state) for r, state in plan(records, "c", [30, 60], log=said.append)] == [(0, "done"),
                                                                                               (1, "scoring")]
    (records.round_folder("c", 1) / MODEL).unlink()  # a round whose weights were too big to record
    marker = json.loads((records.round_folder("c", 1) / MARKER).read_text())
    del marker["files"][MODEL]
    (records.round_folder("c", 1) / MARKER).write_text(json.dumps(marker))
    rec = records.read_round("c", 1)
    (rec.folder / ROUND).write_text((rec.folder / ROUND).read_text().replace('"file": "model.safetensors"',
                                                                             '"file": null'))
    marker["files"][ROUND] = hashlib.sha256((rec.folder / ROUND).read_bytes()).hexdigest()
    (rec.folder / MARKER).write_text(json.dumps(marker))
    assert [(r.index, state) for r, state in plan(records, "c", [30, 60], log=said.append)] == [
        (0, "awaiting_labels")]
    assert "without its weights; that round trains again" in said[-1]
