"""The round report: sections, JSON keys, numbers from the catalog, idempotence, degraded rounds,
and the `umat-al report` command.  The catalog is written row by row, as the rounds pipeline
writes it (contract: Round.metrics / Round.timings, Selection rank/score/reason)."""

from __future__ import annotations

import hashlib
import json
import random
import re
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from typer.testing import CliRunner

from catalog.db import Catalog
from catalog.models import (Campaign, Checkpoint, Family, Material, Measurement, Round, Scan, Score,
                            Selection)
from pipelines.campaigns import UnknownCampaign
from pipelines.formatting import fmt_pct_change, fmt_when, pct_change
from pipelines.report import ReportUnavailable, find_round, write_round_report
from pipelines.workspace import round_dir
from umat_al.cli import app

pytestmark = [pytest.mark.slow, pytest.mark.figures]  # renders whole reports (matplotlib) of a hand-built catalog
FAMILIES = ("plain", "jersey", "leather")
POOL = [f"P{i:02d}" for i in range(1, 13)]
TEST = [f"T{i:02d}" for i in range(1, 7)]


def _sha(text: str) -> str:
    return hashlib.sha256(text.encode()).hexdigest()


def _metrics(rng: random.Random, *, n_train: int, budget: float, level: float, picked: set[str],
             families: dict[str, str], trivial: float | None = None) -> dict:
    """A round's metrics as jobs.evaluate writes them; with `trivial` (the trivial predictor's error
    as a multiple of the model's), the trivial predictor, the skill and the uncertainty quality too,
    as rounds since issue 8 have them (without: an older round's)."""
    per = [{"code": c, "family": families[c], "l_brdf": level * (0.8 + 0.4 * rng.random()),
            "angular_deg": 30 * level * (0.8 + 0.4 * rng.random()), "rough_l1": 0.2 * rng.random(),
            "spec_l1": 0.1 * rng.random(), "sigma_brdf": -6 + level + 0.3 * rng.random()} for c in TEST]
    points = [{"code": c, "family": families[c], "x": rng.gauss(FAMILIES.index(families[c]), 0.3),
               "y": rng.gauss(0, 0.5), "picked": c in picked, "split": "test" if c in TEST else "pool"}
              for c in POOL + TEST]
    test = {"l_brdf": float(np.mean([p["l_brdf"] for p in per])),
            "angular_deg": float(np.mean([p["angular_deg"] for p in per])),
            "rough_l1": 0.1 * level, "rough_rho": 0.5 + 0.1 * rng.random(), "spec_l1": 0.05 * level,
            "spec_rho": 0.4 + 0.1 * rng.random(), "artifact_rate": 0.1,
            "pearson_sigma_lbrdf": 0.3 + 0.2 * rng.random()}
    extra = {}
    if trivial is not None:
        from umat_al.metrics import sigma_brdf_quality

        for p in per:
            p["trivial_l_brdf"], p["trivial_angular_deg"] = trivial * p["l_brdf"], trivial * p["angular_deg"]
        test.update({f"trivial_{k}": trivial * test[k] for k in ("l_brdf", "angular_deg", "rough_l1", "spec_l1")})
        test.update({"skill_l_brdf": 1 - 1 / trivial, "skill_angular_deg": 1 - 1 / trivial})
        quality = sigma_brdf_quality(per)
        extra["sparsification"] = quality.pop("sparsification")
        test.update(quality)
    return {"n_train": n_train, "n_validation": n_train // 3, "budget": budget, "test": test, "per_material": per, **extra,
            "embedding": {"method": "pca", "points": points},
            "train_curve": [{"step": s, "loss_g": 1.0 / (1 + s), "loss_d": 0.7 - 0.001 * s} for s in range(0, 50, 5)],
            "model": {"preset": "tiny", "params": 123456, "checkpoint": "model/last.safetensors",
                      "sha256": _sha(f"ckpt{budget}"), "steps": 50}}


