"""The paper's experiment, tiny: 2 strategies, budgets 50/100, a 28-material 64² library.

One run through the real `umat-al experiment` command, then checks on what it left: the
comparison report, the same cold start for every strategy, no strategy training on another's
picks, and a second run that changes nothing.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest
from sqlalchemy import func, select, update
from typer.testing import CliRunner

from catalog.db import init_catalog
from catalog.models import Campaign, Family, Material, Round, Selection
from pipelines.experiment import ExperimentConfig, beats, paired_ci, run_experiment
from pipelines.importing import import_scans
from pipelines.workspace import round_dir, runs_dir
from umat_al.cli import app

runner = CliRunner()
FAST = {"samples": 4, "tile": 64, "overlap": 8, "score_batch": 6, "thumb_side": 64, "map_side": 64,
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


def _run(library: Path, db: Path, *extra: str):
    return runner.invoke(app, ["experiment", "--library", str(library), "--strategies", ",".join(STRATEGIES),
                               "--budgets", "50,100", "--preset", "tiny", "--steps", "10", "--seed", "1",
                               "--name", "tiny", "--db", str(db), "--json", *_sets(FAST), *extra])


@pytest.fixture(scope="module")
def experiment(tmp_path_factory):
    from umat_al.synth import write_library

    mp = pytest.MonkeyPatch()
    mp.delenv("UMAT_AL_RUNS", raising=False)
    root = tmp_path_factory.mktemp("experiment")
    library = root / "lib"
    write_library(library, n=28, size=64, seed=5)
    db = root / "exp.db"
    cat, test = _catalog(db, library)
    result = _run(library, db)
    yield cat, library, db, test, result
    cat.close()
    mp.undo()


def test_worker_processes_give_the_same_rounds(experiment, tmp_path, monkeypatch):
    cat, library, *_ = experiment
    monkeypatch.delenv("UMAT_AL_RUNS", raising=False)
    other, _ = _catalog(tmp_path / "jobs.db", library)
    result = _run(library, tmp_path / "jobs.db", "--jobs", "2")
    assert result.exit_code == 0, result.output
    assert "worker 1 of 2: sigma_brdf" in result.output and "worker 2 of 2: random" in result.output
    one = json.loads((runs_dir(cat) / "experiment-tiny" / "experiment_report.json").read_text())
    two = json.loads(Path(json.loads(result.stdout)["json"]).read_text())
    assert two["finished"] and list(two["series"]) == list(STRATEGIES)
    for strategy in STRATEGIES:  # seeded and deterministic: the same picks and the same models
        a, b = one["series"][strategy], two["series"][strategy]
        assert [(p["budget"], p["train_set"]) for p in a] == [(p["budget"], p["train_set"]) for p in b]
        assert [p["test"]["l_brdf"] for p in a] == pytest.approx([p["test"]["l_brdf"] for p in b], abs=1e-6)
    other.close()


def test_the_command_prints_where_the_report_is(experiment):
    cat, *_, result = experiment
    assert result.exit_code == 0, result.output
    out = json.loads(result.stdout)
    assert Path(out["html"]) == runs_dir(cat) / "experiment-tiny" / "experiment_report.html"
    assert Path(out["html"]).is_file() and Path(out["json"]).is_file()
    assert out["finished"] is True


def test_every_strategy_reaches_every_budget(experiment):
    cat, *_ = experiment
    data = json.loads((runs_dir(cat) / "experiment-tiny" / "experiment_report.json").read_text())
    assert list(data["series"]) == list(STRATEGIES)
    with cat.session() as s:
        for strategy in STRATEGIES:
            camp = s.scalar(select(Campaign).where(Campaign.name == f"tiny-{strategy}"))
            assert (camp.strategy, camp.settings["labels"], camp.seed, camp.preset) == (strategy, "campaign", 1, "tiny")
            rounds = {r.budget: r for r in camp.rounds if r.metrics}
            assert sorted(rounds) == [50, 100]
            points = data["series"][strategy]
            assert [p["budget"] for p in points] == [50, 100]
            for p in points:
                assert p["test"] == pytest.approx(rounds[p["budget"]].metrics["test"], nan_ok=True)
                assert p["n_train"] == {50: 12, 100: 24}[p["budget"]]


def test_the_comparison_says_whether_sigma_brdf_beats_random(experiment):
    cat, *_ = experiment
    data = json.loads((runs_dir(cat) / "experiment-tiny" / "experiment_report.json").read_text())
    b = data["beats_random"]
    # At 50% both trained on the shared cold start, at 100% on the whole pool: the same
    # materials, so both budgets are shown but neither is judged.
    assert b["same_training_set"] == [50, 100] and b["budgets"] == [] and b["every_budget"] == {}
    assert [r["budget"] for r in b["rows"]] == [50, 100]
    for row in b["rows"]:
        mine = {p["budget"]: p["test"] for p in data["series"]["sigma_brdf"]}[row["budget"]]
        theirs = {p["budget"]: p["test"] for p in data["series"]["random"]}[row["budget"]]
        assert row["cells"]["l_brdf"]["method"] == mine["l_brdf"]
        assert row["cells"]["l_brdf"]["baseline"] == theirs["l_brdf"]
        assert row["cells"]["l_brdf"]["better"] == (mine["l_brdf"] < theirs["l_brdf"])
        assert row["cells"]["rough_rho"]["better"] == (mine["rough_rho"] > theirs["rough_rho"])
    assert "no budget yet where their training sets differ" in data["summary"]
    html = (runs_dir(cat) / "experiment-tiny" / "experiment_report.html").read_text()
    assert 'id="beats-table"' in html and "every budget" in html and html.count("same training set") == 12
    assert html.count('<img class="plot"') == 1
    assert not re.search(r'(src|href)="(https?:)?//', html)
    for link in re.findall(r'href="(\.\./[^"]+)"', html):  # the round reports it links to exist
        assert (runs_dir(cat) / "experiment-tiny" / link).resolve().is_file(), link
    assert data["summary"] in html


def test_the_cold_start_is_the_same_for_every_strategy(experiment):
    cat, *_ = experiment
    with cat.session() as s:
        picks = {}
        for strategy in STRATEGIES:
            camp = s.scalar(select(Campaign).where(Campaign.name == f"tiny-{strategy}"))
            cold = s.scalar(select(Round).where(Round.campaign_id == camp.id, Round.index == 0))
            assert cold.strategy == "cold_start"
            picks[strategy] = set(s.scalars(select(Material.code).join(Selection).where(Selection.round_id == cold.id)))
    assert len(picks["sigma_brdf"]) == 12
    assert picks["sigma_brdf"] == picks["random"]


def test_no_strategy_trains_on_another_strategys_picks_or_the_test_split(experiment):
    cat, library, db, test, _ = experiment
    with cat.session() as s:
        for strategy in STRATEGIES:
            camp = s.scalar(select(Campaign).where(Campaign.name == f"tiny-{strategy}"))
            own = set(s.scalars(select(Material.code).join(Selection).join(Round)
                                .where(Round.campaign_id == camp.id)))
            for r in camp.rounds:
                if r.metrics:
                    codes = set(json.loads((round_dir(cat, camp.name, r.index) / "data" / "train.json")
                                           .read_text())["codes"])
                    assert codes <= own and not codes & set(test)
                    assert len(codes) == r.metrics["n_train"]


def test_running_again_changes_nothing(experiment):
    cat, library, db, *_ = experiment
    folder = runs_dir(cat) / "experiment-tiny"
    before = (folder / "experiment_report.html").read_bytes(), (folder / "experiment_report.json").read_bytes()
    with cat.session() as s:
        n_rounds = s.scalar(select(func.count()).select_from(Round))
    result = run_experiment(ExperimentConfig(library=library, strategies=list(STRATEGIES), budgets=[50, 100],
                                             preset="tiny", steps=10, seed=1, name="tiny", db=str(db),
                                             settings=FAST))
    assert result.finished
    with cat.session() as s:
        assert s.scalar(select(func.count()).select_from(Round)) == n_rounds
    assert ((folder / "experiment_report.html").read_bytes(), (folder / "experiment_report.json").read_bytes()) == before


def test_running_again_with_other_settings_is_refused(experiment):
    cat, library, db, *_ = experiment
    result = runner.invoke(app, ["experiment", "--library", str(library), "--strategies", "sigma_brdf",
                                 "--budgets", "50,100", "--preset", "tiny", "--steps", "99", "--seed", "1",
                                 "--name", "tiny", "--db", str(db)])
    assert result.exit_code == 2
    assert "campaign tiny-sigma_brdf exists with other settings" in result.output


@pytest.mark.parametrize("args, message", [
    (["--strategies", "sigma_brdf,best_guess"], "unknown strategy 'best_guess'"),
    (["--budgets", "50,20"], "not strictly increasing"),
    (["--strategies", "random,random"], "named twice"),
    (["--jobs", "0"], "expected 1 or more worker processes"),
])
def test_bad_arguments_are_refused_before_anything_is_written(tmp_path, args, message):
    (tmp_path / "lib").mkdir()
    (tmp_path / "lib" / "manifest.csv").write_text("code,family,scan,maps\n")
    result = runner.invoke(app, ["experiment", "--library", str(tmp_path / "lib"), "--db", str(tmp_path / "x.db"),
                                 *args])
    assert result.exit_code == 2
    assert message in result.output
    assert not (tmp_path / "x.db").exists()


def test_a_missing_library_is_a_clear_error(tmp_path):
    result = runner.invoke(app, ["experiment", "--library", str(tmp_path / "nowhere"), "--db", str(tmp_path / "x.db")])
    assert result.exit_code == 2
    assert "no such manifest" in result.output and not (tmp_path / "x.db").exists()


def test_beats_compares_only_budgets_both_reached():
    series = {"sigma_brdf": [{"budget": 5, "train_set": "abc", "test": {"l_brdf": 0.5, "rough_rho": 0.1}},
                             {"budget": 10, "train_set": "def", "test": {"l_brdf": 0.2, "rough_rho": 0.5}},
                             {"budget": 20, "test": {"l_brdf": 0.1, "rough_rho": 0.4}}],
              "random": [{"budget": 5, "train_set": "abc", "test": {"l_brdf": 0.6, "rough_rho": 0.1}},
                         {"budget": 10, "train_set": "xyz", "test": {"l_brdf": 0.3, "rough_rho": 0.6}}]}
    b = beats(series)
    assert b["budgets"] == [10] and b["same_training_set"] == [5]
    assert [r["budget"] for r in b["rows"]] == [5, 10]
    b["rows"] = b["rows"][1:]
    assert b["rows"][0]["cells"]["l_brdf"]["better"] is True
    assert b["rows"][0]["cells"]["rough_rho"]["better"] is False
    assert b["every_budget"] == {"l_brdf": True, "rough_rho": False}
    assert beats({"sigma_brdf": series["sigma_brdf"]}) is None


def test_the_batch_aware_pick_is_compared_with_plain_top_k(experiment):
    from pipelines import plots
    from pipelines.experiment import JUDGED
    from pipelines.report import render

    cat, *_ = experiment
    data = json.loads((runs_dir(cat) / "experiment-tiny" / "experiment_report.json").read_text())
    assert data["diverse_vs_topk"] is None  # this experiment has no sigma_brdf_diverse campaign
    html = (runs_dir(cat) / "experiment-tiny" / "experiment_report.html").read_text()
    assert 'id="diverse-table"' not in html
    # With one: a diverse series that trained on other materials at 50% and did better on L_BRDF
    series = {**data["series"], "sigma_brdf_diverse": [
        {**p, "train_set": "other", "test": {**p["test"], "l_brdf": p["test"]["l_brdf"] - 0.01},
         "per_material": {c: {**v, "l_brdf": v["l_brdf"] - 0.01} for c, v in p["per_material"].items()}}
        for p in data["series"]["sigma_brdf"]]}
    b = beats(series, method="sigma_brdf_diverse", baseline="sigma_brdf")
    assert b["budgets"] == [50, 100] and b["every_budget"]["l_brdf"] is True
    html = render("experiment_report.html", d={**data, "diverse_vs_topk": b}, figure=None,
                  metric_labels=plots.METRICS, judged=JUDGED)
    table = html[html.index('id="diverse-table"'):]
    table = table[:table.index("</table>")]
    assert table.count('<span class="yes">yes</span>') >= 2 and "diverse vs top-k" in table
    # L_BRDF is lower on every material: clear; the angular error is the same: within noise
    assert table.count("clear: Δ") == 2 and "within noise: Δ 0" in table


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
    series = {"sigma_brdf": [{"budget": 20, "train_set": "a", "test": {"l_brdf": 0.28}, "per_material": shifted}],
              "random": [{"budget": 20, "train_set": "b", "test": {"l_brdf": 0.30}, "per_material": base}]}
    cell = beats(series)["rows"][0]["cells"]["l_brdf"]
    assert cell["better"] and cell["clear"] and cell["ci"] == clear["ci"]


def test_the_report_says_whether_each_verdict_is_clear_of_noise(experiment):
    cat, *_ = experiment
    data = json.loads((runs_dir(cat) / "experiment-tiny" / "experiment_report.json").read_text())
    for row in data["beats_random"]["rows"]:
        assert {"diff", "ci", "clear", "n"} <= set(row["cells"]["l_brdf"])  # per-material values reach it
        assert row["cells"]["l_brdf"]["n"] == len(TEST_FAMILIES)


def test_every_evaluated_round_has_its_report(experiment):
    """The rounds pipeline writes each round's report through pipelines.report: check them here,
    on a catalog the real pipeline built."""
    cat, *_ = experiment
    with cat.session() as s:
        for strategy in STRATEGIES:
            camp = s.scalar(select(Campaign).where(Campaign.name == f"tiny-{strategy}"))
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
