"""The paper's experiment, tiny: 2 strategies, budgets 50/100, a 28-material 64² library.

Runs through the real `umat-al experiment` command, one seed and two seeds, then checks on
what they left: the comparison report, the same cold start for every strategy of a seed, no
strategy training on another's picks, the first and last rounds' models trained once per seed,
and a second run that changes nothing.  The statistics of the comparison (over seeds, against
random, the share of the pool σ_BRDF needs) are checked on made-up rounds with known numbers.
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

import numpy as np
import pytest
from markupsafe import escape
from sqlalchemy import func, select, update
from typer.testing import CliRunner

from catalog.db import init_catalog
from catalog.models import Campaign, Family, Material, Round, Selection
from pipelines.comparison import JUDGED, assemble, compare, match_shares, render_html
from pipelines.experiment import (ExperimentConfig, ExperimentMismatch, _campaigns, deal, parse_seeds,
                                  recorded_seeds, run_experiment)
from pipelines.importing import import_scans
from pipelines.seed_stats import bootstrap_mean, match_share, over_seeds, paired_ci, t_interval
from pipelines.workspace import round_dir, runs_dir
from umat_al.cli import app

pytestmark = [pytest.mark.slow, pytest.mark.figures]  # trains models: `./run test -m "not slow"` leaves it out

runner = CliRunner()
#: A 12-material round has no family to spare for a validation carve-out: val_fraction 0.
FAST = {"samples": 4, "tile": 64, "overlap": 8, "score_batch": 6, "thumb_side": 64, "map_side": 64, "val_fraction": 0,
        "train": {"batch": 2, "patch": 32, "ckpt_every": 10, "log_every": 5, "cutmix_warmup": 10}}
#: 28 materials are 2 per family: too few for the catalog's 10% test split, so the test sets
#: four by hand (one each of these families) before the experiment imports the rest.
TEST_FAMILIES = ("crepe", "jersey", "leather", "satin")
STRATEGIES = ("sigma_brdf", "random")


def _sets(options: dict) -> list[str]:
    out = []
    for key, value in options.items():
        if isinstance(value, dict):
            out += [a for k, v in value.items() for a in ("--set", f"{key}.{k}={json.dumps(v)}")]
        else:
            out += ["--set", f"{key}={json.dumps(value)}"]
    return out


def _catalog(db: Path, library: Path):
    """A catalog of the library's scans with one test material per TEST_FAMILIES family, by hand."""
    cat = init_catalog(str(db))
    import_scans(cat, manifest=library / "manifest.csv")
    with cat.session() as s:
        rows = s.execute(select(Material.code, Material.family_id)).all()
        fam = dict(s.execute(select(Family.id, Family.name)).all())
        test = [min(c for c, f in rows if fam[f] == name) for name in TEST_FAMILIES]
        s.execute(update(Material).where(Material.code.in_(test)).values(split="test"))
    return cat, test


def _run(library: Path, db: Path, *extra: str, seed: tuple[str, ...] = ("--seed", "1")):
    return runner.invoke(app, ["experiment", "--library", str(library), "--strategies", ",".join(STRATEGIES),
                               "--budgets", "50,100", "--preset", "tiny", "--steps", "10", *seed,
                               "--name", "tiny", "--db", str(db), "--records", str(db.parent / "records"), "--json",
                               *_sets(FAST), *extra])


def _report(cat) -> dict:
    return json.loads((runs_dir(cat) / "experiment-tiny" / "experiment_report.json").read_text())


@pytest.fixture(scope="module")
def library(tmp_path_factory):
    """conftest's library in a folder named `lib`: the experiment is named after its folder."""
    from umat_al.synth import write_library

    library = tmp_path_factory.mktemp("library") / "lib"
    write_library(library, n=28, size=64, seed=5)
    return library


@pytest.fixture(scope="module")
def experiment(tmp_path_factory, library):
    """One seed (1): the campaigns keep the names they had before seeds existed."""
    mp = pytest.MonkeyPatch()
    mp.delenv("UMAT_AL_RUNS", raising=False)
    db = tmp_path_factory.mktemp("experiment") / "exp.db"
    cat, test = _catalog(db, library)
    result = _run(library, db)
    yield cat, library, db, test, result
    cat.close()
    mp.undo()


@pytest.fixture(scope="module")
def seeded(tmp_path_factory, library):
    """Seeds 0 and 1: four campaigns, (strategy, seed), driven by two worker processes."""
    mp = pytest.MonkeyPatch()
    mp.delenv("UMAT_AL_RUNS", raising=False)
    db = tmp_path_factory.mktemp("seeded") / "seeded.db"
    cat, test = _catalog(db, library)
    result = _run(library, db, "--jobs", "2", seed=("--seeds", "0,1"))
    assert result.exit_code == 0, result.output
    yield cat, library, db, test, result
    cat.close()
    mp.undo()


def _campaign(s, name: str) -> Campaign:
    return s.scalar(select(Campaign).where(Campaign.name == name))


# --- one seed -----------------------------------------------------------------------------------

def test_the_command_prints_where_the_report_is(experiment):
    cat, *_, result = experiment
    assert result.exit_code == 0, result.output
    out = json.loads(result.stdout)
    assert Path(out["html"]) == runs_dir(cat) / "experiment-tiny" / "experiment_report.html"
    assert Path(out["html"]).is_file() and Path(out["json"]).is_file()
    assert out["finished"] is True


def test_every_strategy_reaches_every_budget(experiment):
    cat, *_ = experiment
    data = _report(cat)
    assert list(data["runs"]) == list(STRATEGIES) and data["seeds"] == [1]
    with cat.session() as s:
        for strategy in STRATEGIES:
            camp = _campaign(s, f"tiny-{strategy}")
            assert (camp.strategy, camp.settings["labels"], camp.seed, camp.preset) == (strategy, "campaign", 1, "tiny")
            assert camp.settings["experiment"] == {"name": "tiny", "seeds": [1]}
            rounds = {r.budget: r for r in camp.rounds if r.metrics}
            assert sorted(rounds) == [50, 100]
            points = data["runs"][strategy]["1"]
            assert [p["budget"] for p in points] == [50, 100]
            for p in points:
                assert p["test"] == pytest.approx(rounds[p["budget"]].metrics["test"], nan_ok=True)
                assert p["n_train"] == {50: 12, 100: 24}[p["budget"]]
            assert [p["test"]["l_brdf"] for p in data["series"][strategy]] == [p["test"]["l_brdf"] for p in points]


