"""The round report read at a glance (issue 24, point 5): the budget panels against the trivial
predictor on an honest scale, or "no test data" in words; changes of correlations as differences;
the expected L_BRDF ahead of σ_BRDF; previews found again when a report is regenerated; family
colours that can be told apart; the validation curve and the checkpoint's step; every map's skill
and a banner where a map or the σ ranking is behind its baseline.  test_report.py's hand-built
catalog; the figures are built, not drawn (tests/conftest.py): the tests read what the plots receive."""

from __future__ import annotations

import html as markup
import itertools
import json
import math
import re

import pytest

from catalog.models import Checkpoint, Round
from pipelines import plots
from pipelines.workspace import round_dir
from test_report import POOL, _round, _thumb, _write, build_lab  # noqa: E402
from umat_al.calibration import Calibration

pytestmark = pytest.mark.slow


@pytest.fixture
def lab(catalog, monkeypatch):
    monkeypatch.delenv("UMAT_AL_RUNS", raising=False)
    return catalog, build_lab(catalog)


@pytest.fixture
def calls(monkeypatch):
    """What the report hands the plots: name -> [(args, kwargs)]."""
    seen: dict[str, list] = {}
    for name in ("budget_curves", "training_curve"):
        real = getattr(plots, name)

        def spy(*args, _real=real, _name=name, **kwargs):
            seen.setdefault(_name, []).append((args, kwargs))
            return _real(*args, **kwargs)

        monkeypatch.setattr(plots, name, spy)
    return seen


def _set_metrics(cat, round_id: int, **test) -> None:
    with cat.session() as s:
        rnd = s.get(Round, round_id)
        rnd.metrics = {**rnd.metrics, "test": {**rnd.metrics["test"], **test}}


def _words(html: str, id_: str) -> str:
    found = re.search(rf'id="{id_}"[^>]*>(.*?)</(p|span|td)>', html, re.S)
    return " ".join(markup.unescape(re.sub(r"<[^>]+>", "", found.group(1))).split()) if found else ""


# --- (a) metrics against budget ------------------------------------------------------------------

def test_budget_panels_have_the_trivial_line_random_and_an_honest_range(lab, calls):
    cat, ids = lab
    html, data = _write(cat, ids["lab1"])
    (history,), kwargs = calls["budget_curves"][0]
    panels = {p["metric"]: p for p in plots.budget_panels(history, highlight=kwargs["highlight"])}
    lab_rounds = [_round(cat, ids[f"lab{i}"]).metrics["test"] for i in range(3)]
    for key in ("l_brdf", "angular_deg", "rough_l1", "spec_l1"):
        p = panels[key]
        assert p["trivial"]["y"] == pytest.approx([t[f"trivial_{key}"] for t in lab_rounds]), key
        assert p["trivial"]["x"] == [20, 50, 100]
        lo, hi = p["ylim"]
        assert lo == 0 and hi >= max(p["trivial"]["y"] + [y for line in p["lines"] for y in line["y"]])
    # a 2% change is 2% of the panel, not all of it
    lbrdf = panels["l_brdf"]
    mine = next(line for line in lbrdf["lines"] if line["name"] == "lab (sigma_brdf)")
    assert (max(mine["y"]) - min(mine["y"])) / (lbrdf["ylim"][1] - lbrdf["ylim"][0]) < 0.5
    assert {line["name"]: line["random"] for line in lbrdf["lines"]} == {"lab (sigma_brdf)": False, "base (random)": True}
    assert panels["pearson_sigma_lbrdf"]["zero_line"] and panels["pearson_sigma_lbrdf"]["ylim"][0] <= 0
    assert data["budget_has_test"] is True and 'id="no-test-data"' not in html
    assert "the red dashed line is the trivial predictor's" in " ".join(html.split())