def _thumb(path: Path, seed: int) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    Image.fromarray((rng.random((32, 64, 3)) * 255).astype(np.uint8)).save(path)


def build_lab(cat: Catalog, *, second_campaign: bool = True) -> dict[str, int]:
    """Campaign `lab` (sigma_brdf, budgets 20/50/100): round 0 done with 2 measured picks (its model
    worse than the trivial predictor), round 1 awaiting labels with 6 requested picks (thumbnails
    written), round 2 final (no picks) with metrics.  With `second_campaign`, `base` (random) with
    two rounds evaluated before the trivial predictor was measured (older metrics).
    Returns round ids by name ("lab0", "lab1", "lab2", "base0", "base1")."""
    rng = random.Random(7)
    ids: dict[str, int] = {}
    with cat.session() as s:
        fam = {f.name: f for f in s.query(Family).filter(Family.name.in_(FAMILIES))}
        families = {c: FAMILIES[i % 3] for i, c in enumerate(POOL + TEST)}
        mats: dict[str, Material] = {}
        for c in POOL + TEST:
            m = Material(code=c, family_id=fam[families[c]].id, split="test" if c in TEST else "pool")
            s.add(m)
            s.flush()
            mats[c] = m
            s.add(Scan(material_id=m.id, sha256=_sha(c), filename=f"{c}.tif", width=64, height=64, channels=3,
                       bit_depth=16, color_space="linear", ppi=1000.0))
        for c in TEST + POOL[:6]:
            s.add(Measurement(material_id=mats[c].id, normals_sha256=_sha(c + "m"), roughness_sha256=_sha(c + "m"),
                              specular_sha256=_sha(c + "m"), filename=f"{c}.exr", width=64, height=64))
        s.flush()
        scans = {sc.material_id: sc for sc in s.query(Scan)}

        camp = Campaign(name="lab", strategy="sigma_brdf", budgets=[20, 50, 100], preset="tiny", steps=50, seed=0)
        s.add(camp)
        s.flush()
        plan = [(0, 20.0, "done", POOL[4:6], "measured", 0.30, 0.95),
                (1, 50.0, "awaiting_labels", POOL[6:12], "requested", 0.25, 1.25),
                (2, 100.0, "done", [], "requested", 0.20, 1.5)]
        for index, budget, state, picks, status, level, trivial in plan:
            rnd = Round(campaign_id=camp.id, index=index, budget=budget, strategy="sigma_brdf", state=state,
                        metrics=_metrics(rng, n_train=int(budget / 100 * len(POOL)), budget=budget, level=level,
                                         picked=set(picks), families=families, trivial=trivial),
                        timings={"train_s": 12.5 + index, "score_s": 3.25, "select_s": 0.01, "evaluate_s": 1.5})
            s.add(rnd)
            s.flush()
            ck = Checkpoint(campaign_id=camp.id, round_id=rnd.id, path=f"lab/round-{index}/model", preset="tiny",
                            step=50, sha256=_sha(f"ckpt{budget}"))
            s.add(ck)
            s.flush()
            rnd.checkpoint_id = ck.id
            for c in POOL[4 + 2 * index:] if index < 2 else []:  # the pool still unmeasured then
                s.add(Score(round_id=rnd.id, scan_id=scans[mats[c].id].id, sigma_brdf=-5 + rng.random(),
                            sigma_normals=rng.random(), sigma_rough=rng.random(), sigma_spec=rng.random()))
            for rank, c in enumerate(picks, start=1):
                s.add(Selection(round_id=rnd.id, material_id=mats[c].id, rank=rank, score=-4 - 0.1 * rank,
                                reason=f"σ_BRDF rank {rank} in family {families[c]}", status=status))
            ids[f"lab{index}"] = rnd.id
        if second_campaign:
            base = Campaign(name="base", strategy="random", budgets=[20, 50, 100], preset="tiny", steps=50, seed=0)
            s.add(base)
            s.flush()
            for index, budget, level in ((0, 20.0, 0.31), (1, 50.0, 0.29)):
                rnd = Round(campaign_id=base.id, index=index, budget=budget, strategy="random", state="done",
                            metrics=_metrics(rng, n_train=int(budget / 100 * len(POOL)), budget=budget,
                                             level=level, picked=set(), families=families))
                s.add(rnd)
                s.flush()
                ids[f"base{index}"] = rnd.id
    for i, c in enumerate(POOL[6:12]):
        _thumb(round_dir(cat, "lab", 1) / "thumbs" / f"{c}.png", i)
    return ids