def test_the_comparison_says_whether_sigma_brdf_beats_random(experiment):
    cat, *_ = experiment
    data = _report(cat)
    b = data["beats_random"]
    # At 50% both trained on the shared cold start, at 100% on the whole pool: the same
    # materials, so both budgets are shown but neither is judged.
    assert b["same_training_set"] == [50, 100] and b["budgets"] == [] and b["every_budget"] == {}
    assert [r["budget"] for r in b["rows"]] == [50, 100]
    for row in b["rows"]:
        mine = {p["budget"]: p["test"] for p in data["runs"]["sigma_brdf"]["1"]}[row["budget"]]
        theirs = {p["budget"]: p["test"] for p in data["runs"]["random"]["1"]}[row["budget"]]
        assert row["cells"]["l_brdf"]["method"] == mine["l_brdf"]
        assert row["cells"]["l_brdf"]["baseline"] == theirs["l_brdf"]
        assert row["cells"]["l_brdf"]["better"] == (mine["l_brdf"] < theirs["l_brdf"])
        assert row["cells"]["rough_rho"]["better"] == (mine["rough_rho"] > theirs["rough_rho"])
        assert row["cells"]["l_brdf"]["seed_ci"] is None  # one seed: no interval over seeds
    assert "no budget yet where their training sets differ" in data["summary"]
    html = (runs_dir(cat) / "experiment-tiny" / "experiment_report.html").read_text()
    assert 'id="beats-table"' in html and "every budget" in html and html.count("same training set") == 12
    assert html.count('<img class="plot"') == 1
    assert "With one seed, training noise is not measured" in html
    assert not re.search(r'(src|href)="(https?:)?//', html)
    for link in re.findall(r'href="(\.\./[^"]+)"', html):  # the round reports it links to exist
        assert (runs_dir(cat) / "experiment-tiny" / link).resolve().is_file(), link
    assert escape(data["summary"]) in html


def test_the_cold_start_is_the_same_for_every_strategy(experiment):
    cat, *_ = experiment
    with cat.session() as s:
        picks = {}
        for strategy in STRATEGIES:
            camp = _campaign(s, f"tiny-{strategy}")
            cold = s.scalar(select(Round).where(Round.campaign_id == camp.id, Round.index == 0))
            assert cold.strategy == "cold_start"
            picks[strategy] = set(s.scalars(select(Material.code).join(Selection).where(Selection.round_id == cold.id)))
    assert len(picks["sigma_brdf"]) == 12
    assert picks["sigma_brdf"] == picks["random"]
    assert _report(cat)["cold_start"] == {"1": True}


@pytest.mark.parametrize("which", ["experiment", "seeded"])
def test_no_strategy_trains_on_another_strategys_picks_or_the_test_split(which, request):
    cat, library, db, test, _ = request.getfixturevalue(which)
    with cat.session() as s:
        for camp in s.scalars(select(Campaign)):
            own = set(s.scalars(select(Material.code).join(Selection).join(Round)
                                .where(Round.campaign_id == camp.id)))
            for r in camp.rounds:
                if r.metrics:
                    codes = set(json.loads((round_dir(cat, camp.name, r.index) / "data" / "train.json")
                                           .read_text())["codes"])
                    assert codes <= own and not codes & set(test)
                    assert len(codes) == r.metrics["n_train"]


def test_running_again_with_other_settings_is_refused(experiment):
    cat, library, db, *_ = experiment
    result = runner.invoke(app, ["experiment", "--library", str(library), "--strategies", "sigma_brdf",
                                 "--budgets", "50,100", "--preset", "tiny", "--steps", "99", "--seed", "1",
                                 "--name", "tiny", "--db", str(db), "--records", str(db.parent / "no-records")])
    assert result.exit_code == 2
    assert "campaign tiny-sigma_brdf exists with other settings: steps 10 (asked: 99)" in result.output
    result = _run(library, db, "--steps", "99")  # the same refused by the records, before the catalog is opened
    assert result.exit_code == 2
    assert "experiment.json: campaign tiny-sigma_brdf is recorded with other settings: steps 10 (asked: 99)" \
        in result.output


def test_every_evaluated_round_has_its_report(experiment):
    """The rounds pipeline writes each round's report through pipelines.report: check them here,
    on a catalog the real pipeline built."""
    cat, *_ = experiment
    with cat.session() as s:
        for strategy in STRATEGIES:
            camp = _campaign(s, f"tiny-{strategy}")
            for r in camp.rounds:
                folder = round_dir(cat, camp.name, r.index)
                if not r.metrics:
                    assert r.strategy == "cold_start" and not (folder / "report.html").exists()
                    continue
                data = json.loads((folder / "report.json").read_text())
                html = (folder / "report.html").read_text()
                assert data["metrics"]["test"] == pytest.approx(r.metrics["test"], nan_ok=True)
                assert [p["code"] for p in data["picks"]] == [sel.material.code for sel in r.selections]
                assert html.count('<img class="thumb"') == len(r.selections)
                if r.budget == 100:
                    assert "Final budget: nothing to pick" in html


def test_the_report_says_whether_each_verdict_is_clear_of_noise(experiment):
    cat, *_ = experiment
    for row in _report(cat)["beats_random"]["rows"]:
        assert {"diff", "ci", "clear", "n", "seed_ci", "seed_range"} <= set(row["cells"]["l_brdf"])
        assert row["cells"]["l_brdf"]["n"] == len(TEST_FAMILIES)  # per-material values reach it


# --- several seeds --------------------------------------------------------------------------------