def test_no_test_data_is_said_in_words_not_a_blank_image(lab, calls):
    cat, ids = lab
    with cat.session() as s:
        for rnd in s.query(Round):
            if rnd.metrics:
                rnd.metrics = {**rnd.metrics, "per_material": [], "sparsification": None,
                               "test": {k: None for k in rnd.metrics["test"]}}
    html, data = _write(cat, ids["lab1"])
    assert data["budget_has_test"] is False and "budget_curves" not in calls
    assert _words(html, "no-test-data").startswith("No test data: no evaluated round of any campaign on this "
                                                    "catalog was measured on a test material")
    section = re.search(r'<section id="budget">(.*?)</section>', html, re.S).group(1)
    assert "<img" not in section
    assert plots.budget_curves(data["history"]) is None and plots.budget_panels(data["history"]) == []


# --- (b) changes of correlations ---------------------------------------------------------------

def test_a_change_of_a_correlation_is_a_difference_not_a_ratio(lab):
    cat, ids = lab
    _set_metrics(cat, ids["lab0"], pearson_sigma_lbrdf=0.009, rough_rho=0.5)
    _set_metrics(cat, ids["lab1"], pearson_sigma_lbrdf=0.154, rough_rho=0.45)
    html, data = _write(cat, ids["lab1"])
    changes = data["previous"]["changes"]
    assert changes["pearson_sigma_lbrdf"] == {"text": "+0.145", "kind": "difference", "direction": "better"}
    assert changes["rough_rho"] == {"text": "−0.050", "kind": "difference", "direction": "worse"}
    assert 'data-change="pearson_sigma_lbrdf">+0.145<' in html and "1611%" not in html
    assert 'class="num worse" data-change="rough_rho">−0.050<' in html
    assert changes["l_brdf"]["kind"] == "relative" and changes["l_brdf"]["text"].endswith("%")


# --- (c) the expected L_BRDF leads, σ_BRDF is the detail ----------------------------------------

def _calibrate(cat, round_id: int) -> Calibration:
    cal = Calibration(a=2.0, b=0.8, s=0.2, dof=4, n=6, mean_x=-4.5, sxx=1.5)
    with cat.session() as s:
        rnd = s.get(Round, round_id)
        rnd.metrics = {**rnd.metrics, "calibration": {"fit": cal.as_dict(), "validation": [], "test": {"n": 0}}}
    return cal


def test_picks_lead_with_the_expected_l_brdf_and_its_interval(lab):
    cat, ids = lab
    cal = _calibrate(cat, ids["lab1"])
    html, data = _write(cat, ids["lab1"])
    header = re.search(r'<table id="picks-table">\s*<tr>(.*?)</tr>', html, re.S).group(1)
    assert "expected L_BRDF (80% interval)" in header
    assert header.index("expected L_BRDF") < header.index("σ_BRDF <span class=\"note\">(log, detail)")
    for p in data["picks"]:
        low, high = cal.interval(p["sigma_brdf"])
        assert p["expected_l_brdf"] == pytest.approx(float(cal.expected(p["sigma_brdf"])))
        row = re.search(rf'<td><b>{p["code"]}</b></td>.*?</tr>', html, re.S).group(0)
        cell = f'data-pick="expected"><b>{p["expected_l_brdf"]:.3g}</b> <span class="note">({low:.3g}–{high:.3g})'
        assert cell in row and row.index(cell) < row.index(f">{p['sigma_brdf']:.4g}<")
    sc = data["scores"]
    assert sc["expected_median"] == pytest.approx(float(cal.expected(sc["sigma_brdf_median"])))
    assert _words(html, "scores-summary").startswith(
        f"Expected L_BRDF of the {sc['n_scored']} scored pool scans (σ_BRDF read by this round's calibration): "
        f"median {sc['expected_median']:.3g} (80% interval")