runner = CliRunner()


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    """One catalog whose reports of three rounds are written once, for the tests that only read them."""
    from catalog.db import init_catalog

    mp = pytest.MonkeyPatch()
    mp.delenv("UMAT_AL_RUNS", raising=False)
    root = tmp_path_factory.mktemp("written")
    cat = init_catalog(str(root / "catalog.db"))
    ids = build_lab(cat)
    paths = {name: write_round_report(cat, ids[name]) for name in ("lab1", "lab2", "base1")}
    yield cat, ids, paths
    cat.close()
    mp.undo()


@pytest.fixture
def lab(catalog, monkeypatch):
    """A catalog of our own, for the tests that change it."""
    monkeypatch.delenv("UMAT_AL_RUNS", raising=False)
    return catalog, build_lab(catalog)


def _write(cat: Catalog, round_id: int) -> tuple[str, dict]:
    path = write_round_report(cat, round_id)
    return path.read_text(), json.loads(path.with_suffix(".json").read_text())


def _read(written, name: str) -> tuple[str, dict]:
    path = written[2][name]
    return path.read_text(), json.loads(path.with_suffix(".json").read_text())


def _round(cat: Catalog, round_id: int) -> Round:
    with cat.session() as s:
        return s.get(Round, round_id)


SECTIONS = ("summary", "metrics", "budget", "sigma-error", "families", "picks", "embedding", "training",
            "timings", "model")


def test_report_goes_beside_the_database(written):
    cat, ids, paths = written
    path = paths["lab1"]
    assert path == Path(cat.url.removeprefix("sqlite:///")).with_suffix(".runs") / "lab" / "round-1" / "report.html"
    assert path.with_suffix(".json").is_file()
    assert not [p for p in path.parent.iterdir() if p.name.endswith(".tmp")]


def test_runs_dir_follows_the_environment(lab, tmp_path, monkeypatch):
    cat, ids = lab
    monkeypatch.setenv("UMAT_AL_RUNS", str(tmp_path / "elsewhere"))
    assert write_round_report(cat, ids["lab0"]) == tmp_path / "elsewhere" / "lab" / "round-0" / "report.html"


def test_html_has_every_section_and_is_self_contained(written):
    cat, ids, _ = written
    html, _ = _read(written, "lab1")
    for section in SECTIONS:
        assert f'id="{section}"' in html, section
    assert html.count('<img class="plot"') == 5  # budget, σ vs error, families, embedding, training
    assert html.count('<img class="thumb"') == 6
    assert not re.search(r'(src|href)="(https?:)?//', html)
    assert "<script" not in html


def test_json_has_the_keys(written):
    cat, ids, _ = written
    _, data = _read(written, "lab1")
    assert {"campaign", "round", "summary", "counts", "metrics", "previous", "by_family", "history",
            "next_budget", "picks", "scores", "embedding", "train_curve", "timings", "total_s", "model"} <= set(data)
    assert data["round"]["index"] == 1 and data["campaign"]["name"] == "lab"
    assert data["next_budget"] == 100
    assert data["counts"] == {"pool": 12, "pool_labeled": 6, "pool_requested": 6, "test": 6, "test_measured": 6}
    assert [p["rank"] for p in data["picks"]] == [1, 2, 3, 4, 5, 6]
    assert {"code", "family", "score", "reason", "status", "sigma_brdf", "thumbnail"} <= set(data["picks"][0])
    assert [f["family"] for f in data["by_family"]] == ["jersey", "leather", "plain"]