def test_every_strategy_runs_with_each_seed(seeded):
    cat, *_ = seeded
    data = _report(cat)
    assert data["seeds"] == [0, 1] and data["finished"]
    assert sorted(data["campaigns"]) == sorted(f"tiny-{st}-s{seed}" for st in STRATEGIES for seed in (0, 1))
    with cat.session() as s:
        for strategy in STRATEGIES:
            for seed in (0, 1):
                camp = _campaign(s, f"tiny-{strategy}-s{seed}")
                assert (camp.strategy, camp.seed) == (strategy, seed)
                assert camp.settings["experiment"] == {"name": "tiny", "seeds": [0, 1]}
                assert [p["budget"] for p in data["runs"][strategy][str(seed)]] == [50, 100]
        assert _campaign(s, "tiny-sigma_brdf") is None
    for row in data["table"]:  # the mean over the two seeds
        for strategy in STRATEGIES:
            cell = row["values"][strategy]["l_brdf"]
            values = [p["test"]["l_brdf"] for seed in ("0", "1") for p in data["runs"][strategy][seed]
                      if p["budget"] == row["budget"]]
            assert cell["n"] == 2 and cell["mean"] == pytest.approx(np.mean(values))
            assert (cell["min"], cell["max"]) == (min(values), max(values))


def test_each_seed_has_one_cold_start_shared_by_its_strategies(seeded):
    cat, *_ = seeded
    with cat.session() as s:
        picks = {}
        for strategy in STRATEGIES:
            for seed in (0, 1):
                cold = s.scalar(select(Round).where(Round.campaign_id == _campaign(s, f"tiny-{strategy}-s{seed}").id,
                                                    Round.index == 0))
                picks[strategy, seed] = set(s.scalars(select(Material.code).join(Selection)
                                                      .where(Selection.round_id == cold.id)))
    assert picks["sigma_brdf", 0] == picks["random", 0] and picks["sigma_brdf", 1] == picks["random", 1]
    assert picks["sigma_brdf", 0] != picks["sigma_brdf", 1]
    assert _report(cat)["cold_start"] == {"0": True, "1": True}


def test_the_shared_rounds_are_trained_once_per_seed(seeded):
    """Both rounds train on the same materials for both strategies of a seed (the cold start,
    then the whole pool): the second strategy reuses the first one's model."""
    from catalog.models import Checkpoint

    cat, *_ = seeded
    data = _report(cat)
    reused = [(r["campaign"].rsplit("-", 1)[1], r["round"]) for r in data["shared_models"]]
    assert sorted(reused) == [("s0", 1), ("s0", 2), ("s1", 1), ("s1", 2)]  # one of the two, every time
    assert data["cost"]["models_reused"] == 4 and data["cost"]["total_s"] > 0
    with cat.session() as s:
        for seed in (0, 1):
            for index in (1, 2):
                rounds = [s.scalar(select(Round).where(Round.campaign_id == _campaign(s, f"tiny-{st}-s{seed}").id,
                                                       Round.index == index)) for st in STRATEGIES]
                a, b = (s.get(Checkpoint, r.checkpoint_id) for r in rounds)
                assert a.sha256 == b.sha256 and a.step == b.step and a.path != b.path
                assert rounds[0].metrics["test"] == pytest.approx(rounds[1].metrics["test"], nan_ok=True)


def test_a_shared_model_scores_the_pool_once(seeded):
    """Round 1 of a seed is one model (the cold start's): the strategy that comes second takes
    the first one's scores instead of computing σ again; at 100% nothing is left to score."""
    from catalog.models import Event, Score

    cat, *_ = seeded
    with cat.session() as s:
        events = s.scalars(select(Event).where(Event.kind == "round.scores_reused")).all()
        assert sorted(e.subject.rsplit("-", 1)[1] for e in events) == ["s0/1", "s1/1"]
        for seed in (0, 1):
            scores = []
            for st in STRATEGIES:
                r = s.scalar(select(Round).where(Round.campaign_id == _campaign(s, f"tiny-{st}-s{seed}").id,
                                                 Round.index == 1))
                scores.append(sorted((sc.scan_id, sc.sigma_brdf, sc.map_sha256)
                                     for sc in s.scalars(select(Score).where(Score.round_id == r.id))))
            assert scores[0] == scores[1] and len(scores[0]) == 12  # the 12 scans the cold start left


def test_the_workers_record_their_campaigns_rounds(seeded):
    from pipelines.experiment_records import Records, RoundRecord

    cat, library, db, *_ = seeded
    records = Records(db.parent / "records")
    for strategy in STRATEGIES:
        for seed in (0, 1):
            recs = records.rounds(f"tiny-{strategy}-s{seed}")
            assert [r.index for r in recs] == [0, 1, 2] and all(isinstance(r, RoundRecord) for r in recs)
            assert recs[2].done is not None and recs[1].picks is not None and recs[1].weights.is_file()


def test_running_again_changes_nothing(seeded):
    cat, library, db, *_ = seeded
    folder = runs_dir(cat) / "experiment-tiny"
    before = (folder / "experiment_report.html").read_bytes(), (folder / "experiment_report.json").read_bytes()
    with cat.session() as s:
        n_rounds = s.scalar(select(func.count()).select_from(Round))
    result = run_experiment(ExperimentConfig(library=library, strategies=list(STRATEGIES), budgets=[50, 100],
                                             preset="tiny", steps=10, seeds=[1, 0], name="tiny", db=str(db),
                                             settings=FAST, records=str(db.parent / "records")))  # seeds reordered
    assert result.finished
    with cat.session() as s:
        assert s.scalar(select(func.count()).select_from(Round)) == n_rounds
    after = (folder / "experiment_report.html").read_bytes(), (folder / "experiment_report.json").read_bytes()
    assert after == before


@pytest.mark.parametrize("seed, message", [
    (("--seeds", "0,1,2"), "experiment tiny is recorded with --seeds 0,1 (asked: --seeds 0,1,2)"),
    (("--seeds", "1"), "experiment tiny is recorded with --seeds 0,1 (asked: --seed 1)"),
    (("--seed", "0"), "experiment tiny is recorded with --seeds 0,1 (asked: --seed 0)"),
])
def test_carrying_on_with_other_seeds_is_refused(seeded, seed, message):
    cat, library, db, *_ = seeded
    with cat.session() as s:
        n_campaigns = s.scalar(select(func.count()).select_from(Campaign))
    result = _run(library, db, seed=seed)
    assert result.exit_code == 2 and message in result.output
    with cat.session() as s:
        assert s.scalar(select(func.count()).select_from(Campaign)) == n_campaigns