def test_without_a_calibration_the_picks_say_so_and_sigma_is_explained(lab):
    cat, ids = lab
    html, data = _write(cat, ids["lab1"])
    assert data["scores"]["expected_median"] is None
    assert html.count('data-pick="expected"><span class="note">not calibrated</span>') == 6
    assert "(a log, Eq. 2: higher is less sure; not calibrated" in _words(html, "scores-summary")


# --- (d) previews on regeneration --------------------------------------------------------------

def test_a_regenerated_report_finds_the_previews_where_its_round_wrote_them(lab, tmp_path):
    """The round ran with its runs folder elsewhere (UMAT_AL_RUNS of the cron job): `umat-al
    report` from a shell without it finds the thumbnails and previews beside the round's model."""
    cat, ids = lab
    ran = tmp_path / "cron-runs" / "lab" / "round-1"
    with cat.session() as s:
        s.get(Checkpoint, s.get(Round, ids["lab1"]).checkpoint_id).path = str(ran / "model")
    codes = POOL[6:12]
    for i, code in enumerate(codes):
        _thumb(ran / "previews" / f"{code}.png", 100 + i)
    (round_dir(cat, "lab", 1) / "thumbs" / f"{codes[0]}.png").unlink()
    _thumb(ran / "thumbs" / f"{codes[0]}.png", 7)
    html, data = _write(cat, ids["lab1"])
    assert [p["preview"] for p in data["picks"]] == [str(ran / "previews" / f"{c}.png") for c in codes]
    assert data["picks"][0]["thumbnail"] == str(ran / "thumbs" / f"{codes[0]}.png")
    assert [p["thumbnail"] for p in data["picks"][1:]] == [f"thumbs/{c}.png" for c in codes[1:]]
    assert html.count('<img class="preview"') == 6 and "no preview" not in html
    assert html.count('<img class="thumb"') == 6 and data["previews"]["missing"] == 0


def test_previews_in_the_rounds_own_folder_are_found_again(lab):
    cat, ids = lab
    codes = POOL[6:12]
    for i, code in enumerate(codes[:4]):
        _thumb(round_dir(cat, "lab", 1) / "previews" / f"{code}.png", 200 + i)
    _write(cat, ids["lab1"])
    html, data = _write(cat, ids["lab1"])  # written again later: the same previews
    assert [p["preview"] for p in data["picks"]] == [f"previews/{c}.png" for c in codes[:4]] + [None, None]
    assert html.count('<img class="preview"') == 4 and html.count("no preview") == 2


# --- (e) family colours ------------------------------------------------------------------------

def _lab(hex_colour: str) -> tuple[float, float, float]:
    """CIE L*a*b* (D65) of an sRGB colour."""
    rgb = [int(hex_colour[i:i + 2], 16) / 255 for i in (1, 3, 5)]
    r, g, b = [((c + 0.055) / 1.055) ** 2.4 if c > 0.04045 else c / 12.92 for c in rgb]
    xyz = ((0.4124 * r + 0.3576 * g + 0.1805 * b) / 0.95047, 0.2126 * r + 0.7152 * g + 0.0722 * b,
           (0.0193 * r + 0.1192 * g + 0.9505 * b) / 1.08883)
    fx, fy, fz = [v ** (1 / 3) if v > 0.008856 else 7.787 * v + 16 / 116 for v in xyz]
    return 116 * fy - 16, 500 * (fx - fy), 200 * (fy - fz)


def test_the_fourteen_families_have_colours_that_can_be_told_apart():
    families = ["crepe", "jacquard", "pile", "plain", "satin", "twill", "fleece", "french_terry", "interlock",
                "jersey", "milano", "pique", "rib", "leather"]
    colours = [plots.family_color(f, families) for f in families]
    assert len(set(colours)) == 14 and len(plots.FAMILY_PALETTE) >= 14
    closest = min(math.dist(_lab(a), _lab(b)) for a, b in itertools.combinations(colours, 2))
    assert closest > 25  # CIE76 ΔE; the old palette had twill and leather 12 apart
    assert {plots.family_marker(f) for f in families} == {"o", "s", "D"}  # woven, knit, leather


