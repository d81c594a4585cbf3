"""The round report in a real browser: headless Chromium loads it, runs layout, and the plots,
the thumbnails and the picks table are there.  Skips only when no Chromium is installed
(`apt-get install -y chromium`)."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
from html.parser import HTMLParser

import pytest

from pipelines.report import write_round_report

from test_report import build_lab  # noqa: E402  (the hand-built catalog of test_report.py)

CHROMIUM = next((p for p in (shutil.which("chromium"), shutil.which("chromium-browser"),
                             shutil.which("google-chrome")) if p), None)
pytestmark = [pytest.mark.skipif(CHROMIUM is None, reason="no chromium on PATH (apt-get install -y chromium)"),
              pytest.mark.slow, pytest.mark.figures]


def chromium(tmp_path, *args: str) -> subprocess.CompletedProcess:
    profile = tmp_path / "profile"
    profile.mkdir(exist_ok=True)
    return subprocess.run([CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                           "--disable-component-update", "--disable-sync", "--no-first-run",
                           f"--user-data-dir={profile}", *args], capture_output=True, text=True, timeout=120)


class Dom(HTMLParser):
    """What the page holds after the browser has parsed it: images by class, table rows by id."""

    def __init__(self) -> None:
        super().__init__()
        self.images: list[dict[str, str]] = []
        self.tables: dict[str, int] = {}
        self._table: list[str] = []

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "img":
            self.images.append(a)
        elif tag == "table":
            self._table.append(a.get("id", ""))
            self.tables.setdefault(a.get("id", ""), 0)
        elif tag == "tr" and self._table:
            self.tables[self._table[-1]] += 1

    def handle_endtag(self, tag):
        if tag == "table" and self._table:
            self._table.pop()


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    from catalog.db import init_catalog

    root = tmp_path_factory.mktemp("browser")
    mp = pytest.MonkeyPatch()
    mp.delenv("UMAT_AL_RUNS", raising=False)
    cat = init_catalog(str(root / "catalog.db"))
    ids = build_lab(cat)
    path = write_round_report(cat, ids["lab1"])
    yield cat, path
    cat.close()
    mp.undo()


def test_chromium_renders_the_plots_and_the_picks_table(report, tmp_path):
    cat, path = report
    result = chromium(tmp_path, "--dump-dom", path.as_uri())
    assert result.returncode == 0, result.stderr[-2000:]
    dom = Dom()
    dom.feed(result.stdout)
    plots = [i for i in dom.images if i.get("class") == "plot"]
    thumbs = [i for i in dom.images if i.get("class") == "thumb"]
    assert len(plots) == 5 and all(i["src"].startswith("data:image/png;base64,") for i in plots)
    assert len(thumbs) == 6
    picks = json.loads(path.with_suffix(".json").read_text())["picks"]
    assert dom.tables["picks-table"] == len(picks) + 1  # header + one row per pick
    for p in picks:
        assert re.search(rf"<b>{p['code']}</b>", result.stdout)
    assert dom.tables["metrics-table"] >= 7


def test_screenshot_of_the_report(report, tmp_path):
    cat, path = report
    shot = path.with_name("report.png")
    result = chromium(tmp_path, f"--screenshot={shot}", "--window-size=1280,3000", "--hide-scrollbars", path.as_uri())
    assert result.returncode == 0, result.stderr[-2000:]
    data = shot.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    width, height = int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
    assert (width, height) == (1280, 3000)