def test_worker_processes_give_the_same_rounds(seeded, experiment):
    """Two workers for the four campaigns, a seed each (its strategies share their models
    within the worker); the seed-1 campaigns give the same rounds as the one-seed experiment
    (seed 1) in one process."""
    *_, result = seeded
    assert "worker 1 of 2: sigma_brdf (seed 0), random (seed 0)" in result.output
    assert "worker 2 of 2: sigma_brdf (seed 1), random (seed 1)" in result.output
    one, two = _report(experiment[0]), json.loads(Path(json.loads(result.stdout)["json"]).read_text())
    assert two["finished"] and list(two["runs"]) == list(STRATEGIES)
    for strategy in STRATEGIES:  # seeded and deterministic: the same picks and the same models
        a, b = one["runs"][strategy]["1"], two["runs"][strategy]["1"]
        assert [(p["budget"], p["train_set"]) for p in a] == [(p["budget"], p["train_set"]) for p in b]
        assert [p["test"]["l_brdf"] for p in a] == pytest.approx([p["test"]["l_brdf"] for p in b], abs=1e-6)


@pytest.mark.parametrize("finish", ["later", "between_reads"])
def test_a_campaign_waits_for_the_model_a_sibling_is_training_in_another_process(library, tmp_path, monkeypatch,
                                                                                  finish):
    """The protocol between workers, staged by hand: sibling A has made its cold start and is
    training round 1 under another process's lease; B's round 1 will train on the same pick, so
    B waits, then adopts A's model as soon as its Checkpoint row is there. `between_reads`: A
    finishes right after B has looked for a finished model and before it asks whether A is still
    training (a race CI once hit); B must still wait for it, not train its own."""
    import threading
    from datetime import datetime, timedelta, timezone

    from catalog.models import Checkpoint, Event
    from pipelines import shared_models
    from pipelines.campaigns import create_campaign
    from pipelines.workspace import model_dir

    monkeypatch.delenv("UMAT_AL_RUNS", raising=False)
    cat, _ = _catalog(tmp_path / "wait.db", library)
    for name in ("w-sigma_brdf-s0", "w-random-s0"):
        create_campaign(cat, name, strategy=name.split("-")[1], budgets=[50, 100], preset="tiny", steps=10,
                        labels="campaign", settings=FAST)
    with cat.session() as s:
        a = _campaign(s, "w-sigma_brdf-s0")
        pool_ids = list(s.scalars(select(Material.id).where(Material.split == "pool").order_by(Material.code)))
        cold = Round(campaign_id=a.id, index=0, budget=50, strategy="cold_start", state="done", timings={})
        s.add(cold)
        s.flush()
        s.add_all(Selection(round_id=cold.id, material_id=mid, rank=i + 1, score=0.0, status="measured")
                  for i, mid in enumerate(pool_ids[:12]))
        training = Round(campaign_id=a.id, index=1, budget=50, strategy="sigma_brdf", state="training", timings={})
        s.add(training)
        a.lease_holder, a.lease_expires_at = "elsewhere:1", datetime.now(timezone.utc) + timedelta(minutes=5)
        s.commit()
        codes = sorted(s.scalars(select(Material.code).where(Material.id.in_(pool_ids[:12]))))
        a_id, round_id = a.id, training.id
    (round_dir(cat, "w-sigma_brdf-s0", 1) / "data").mkdir(parents=True)
    (round_dir(cat, "w-sigma_brdf-s0", 1) / "data" / "train.json").write_text(json.dumps({"codes": codes}))
    siblings = ["w-sigma_brdf-s0"]
    planned = shared_models.upcoming(cat, "w-random-s0", siblings)
    assert [(u.index, u.budget, sorted(u.codes)) for u in planned][0] == (1, 50, codes)
    assert planned[1].index == 2 and len(planned[1].codes) == 24  # the whole pool at 100%
    assert shared_models.being_trained(cat, "w-random-s0", siblings)

    run = model_dir(cat, "w-sigma_brdf-s0", 1)

    def finish_training() -> None:  # what A's process does when its training ends
        (run / "checkpoints" / "step-0000010").mkdir(parents=True)
        (run / "checkpoints" / "step-0000010" / "meta.json").write_text('{"step": 10}')
        (run / "checkpoints" / "LATEST").write_text("step-0000010\n")
        (run / "config.json").write_text("{}")
        with cat.session() as s:
            ck = Checkpoint(campaign_id=a_id, round_id=round_id, path=str(run), preset="tiny", step=10)
            s.add(ck)
            s.flush()
            s.get(Round, round_id).checkpoint_id = ck.id
            s.commit()

    if finish == "later":
        timer = threading.Timer(0.3, finish_training)
        timer.start()
        assert shared_models.wait_for_sibling(cat, planned[0], siblings, poll=0.05) == run
        timer.join()
    else:
        usable, calls = shared_models._usable, []

        def usable_then_finish(path):
            found = usable(path)
            if not calls:
                calls.append(path)
                finish_training()
            return found

        monkeypatch.setattr(shared_models, "_usable", usable_then_finish)
        assert shared_models.wait_for_sibling(cat, planned[0], siblings, poll=0.05) == run
        assert calls == [None]  # A had no model at B's first look
        monkeypatch.setattr(shared_models, "_usable", usable)
    assert shared_models.reuse(cat, "w-random-s0", siblings) == 1
    copy = model_dir(cat, "w-random-s0", 1)
    assert (copy / "checkpoints" / "LATEST").read_text() == "step-0000010\n" and (copy / "config.json").is_file()
    assert os.stat(copy / "checkpoints" / "step-0000010" / "meta.json").st_nlink == 2  # linked, not copied
    assert shared_models.reused(cat, ["w-random-s0"]) == [{"campaign": "w-random-s0", "round": 1, "source": str(run)}]
    assert shared_models.reuse(cat, "w-random-s0", siblings) == 0  # in place: nothing more to do
    assert not shared_models.being_trained(cat, "w-random-s0", siblings)
    with cat.session() as s:
        assert s.scalar(select(func.count()).select_from(Event).where(Event.kind == "experiment.model_reused")) == 1
        assert _campaign(s, "w-random-s0").lease_holder is None  # adopt let the lease go
    cat.close()


# --- arguments ------------------------------------------------------------------------------------

@pytest.mark.parametrize("text, seeds", [("0,1,2", [0, 1, 2]), (" 7 ", [7]), ("3,1,", [3, 1])])
def test_seeds_are_parsed(text, seeds):
    assert parse_seeds(text) == seeds


