"""The picks table of a round report shows each pick rendered by Mitsuba as the round's model
predicts it (`pipelines.previews.render_previews`, `previews/{code}.png`); without Mitsuba the report says
once how to install it and the round goes on as before.  The labs are test_rounds.py's (64²
library, tiny model, 10 steps); Mitsuba is the optional 'render' extra, which CI does not install."""

from __future__ import annotations

import html as markup
import json
import sys
from pathlib import Path

import OpenImageIO as oiio
import pytest
from sqlalchemy import select

from catalog.db import Catalog
from catalog.models import Campaign, Material, Round
from pipelines import jobs, previews
from pipelines.workspace import link_measurement, link_scan, preview_path
from test_rounds import cli, clone, make_lab, round_folder, selections

pytestmark = pytest.mark.slow
INSTALL = "pip install -e '.[render]'"


def _round_one(folder: Path, library: Path) -> tuple[Catalog, str]:
    """A lab whose round 1 (trained on the cold start's 6 picks) has picked its 6 and written its
    report; and the output of the `round run` that did it."""
    cat = make_lab(folder, library)
    assert cli(cat, "round", "run").exit_code == 0  # the cold start: no model, so no previews
    assert cli(cat, "simulate-lab", "--library", str(library)).exit_code == 0
    r = cli(cat, "round", "run")
    assert r.exit_code == 0 and "waiting for 6" in r.output, r.output
    return cat, r.output


@pytest.fixture(scope="module")
def rendered(tmp_path_factory, library) -> tuple[Path, str]:
    """The folder of a round-1 lab made where Mitsuba is installed, and its `round run` output."""
    pytest.importorskip("mitsuba")
    folder = tmp_path_factory.mktemp("previews")
    cat, output = _round_one(folder, library)
    cat.close()
    return folder, output


def _report(cat: Catalog, index: int = 1) -> tuple[str, dict]:
    r = cli(cat, "report", "--round", str(index))
    assert r.exit_code == 0, r.output
    folder = round_folder(cat, index)
    return markup.unescape((folder / "report.html").read_text()), json.loads((folder / "report.json").read_text())


def _step(cat: Catalog, logs: list[str]) -> tuple[jobs.Step, Campaign, Round]:
    """What the pick step renders previews with, to run them again on round 1 outside `round run`."""
    with cat.session() as s:
        camp = s.scalar(select(Campaign).where(Campaign.name == "lab"))
        rnd = s.scalar(select(Round).where(Round.campaign_id == camp.id, Round.index == 1))
    step = jobs.Step(cat=cat, lease=None, campaign="lab", campaign_id=camp.id, round_id=rnd.id, index=1,
                     actor="test", log=logs.append)
    return step, camp, rnd


def _previews(step: jobs.Step, camp: Campaign, rnd: Round, inputs: list[tuple[str, Path, Path | None]]) -> None:
    """The pick step's call of pipelines.previews.render_previews, for `inputs` (`_inputs`)."""
    previews.render_previews([(code, scan, maps, preview_path(step.cat, camp.name, rnd.index, code))
                              for code, scan, maps in inputs], load_model=lambda: jobs.load_model(step, rnd),
                             tile=step.setting(camp, "tile"), overlap=step.setting(camp, "overlap"), log=step.log,
                             who=f"round {rnd.index}")


def _inputs(cat: Catalog, codes: list[str], *, measured: bool = False) -> list[tuple[str, Path, Path | None]]:
    """(code, scan, measured maps or None) of `codes`, linked as `_thumbnails` links them."""
    folder = round_folder(cat, 1) / "data"
    with cat.session() as s:
        rows = {m.code: m for m in s.scalars(select(Material).where(Material.code.in_(codes)))}
        return [(c, link_scan(cat, rows[c].scans[0], c, folder),
                 link_measurement(cat, rows[c].measurements[0], c, folder) if measured else None) for c in codes]


def _size(path: Path) -> tuple[int, int]:
    inp = oiio.ImageInput.open(str(path))
    spec = inp.spec()
    inp.close()
    return spec.width, spec.height


def test_a_rounds_report_shows_a_preview_of_each_pick(rendered, tmp_path):
    cat = clone(rendered[0], tmp_path)
    picks = [code for _, code, _, _ in selections(cat, 1)]
    assert len(picks) == 6
    assert "rendered 6 preview(s) of the picks with Mitsuba" in rendered[1]
    for code in picks:
        assert _size(preview_path(cat, "lab", 1, code)) == (previews.PREVIEW_SIDE, previews.PREVIEW_SIDE + 18)
    html = markup.unescape((round_folder(cat, 1) / "report.html").read_text())  # the one `round run` wrote
    data = json.loads((round_folder(cat, 1) / "report.json").read_text())
    assert html.count('<img class="preview"') == 6 and html.count('<img class="thumb"') == 6
    assert "no preview" not in html and INSTALL not in html
    assert [p["preview"] for p in data["picks"]] == [f"previews/{c}.png" for c in picks]
    assert data["previews"]["renderer"].startswith("Mitsuba 3") and data["previews"]["missing"] == 0
    assert not (round_folder(cat, 0) / "previews").exists()  # the cold start has no model to predict with
    html0, data0 = _report(cat, 0)
    assert data0["previews"] is None and "preview (predicted" not in html0 and INSTALL not in html0


