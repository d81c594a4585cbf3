"""`umat-al serve` (pipelines.serve): the pages show the numbers the Python API returns, the JSON
API is the commands' `--json`, files come only from inside the runs folder, writes need the
server's token, errors are one line (JSON under /api/, an HTML page elsewhere), and a real browser
loads the worklist from a live `umat-al serve` with its thumbnails.

The reads share one module-scoped lab whose round 0 (a cold start) is measured and whose round 1
trains a tiny model for 10 steps and waits for its picks (as tests/test_api.py builds it); the
tests that write, or plant files, work on copies of it.
"""

from __future__ import annotations

import csv
import http.client
import io
import json
import os
import re
import shutil
import socket
import subprocess
import sys
import time
import warnings
from html.parser import HTMLParser
from pathlib import Path

import pytest
from sqlalchemy import update

pytest.importorskip("fastapi", reason="the serve extra is not installed (pip install -e '.[serve]')")
with warnings.catch_warnings():  # newer Starlette prefers httpx2 for its TestClient; httpx works
    warnings.simplefilter("ignore")
    from fastapi.testclient import TestClient

from catalog.models import Round  # noqa: E402
from pipelines import api  # noqa: E402
from pipelines.formatting import fmt  # noqa: E402
from pipelines.rounds import worklist_csv  # noqa: E402
from pipelines.serve import create_app, served_file  # noqa: E402
from pipelines.workspace import model_dir, round_dir, thumb_path  # noqa: E402
from test_api import cli_json, plain  # noqa: E402
from test_rounds import cli, clone, db_args, make_lab  # noqa: E402

pytestmark = pytest.mark.slow  # the lab trains a model: `./run test -m "not slow"` leaves this module out

TOKEN = "correct-horse-battery-staple"
CHROMIUM = next((p for p in (shutil.which("chromium"), shutil.which("chromium-browser"),
                             shutil.which("google-chrome")) if p), None)
SHOTS = Path("/tmp/serve-shots")  # where the lead engineer looks at the screenshots
EXTERNAL = re.compile(r"\bhttps?://[^\s\"'<>)]*", re.IGNORECASE)




@pytest.fixture(scope="module")
def lab_dir(tmp_path_factory, library):
    """A lab whose round 0 (cold start) is measured and whose round 1 is trained, scored, reported
    and waits for its picks; 4 validation materials, so that round 1 calibrates σ_BRDF."""
    folder = tmp_path_factory.mktemp("serve-lab")
    cat = make_lab(folder, library, settings={"val_min": 4})
    try:
        for args in (["round", "run"], ["simulate-lab", "--library", str(library)], ["round", "run"]):
            r = cli(cat, *args)
            assert r.exit_code == 0, r.output
    finally:
        cat.close()
    return folder


@pytest.fixture(scope="module")
def cat(lab_dir):
    """The module's lab itself, opened: only for tests that read."""
    from catalog.db import open_catalog

    opened = open_catalog(str(lab_dir / "lab.db"))
    yield opened
    opened.close()


@pytest.fixture(scope="module")
def lab(cat):
    with api.open(cat.url, cat.store.root) as opened:
        yield opened


@pytest.fixture(scope="module")
def client(lab):
    """A read-only server (no token) over the module's lab."""
    return TestClient(create_app(lab))


@pytest.fixture
def copy(lab_dir, tmp_path):
    """A copy of the module's lab (a test may write to it or plant files in it), as (catalog, Lab)."""
    cloned = clone(lab_dir, tmp_path)
    with api.open(cloned.url, cloned.store.root) as opened:
        yield cloned, opened
    cloned.close()


def html_text(html: str) -> str:
    """A page's text, tags dropped, entities decoded, whitespace folded: what a reader sees."""
    class Text(HTMLParser):
        def __init__(self):
            super().__init__()
            self.parts: list[str] = []

        def handle_data(self, data):
            self.parts.append(data)

    parser = Text()
    parser.feed(html)
    return " ".join(" ".join(parser.parts).split())