@pytest.mark.parametrize("args, message", [
    (["--strategies", "sigma_brdf,best_guess"], "unknown strategy 'best_guess'"),
    (["--budgets", "50,20"], "not strictly increasing"),
    (["--strategies", "random,random"], "named twice"),
    (["--jobs", "0"], "expected 1 or more worker processes"),
    (["--seeds", "0,1,0"], "seed 0 is given twice"),
    (["--seeds", ""], "give at least one seed"),
    (["--seeds", " , "], "give at least one seed"),
    (["--seeds", "0,one"], "expected comma-separated whole numbers"),
    (["--seeds", "-1,2"], "-1 is negative"),
    (["--seed", "1", "--seeds", "1,2"], "give one of them"),
])
def test_bad_arguments_are_refused_before_anything_is_written(tmp_path, args, message):
    (tmp_path / "lib").mkdir()
    (tmp_path / "lib" / "manifest.csv").write_text("code,family,scan,maps\n")
    result = runner.invoke(app, ["experiment", "--library", str(tmp_path / "lib"), "--db", str(tmp_path / "x.db"),
                                 *args])
    assert result.exit_code == 2
    assert message in result.output
    assert not (tmp_path / "x.db").exists()


def test_repeated_or_no_seeds_are_refused_by_the_library_too(tmp_path):
    from umat_al.errors import UmatError

    for seeds, message in (([2, 2], "given twice"), ([], "the list is empty")):
        with pytest.raises(UmatError, match=message):
            run_experiment(ExperimentConfig(library=tmp_path, seeds=seeds, db=str(tmp_path / "x.db")))
    assert not (tmp_path / "x.db").exists()


def test_a_missing_library_is_a_clear_error(tmp_path):
    result = runner.invoke(app, ["experiment", "--library", str(tmp_path / "nowhere"), "--db", str(tmp_path / "x.db")])
    assert result.exit_code == 2
    assert "no such manifest" in result.output and not (tmp_path / "x.db").exists()


def test_campaigns_are_named_by_strategy_and_with_several_seeds_by_seed(tmp_path):
    one = ExperimentConfig(library=tmp_path, strategies=["sigma_brdf", "random"], seed=4, name="e")
    assert [u.campaign for u in one.all_units()] == ["e-sigma_brdf", "e-random"] and one.seed_list == [4]
    many = ExperimentConfig(library=tmp_path, strategies=["sigma_brdf", "random"], seeds=[0, 2], name="e")
    assert [(u.strategy, u.seed, u.campaign) for u in many.all_units()] == [
        ("sigma_brdf", 0, "e-sigma_brdf-s0"), ("random", 0, "e-random-s0"),
        ("sigma_brdf", 2, "e-sigma_brdf-s2"), ("random", 2, "e-random-s2")]
    worker = ExperimentConfig(**{**many.__dict__, "units": [["random", 2], ["sigma_brdf", 0]]})
    assert [u.campaign for u in worker.driven()] == ["e-sigma_brdf-s0", "e-random-s2"]


def test_campaigns_are_dealt_to_workers_in_contiguous_groups(tmp_path):
    units = ExperimentConfig(library=tmp_path, strategies=["sigma_brdf", "random", "sigma_brdf_diverse"],
                             seeds=[0, 1, 2]).all_units()
    groups = deal(units, 2)
    assert [len(g) for g in groups] == [5, 4] and [u for g in groups for u in g] == units
    assert [len(g) for g in deal(units[:2], 4)] == [1, 1]


def test_an_experiment_from_before_seeds_carries_on_and_refuses_other_seeds(tmp_path):
    """Campaigns made without the "experiment" setting (one seed, named NAME-STRATEGY) resume."""
    from pipelines.campaigns import create_campaign

    cat = init_catalog(str(tmp_path / "old.db"))
    try:
        create_campaign(cat, "old-sigma_brdf", strategy="sigma_brdf", budgets=[50, 100], preset="tiny", steps=10,
                        seed=3, labels="campaign", settings={"samples": 4})
        assert recorded_seeds(cat, "old") == [3] and recorded_seeds(cat, "new") is None
        config = ExperimentConfig(library=tmp_path, strategies=["sigma_brdf", "random"], budgets=[50, 100],
                                  preset="tiny", steps=10, seed=3, name="old", settings={"samples": 4})
        assert [u.campaign for u in _campaigns(cat, config, 10, log=lambda _: None)] == ["old-sigma_brdf",
                                                                                        "old-random"]
        with cat.session() as s:
            assert "experiment" not in _campaign(s, "old-sigma_brdf").settings  # left as it was
            assert _campaign(s, "old-random").settings["experiment"] == {"name": "old", "seeds": [3]}
        with pytest.raises(ExperimentMismatch, match=r"was run with --seed 3 \(asked: --seeds 3,4\)"):
            _campaigns(cat, ExperimentConfig(**{**config.__dict__, "seeds": [3, 4]}), 10, log=lambda _: None)
    finally:
        cat.close()


def test_the_tiles_a_campaign_recorded_at_creation_are_compared_only_when_asked(tmp_path):
    """A campaign made before tiles were recorded (none in its settings) carries on, and so does one
    whose creation recorded them; asking other tiles than those recorded is refused."""
    cat = init_catalog(str(tmp_path / "tiles.db"))
    try:
        config = ExperimentConfig(library=tmp_path, strategies=["sigma_brdf", "random"], budgets=[50, 100],
                                  preset="tiny", steps=10, seed=3, name="t", settings={"samples": 4})
        _campaigns(cat, config, 10, log=lambda _: None)  # creates both, recording the tiles
        with cat.transaction(actor="test") as tx:  # as a campaign made before tiles were recorded
            camp = _campaign(tx.session, "t-random")
            camp.settings = {k: v for k, v in camp.settings.items() if k not in ("tile", "overlap")}
        assert len(_campaigns(cat, config, 10, log=lambda _: None)) == 2
        with cat.session() as s:
            assert _campaign(s, "t-sigma_brdf").settings["tile"] == 256
            assert "tile" not in _campaign(s, "t-random").settings  # left as it was: it reads DEFAULTS
        asked = ExperimentConfig(**{**config.__dict__, "settings": {"samples": 4, "tile": 128}})
        with pytest.raises(ExperimentMismatch, match=r"tile"):
            _campaigns(cat, asked, 10, log=lambda _: None)
    finally:
        cat.close()