def test_a_rerun_renders_nothing_again(rendered, tmp_path, monkeypatch):
    from umat_al import preview

    cat = clone(rendered[0], tmp_path)
    picks = [code for _, code, _, _ in selections(cat, 1)]
    before = {c: preview_path(cat, "lab", 1, c).read_bytes() for c in picks}
    calls: list[str] = []
    real = preview.render
    monkeypatch.setattr(preview, "render", lambda folder, code, **kw: calls.append(code) or real(folder, code, **kw))
    html, _ = _report(cat)  # the report only reads the previews
    assert html.count('<img class="preview"') == 6 and calls == []
    logs: list[str] = []
    step, camp, rnd = _step(cat, logs)
    _previews(step, camp, rnd, _inputs(cat, picks))  # the pick step again: every preview is there
    assert calls == [] and logs == []
    preview_path(cat, "lab", 1, picks[2]).unlink()
    _previews(step, camp, rnd, _inputs(cat, picks))
    assert calls == [picks[2]] and len(logs) == 1 and "rendered 1 preview(s) of the picks" in logs[0]
    assert {c: preview_path(cat, "lab", 1, c).read_bytes() for c in picks} == before  # seeded: the same image


def test_a_measured_material_is_shown_beside_its_prediction(rendered, tmp_path):
    cat = clone(rendered[0], tmp_path)
    with cat.session() as s:
        code = s.scalar(select(Material.code).where(Material.split == "test").order_by(Material.code))
    logs: list[str] = []
    step, camp, rnd = _step(cat, logs)
    _previews(step, camp, rnd, _inputs(cat, [code], measured=True))
    assert _size(preview_path(cat, "lab", 1, code)) == (2 * previews.PREVIEW_SIDE + 4, previews.PREVIEW_SIDE + 18)


def test_a_preview_mitsuba_fails_to_render_is_a_warning_and_no_preview(rendered, tmp_path, monkeypatch):
    from umat_al import preview

    cat = clone(rendered[0], tmp_path)
    picks = [code for _, code, _, _ in selections(cat, 1)]
    broken = picks[0]
    preview_path(cat, "lab", 1, broken).unlink()

    def fail(folder, code, **kw):
        raise RuntimeError("[Scene] the bitmap could not\n be loaded")

    monkeypatch.setattr(preview, "render", fail)
    logs: list[str] = []
    step, camp, rnd = _step(cat, logs)
    _previews(step, camp, rnd, _inputs(cat, picks))
    assert logs == [f"warning: round 1: no preview of {broken}: Mitsuba failed "
                    f"(RuntimeError: [Scene] the bitmap could not be loaded)"]
    assert not preview_path(cat, "lab", 1, broken).exists()
    html, data = _report(cat)
    assert html.count('<img class="preview"') == 5 and html.count("no preview") == 1
    assert data["picks"][0]["preview"] is None and data["previews"]["missing"] == 1
    assert INSTALL not in html  # Mitsuba is installed: nothing to install


def test_without_mitsuba_the_report_says_how_to_install_it_once(tmp_path, library, monkeypatch):
    monkeypatch.setitem(sys.modules, "mitsuba", None)  # `import mitsuba` raises ImportError, as in CI
    cat, output = _round_one(tmp_path, library)
    assert "preview(s)" not in output and "no preview" not in output
    folder = round_folder(cat, 1)
    assert not (folder / "previews").exists() and len(list((folder / "thumbs").iterdir())) == 6
    html = markup.unescape((folder / "report.html").read_text())
    data = json.loads((folder / "report.json").read_text())
    assert html.count(INSTALL) == 1 and html.count('id="previews-absent"') == 1
    assert html.count('<img class="thumb"') == 6  # the table as it was: no preview column
    assert "preview (predicted" not in html and "no preview" not in html
    assert data["previews"] == {"renderer": None, "install": INSTALL, "missing": 6}
    assert all(p["preview"] is None and p["thumbnail"] for p in data["picks"])
    with cat.session() as s:
        assert s.scalar(select(Round.state).where(Round.index == 1)) == "awaiting_labels"