def row(html: str, attr: str, value: str) -> str:
    """The HTML of the table row whose `attr` is `value`."""
    found = re.search(rf'<tr {attr}="{re.escape(value)}">(.*?)</tr>', html, flags=re.DOTALL)
    assert found, f"no row {attr}={value!r}"
    return found[1]


def cell(html: str, key: str, attr: str = "data-metric") -> str:
    found = re.search(rf'{attr}="{re.escape(key)}">(.*?)</(?:td|dd)>', html, flags=re.DOTALL)
    assert found, f"no cell {key!r}"
    return found[1].strip()


def no_external_urls(text: str) -> None:
    assert EXTERNAL.findall(text) == []


# --- the pages show what the API returns ---------------------------------------------------------

def test_the_campaigns_page(client, lab):
    r = client.get("/")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
    for c in lab.campaigns():
        tr = row(r.text, "data-campaign", c.name)
        m = c.last_metrics
        for key in ("l_brdf", "skill_l_brdf", "angular_deg", "skill_angular_deg"):
            assert cell(tr, key) == fmt(m[key])
        text = html_text(tr)
        assert c.strategy in text and c.state in text and f"{c.labeled}/{c.pool}" in text
        assert f"stopping rule: {c.stop_rule}" in text and fmt(c.budget) in text
    no_external_urls(r.text)


def test_the_campaign_page_lists_every_round_with_its_report(client, lab):
    r = client.get("/campaigns/lab")
    assert r.status_code == 200
    rounds = lab.rounds("lab")
    assert [int(i) for i in re.findall(r'<tr data-round="(\d+)">', r.text)] == [x.index for x in rounds] == [0, 1]
    for rec in rounds:
        tr = row(r.text, "data-round", str(rec.index))
        for key in ("l_brdf", "trivial_l_brdf", "skill_l_brdf", "angular_deg", "trivial_angular_deg",
                    "skill_angular_deg"):
            assert cell(tr, key) == fmt(rec.test.get(key))
        assert rec.strategy in tr and rec.state in tr
    assert '<a href="/campaigns/lab/rounds/1/report.html">' in r.text  # round 0, a cold start, has none
    assert "/rounds/0/report.html" not in r.text
    assert 'id="budget-chart"' in r.text and "<circle" in r.text
    st = lab.status("lab")
    assert f"requests {st['selections']['requested']} open" in html_text(r.text)
    assert 'id="training"' not in r.text  # no round in training
    no_external_urls(r.text)


def test_the_round_report_is_served_as_written(client, cat):
    r = client.get("/campaigns/lab/rounds/1/report.html")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
    assert r.content == (round_dir(cat, "lab", 1) / "report.html").read_bytes()
    data = client.get("/campaigns/lab/rounds/1/report.json")
    written = json.loads((round_dir(cat, "lab", 1) / "report.json").read_text())
    assert data.status_code == 200 and data.json() == written
    missing = client.get("/campaigns/lab/rounds/0/report.html")
    assert missing.status_code == 404 and "has no report" in missing.text
    no_external_urls(r.text)


def test_the_worklist_page_and_its_thumbnails(client, lab):
    r = client.get("/campaigns/lab/worklist")
    assert r.status_code == 200
    items = lab.worklist("lab")
    assert len(items) == 6 and re.findall(r'<tr data-code="([^"]+)">', r.text) == [i.code for i in items]
    for i in items:
        tr = row(r.text, "data-code", i.code)
        assert cell(tr, "sigma_brdf", "data-field") == fmt(i.sigma_brdf)
        assert cell(tr, "expected_l_brdf", "data-field") == fmt(i.expected_l_brdf)
        assert html_text(cell(tr, "interval", "data-field")) == f"{fmt(i.expected_low)}–{fmt(i.expected_high)}"
        assert i.family in tr and html_text(i.reason) in html_text(tr) and f'href="/materials/{i.code}"' in tr
        src = f"/thumbs/lab/{i.round}/{i.code}.png"
        assert f'src="{src}"' in tr
        thumb = client.get(src)
        assert thumb.status_code == 200 and thumb.headers["content-type"] == "image/png"
        assert thumb.content == Path(i.thumbnail).read_bytes()
    no_external_urls(r.text)