def test_numbers_in_the_html_match_the_catalog(written):
    cat, ids, _ = written
    html, data = _read(written, "lab1")
    rnd = _round(cat, ids["lab1"])
    for key, value in rnd.metrics["test"].items():
        assert f'data-metric="{key}">{value:.4g}<' in html, key
    with cat.session() as s:
        picks = s.query(Selection, Material).join(Material).filter(Selection.round_id == rnd.id).all()
        assert len(picks) == 6
        for sel, mat in picks:
            score = s.query(Score).join(Scan).filter(Score.round_id == rnd.id, Scan.material_id == mat.id).one()
            row = re.search(rf"<tr><td class=\"num\">{sel.rank}</td><td><b>{mat.code}</b></td>.*?</tr>", html, re.S)
            assert row, mat.code
            assert f">{score.sigma_brdf:.4g}<" in row.group(0)
            assert f">{sel.score:.4g}<" in row.group(0)
            assert sel.reason in row.group(0)
    assert f"{rnd.timings['train_s']:.3g} s" in html
    assert rnd.metrics["model"]["sha256"] in html


def test_trained_on_says_what_the_carve_out_was_for():
    from pipelines.formatting import trained_on

    assert trained_on(51, 5, 20) == "trained on 51 measured materials, 20% of the pool (46 fitted, 5 held out to calibrate σ_BRDF)"
    assert trained_on(51, 5, chose=True).endswith("(46 fitted, 5 held out to choose the checkpoint and calibrate σ_BRDF)")
    assert trained_on(51, 0) == "trained on 51 measured materials"


def test_a_round_that_kept_its_last_step_says_the_carve_out_only_calibrated(lab):
    """The default recipe keeps the last step's model: the summary must not say it chose one."""
    cat, ids = lab
    with cat.transaction(actor="test") as tx:
        rnd = tx.session.get(Round, ids["lab1"])
        rnd.metrics = {**rnd.metrics, "chose_checkpoint": False}
    html, data = _write(cat, ids["lab1"])
    assert "(4 fitted, 2 held out to calibrate σ_BRDF)" in data["summary"], data["summary"]
    assert "choose the checkpoint" not in data["summary"]
    assert "the other 2 held out to calibrate σ_BRDF." in html and "choose its checkpoint" not in html


def test_summary_says_what_happened(written):
    cat, ids, _ = written
    html, data = _read(written, "lab1")
    now, before = (_round(cat, ids[k]).metrics["test"]["l_brdf"] for k in ("lab1", "lab0"))
    pct = (now - before) / before * 100
    assert abs(pct) >= 1  # the fixture's rounds differ by a few percent: printed without decimals
    change = f"{pct:+.0f}%".replace("-", "−")
    summary = data["summary"]
    assert summary.startswith("Round 1 of campaign lab")
    assert "trained on 6 measured materials, 50% of the pool (4 fitted, 2 held out to choose the checkpoint and calibrate σ_BRDF)" in summary
    assert f"L_BRDF on 6 test materials {now:.4g} ({change} vs round 0)" in summary
    assert "picked 6 for measurement (to reach 100%)" in summary
    assert summary in html
    assert ("the model was trained on 6 measured pool materials: fitted on 4, the other 2 held out to choose its "
            "checkpoint and calibrate σ_BRDF.") in " ".join(html.split())


def test_writing_twice_gives_the_same_files(written):
    cat, ids, paths = written
    path = paths["lab1"]
    first = path.read_bytes(), path.with_suffix(".json").read_bytes()
    write_round_report(cat, ids["lab1"])
    assert (path.read_bytes(), path.with_suffix(".json").read_bytes()) == first


def test_final_round_says_nothing_to_pick(written):
    cat, ids, _ = written
    html, data = _read(written, "lab2")
    assert data["picks"] == [] and data["next_budget"] is None
    assert "Final budget: nothing to pick" in html
    assert "final budget: nothing to pick" in data["summary"]
    assert 'id="picks-table"' not in html


