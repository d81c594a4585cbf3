"""Rounds end to end on a 64² synthetic library: cold start, training, scoring, selecting, done.

The helpers at the top (`make_lab`, `cli`, `counts`, …) are shared with the other round tests
(test_round_faults.py, test_worklist_cli.py, test_stopping.py, …), which import them from here;
the `library` they share is conftest.py's.  Every test that takes `backend` runs on SQLite and
on PostgreSQL (conftest.py).
"""

from __future__ import annotations

import csv
import json
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from sqlalchemy import delete, func, select, update
from typer.testing import CliRunner

from catalog.db import Catalog, init_catalog, open_catalog
from catalog.models import (Campaign, Checkpoint, Event, Family, Material, Measurement, Round, Score,
                            Selection)
from pipelines.campaigns import create_campaign
from pipelines.importing import import_measurements, import_scans
from pipelines.recipe import setting
from pipelines.workspace import run_folder
from umat_al.cli import app
from umat_al.errors import UmatError

runner = CliRunner()
pytestmark = [pytest.mark.both_backends, pytest.mark.slow]
#: Small and fast: tiny model, 4 MC samples, 32 px patches, L1-only training (the GAN is
#: trained by the whole-campaign test only).
FAST = {"samples": 4, "tile": 64, "overlap": 8, "score_batch": 5, "val_min": 2,
        "train": {"batch": 2, "patch": 32, "ckpt_every": 10, "log_every": 5, "baseline": True}}
GAN = {"train": {"batch": 2, "patch": 32, "ckpt_every": 10, "log_every": 5, "cutmix_warmup": 10}}
TEST_FAMILIES = ("crepe", "jersey", "leather", "satin")


# --- shared helpers ------------------------------------------------------------------------------

def manifest_rows(library: Path) -> dict[str, dict]:
    with open(library / "manifest.csv", newline="") as fh:
        return {r["code"]: r for r in csv.DictReader(fh)}


def make_lab(tmp_path: Path, library: Path, backend=None, *, budgets=(25, 50, 100), strategy="sigma_brdf",
             steps=10, measured_pool: tuple[str, ...] = (), create: bool = True, **campaign) -> Catalog:
    """A catalog (tmp_path/lab.db, or a new database of `backend`; store and runs in tmp_path)
    with the library's scans, one material of each TEST_FAMILIES in the test split (measured:
    what every round is evaluated on), and campaign `lab` (unless not `create`)."""
    tmp_path.mkdir(parents=True, exist_ok=True)
    url = backend.new(tmp_path, "lab") if backend is not None else f"sqlite:///{tmp_path / 'lab.db'}"
    (tmp_path / "lab.url").write_text(url)
    cat = init_catalog(url, tmp_path / "lab.store", tmp_path / "lab.runs")
    import_scans(cat, manifest=library / "manifest.csv")
    rows = manifest_rows(library)
    test = [next(c for c in sorted(rows) if rows[c]["family"] == f) for f in TEST_FAMILIES]
    with cat.session() as s:
        s.execute(update(Material).where(Material.code.in_(test)).values(split="test"))
    measure(cat, library, [*test, *measured_pool])
    if not create:
        return cat
    create_campaign(cat, "lab", strategy=strategy, budgets=budgets, preset="tiny", steps=steps, seed=1,
                    settings={**FAST, **campaign.pop("settings", {})}, **campaign)
    return cat


def clone(prepared: Path, into: Path, backend=None) -> Catalog:
    """A copy of the lab (database, store, runs) that make_lab put in `prepared`, opened.

    A SQLite copy finds its own store and runs (recorded beside the file); a PostgreSQL copy
    records them again (`init --store --runs`)."""
    for name in ("lab.store", "lab.runs"):
        if (prepared / name).is_dir():
            shutil.copytree(prepared / name, into / name, symlinks=True)
    url = (prepared / "lab.url").read_text()
    if backend is None or backend.server is None:
        for suffix in ("", "-wal", "-shm"):
            if Path(f"{url.removeprefix('sqlite:///')}{suffix}").exists():
                shutil.copy2(f"{url.removeprefix('sqlite:///')}{suffix}", into / f"lab.db{suffix}")
        return open_catalog(str(into / "lab.db"))
    return init_catalog(backend.server.database(template=url), into / "lab.store", into / "lab.runs")