def test_the_worklist_csv_is_next_format_csv(client, cat, lab):
    r = client.get("/campaigns/lab/worklist.csv")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/csv")
    assert 'filename="lab-worklist.csv"' in r.headers["content-disposition"]
    command = cli(cat, "next", "--format", "csv")
    assert command.exit_code == 0 and r.text == worklist_csv(lab.worklist("lab"))
    assert r.text.replace("\r\n", "\n") == command.output  # click's test runner prints csv's \r\n as \n
    rows = list(csv.DictReader(io.StringIO(r.text)))
    assert [(x["code"], int(x["rank"]), float(x["sigma_brdf"])) for x in rows] == \
        [(i.code, i.rank, pytest.approx(i.sigma_brdf, rel=1e-5)) for i in lab.worklist("lab")]


def test_the_material_page(client, lab):
    code = lab.worklist("lab")[0].code
    info = lab.material(code)
    r = client.get(f"/materials/{code}")
    assert r.status_code == 200
    text = html_text(r.text)
    assert f"{info.family} ({info.group})" in text and info.split in text
    assert info.scans[0].filename in text and f"{info.scans[0].width}×{info.scans[0].height}" in text
    assert [r.picked for r in info.rounds] == [True]
    for rnd in info.rounds:
        tr = row(r.text, "data-round", f"{rnd.campaign}/{rnd.round}")
        assert cell(tr, "sigma_brdf", "data-field") == fmt(rnd.sigma_brdf)
        assert rnd.status in tr and "yes" in tr
        assert f'src="/thumbs/{rnd.campaign}/{rnd.round}/{code}.png"' in r.text
    measured = next(m for m in lab.materials(labeled=True))
    page = client.get(f"/materials/{measured.code}")
    assert page.status_code == 200 and 'id="measurements-table"' in page.text
    no_external_urls(r.text + page.text)


def test_a_round_in_training_shows_its_progress(copy, tmp_path):
    """The trainer's progress.json of a round in training: step of steps, best validation L_BRDF,
    the line of `round status`; the API's status is `round status --json`'s, progress included."""
    cat, lab = copy
    with cat.session() as s:
        s.execute(update(Round).where(Round.index == 1).values(state="training"))
    record = {"step": 7, "steps": 10, "loss": 0.5, "val_l_brdf": 0.31, "best_val_l_brdf": 0.2875, "eta_s": 12.0,
              "updated_at": "2026-12-22T13:05:00Z"}
    (model_dir(cat, "lab", 1) / "progress.json").write_text(json.dumps(record))
    client = TestClient(create_app(lab))
    r = client.get("/campaigns/lab")
    assert r.status_code == 200 and 'id="training"' in r.text
    assert cell(r.text, "step", "data-progress") == "7 of 10"
    assert cell(r.text, "best_val_l_brdf", "data-progress") == fmt(0.2875)
    assert "training: step 7 of 10" in html_text(r.text)
    st = client.get("/api/campaigns/lab/status").json()
    assert st["training_progress"]["step"] == 7 and st == cli_json(cat, "round", "status", "--json")


# --- the JSON API is the commands' --json ------------------------------------------------------

def test_the_api_is_the_commands_json(client, cat, lab):
    assert client.get("/api/campaigns").json() == cli_json(cat, "campaign", "list", "--json")
    assert client.get("/api/campaigns/lab").json() == cli_json(cat, "campaign", "list", "--json")[0]
    assert client.get("/api/campaigns/lab/status").json() == cli_json(cat, "round", "status", "--json")
    assert client.get("/api/campaigns/lab/worklist").json() == cli_json(cat, "next", "--format", "json")
    first_two = cli_json(cat, "next", "--format", "json", "--k", "2")
    assert client.get("/api/campaigns/lab/worklist?k=2").json() == first_two and len(first_two) == 2
    assert client.get("/api/campaigns/lab/rounds").json() == plain([r.as_dict() for r in lab.rounds("lab")])
    code = lab.worklist("lab")[0].code
    assert client.get(f"/api/materials/{code}").json() == plain(lab.material(code).as_dict())