def test_round_still_training_renders(lab):
    cat, ids = lab
    with cat.session() as s:
        camp = s.query(Campaign).filter_by(name="base").one()
        rnd = Round(campaign_id=camp.id, index=2, budget=100.0, strategy="random", state="training")
        s.add(rnd)
        s.flush()
        rid = rnd.id
    html, data = _write(cat, rid)
    assert data["metrics"] is None and data["picks"] == []
    assert "not evaluated yet (state: training)" in data["summary"]
    assert "Not evaluated yet" in html
    assert '<img class="plot"' in html  # the budget curve of the earlier rounds still shows
    for section in SECTIONS:
        assert f'id="{section}"' in html


@pytest.mark.parametrize("new, old, text", [(0.9, 1.0, "−10%"), (0.998, 1.0, "−0.2%"), (1.5, 1.0, "+50%"),
                                            (1.0, 0.0, "—"), (None, 1.0, "—")])
def test_relative_changes_are_printed_with_a_sign(new, old, text):
    assert fmt_pct_change(pct_change(new, old)) == text


@pytest.mark.parametrize("iso, text", [("2026-12-12T13:00:23.553272+00:00", "2026-12-12 13:00 UTC"),
                                       ("2026-12-12T14:05:00+01:00", "2026-12-12 13:05 UTC"),
                                       ("2026-12-12T13:00:00", "2026-12-12 13:00 UTC"), (None, "—")])
def test_times_are_printed_in_utc_to_the_minute(iso, text):
    assert fmt_when(iso) == text


def test_non_finite_metric_is_null_in_json_and_a_dash_in_html(lab):
    cat, ids = lab
    with cat.session() as s:
        rnd = s.get(Round, ids["lab0"])
        rnd.metrics = {**rnd.metrics, "test": {**rnd.metrics["test"], "pearson_sigma_lbrdf": float("nan")}}
    html, data = _write(cat, ids["lab0"])
    assert data["metrics"]["test"]["pearson_sigma_lbrdf"] is None
    assert 'data-metric="pearson_sigma_lbrdf">—<' in html


def test_history_has_one_line_per_campaign(written):
    cat, ids, _ = written
    _, data = _read(written, "base1")
    assert list(data["history"]) == ["base (random)", "lab (sigma_brdf)"]  # this campaign first
    assert [p["budget"] for p in data["history"]["lab (sigma_brdf)"]] == [20, 50, 100]


def test_embedding_rings_this_rounds_picks(written):
    cat, ids, _ = written
    _, data = _read(written, "lab1")
    ringed = {p["code"] for p in data["embedding"]["points"] if p["picked"]}
    assert ringed == {p["code"] for p in data["picks"]}


def test_find_round(written):
    cat, ids, _ = written
    assert find_round(cat, campaign="lab") == ids["lab2"]
    assert find_round(cat, campaign="lab", index=0) == ids["lab0"]
    with pytest.raises(UnknownCampaign, match=r"2 campaigns \(base, lab\); say which with --campaign"):
        find_round(cat)
    with pytest.raises(ReportUnavailable, match=r"has no round 7 \(rounds: 0, 1, 2\)"):
        find_round(cat, campaign="lab", index=7)


def _db(written) -> Path:
    return Path(written[0].url.removeprefix("sqlite:///"))


def cli(*args: str, db: Path):
    return runner.invoke(app, ["report", *args, "--db", str(db)])


def test_cli_prints_the_path(written):
    cat, ids, _ = written
    result = cli("--campaign", "lab", "--round", "1", db=_db(written))
    assert result.exit_code == 0, result.output
    path = Path(result.output.strip())
    assert path == round_dir(cat, "lab", 1) / "report.html" and path.is_file()


def test_cli_defaults_to_latest_evaluated_round_and_json(written):
    cat, ids, _ = written
    result = cli("--campaign", "base", "--json", db=_db(written))
    assert result.exit_code == 0, result.output
    out = json.loads(result.output)
    assert Path(out["html"]) == round_dir(cat, "base", 1) / "report.html"
    assert json.loads(Path(out["json"]).read_text())["round"]["index"] == 1