def measure(cat: Catalog, library: Path, codes) -> None:
    """Import the library's measurements of `codes`."""
    rows = manifest_rows(library)
    if codes:
        import_measurements(cat, [library / rows[c]["maps"] for c in codes], manifest=library / "manifest.csv")


def db_args(cat: Catalog) -> list[str]:
    return ["--db", cat.url.removeprefix("sqlite:///"), "--store", str(cat.store.root)]


def round_folder(cat: Catalog, index: int) -> Path:
    """runs/lab/round-INDEX of the lab."""
    from pipelines.workspace import round_dir

    return round_dir(cat, "lab", index)


def cli(cat: Catalog, *args: str):
    return runner.invoke(app, [*args, *db_args(cat)], catch_exceptions=False)


def umat_al(cat: Catalog, *args: str, env: dict | None = None, **kw) -> subprocess.Popen:
    """`umat-al ARGS` as a separate process (for kills and concurrency)."""
    exe = Path(sys.executable).with_name("umat-al")
    return subprocess.Popen([str(exe), *args, *db_args(cat)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env={**os.environ, "OMP_NUM_THREADS": "1", **(env or {})}, **kw)


def counts(cat: Catalog) -> dict[str, int]:
    with cat.session() as s:
        return {m.__name__: s.scalar(select(func.count()).select_from(m))
                for m in (Round, Checkpoint, Score, Selection, Measurement, Event)}


def selections(cat: Catalog, index: int | None = None) -> list[tuple[int, str, str, str]]:
    """(round index, code, family, status) of every selection, by round and rank."""
    with cat.session() as s:
        q = (select(Round.index, Material.code, Family.name, Selection.status)
             .join(Round, Selection.round_id == Round.id).join(Material, Selection.material_id == Material.id)
             .join(Family, Material.family_id == Family.id).order_by(Round.index, Selection.rank))
        if index is not None:
            q = q.where(Round.index == index)
        return [tuple(r) for r in s.execute(q)]


def round_states(cat: Catalog) -> list[tuple[int, str, str, float]]:
    with cat.session() as s:
        return [tuple(r) for r in s.execute(select(Round.index, Round.strategy, Round.state, Round.budget)
                                            .order_by(Round.index))]


def split_test_codes(cat: Catalog) -> set[str]:
    with cat.session() as s:
        return set(s.scalars(select(Material.code).where(Material.split == "test")))


# --- cold start ----------------------------------------------------------------------------------

def test_cold_start_requests_a_random_pick_stratified_by_family(tmp_path, library, backend):
    cat = make_lab(tmp_path, library, backend)
    r = cli(cat, "round", "run")
    assert r.exit_code == 0, r.output
    assert "waiting for 6 measurement(s)" in r.output  # 25% of the 24 pool materials
    assert round_states(cat) == [(0, "cold_start", "awaiting_labels", 25.0)]
    picks = selections(cat, 0)
    assert len(picks) == 6 and len({fam for _, _, fam, _ in picks}) == 6
    assert not {code for _, code, _, _ in picks} & split_test_codes(cat)
    with cat.session() as s:
        assert s.scalar(select(func.count()).select_from(Checkpoint)) == 0  # no model for a cold start


def test_cold_start_counts_what_is_already_measured(tmp_path, library, backend):
    rows = manifest_rows(library)
    pre = [c for c in sorted(rows) if rows[c]["family"] in ("pile", "rib")][:4]  # both of pile and rib
    cat = make_lab(tmp_path, library, backend, measured_pool=tuple(pre))
    assert cli(cat, "round", "run").exit_code == 0
    picks = selections(cat, 0)
    assert len(picks) == 2  # 6 needed, 4 measured
    assert not {fam for _, _, fam, _ in picks} & {"pile", "rib"}


def test_cold_start_is_seeded(tmp_path, library, backend):
    a = make_lab(tmp_path / "a", library, backend)
    b = make_lab(tmp_path / "b", library, backend)
    assert cli(a, "round", "run").exit_code == 0 and cli(b, "round", "run").exit_code == 0
    assert selections(a) == selections(b)


@pytest.mark.sqlite_only  # what it checks is the first round's plan, not the catalog
def test_enough_labels_skips_the_cold_start(tmp_path, library, backend):
    rows = manifest_rows(library)
    pool = sorted(set(rows) - {next(c for c in sorted(rows) if rows[c]["family"] == f) for f in TEST_FAMILIES})
    cat = make_lab(tmp_path, library, backend, budgets=(25, 100), steps=2, measured_pool=tuple(pool[:6]))
    r = cli(cat, "round", "run", "--json")
    assert r.exit_code == 0, r.output
    states = round_states(cat)
    assert states[0][:2] == (0, "sigma_brdf")


# --- a whole campaign ----------------------------------------------------------------------------

def drive(cat: Catalog, library: Path, *, limit: int = 12) -> list[str]:
    """round run + simulate-lab until the campaign is finished; the outputs of round run."""
    outputs = []
    for _ in range(limit):
        r = cli(cat, "round", "run")
        assert r.exit_code == 0, r.output
        outputs.append(r.output)
        if "finished" in r.output:
            return outputs
        lab = cli(cat, "simulate-lab", "--library", str(library))
        assert lab.exit_code == 0, lab.output
    raise AssertionError(f"campaign not finished after {limit} rounds: {round_states(cat)}")


def test_a_campaign_runs_to_done_and_never_touches_the_test_split(tmp_path, library, backend):
    # select_best on (the default keeps the last step): the model chosen on the carve-out
    cat = make_lab(tmp_path, library, backend, settings={"train": {**GAN["train"], "select_best": True}})
    said = " ".join(" ".join(drive(cat, library)).split())
    assert round_states(cat) == [(0, "cold_start", "done", 25.0), (1, "sigma_brdf", "done", 25.0),
                                 (2, "sigma_brdf", "done", 50.0), (3, "sigma_brdf", "done", 100.0)]
    test = split_test_codes(cat)
    picked = {code for _, code, _, _ in selections(cat)}
    assert len(picked) == 24 and not picked & test
    with cat.session() as s:
        rounds = list(s.scalars(select(Round).order_by(Round.index)))
        for r in rounds[1:]:
            trained = set(json.loads((run_folder(cat, r.checkpoint.path).parent / "data" / "train.json").read_text())["codes"])
            assert not trained & test
            m = r.metrics
            assert m["n_train"] == len(trained) and m["budget"] == r.budget
            assert {p["code"] for p in m["per_material"]} == test
            assert set(m["test"]) >= {"l_brdf", "angular_deg", "rough_l1", "rough_rho", "spec_l1", "spec_rho",
                                      "artifact_rate", "pearson_sigma_lbrdf"}
            assert m["test"]["l_brdf"] > 0 and 0 <= m["test"]["artifact_rate"] <= 1
            assert len(m["embedding"]["points"]) == 28 and m["train_curve"]
            assert r.checkpoint.config["steps_done"] == 10 and m["model"]["sha256"] == r.checkpoint.sha256
            assert m["model"]["steps"] == r.checkpoint.config["best"]["step"]  # the model chosen on validation
            assert not set(r.checkpoint.config["validation"]) & test  # chosen on the pool, never the test split
            assert m["n_validation"] == len(r.checkpoint.config["validation"]) == m["n_train"] - r.checkpoint.config["n_fit"]
            assert m["n_validation"] > 0 and (f"round {r.index}: trained on {m['n_train']} measured materials "
                                              f"({r.checkpoint.config['n_fit']} fitted, {m['n_validation']} held out "
                                              "to choose the checkpoint and calibrate σ_BRDF) for 10 of 10 steps") in said
            assert set(r.timings) >= {"train_s", "score_s", "evaluate_s"}
        # n_train grows 6 -> 12 -> 24; round 1 scored the 18 unlabelled, round 2 the 12 left.
        assert [r.metrics["n_train"] for r in rounds[1:]] == [6, 12, 24]
        assert [len(r.scores) for r in rounds] == [0, 18, 12, 0]
        picked_r1 = {sel.material.code for sel in rounds[1].selections}
        points = {p["code"]: p["picked"] for p in rounds[1].metrics["embedding"]["points"]}
        assert {c for c, flag in points.items() if flag} == picked_r1 and len(picked_r1) == 6
        assert all(sc.map_sha256 and cat.store.has(sc.map_sha256) for sc in rounds[1].scores)
        assert rounds[3].selections == []  # the last budget selects nothing
    st = json.loads(cli(cat, "round", "status", "--json").output)
    assert st["campaign_done"] is True and st["state"] == "done"


@pytest.mark.sqlite_only  # a campaign runs to done on both backends (above); this is the plan after it
def test_extending_a_done_campaign_picks_from_its_last_scores_and_goes_on(tmp_path, library, backend):
    """`campaign extend`: the final round (done, its pool scored) goes back to selecting, picks for
    the new budget from the scores it has (none scored again), and the campaign runs on to it."""
    cat = make_lab(tmp_path, library, backend, budgets=(25, 50))
    drive(cat, library)
    assert round_states(cat)[-1] == (2, "sigma_brdf", "done", 50.0)
    report = round_folder(cat, 2) / "report.json"
    with cat.session() as s:
        scored = {(sc.scan_id, sc.sigma_brdf) for sc in s.get(Round, _round_id(s, 2)).scores}
    assert report.is_file() and len(scored) == 12
    bad = cli(cat, "campaign", "extend", "lab", "--budgets", "40")
    assert bad.exit_code == 2 and "not strictly increasing (50 then 40)" in bad.output
    assert round_states(cat)[-1] == (2, "sigma_brdf", "done", 50.0)  # nothing changed
    r = cli(cat, "campaign", "extend", "lab", "--budgets", "100")
    assert r.exit_code == 0 and "round 2 picks for 100%" in r.output, r.output
    assert round_states(cat)[-1] == (2, "sigma_brdf", "selecting", 50.0) and not report.exists()
    outputs = drive(cat, library)
    assert "scored" not in outputs[0].split("requested")[0]  # it picked from the scores it had
    assert round_states(cat)[-2:] == [(2, "sigma_brdf", "done", 50.0), (3, "sigma_brdf", "done", 100.0)]
    with cat.session() as s:
        rnd = s.get(Round, _round_id(s, 2))
        assert {(sc.scan_id, sc.sigma_brdf) for sc in rnd.scores} == scored
        picks = sorted(rnd.selections, key=lambda sel: sel.rank)
        by_sigma = sorted(rnd.scores, key=lambda sc: -sc.sigma_brdf)
        assert [sel.material_id for sel in picks] == [sc.scan.material_id for sc in by_sigma][:len(picks)]
        assert len(picks) == 12
        events = list(s.scalars(select(Event.kind).where(Event.kind == "campaign.extend")))
    assert events == ["campaign.extend"] and report.is_file()


def _round_id(s, index: int) -> int:
    return s.scalar(select(Round.id).where(Round.index == index))


@pytest.fixture(scope="module")
def round1(tmp_path_factory, library, backend) -> Path:
    """A lab whose round 1 (trained on the 6 cold-start picks) awaits its 6 requests."""
    folder = tmp_path_factory.mktemp("round1")
    cat = make_lab(folder, library, backend)
    assert cli(cat, "round", "run").exit_code == 0  # the cold start
    assert cli(cat, "simulate-lab", "--library", str(library)).exit_code == 0
    r = cli(cat, "round", "run")  # round 1 trains, scores, selects
    assert r.exit_code == 0 and "waiting for 6" in r.output, r.output
    (folder / "round-run.out").write_text(r.output)
    cat.close()
    return folder


@pytest.mark.sqlite_only  # the metrics a round computes; rounds on PostgreSQL: the whole campaign's test
def test_evaluation_stands_beside_the_trivial_predictor(round1, tmp_path, library, backend):
    """Round.metrics["test"] holds the trivial predictor's metrics (recomputed here from the
    library's maps of the round's training set), the skill and how well σ_BRDF tracks the error;
    `round run` warns exactly when the skill is not positive."""
    import numpy as np
    import torch

    from pipelines.round_metrics import behind_trivial
    from umat_al import mapio
    from umat_al.metrics import QUALITY_KEYS, table2, trivial_maps

    cat = clone(round1, tmp_path, backend)
    with cat.session() as s:
        r1 = s.scalar(select(Round).where(Round.index == 1))
        metrics, data = r1.metrics, run_folder(cat, r1.checkpoint.path).parent / "data"
    rows = manifest_rows(library)
    maps = {c: torch.from_numpy(mapio.read_maps(library / rows[c]["maps"]).to_array()) for c in rows}
    trained = json.loads((data / "train.json").read_text())["codes"]
    rough, spec = (float(np.mean([maps[c][ch].mean() for c in trained])) for ch in (3, 4))
    flat = {row["code"]: table2(maps[row["code"]], trivial_maps(maps[row["code"]], rough, spec))
            for row in metrics["per_material"]}
    for row in metrics["per_material"]:
        assert row["trivial_l_brdf"] == pytest.approx(flat[row["code"]]["l_brdf"], rel=1e-4)
        assert row["trivial_angular_deg"] == pytest.approx(flat[row["code"]]["angular_deg"], rel=1e-4)
    test = metrics["test"]
    for name in ("l_brdf", "angular_deg", "rough_l1", "spec_l1"):
        assert test[f"trivial_{name}"] == pytest.approx(np.mean([f[name] for f in flat.values()]), rel=1e-4)
    for name in ("l_brdf", "angular_deg"):
        assert test[f"skill_{name}"] == pytest.approx(1 - test[name] / test[f"trivial_{name}"])
    assert set(QUALITY_KEYS) <= set(test) and test["topk_k"] == 1  # 4 test materials: max(1, round(4 / 4))
    assert -1 <= test["spearman_sigma_lbrdf"] <= 1 and test["topk_capture"] in (0.0, 1.0)
    assert test["ause"] >= 0 and test["ause_random"] >= 0
    curves = metrics["sparsification"]
    assert set(curves) == {"fraction", "sigma", "oracle"} and len(curves["sigma"]) == 20
    assert curves["oracle"][0] == pytest.approx(test["l_brdf"])
    said = (round1 / "round-run.out").read_text()
    assert "round 1: evaluated on 4 test materials: L_BRDF " in said
    warned = "warning: round 1's model does not beat the trivial predictor" in said
    assert warned == bool(behind_trivial(test))


@pytest.mark.sqlite_only  # the round's calibration, not the catalog
def test_a_round_with_too_few_validation_materials_says_it_cannot_calibrate(round1, tmp_path, backend):
    cat = clone(round1, tmp_path, backend)
    with cat.session() as s:
        r1 = s.scalar(select(Round).where(Round.index == 1))
        cal, ck = r1.metrics["calibration"], r1.checkpoint
    assert cal["fit"] is None and cal["test"] is None, cal
    assert "cannot calibrate σ_BRDF: 2 validation materials" in cal["why_not"], cal
    assert sorted(p["code"] for p in cal["validation"]) == sorted(ck.config["validation"])
    assert json.loads((run_folder(cat, ck.path) / "calibration.json").read_text())["fit"] is None
    assert all(i["expected_l_brdf"] is None for i in json.loads(cli(cat, "next", "--format", "json").output))
    assert "too few validation materials to calibrate" in " ".join(cli(cat, "next").output.split())
    assert "Not calibrated: cannot calibrate" in (round_folder(cat, 1) / "report.html").read_text()


@pytest.mark.sqlite_only  # what it checks is the fit on the model's validation materials, not the catalog
def test_a_round_calibrates_sigma_on_its_validation_materials(tmp_path, library, backend):
    """With 4 validation materials the round fits the calibration on them (never on the test
    split), writes it beside its model, checks it on the test split, and `next`, the picks
    and the report read σ_BRDF through it."""
    import numpy as np

    from umat_al.calibration import Calibration

    cat = make_lab(tmp_path, library, backend, settings={"val_min": 4})
    assert cli(cat, "round", "run").exit_code == 0
    assert cli(cat, "simulate-lab", "--library", str(library)).exit_code == 0
    assert cli(cat, "round", "run").exit_code == 0
    with cat.session() as s:
        r1 = s.scalar(select(Round).where(Round.index == 1))
        metrics, ck = r1.metrics, r1.checkpoint
    cal = metrics["calibration"]
    codes = [p["code"] for p in cal["validation"]]
    assert sorted(codes) == sorted(ck.config["validation"]) and len(codes) == 4
    assert not set(codes) & split_test_codes(cat)
    assert cal["fit"] is not None and cal["fit"]["n"] == 4 and cal["fit"]["b"] >= 0
    assert json.loads((run_folder(cat, ck.path) / "calibration.json").read_text()) == cal
    with cat.session() as s:
        camp = s.scalar(select(Campaign))
        assert cal["sigma_from"] == {"samples": setting(camp, "samples"), "tile": setting(camp, "tile"),
                                     "overlap": min(setting(camp, "overlap"), setting(camp, "tile") // 4)}
    fit = Calibration.from_dict(cal["fit"])
    per = metrics["per_material"]
    low, high = fit.interval([p["sigma_brdf"] for p in per])
    inside = [lo <= p["l_brdf"] <= hi for p, lo, hi in zip(per, low, high)]
    assert cal["test"]["n"] == len(per) and cal["test"]["coverage"] == pytest.approx(np.mean(inside))
    items = json.loads(cli(cat, "next", "--format", "json").output)
    for i in items:
        assert i["expected_l_brdf"] == pytest.approx(float(fit.expected(i["sigma_brdf"])))
        assert i["expected_low"] < i["expected_l_brdf"] < i["expected_high"]
    table = cli(cat, "next")
    assert "expected L_BRDF" in table.output and "80% interval" in table.output
    html = (round_folder(cat, 1) / "report.html").read_text()
    assert 'id="calibration-table"' in html and 'id="reliability-bins"' in html
    assert f'{items[0]["expected_l_brdf"]:.3g}' in html


@pytest.mark.parametrize("skills, named", [({"skill_l_brdf": 0.1, "skill_angular_deg": 0.2}, []),
                                           ({"skill_l_brdf": -0.1, "skill_angular_deg": 0.2}, ["L_BRDF"]),
                                           ({"skill_l_brdf": 0.1, "skill_angular_deg": 0.0}, ["angular error"]),
                                           ({"skill_l_brdf": None}, []), ({}, [])])
def test_the_warning_names_each_metric_behind_the_trivial_predictor(skills, named):
    from pipelines.round_metrics import behind_trivial, trivial_warning

    assert list(behind_trivial(skills)) == named
    warning = trivial_warning(skills, who="round 3's model")
    if named:
        assert warning.startswith("warning: round 3's model does not beat the trivial predictor")
        assert all(f"{label} (skill" in warning for label in named) and "\n" not in warning
    else:
        assert warning is None


@pytest.mark.sqlite_only  # the round's ranking, not the catalog
def test_selection_follows_the_strategy(round1, tmp_path, backend):
    cat = clone(round1, tmp_path, backend)
    with cat.session() as s:
        r1 = s.scalar(select(Round).where(Round.index == 1))
        sigma = {sc.scan.material.code: sc.sigma_brdf for sc in r1.scores}
        picked = [sel.material.code for sel in r1.selections]
        reasons = [sel.reason for sel in r1.selections]
    ranked = sorted(sigma, key=lambda c: (-sigma[c], c))
    assert len(sigma) == 18 and picked == ranked[:6]
    assert reasons[0].startswith("\u03c3_BRDF ") and "1st highest of 18 unmeasured" in reasons[0]
    assert reasons[5].endswith("6th highest of 18 unmeasured")


def test_a_kmeanspp_campaign_with_a_typicality_cold_start_selects_through_the_cli(tmp_path, library, backend):
    """`campaign create --strategy sigma_brdf_kmeanspp --set cold_start=typiclust`: round 0 picks one
    typical scan per cluster of an untrained generator's embeddings, round 1 scores the pool (each
    score with its embedding) and picks its batch by k-means++; a round whose scores have no
    embedding (scored before they were kept) picks in σ_BRDF order and says so."""
    cat = make_lab(tmp_path, library, backend, create=False)
    sets = [f"{k}={json.dumps(v)}" for k, v in FAST.items() if k != "train"]
    sets += [f"train.{k}={json.dumps(v)}" for k, v in FAST["train"].items()] + ["cold_start=typiclust"]
    made = cli(cat, "campaign", "create", "lab", "--strategy", "sigma_brdf_kmeanspp", "--budgets", "25,50,100",
               "--preset", "tiny", "--steps", "10", "--seed", "1", *[a for x in sets for a in ("--set", x)])
    assert made.exit_code == 0, made.output
    r = cli(cat, "round", "run")
    assert r.exit_code == 0 and "waiting for 6 measurement(s)" in r.output, r.output
    assert "embedded 24 pool scans with an untrained tiny generator (seed 1)" in r.output
    assert round_states(cat) == [(0, "cold_start_typiclust", "awaiting_labels", 25.0)]
    with cat.session() as s:
        reasons = list(s.scalars(select(Selection.reason).order_by(Selection.rank)))
    assert len(reasons) == 6 and all(x.startswith("cold start: most typical of cluster ") for x in reasons)
    assert cli(cat, "simulate-lab", "--library", str(library)).exit_code == 0
    r = cli(cat, "round", "run")
    assert r.exit_code == 0, r.output
    assert round_states(cat)[1] == (1, "sigma_brdf_kmeanspp", "awaiting_labels", 25.0)
    with cat.session() as s:
        r1 = s.scalar(select(Round).where(Round.index == 1))
        assert len(r1.scores) == 18 and all(len(sc.embedding) == 32 for sc in r1.scores)  # tiny's embed_dim
        picked = [(sel.material.code, sel.reason) for sel in sorted(r1.selections, key=lambda x: x.rank)]
        top = max(r1.scores, key=lambda sc: (sc.sigma_brdf, -sc.scan_id)).scan.material.code
    assert len(picked) == 6 and picked[0][0] == top
    assert "the first of the σ_BRDF-weighted k-means++ batch" in picked[0][1]
    assert all("by σ_BRDF-weighted k-means++ (seed 2)" in why for _, why in picked[1:])
    worklist = cli(cat, "next", "--format", "csv")
    rows = list(csv.DictReader(worklist.output.splitlines()))
    assert [row["code"] for row in rows] == [code for code, _ in picked] and "k-means++" in rows[1]["reason"]
    # The same round as if scored before embeddings were kept: σ_BRDF order, said in the log and every reason.
    with cat.transaction(actor="test") as tx:
        tx.session.execute(update(Score).where(Score.round_id == r1.id).values(embedding=None))
        tx.session.execute(delete(Selection).where(Selection.round_id == r1.id))
        tx.session.execute(update(Round).where(Round.id == r1.id).values(state="selecting"))
    r = cli(cat, "round", "run")
    assert r.exit_code == 0, r.output
    assert "campaign lab round 1: 18 of 18 candidates' scores have no embedding" in " ".join(r.output.split())
    with cat.session() as s:
        again = [sel.reason for sel in s.scalars(select(Selection).where(Selection.round_id == r1.id)
                                                  .order_by(Selection.rank))]
    assert len(again) == 6 and all("sigma_brdf_kmeanspp fell back to σ_BRDF order" in why for why in again)


def test_run_twice_does_nothing_twice(round1, tmp_path, backend):
    cat = clone(round1, tmp_path, backend)
    before = counts(cat)
    for _ in range(2):
        again = cli(cat, "round", "run")
        assert again.exit_code == 0
        assert "waiting for 6 measurement(s)" in again.output
        assert counts(cat) == before
    with cat.session() as s:
        assert s.scalar(select(Campaign.lease_holder)) is None


@pytest.mark.sqlite_only  # what it checks is the next round's pick, not the catalog
def test_skip_gets_a_replacement_in_the_next_round(tmp_path, library, backend):
    cat = make_lab(tmp_path, library, backend)
    assert cli(cat, "round", "run").exit_code == 0
    skipped = selections(cat, 0)[0][1]
    assert cli(cat, "skip", skipped, "--reason", "too stiff for the holder").exit_code == 0
    assert cli(cat, "simulate-lab", "--library", str(library)).exit_code == 0
    r = cli(cat, "round", "run")
    assert r.exit_code == 0, r.output
    with cat.session() as s:
        r1 = s.scalar(select(Round).where(Round.index == 1))
        assert r1.metrics["n_train"] == 5  # the skipped one is missing from round 1's training
    picks = selections(cat, 1)
    assert len(picks) == 7  # 12 for 50%, 5 measured: one more than without the skip
    assert skipped not in {c for _, c, _, _ in picks}


@pytest.mark.sqlite_only  # what it checks is the training's starting weights, not the catalog
def test_warm_start_begins_from_the_previous_rounds_weights(tmp_path, library, backend):
    cat = make_lab(tmp_path, library, backend, budgets=(25, 100), steps=60, warm_start=True,
                   settings={"epochs": 8, "min_steps": 1, "warm_epochs": 1})
    drive(cat, library)
    with cat.session() as s:
        r1, r2 = (s.scalar(select(Round).where(Round.index == i)) for i in (1, 2))
        fitted = [set(json.loads((run_folder(cat, r.checkpoint.path) / "heldout.json").read_text())["train"])
                  for r in (r1, r2)]
        assert r1.checkpoint.config["steps_done"] == math.ceil(8 * len(fitted[0]) / 2)  # from scratch: epochs
        added = len(fitted[1] - fitted[0])
        assert 0 < added < len(fitted[1])
        # its own schedule, from round 1's weights: warm_epochs passes over what round 1 did not fit
        assert r2.checkpoint.config["steps_done"] == math.ceil(1 * added / 2)
        assert r2.checkpoint.config["init_weights"] == r1.checkpoint.path
        started = json.loads((run_folder(cat, r2.checkpoint.path) / "config.json").read_text())["data"]["init_weights"]
        assert started["generator_sha256"] == r1.checkpoint.sha256  # the model round 1 was scored with
        assert r2.checkpoint.config["warm_start"] is True and r2.metrics["n_train"] == 24
        assert r1.checkpoint.path != r2.checkpoint.path
    assert (run_folder(cat, r1.checkpoint.path) / "checkpoints").is_dir()  # round 1's run is left as it was


# --- the round's training budget and validation carve-out -----------------------------------------

def test_a_rounds_steps_grow_with_its_materials_within_floor_and_cap():
    from pipelines.recipe import round_steps

    camp = Campaign(name="c", preset="tiny", steps=1000, seed=0, settings={"epochs": 100, "min_steps": 50})
    assert [round_steps(camp, n, 16) for n in (4, 40, 400)] == [50, 250, 1000]
    assert round_steps(Campaign(name="c", steps=77, settings={"epochs": 0}), 400, 16) == 77  # a fixed count
    # warm-started: warm_epochs (default 150) passes over the materials added, in the same bounds
    assert [round_steps(camp, 400, 16, n_added=n) for n in (1, 40, 400)] == [50, 375, 1000]
    camp.settings["warm_epochs"] = 0  # 0: as from scratch
    assert round_steps(camp, 400, 16, n_added=40) == 1000


def test_a_validation_carve_out_too_large_is_refused_before_training(tmp_path, library, backend):
    cat = make_lab(tmp_path, library, backend, budgets=(25, 100), settings={"val_min": 50})
    first = cli(cat, "round", "run")  # cold start: asks for labels, trains nothing
    assert first.exit_code == 0, first.output
    assert cli(cat, "simulate-lab", "--library", str(library)).exit_code == 0
    r = cli(cat, "round", "run")
    assert r.exit_code != 0 and "campaign lab: a validation carve-out of 50 materials does not fit 6 measured " \
        "ones" in r.output
    assert not (round_folder(cat, 1) / "model").exists()


def test_set_parses_settings_and_refuses_unknown_ones():
    from pipelines.recipe import parse_settings

    assert parse_settings(["epochs=50", "train.l1_warmup=1.0", "train.schedule=cosine"]) == \
        {"epochs": 50, "train": {"l1_warmup": 1.0, "schedule": "cosine"}}
    with pytest.raises(UmatError, match="unknown setting"):
        parse_settings(["epoch=50"])


@pytest.mark.parametrize("settings, message", [({"epochs": -1}, "epochs=-1"), ({"val_fraction": 0.9}, "0..0.5"),
                                               ({"min_steps": 0}, "min_steps=0"),
                                               ({"train": {"schedule": "sometimes"}}, "schedule"),
                                               ({"train": {"nonsense": 1}}, "nonsense"),
                                               ({"train": {"generator": {"decoder_drop": 1.5}}}, "decoder_drop=1.5"),
                                               ({"train": {"generator": {"widthz": [8, 16]}}}, "widthz"),
                                               ({"train": {"generator": [8, 16]}}, "expected a JSON object"),
                                               ({"strategy_params": {"penalty": 1}}, "takes no parameter 'penalty'"),
                                               ({"strategy_params": [1]}, "expected a JSON object"),
                                               ({"cold_start": "kmeans"}, "cold_start='kmeans'.*'stratified', "
                                                                          "'typiclust'"),
                                               ({"cold_start": ["typiclust"]}, "cold_start=\\['typiclust'\\]"),
                                               ({"strategy_params": {"beta": 1}}, "takes no parameter 'beta'")])
def test_settings_that_cannot_work_are_refused_at_create(tmp_path, settings, message):
    cat = init_catalog(str(tmp_path / "c.db"), tmp_path / "c.store")
    with pytest.raises(UmatError, match=message):
        create_campaign(cat, "c", settings=settings)
    with cat.session() as s:
        assert s.scalar(select(func.count()).select_from(Campaign)) == 0