# --- (f) the validation curve and the round's checkpoint ----------------------------------------

def test_the_training_panel_has_the_validation_curve_and_the_checkpoint_step(lab, tmp_path, calls):
    cat, ids = lab
    run = tmp_path / "run" / "model"
    run.mkdir(parents=True)
    val = [{"step": s, "l1": 0.5 / (1 + s / 10), "l_brdf": 0.3, "angular_deg": 20.0} for s in (10, 20, 30, 40, 50)]
    (run / "history.json").write_text(json.dumps({"step": 50, "train": [], "val": val}))
    with cat.session() as s:
        rnd = s.get(Round, ids["lab1"])
        s.get(Checkpoint, rnd.checkpoint_id).path = str(run)
        rnd.metrics = {**rnd.metrics, "train_curve": [
            {"step": st, "loss_g": 2.0 / (1 + st), "l1_normals": 0.3, "l1_roughness": 0.1, "l1_specular": 0.05}
            for st in range(5, 55, 5)]}
    html, data = _write(cat, ids["lab1"])
    assert data["val_curve"] == val and data["checkpoint_step"] == 50
    (curve,), kwargs = calls["training_curve"][0]
    assert kwargs == {"val": val, "checkpoint_step": 50}
    lines = {line["name"]: line for line in plots.training_series(curve, kwargs["val"])}
    assert lines["validation L1 (sum over maps)"]["y"] == [v["l1"] for v in val]
    assert lines["training L1 (sum over maps)"]["y"] == pytest.approx([0.45] * 10)
    note = _words(html, "training-note")
    assert "the validation L1 (the per-map L1 summed, on the 2 held-out materials, every 10 steps" in note
    assert note.endswith("the red dotted line marks the step of the round's model, step 50.")


# --- (g) every map against the trivial predictor; σ ranking against random --------------------

def test_every_map_has_its_skill_and_one_behind_raises_the_banner(lab):
    cat, ids = lab
    test = _round(cat, ids["lab1"]).metrics["test"]
    _set_metrics(cat, ids["lab1"], trivial_rough_l1=0.8 * test["rough_l1"], ause=0.03, ause_random=0.042)
    html, data = _write(cat, ids["lab1"])
    assert "skill_rough_l1" not in test and "skill_spec_l1" not in test  # as rounds store them
    assert data["skills"]["rough_l1"] == pytest.approx(1 - 1 / 0.8)
    assert data["skills"]["spec_l1"] == pytest.approx(1 - test["spec_l1"] / test["trivial_spec_l1"])
    assert data["behind_trivial"] == {"roughness L1": pytest.approx(-0.25)}
    assert 'class="num worse" data-metric="skill_rough_l1">-0.25<' in html
    assert f'class="num better" data-metric="skill_spec_l1">{data["skills"]["spec_l1"]:.3g}<' in html
    assert "on roughness L1 (skill -0.25):" in _words(html, "trivial-banner")
    assert data["ranking_behind_random"] is None and 'id="ranking-banner"' not in html


def test_a_sigma_ranking_worse_than_random_raises_a_banner(lab):
    cat, ids = lab
    _set_metrics(cat, ids["lab1"], ause=0.053, ause_random=0.042)
    html, data = _write(cat, ids["lab1"])
    assert data["ranking_behind_random"] == {"ause": 0.053, "ause_random": 0.042}
    assert 'class="alarm" id="ranking-banner"' in html and html.index('id="ranking-banner"') < html.index('id="summary"')
    assert _words(html, "ranking-banner").startswith("σ_BRDF ranks this round's test errors worse than a random "
                                                      "ranking would: its AUSE is 0.053, a random ranking's 0.042")
    assert "σ_BRDF ranks the test errors worse than a random ranking (AUSE 0.053 against 0.042)" in data["summary"]