def test_the_openapi_schema_lists_the_api(client):
    r = client.get("/api/openapi.json")
    assert r.status_code == 200
    paths = r.json()["paths"]
    assert set(paths) == {"/api/campaigns", "/api/campaigns/{name}", "/api/campaigns/{name}/rounds",
                          "/api/campaigns/{name}/status", "/api/campaigns/{name}/worklist",
                          "/api/materials/{code}", "/api/materials/{code}/skip"}
    assert "requestBody" in paths["/api/materials/{code}/skip"]["post"]
    assert client.get("/docs").status_code == 404  # Swagger's page loads its scripts from a CDN: not served


# --- errors --------------------------------------------------------------------------------------

def test_unknown_names_are_404_with_the_apis_message(client, lab):
    for path, error in [("/api/campaigns/nope", "no campaign named 'nope' (campaigns: lab)"),
                        ("/api/campaigns/nope/rounds", None), ("/api/campaigns/nope/status", None),
                        ("/api/campaigns/nope/worklist", None),
                        ("/api/materials/satin-9999", "no material with code 'satin-9999'")]:
        r = client.get(path)
        assert r.status_code == 404 and r.headers["content-type"] == "application/json", path
        assert list(r.json()) == ["error"] and (error is None or r.json()["error"].startswith(error))
    with pytest.raises(api.UmatError) as e:
        lab.campaign("nope")
    assert client.get("/api/campaigns/nope").json() == {"error": str(e.value)}
    for path in ["/campaigns/nope", "/campaigns/nope/worklist", "/materials/satin-9999", "/no/such/page"]:
        r = client.get(path)
        assert r.status_code == 404 and r.headers["content-type"].startswith("text/html"), path
        assert "Traceback" not in r.text and 'id="error"' in r.text
    assert client.get("/api/no/such/route").json() == {"error": "nothing at /api/no/such/route"}


def test_an_unexpected_error_is_500_without_its_traceback(lab, monkeypatch):
    def broken():
        raise RuntimeError("secret detail at /srv/umat-al")

    monkeypatch.setattr(lab, "campaigns", broken)
    client = TestClient(create_app(lab), raise_server_exceptions=False)
    data, html = client.get("/api/campaigns"), client.get("/")
    assert data.status_code == html.status_code == 500
    assert data.json() == {"error": "internal error (RuntimeError); the server's log says more"}
    assert "Traceback" not in html.text and "secret detail" not in html.text + data.text


def test_bad_names_and_parameters_are_400(client):
    for path in ["/api/campaigns/bad name", "/api/materials/-rf", "/api/campaigns/lab/worklist?k=x",
                 "/api/campaigns/lab/worklist?k=0"]:
        r = client.get(path)
        assert r.status_code == 400 and list(r.json()) == ["error"], path
    assert "may hold ASCII letters" in client.get("/api/materials/-rf").json()["error"]
    assert client.get("/materials/.hidden").status_code == 400


# --- files: only from inside the runs folder ----------------------------------------------------

TRAVERSALS = ["/thumbs/lab/1/..%2f..%2f..%2flab.db", "/thumbs/lab/1/%2e%2e%2f%2e%2e%2flab.db",
              "/thumbs/%2e%2e/1/lab.db.png", "/thumbs/lab/1/%2e%2e.png", "/thumbs/..%2f..%2flab.store/1/x.png",
              "/thumbs/lab/1/%2Fetc%2Fpasswd", "/thumbs/lab/1/%2fetc%2fpasswd.png", "/thumbs//etc/1/passwd.png",
              "/campaigns/%2e%2e/rounds/1/report.html", "/campaigns/..%2f..%2f/rounds/1/report.html",
              "/campaigns/lab/rounds/1/..%2f..%2f..%2flab.db", "/campaigns/lab/rounds/-1/report.html",
              "/materials/..%2f..%2flab.db", "/materials/%2e%2e", "/api/materials/%2e%2e%2flab.db"]