def test_cli_unknown_campaign_is_a_clear_error(written):
    result = cli("--campaign", "nope", db=_db(written))
    assert result.exit_code == 2
    assert "no campaign named 'nope' (campaigns: base, lab)" in result.output


def test_cli_open_calls_the_browser(written, monkeypatch):
    cat, ids, _ = written
    opened = []
    monkeypatch.setattr("webbrowser.open", lambda url: opened.append(url) or True)
    result = cli("--campaign", "lab", "--open", db=_db(written))
    assert result.exit_code == 0, result.output
    assert opened == [(round_dir(cat, "lab", 2) / "report.html").resolve().as_uri()]


def test_cli_without_catalog_fails(tmp_path):
    result = cli(db=tmp_path / "missing.db")
    assert result.exit_code != 0
    assert "umat-al init" in result.output


def test_cold_start_round_says_what_it_asked_for(lab):
    cat, ids = lab
    with cat.session() as s:
        camp = Campaign(name="fresh", strategy="sigma_brdf", budgets=[25, 100], preset="tiny", steps=5, seed=0)
        s.add(camp)
        s.flush()
        rnd = Round(campaign_id=camp.id, index=0, budget=25.0, strategy="cold_start", state="awaiting_labels")
        s.add(rnd)
        s.flush()
        mats = {m.code: m.id for m in s.query(Material)}
        for rank, code in enumerate(("P07", "P08", "P09"), start=1):
            s.add(Selection(round_id=rnd.id, material_id=mats[code], rank=rank, score=0.0,
                            reason="cold start: random within its family"))
        rid = rnd.id
    html, data = _write(cat, rid)
    assert data["cold_start"] is True and data["next_budget"] == 25
    assert data["summary"] == ("Round 0 of campaign fresh (strategy sigma_brdf): cold start, too few measured "
                               "materials to train a model; picked 3 materials at random, stratified by family, "
                               "to reach 25% of the pool.")
    assert "Cold start: too few measured pool materials" in html and "random, stratified by family" in html
    assert html.count("<tr><td class=\"num\">") == 3  # the three picks
    with cat.session() as s:  # the same round, had the campaign chosen the typicality cold start
        s.get(Round, rid).strategy = "cold_start_typiclust"
    html, data = _write(cat, rid)
    assert "picked 3 materials, the most typical scan of each of 3 clusters of the pool, to reach 25%" \
        in data["summary"] and "the most typical scan of each of as many clusters" in html


# --- beside the trivial predictor; uncertainty against error ------------------------------

def _png_width(uri: str) -> int:
    import base64

    return int.from_bytes(base64.b64decode(uri.split(",", 1)[1])[16:20], "big")


def _sigma_figure(html: str) -> str:
    return re.search(r'<img class="plot" alt="sigma_BRDF against L_BRDF[^"]*" src="([^"]+)"', html).group(1)


def test_the_trivial_predictor_and_the_skill_stand_beside_the_model(written):
    cat, ids, _ = written
    html, data = _read(written, "lab1")
    test = _round(cat, ids["lab1"]).metrics["test"]
    header = re.search(r'<table id="metrics-table">\s*<tr>(.*?)</tr>', html, re.S).group(1)
    assert header.index("this round") < header.index("trivial predictor") < header.index("skill")
    row = re.search(r'<tr><td>L_BRDF.*?</tr>', html, re.S).group(0)
    assert f'data-metric="trivial_l_brdf">{test["trivial_l_brdf"]:.4g}<' in row
    assert f'class="num better" data-metric="skill_l_brdf">{test["skill_l_brdf"]:.3g}<' in row
    assert data["behind_trivial"] == {} and 'id="trivial-banner"' not in html
    rough, spec = (1 - test[k] / test[f"trivial_{k}"] for k in ("rough_l1", "spec_l1"))
    assert f"skill over the trivial predictor {test['skill_l_brdf']:.3g} on L_BRDF, " \
           f"{test['skill_angular_deg']:.3g} on angular error, {rough:.3g} on roughness L1 and " \
           f"{spec:.3g} on specular L1" in data["summary"]