def test_an_experiment_asked_for_more_budgets_extends_its_campaigns(tmp_path):
    """Run again with budgets added after the last, an experiment carries its campaigns further
    (`pipelines.rounds.extend`); any other change of the schedule is refused."""
    cat = init_catalog(str(tmp_path / "more.db"))
    try:
        config = ExperimentConfig(library=tmp_path, strategies=["sigma_brdf", "random"], budgets=[10, 20],
                                  preset="tiny", steps=10, seed=3, name="m", settings={"samples": 4})
        _campaigns(cat, config, 10, log=lambda _: None)
        said = []
        more = ExperimentConfig(**{**config.__dict__, "budgets": [10, 20, 40]})
        assert len(_campaigns(cat, more, 10, log=said.append)) == 2
        assert said == ["campaign m-sigma_brdf: budgets 10,20,40", "campaign m-random: budgets 10,20,40"]
        with cat.session() as s:
            assert [_campaign(s, n).budgets for n in ("m-sigma_brdf", "m-random")] == [[10, 20, 40]] * 2
        for budgets in ([10, 30, 40], [10, 20]):
            with pytest.raises(ExperimentMismatch, match="budgets"):
                _campaigns(cat, ExperimentConfig(**{**config.__dict__, "budgets": budgets}), 10, log=lambda _: None)
    finally:
        cat.close()


# --- the statistics, on made-up rounds ---------------------------------------------------------------

def _point(seed: int, budget: float, train_set: str, per_material: dict[str, dict] | None = None, **test):
    per_material = per_material or {}
    return {"seed": seed, "campaign": f"c{seed}", "round": 1, "budget": budget, "n_train": 10, "train_set": train_set,
            "test": test, "timings": {}, "per_material": per_material, "report": "../c/round-1/report.html"}


def _materials(values: list[float], **more: list[float]) -> dict[str, dict]:
    return {f"m{i}": {"l_brdf": v, **{k: vs[i] for k, vs in more.items()}} for i, v in enumerate(values)}


def test_a_metric_over_seeds_has_mean_sd_range_and_a_t_interval():
    stats = over_seeds({"0": 0.30, "1": 0.26, "2": 0.28, "3": None, "4": float("nan")})
    assert stats["n"] == 3 and stats["mean"] == pytest.approx(0.28) and stats["sd"] == pytest.approx(0.02)
    assert (stats["min"], stats["max"]) == (0.26, 0.30) and set(stats["by_seed"]) == {"0", "1", "2"}
    lo, hi = t_interval(stats)  # t(0.975, 2 df) = 4.303
    assert (lo, hi) == pytest.approx((0.28 - 4.303 * 0.02 / 3 ** 0.5, 0.28 + 4.303 * 0.02 / 3 ** 0.5))
    assert t_interval(over_seeds({"0": 0.3})) is None and over_seeds({})["mean"] is None


def test_the_bootstrap_pools_materials_over_seeds_with_equal_weight():
    assert bootstrap_mean([np.full(5, -0.02), np.full(3, -0.04)]) == pytest.approx([-0.03, -0.03])
    lo, hi = bootstrap_mean([np.array([0.1, 0.3]), np.array([0.2, 0.2, 0.2])])
    assert 0.15 <= lo < 0.2 < hi <= 0.25
    assert bootstrap_mean([np.array([0.1])]) is None and bootstrap_mean([]) is None


def test_a_strategy_against_random_over_seeds():
    """Seed 0: σ_BRDF 0.02 better on every material; seed 1: 0.01 worse on every one."""
    base0, base1 = [0.30, 0.32, 0.28, 0.31], [0.29, 0.33, 0.30, 0.27]
    mine = {"0": _materials([v - 0.02 for v in base0]), "1": _materials([v + 0.01 for v in base1])}
    theirs = {"0": _materials(base0), "1": _materials(base1)}
    runs = {"sigma_brdf": {"0": [_point(0, 10, "a", l_brdf=0.3), _point(0, 20, "b", mine["0"], l_brdf=0.2825,
                                                                        rough_rho=0.5)],
                           "1": [_point(1, 10, "c", l_brdf=0.31), _point(1, 20, "d", mine["1"], l_brdf=0.3075,
                                                                         rough_rho=0.7)]},
            "random": {"0": [_point(0, 10, "a", l_brdf=0.3), _point(0, 20, "e", theirs["0"], l_brdf=0.3025,
                                                                    rough_rho=0.4)],
                       "1": [_point(1, 10, "c", l_brdf=0.31), _point(1, 20, "f", theirs["1"], l_brdf=0.2975,
                                                                     rough_rho=0.4)]}}
    b = compare(runs)
    assert b["same_training_set"] == [10] and b["budgets"] == [20]
    cell = b["rows"][1]["cells"]["l_brdf"]
    assert cell["diff"] == pytest.approx(-0.005) and cell["better"] and cell["seeds"] == 2
    assert cell["seed_range"] == pytest.approx([-0.02, 0.01]) and cell["sd"] == pytest.approx(0.03 / 2 ** 0.5)
    assert cell["seed_ci"] == pytest.approx([-0.005 - 12.706 * 0.015, -0.005 + 12.706 * 0.015])
    assert cell["ci"] == pytest.approx([-0.005, -0.005]) and cell["n"] == 8  # every material moves alike
    assert cell["clear"] is False  # clear of test-split noise, not of the seed's
    rho = b["rows"][1]["cells"]["rough_rho"]  # no per-material values: the seed interval only
    assert rho["diff"] == pytest.approx(0.2) and rho["better"] and "ci" not in rho and rho["clear"] is False
    assert b["every_budget"] == {m: True for m in ("l_brdf", "rough_rho")}
    assert b["every_budget_clear"] == {m: False for m in ("l_brdf", "rough_rho")}
    assert compare({"sigma_brdf": runs["sigma_brdf"]}) is None