@pytest.mark.parametrize("path", TRAVERSALS)
def test_traversal_is_refused(client, lab_dir, path):
    r = client.get(path)
    assert r.status_code in (400, 404), (path, r.status_code)
    assert b"SQLite format" not in r.content and b"root:" not in r.content


def test_links_out_of_the_runs_folder_are_not_followed(copy, tmp_path):
    """A thumbnail or a round folder that is a symbolic link to a file outside the runs folder is
    404; a link that stays inside it is served."""
    cat, lab = copy
    secret = tmp_path / "outside" / "secret.png"
    secret.parent.mkdir()
    secret.write_bytes(b"\x89PNG not for the web")
    first, second = (i.code for i in lab.worklist("lab")[:2])
    thumb = thumb_path(cat, "lab", 1, first)
    thumb.unlink()
    thumb.symlink_to(secret)
    inside = thumb_path(cat, "lab", 1, second)
    other = inside.with_name("elsewhere.png")
    inside.rename(other)
    inside.symlink_to(other)
    (cat.runs / "lab" / "round-7").symlink_to(secret.parent, target_is_directory=True)
    (secret.parent / "report.html").write_text("<p>outside</p>")
    client = TestClient(create_app(lab))
    assert client.get(f"/thumbs/lab/1/{first}.png").status_code == 404
    assert client.get(f"/thumbs/lab/1/{second}.png").content == other.read_bytes()
    refused = client.get("/campaigns/lab/rounds/7/report.html")
    assert refused.status_code == 404 and "<p>outside</p>" not in refused.text
    shown = re.findall(r'src="([^"]+)"', client.get(f"/materials/{first}").text)
    assert f"/thumbs/lab/1/{first}.png" not in shown  # the page does not offer what the route refuses


def test_served_file_checks_the_real_path(tmp_path):
    root, out = tmp_path / "runs", tmp_path / "out"
    (root / "a").mkdir(parents=True)
    out.mkdir()
    (root / "a" / "x.png").write_bytes(b"x")
    (out / "y.png").write_bytes(b"y")
    (root / "a" / "link.png").symlink_to(out / "y.png")
    assert served_file(root / "a" / "x.png", root) == (root / "a" / "x.png").resolve()
    assert served_file(root / "a" / ".." / ".." / "out" / "y.png", root) is None
    assert served_file(root / "a" / "link.png", root) is None
    assert served_file(Path("/etc/passwd"), root) is None
    assert served_file(root / "a", root) is None  # a folder is not a file
    assert served_file(root / "a" / "missing.png", root) is None


# --- writes --------------------------------------------------------------------------------------

def statuses(lab, code):
    return [(r.round, r.status, r.status_reason) for r in lab.material(code).rounds]


def test_without_a_token_every_write_is_403(client, lab):
    code = lab.worklist("lab")[0].code
    before = statuses(lab, code)
    for headers in ({}, {"Authorization": f"Bearer {TOKEN}"}):
        r = client.post(f"/api/materials/{code}/skip", json={"reason": "too thick", "campaign": "lab"},
                        headers=headers)
        assert r.status_code == 403 and r.json()["error"].startswith("read-only server")
    assert statuses(lab, code) == before