def test_a_model_behind_the_trivial_predictor_gets_a_red_banner_at_the_top(lab):
    cat, ids = lab
    html, data = _write(cat, ids["lab0"])
    test = _round(cat, ids["lab0"]).metrics["test"]
    assert test["skill_l_brdf"] < 0 and test["skill_angular_deg"] < 0
    rough, spec = (1 - test[k] / test[f"trivial_{k}"] for k in ("rough_l1", "spec_l1"))  # every map is behind
    assert data["behind_trivial"] == pytest.approx({"L_BRDF": test["skill_l_brdf"], "angular error":
                                                    test["skill_angular_deg"], "roughness L1": rough, "specular L1": spec})
    banner = re.search(r'<p class="alarm" id="trivial-banner">(.*?)</p>', html, re.S)
    assert banner and html.index('id="trivial-banner"') < html.index('id="summary"')
    words = " ".join(banner.group(1).split())
    assert words.startswith("This round's model does not beat the trivial predictor")
    assert f"L_BRDF (skill {test['skill_l_brdf']:.3g}), angular error (skill {test['skill_angular_deg']:.3g}), " \
           f"roughness L1 (skill {rough:.3g}) and specular L1 (skill {spec:.3g})" in words
    assert 'class="num worse" data-metric="skill_angular_deg"' in html
    assert ".alarm {" in html  # red: report.css is inlined


def test_only_the_metric_behind_is_named_in_the_banner(lab):
    cat, ids = lab
    with cat.session() as s:
        rnd = s.get(Round, ids["lab1"])
        rnd.metrics = {**rnd.metrics, "test": {**rnd.metrics["test"], "skill_angular_deg": 0.0}}
    html, data = _write(cat, ids["lab1"])
    assert data["behind_trivial"] == {"angular error": 0.0}
    banner = " ".join(re.search(r'id="trivial-banner">(.*?)</p>', html, re.S).group(1).split())
    assert "on angular error (skill 0)" in banner and "L_BRDF (skill" not in banner


def test_uncertainty_panel_has_every_measure_and_the_sparsification_plot(written):
    cat, ids, _ = written
    html, data = _read(written, "lab1")
    metrics = _round(cat, ids["lab1"]).metrics
    panel = re.search(r'<section id="sigma-error">(.*?)</section>', html, re.S).group(1)
    for key in ("spearman_sigma_lbrdf", "ause", "ause_random", "topk_capture"):
        assert f'data-metric="{key}">{metrics["test"][key]:.4g}<' in panel, key
    assert f'id="pearson">{metrics["test"]["pearson_sigma_lbrdf"]:.4g}<' in panel
    k = metrics["test"]["topk_k"]
    assert f'top-<span data-metric="topk_k">{k}</span> capture' in panel and f"chance: {k / 6:.2g}" in panel
    assert data["metrics"]["sparsification"] == metrics["sparsification"]
    assert _png_width(_sigma_figure(html)) == 1150  # the scatter and the sparsification curves side by side
    assert html.count('<img class="plot"') == 5


def test_an_older_round_without_these_measures_still_renders(written):
    cat, ids, _ = written
    html, data = _read(written, "base1")
    assert "trivial_l_brdf" not in _round(cat, ids["base1"]).metrics["test"]
    for key in ("trivial_l_brdf", "trivial_angular_deg", "skill_l_brdf", "spearman_sigma_lbrdf", "ause",
                "topk_capture"):
        assert f'data-metric="{key}">—<' in html, key
    assert data["behind_trivial"] == {} and 'id="trivial-banner"' not in html
    assert data["metrics"]["sparsification"] is None and "No sparsification curve was recorded" in html
    assert _png_width(_sigma_figure(html)) == 600  # the scatter alone
    assert "skill over the trivial predictor" not in data["summary"]