def test_a_difference_is_clear_only_when_it_outgrows_the_test_split_noise():
    rng = np.random.default_rng(3)
    base = {f"m{i}": {"l_brdf": float(v)} for i, v in enumerate(rng.uniform(0.2, 0.4, 28))}
    shifted = {c: {"l_brdf": v["l_brdf"] - 0.02} for c, v in base.items()}  # better on every material
    noisy = {c: {"l_brdf": v["l_brdf"] + float(e)} for (c, v), e in zip(base.items(), rng.normal(0, 0.05, 28))}
    clear = paired_ci(shifted, base, "l_brdf")
    assert clear["clear"] and clear["diff"] == pytest.approx(-0.02) and clear["ci"][1] < 0 and clear["n"] == 28
    vague = paired_ci(noisy, base, "l_brdf")
    assert vague["ci"][0] < vague["diff"] < vague["ci"][1]
    assert vague["clear"] == (vague["ci"][0] > 0 or vague["ci"][1] < 0)
    assert not paired_ci(base, base, "l_brdf")["clear"]
    assert paired_ci({}, base, "l_brdf") == {} and paired_ci(None, base, "l_brdf") == {}
    runs = {"sigma_brdf": {"0": [_point(0, 20, "a", shifted, l_brdf=0.28)]},
            "random": {"0": [_point(0, 20, "b", base, l_brdf=0.30)]}}
    cell = compare(runs)["rows"][0]["cells"]["l_brdf"]  # one seed: the test-split interval alone decides
    assert cell["better"] and cell["clear"] and cell["ci"] == clear["ci"] and cell["seed_ci"] is None


@pytest.mark.parametrize("curve, target, lower, needs", [
    ([(10, 0.30), (20, 0.28), (40, 0.24)], 0.26, True, 30.0),      # halfway between 20 and 40
    ([(10, 0.30), (20, 0.28), (40, 0.24)], 0.28, True, 20.0),      # exactly a point
    ([(10, 0.30), (20, 0.28), (40, 0.24)], 0.31, True, 10.0),      # already at the first budget
    ([(10, 0.30), (20, 0.28), (40, 0.24)], 0.20, True, None),      # never
    ([(10, 0.30), (20, 0.25), (40, 0.27)], 0.26, True, 18.0),      # the first crossing counts
    ([(40, 0.24), (10, 0.30), (20, None)], 0.27, True, 25.0),      # unsorted, a gap
    ([(10, 0.5), (30, 0.7)], 0.6, False, 20.0),                    # higher is better
])
def test_the_share_sigma_brdf_needs_is_interpolated_on_its_curve(curve, target, lower, needs):
    assert match_share(curve, target, lower=lower) == (pytest.approx(needs) if needs is not None else None)


def test_the_share_is_given_per_budget_of_random():
    series = {"sigma_brdf": [{"budget": b, "test": {"l_brdf": v}} for b, v in ((10, 0.30), (20, 0.27), (40, 0.25))],
              "random": [{"budget": b, "test": {"l_brdf": v}} for b, v in ((10, 0.30), (20, 0.29), (40, 0.27))]}
    rows = match_shares(series, pool=250)
    assert [r["budget"] for r in rows] == [10, 20, 40]
    assert [r["needs"] for r in rows] == pytest.approx([10.0, 40 / 3, 20.0])
    assert [r["materials"] for r in rows] == [25, 34, 50] and rows[2]["saving"] == pytest.approx(20.0)
    series["random"].append({"budget": 60, "test": {"l_brdf": 0.24}})
    assert match_shares(series, pool=250)[-1]["needs"] is None
    assert match_shares({"random": series["random"]}) is None


def _made_up(with_new_metrics: bool) -> dict:
    """Comparison data of two seeds of sigma_brdf and random, with or without the trivial/uncertainty keys."""
    runs = {}
    for strategy, shift in (("sigma_brdf", -0.01), ("random", 0.0)):
        runs[strategy] = {}
        for seed in (0, 1):
            pts = []
            for budget, l in ((10, 0.30), (20, 0.28), (40, 0.26)):
                l = l + (shift if budget > 10 else 0.0) + 0.01 * seed
                test = {"l_brdf": l, "angular_deg": 20.0, "rough_l1": 0.1, "spec_l1": 0.1, "rough_rho": 0.5,
                        "spec_rho": 0.5, "artifact_rate": 0.0, "pearson_sigma_lbrdf": 0.2 + 0.4 * seed}
                more = {}
                if with_new_metrics:
                    test |= {"trivial_l_brdf": 0.3128, "trivial_angular_deg": 23.85, "trivial_rough_l1": 0.1473,
                             "trivial_spec_l1": 0.0993, "skill_l_brdf": 1 - l / 0.3128, "skill_angular_deg": 0.1614,
                             "spearman_sigma_lbrdf": 0.5 + 0.2 * seed, "ause": 0.01, "ause_random": 0.05,
                             "topk_capture": 0.75}
                    more = {"trivial_l_brdf": [0.31, 0.32, 0.30, 0.32]}
                train_set = f"cold{seed}" if budget == 10 else f"{strategy}{seed}{budget}"
                pts.append(_point(seed, budget, train_set, _materials([l - 0.01, l + 0.01, l, l], **more), **test))
            runs[strategy][str(seed)] = pts
    facts = {f"x-{st}-s{seed}": {"strategy": st, "seed": seed, "budgets": [10, 20, 40], "preset": "tiny",
                                 "steps": 10, "rounds": 4, "state": "done", "last_budget": 40, "cold_start": ["a"],
                                 "train_s": 10.0, "evaluate_s": 2.0, "score_s": 3.0, "select_s": 0.5}
             for st in runs for seed in (0, 1)}
    return assemble("x", "sqlite:///x.db", facts, runs, pool=200, test=4, seeds=[0, 1],
                    shared=[{"campaign": "x-random-s0", "round": 1, "source": "/r/x-sigma_brdf-s0/round-1/model"}])