def test_a_wrong_or_missing_token_is_401_and_changes_nothing(copy):
    cat, lab = copy
    client = TestClient(create_app(lab, token=TOKEN))
    code = lab.worklist("lab")[0].code
    before = statuses(lab, code)
    for headers in ({}, {"Authorization": "Bearer wrong"}, {"Authorization": TOKEN},
                    {"Authorization": f"Basic {TOKEN}"}, {"Authorization": f"Bearer {TOKEN}x"}):
        r = client.post(f"/api/materials/{code}/skip", json={"reason": "too thick", "campaign": "lab"},
                        headers=headers)
        assert r.status_code == 401 and r.headers["www-authenticate"] == "Bearer", headers
    assert client.post(f"/api/materials/{code}/skip", content=b"not json").status_code == 401  # the token first
    assert statuses(lab, code) == before


def test_the_right_token_skips_and_the_skip_is_recorded(copy):
    cat, lab = copy
    client = TestClient(create_app(lab, token=TOKEN))
    auth = {"Authorization": f"Bearer {TOKEN}"}
    code = lab.worklist("lab")[0].code
    r = client.post(f"/api/materials/{code}/skip", json={"reason": "  too thick for the holder ", "campaign": "lab"},
                    headers=auth)
    assert r.status_code == 200, r.text
    assert r.json() == {"campaign": "lab", "code": code, "status": "skipped", "reason": "too thick for the holder"}
    assert statuses(lab, code)[-1] == (1, "skipped", "too thick for the holder")
    assert code not in [i["code"] for i in client.get("/api/campaigns/lab/worklist").json()]
    assert code not in [x["code"] for x in cli_json(cat, "next", "--format", "json")]
    again = client.post(f"/api/materials/{code}/skip", json={"reason": "again"}, headers=auth)
    assert again.status_code == 400 and "already skipped" in again.json()["error"]
    unknown = client.post("/api/materials/satin-9999/skip", json={"reason": "x"}, headers=auth)
    assert unknown.status_code == 404 and unknown.json()["error"].startswith("no material with code 'satin-9999'")
    for body in ({}, {"reason": 3}, {"reason": "   "}):
        bad = client.post(f"/api/materials/{lab.worklist('lab')[0].code}/skip", json=body, headers=auth)
        assert bad.status_code == 400 and list(bad.json()) == ["error"], body
    other = lab.worklist("lab")[0].code
    nope = client.post(f"/api/materials/{other}/skip", json={"reason": "x", "campaign": "nope"}, headers=auth)
    assert nope.status_code == 404 and nope.json()["error"].startswith("no campaign named 'nope'")


def test_an_empty_token_is_refused():
    with pytest.raises(api.UmatError, match="empty"):
        create_app(None, token=" ")


# --- the command ---------------------------------------------------------------------------------

def test_serve_refuses_a_catalog_it_cannot_open_like_every_command(tmp_path):
    from typer.testing import CliRunner

    from umat_al.cli import app

    runner = CliRunner()
    missing = str(tmp_path / "none.db")
    served, status = (runner.invoke(app, [cmd, "--db", missing]) for cmd in ("serve", "status"))
    assert served.exit_code == status.exit_code == 3 and served.output == status.output
    assert len(served.output.strip().splitlines()) == 1
    empty = runner.invoke(app, ["serve", "--db", missing], env={"UMAT_AL_SERVE_TOKEN": " "})
    assert empty.exit_code == 2 and "--token is empty" in empty.output


def test_the_cli_does_not_load_the_web_stack():
    code = "import sys, umat_al.cli; print(sorted(m for m in ('fastapi', 'uvicorn', 'starlette') if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def live(cat, tmp_path_factory):
    """`umat-al serve` on the module's lab, on a free port of 127.0.0.1, with a token from the
    environment; yields (base URL, its log file).  Stopped (this process only) at the end."""
    port = free_port()
    log = tmp_path_factory.mktemp("serve-log") / "serve.log"
    exe = Path(sys.executable).with_name("umat-al")
    with open(log, "w") as out:
        proc = subprocess.Popen([str(exe), "serve", "--port", str(port), *db_args(cat)], stdout=out, stderr=out,
                                env={**os.environ, "OMP_NUM_THREADS": "1", "UMAT_AL_SERVE_TOKEN": TOKEN})
    try:
        deadline = time.monotonic() + 60
        while True:
            try:
                with socket.create_connection(("127.0.0.1", port), timeout=1):
                    break
            except OSError:
                if proc.poll() is not None or time.monotonic() > deadline:
                    raise AssertionError(f"umat-al serve did not start:\n{log.read_text()}") from None
                time.sleep(0.2)
        yield f"http://127.0.0.1:{port}", log
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def raw_get(base: str, path: str, method: str = "GET", headers: dict | None = None) -> tuple[int, bytes]:
    """A request with `path` sent as it is (no client normalises its `..`)."""
    host, port = base.removeprefix("http://").split(":")
    conn = http.client.HTTPConnection(host, int(port), timeout=30)
    try:
        conn.request(method, path, headers=headers or {})
        resp = conn.getresponse()
        return resp.status, resp.read()
    finally:
        conn.close()


def test_the_live_server_refuses_raw_traversals_and_takes_its_token_from_the_environment(live, lab):
    base, _ = live
    assert raw_get(base, "/")[0] == 200
    for path in ["/thumbs/lab/1/../../../lab.db", "/thumbs/lab/../../lab.db/1/x.png", "/../lab.db",
                 "/campaigns/lab/rounds/1/../../../../lab.db", "/thumbs/lab/1//etc/passwd", "/materials/../lab.db",
                 *TRAVERSALS]:
        status, body = raw_get(base, path)
        assert status in (400, 404) and b"SQLite format" not in body and b"root:" not in body, path
    code = lab.worklist("lab")[0].code
    status, body = raw_get(base, f"/api/materials/{code}/skip", "POST", {"Authorization": "Bearer wrong",
                                                                         "Content-Type": "application/json"})
    assert status == 401  # a server without a token would say 403


pytest_chromium = pytest.mark.skipif(CHROMIUM is None, reason="no chromium on PATH (apt-get install -y chromium)")


def chromium(tmp_path, *args: str) -> subprocess.CompletedProcess:
    profile = tmp_path / "profile"
    profile.mkdir(exist_ok=True)
    return subprocess.run([CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                           "--disable-component-update", "--disable-sync", "--no-first-run",
                           f"--user-data-dir={profile}", *args], capture_output=True, text=True, timeout=120)


def screenshot(tmp_path, url: str, name: str, height: int) -> Path:
    """A PNG of `url` in tmp_path, also copied to SHOTS; its size checked."""
    shot = tmp_path / name
    result = chromium(tmp_path, f"--screenshot={shot}", f"--window-size=1280,{height}", "--hide-scrollbars", url)
    assert result.returncode == 0, result.stderr[-2000:]
    data = shot.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    assert (int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")) == (1280, height)
    SHOTS.mkdir(parents=True, exist_ok=True)
    shutil.copy(shot, SHOTS / name)
    return shot


@pytest_chromium
def test_chromium_loads_the_worklist_and_its_thumbnails(live, lab, tmp_path):
    """The worklist page from a live `umat-al serve`: its rows are in the browser's DOM, and the
    browser fetched every thumbnail (the server's access log says 200 for each)."""
    base, log = live
    result = chromium(tmp_path, "--dump-dom", f"{base}/campaigns/lab/worklist")
    assert result.returncode == 0, result.stderr[-2000:]
    items = lab.worklist("lab")
    assert re.findall(r'<tr data-code="([^"]+)">', result.stdout) == [i.code for i in items]
    screenshot(tmp_path, f"{base}/campaigns/lab/worklist", "serve-worklist.png", 900)
    screenshot(tmp_path, f"{base}/campaigns/lab", "serve-campaign.png", 1100)
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        served = log.read_text()
        if all(f"GET /thumbs/lab/{i.round}/{i.code}.png HTTP/1.1\" 200" in served for i in items):
            break
        time.sleep(0.2)
    for i in items:
        assert f"GET /thumbs/lab/{i.round}/{i.code}.png HTTP/1.1\" 200" in served, served[-3000:]