@pytest.mark.parametrize("with_new_metrics", [True, False])
def test_the_report_renders_with_and_without_the_trivial_and_uncertainty_metrics(with_new_metrics):
    data = _made_up(with_new_metrics)
    assert data["cost"] == {"train_s": 40.0, "evaluate_s": 8.0, "score_s": 12.0, "select_s": 2.0, "total_s": 62.0,
                            "models_reused": 1, "by_strategy": {st: {"train_s": 20.0, "evaluate_s": 4.0,
                                                                     "score_s": 6.0, "select_s": 1.0}
                                                                for st in STRATEGIES}}
    # σ_BRDF's mean curve: 0.305, 0.275, 0.255 at 10, 20, 40%; random's: 0.305, 0.285, 0.265
    assert [r["needs"] for r in data["match_random"]["sigma_brdf"]] == pytest.approx([10.0, 50 / 3, 30.0])
    assert data["headline"] in data["summary"] and "16.7% for random's 20%; 30% for random's 40%" in data["headline"]
    pearson = data["table"][1]["values"]["sigma_brdf"]["pearson_sigma_lbrdf"]
    assert (pearson["mean"], pearson["min"], pearson["max"]) == pytest.approx((0.4, 0.2, 0.6))
    html = render_html(data, None)
    assert 'id="match-table"' in html and "62 s</b> of process time" in html and 'id="vs-' not in html
    tables = {m: html[html.index(f'data-metric="{m}"'):].split("</table>")[0]
              for m in ("l_brdf", "pearson_sigma_lbrdf")}
    assert "0.4 ± 0.2828" in tables["pearson_sigma_lbrdf"] and "0.2 to 0.6 (2 seeds)" in tables["pearson_sigma_lbrdf"]
    assert "0.275 ± 0.007071" in tables["l_brdf"]
    spearman = data["table"][1]["values"]["sigma_brdf"]["spearman_sigma_lbrdf"]
    trivial = data["table"][0]["values"]["random"]["trivial_l_brdf"]
    if with_new_metrics:
        assert (spearman["mean"], spearman["min"], spearman["max"]) == pytest.approx((0.6, 0.5, 0.7))
        assert trivial["mean"] == 0.3128 and trivial["ci"] == pytest.approx([0.305, 0.3175], abs=0.006)
        for key in ("spearman_sigma_lbrdf", "skill_l_brdf", "trivial_angular_deg", "ause", "topk_capture"):
            assert f'data-metric="{key}"' in html
        assert "Not in the metrics of these rounds" not in html and "skill at 40% is" in data["summary"]
    else:
        assert spearman["n"] == 0 and spearman["mean"] is None and trivial["n"] == 0
        assert 'data-metric="spearman_sigma_lbrdf"' not in html and 'data-metric="skill_l_brdf"' not in html
        assert html.count("Not in the metrics of these rounds") == 2 and "skill at" not in data["summary"]
    assert escape(data["summary"]) in html


def test_the_batch_aware_pick_is_compared_with_plain_top_k(experiment):
    cat, *_ = experiment
    data = _report(cat)
    assert data["diverse_vs_topk"] is None  # this experiment has no sigma_brdf_diverse campaign
    html = (runs_dir(cat) / "experiment-tiny" / "experiment_report.html").read_text()
    assert 'id="diverse-table"' not in html
    # With one: a diverse series that trained on other materials and did better on L_BRDF
    runs = {**data["runs"], "sigma_brdf_diverse": {"1": [
        {**p, "train_set": "other", "test": {**p["test"], "l_brdf": p["test"]["l_brdf"] - 0.01},
         "per_material": {c: {**v, "l_brdf": v["l_brdf"] - 0.01} for c, v in p["per_material"].items()}}
        for p in data["runs"]["sigma_brdf"]["1"]]}}
    b = compare(runs, method="sigma_brdf_diverse", baseline="sigma_brdf")
    assert b["budgets"] == [50, 100] and b["every_budget"]["l_brdf"] is True
    html = render_html({**data, "diverse_vs_topk": b}, None)
    table = html[html.index('id="diverse-table"'):]
    table = table[:table.index("</table>")]
    assert table.count('<span class="yes">yes</span>') >= 2 and "diverse vs top-k" in table
    # L_BRDF is lower on every material: clear; the angular error is the same: within noise
    assert table.count("clear: Δ") == 2 and "within noise: Δ 0" in table
    assert set(JUDGED) >= set(b["every_budget"])


def test_warm_started_siblings_share_only_their_first_model(library, tmp_path, monkeypatch):
    """A warm-started campaign's first model is trained from scratch like a sibling's, so it is
    shared; every later one starts from the campaign's own previous model, so none is."""
    from catalog.models import Checkpoint
    from pipelines import shared_models
    from pipelines.campaigns import create_campaign

    monkeypatch.delenv("UMAT_AL_RUNS", raising=False)
    cat, _ = _catalog(tmp_path / "warm.db", library)
    for name in ("w-sigma_brdf-s0", "w-random-s0", "c-random-s0"):
        create_campaign(cat, name, strategy=name.split("-")[1], budgets=[50, 100], preset="tiny", steps=10,
                        labels="campaign", settings=FAST, warm_start=name.startswith("w-"))
    with cat.session() as s:
        a = _campaign(s, "w-sigma_brdf-s0")
        pool_ids = list(s.scalars(select(Material.id).where(Material.split == "pool").order_by(Material.code)))
        cold = Round(campaign_id=a.id, index=0, budget=50, strategy="cold_start", state="done", timings={})
        s.add(cold)
        s.flush()
        s.add_all(Selection(round_id=cold.id, material_id=mid, rank=i + 1, score=0.0, status="measured")
                  for i, mid in enumerate(pool_ids[:12]))
        s.commit()
    planned = shared_models.upcoming(cat, "w-random-s0", ["w-sigma_brdf-s0"])
    assert [(u.index, len(u.codes)) for u in planned] == [(1, 12)]  # not the 100% one: it starts warm
    # a campaign trained from scratch plans its 100% round too (its cold start is its own: the
    # sibling trains otherwise)
    assert [u.index for u in shared_models.upcoming(cat, "c-random-s0", ["w-sigma_brdf-s0"])] == [2]
    with cat.session() as s:  # a cold and a warm campaign never share: their later rounds differ
        assert not shared_models._same_recipe(_campaign(s, "w-random-s0"), _campaign(s, "c-random-s0"))
        b = _campaign(s, "w-random-s0")
        trained = Round(campaign_id=b.id, index=1, budget=50, strategy="random", state="selecting", timings={})
        s.add(trained)
        s.flush()
        ck = Checkpoint(campaign_id=b.id, round_id=trained.id, path="x", preset="tiny", step=10)
        s.add(ck)
        s.flush()
        trained.checkpoint_id = ck.id
        s.commit()
    assert shared_models.upcoming(cat, "w-random-s0", ["w-sigma_brdf-s0"]) == []
    cat.close()
