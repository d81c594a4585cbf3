"""Names that become file names (catalog.names), paths that must stay in their folder, and
database URLs that must not show their password.

The import side (codes and families in manifests and file names) is in
test_import_bad_input.py's corpus; here: the rule itself, `campaign create`, `family add`,
`experiment --name`, the run folders, a file that changes during an import, and URL masking.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
from sqlalchemy import func, select
from typer.testing import CliRunner

from catalog.db import shown
from catalog.errors import BadName
from catalog.models import Campaign, Event, Family, Material, Measurement, Scan
from catalog.names import MAX_NAME, check_campaign_name, check_code, check_family, name_problem, safe_child
from umat_al.cli import app

runner = CliRunner()
TRAVERSAL = "../../../../../outside/pwned"
SECRET_URL = "postgresql://lab:SECRET@db.example:5432/umat"


def cli(catalog, *args):
    return runner.invoke(app, [*args, "--db", catalog.url.removeprefix("sqlite:///"),
                               "--store", str(catalog.store.root)])


def state(catalog) -> tuple:
    """Row counts of the tables a bad name could touch, and every file under the catalog's folder."""
    with catalog.session() as s:
        rows = {m.__name__: s.scalar(select(func.count()).select_from(m))
                for m in (Material, Scan, Measurement, Campaign, Family, Event)}
    root = catalog.store.root.parent
    files = sorted(str(p.relative_to(root)) for p in root.rglob("*") if p.is_file() and "-wal" not in p.name
                   and "-shm" not in p.name and p.suffix != ".db")
    return rows, files


# --- the rule ----------------------------------------------------------------------------------

@pytest.mark.parametrize("code", ["S0042", "satin-0004", "french_terry-0001", "lab_2027.v2", "_x", "7",
                                  "a" * MAX_NAME])
def test_good_codes_pass(code):
    assert name_problem(code) is None
    assert check_code(code) == code


@pytest.mark.parametrize("code, why", [
    (TRAVERSAL, "contains '/'"),
    ("a\\b", "contains '\\\\'"),
    ("..", "starts with '.'"),
    (".hidden", "starts with '.'"),
    ("-rf", "starts with '-'"),
    ("S 01", "contains a space"),
    ("ab\tcd", r"control character ('\t')"),
    ("ab\ncd", r"control character ('\n')"),
    ("ab\x00cd", r"control character ('\x00')"),
    ("ab\x1b[31m", r"control character ('\x1b')"),
    ("Øresund-1", "contains 'Ø'"),
    ("a:b", "contains ':'"),
    ("", "empty"),
    ("c" * 300, "300 characters long, the most is 128"),
    ("c" * (MAX_NAME + 1), f"{MAX_NAME + 1} characters long"),
])
def test_bad_codes_say_what_is_wrong(code, why):
    problem = name_problem(code)
    assert problem is not None and why in problem, problem
    assert "\n" not in problem and "\t" not in problem  # one line, whatever the value holds
    with pytest.raises(BadName, match="code"):
        check_code(code)


def test_families_are_lower_case_slugs_that_fit_their_column():
    assert check_family("french_terry") == "french_terry"
    for bad in ("Satin", "1st", "_x", "a-b", "../plain", "f" * 65):
        with pytest.raises(BadName, match="family"):
            check_family(bad)


def test_campaign_names_follow_the_code_rule():
    assert check_campaign_name("exp-sigma_brdf-s2") == "exp-sigma_brdf-s2"
    with pytest.raises(BadName, match="campaign name '../x' contains '/'"):
        check_campaign_name("../x")


@pytest.mark.parametrize("name", ["", ".", "..", "a/b", "../x.png", "/etc/passwd", "a\\b", "a\0b"])
def test_safe_child_refuses_anything_but_one_plain_entry(tmp_path, name):
    with pytest.raises(BadName, match="not a plain file name"):
        safe_child(tmp_path, name)


def test_safe_child_joins_a_plain_name(tmp_path):
    assert safe_child(tmp_path, "S 01.png") == tmp_path / "S 01.png"  # a legacy code still works
    assert safe_child(tmp_path, "...png") == tmp_path / "...png"  # dots inside a name are a name


# --- entry points that take names ----------------------------------------------------------------

@pytest.mark.parametrize("name, why", [
    ("../evil", "contains '/'"), ("a/b", "contains '/'"), ("lab one", "contains a space"),
    ("tab\there", "control character"), ("x" * 300, "300 characters long"), ("-rf", "starts with '-'"),
    (".hidden", "starts with '.'"),
])
def test_campaign_create_refuses_a_bad_name_and_writes_nothing(catalog, name, why):
    before = state(catalog)
    r = runner.invoke(app, ["campaign", "create", "--db", catalog.url.removeprefix("sqlite:///"),
                            "--store", str(catalog.store.root), "--", name])  # "--": "-rf" is a name here
    assert r.exit_code == 2, r.output
    assert r.exception is None or isinstance(r.exception, SystemExit), repr(r.exception)
    assert "campaign name" in r.output and why in r.output, r.output
    assert repr(name[:40])[:-1] in r.output, r.output  # the value, as given (long ones cut)
    assert state(catalog) == before
    assert not (catalog.store.root.parent / "catalog.runs").exists()


def test_family_add_refuses_what_does_not_fit_the_column(catalog):
    before = state(catalog)
    r = cli(catalog, "family", "add", "f" * 300, "--group", "woven")
    assert r.exit_code == 2 and "300 characters long, the most is 64" in r.output, r.output
    r = cli(catalog, "family", "add", "denim", "--group", "woven/knit")
    assert r.exit_code == 2 and "group 'woven/knit' contains '/'" in r.output, r.output
    assert state(catalog) == before


@pytest.mark.parametrize("name, library, why", [
    ("../../x", "lib", "experiment name '../../x' contains '/'"),
    (None, "my lib", "pass --name"),                       # the default name is the folder's
    ("x" * 120, "lib", "campaign name 'xxxx"),              # NAME-sigma_brdf is one too long
])
def test_experiment_refuses_a_bad_name_before_writing_anything(tmp_path, monkeypatch, name, library, why):
    monkeypatch.chdir(tmp_path)
    (tmp_path / library).mkdir()
    args = ["experiment", "--library", library, "--strategies", "sigma_brdf,random"]
    r = runner.invoke(app, args + (["--name", name] if name else []))
    assert r.exit_code == 2 and why in r.output, r.output
    assert sorted(p.name for p in tmp_path.iterdir()) == [library]  # no experiment-*.db, no runs


# --- paths built from names ------------------------------------------------------------------------

def _legacy_material(catalog, code: str):
    """A material whose code breaks the rule, as a catalog written before it could hold one."""
    with catalog.transaction(actor="test") as tx:
        sha = tx.put_bytes(b"not really a scan")
        mat = Material(code=code, family=tx.session.scalar(select(Family).where(Family.name == "plain")))
        scan = Scan(material=mat, sha256=sha, filename="x.tif", width=1, height=1, channels=3, bit_depth=8,
                    color_space="linear")
        tx.session.add_all([mat, scan])
    return scan


def test_run_folders_never_leave_the_runs_directory(catalog, tmp_path):
    from pipelines.workspace import link_scan, round_dir, runs_dir, thumb_path

    scan = _legacy_material(catalog, TRAVERSAL)
    data = tmp_path / "a" / "b" / "c" / "d" / "e" / "data"  # deep enough that an escape stays in tmp_path
    escaped = Path(os.path.normpath(data / "scans" / f"{TRAVERSAL}.tif"))
    with pytest.raises(BadName, match="not a plain file name"):
        link_scan(catalog, scan, TRAVERSAL, data)
    assert not escaped.exists() and not escaped.parent.exists()
    with pytest.raises(BadName, match=r"pwned\.png"):
        thumb_path(catalog, "lab", 0, TRAVERSAL)
    with pytest.raises(BadName, match="not a plain file name"):
        round_dir(catalog, "../evil", 0)
    assert round_dir(catalog, "lab", 2) == runs_dir(catalog) / "lab" / "round-2"


def test_predict_keeps_each_output_folder_inside_out(tmp_path):
    """`predict` names an output folder after a scan's stem: "...png" has the stem ".."."""
    scan = tmp_path / "...png"
    scan.write_bytes(b"x")
    r = runner.invoke(app, ["predict", str(scan), "--model", str(tmp_path / "no-model"),
                            "--out", str(tmp_path / "out")])
    assert r.exit_code == 2 and "'..' is not a plain file name" in r.output, r.output
    assert not (tmp_path / "out").exists()


# --- a file that changes while it is imported ----------------------------------------------------

def test_a_scan_that_changes_during_its_import_is_refused_not_asserted(catalog, tmp_path, monkeypatch):
    """The check on a user's file is an error with a message, not an `assert` (gone under -O)."""
    from umat_al import io

    path = io.write_scan(tmp_path / "S0001.tif",
                         np.random.default_rng(0).uniform(0.1, 0.9, (3, 16, 16)).astype(np.float32))
    before = state(catalog)
    # the hash taken when the file was checked differs from the bytes the store then reads
    monkeypatch.setattr("pipelines.importing.sha256_file", lambda p: "0" * 64)
    r = cli(catalog, "import", "scans", str(path), "--family", "plain")
    assert r.exit_code == 4, (r.output, r.exception)
    assert r.exception is None or isinstance(r.exception, SystemExit), repr(r.exception)
    assert "S0001.tif: the file changed while it was being imported" in r.output, r.output
    assert state(catalog) == before


# --- database URLs ---------------------------------------------------------------------------------

def test_shown_hides_the_password():
    assert shown(SECRET_URL) == "postgresql://lab:***@db.example:5432/umat"
    assert shown("postgresql+psycopg://lab:p%40ss@db/umat") == "postgresql+psycopg://lab:***@db/umat"
    assert shown("sqlite:///lab.db") == "sqlite:///lab.db"
    assert "SECRET" not in shown("not a scheme://lab:SECRET@db/umat")  # unparsable: masked by pattern


@pytest.mark.parametrize("url, expected", [
    # a raw "@" in the password (issue 23): everything up to the authority's last "@" is hidden
    ("postgresql://lab:S3cret@PW@host/db", "postgresql://lab:***@host/db"),
    ("postgresql+psycopg://lab:a@b:c@@db.example:5432/umat", "postgresql+psycopg://lab:***@db.example:5432/umat"),
    # no password, or a user alone: nothing to hide
    ("postgresql://db.example:5432/umat", "postgresql://db.example:5432/umat"),
    ("postgresql://lab@db.example/umat", "postgresql://lab@db.example/umat"),
    # an "@" in the path or the query is not the end of the password
    ("postgresql://lab:pw@host/d@b", "postgresql://lab:***@host/d@b"),
    ("postgresql://lab:pw@host/db?sslcert=/keys/lab@host.crt", "postgresql://lab:***@host/db?sslcert=/keys/lab@host.crt"),
    ("postgresql://lab@host/db?application_name=cron@lab", "postgresql://lab@host/db?application_name=cron@lab"),
    # a raw "/" in the password (SQLAlchemy still reads one): hidden, to the last "@"
    ("postgresql://lab:a/b@host/db", "postgresql://lab:***@host/db"),
    # a password in the query, which libpq reads too
    ("postgresql://lab@host/db?sslmode=require&password=S3cret", "postgresql://lab@host/db?sslmode=require&password=***"),
])
def test_shown_hides_the_whole_password(url, expected):
    assert shown(url) == expected
    assert not any(part in shown(url) for part in ("S3cret", "PW@", "a@b", "c@@", "a/b"))


def _with_url(real, url: str):
    """`real` (init_catalog or open_catalog), returning a catalog that says its URL is `url`."""
    def fake(*args, **kwargs):
        cat = real(*args, **kwargs)
        cat.url = url
        return cat
    return fake


@pytest.mark.parametrize("command", ["init", "status"])
def test_init_and_status_never_print_the_password(catalog, monkeypatch, command):
    import catalog.db as db

    monkeypatch.setattr(db, "init_catalog", _with_url(db.init_catalog, SECRET_URL))
    monkeypatch.setattr(db, "open_catalog", _with_url(db.open_catalog, SECRET_URL))
    r = runner.invoke(app, [command, "--db", catalog.url.removeprefix("sqlite:///"), "--store",
                            str(catalog.store.root)], env={"COLUMNS": "200"})
    assert r.exit_code == 0, r.output
    assert "SECRET" not in r.output and "lab:***@db.example" in r.output, r.output


def test_errors_and_reports_never_show_the_password(catalog):
    from pipelines.report import ReportUnavailable, round_report_data

    catalog.url = SECRET_URL  # the engine stays the SQLite one
    with pytest.raises(ReportUnavailable) as e:
        round_report_data(catalog, 12345)
    assert "SECRET" not in str(e.value) and "lab:***@db.example" in str(e.value)
    assert "SECRET" not in repr(catalog)


def test_experiment_workers_get_the_url_by_environment_not_command_line(monkeypatch):
    """A command line is public (`ps`); a process's environment is its user's."""
    from pipelines import experiment, experiment_workers

    started = []

    class FakeProcess:
        def __init__(self, argv, env):
            started.append((argv, env))

        def wait(self) -> int:
            return 0

    monkeypatch.setattr(experiment_workers.subprocess, "Popen", FakeProcess)
    config = experiment.ExperimentConfig(library=Path("lib"), strategies=["sigma_brdf", "random"], name="e")
    experiment_workers.run_workers(config, SECRET_URL, config.all_units(), 2, log=lambda _: None)
    assert len(started) == 2
    for argv, env in started:
        assert "SECRET" not in " ".join(argv)
        assert env[experiment_workers.WORKER_DB] == SECRET_URL
    seen = []
    monkeypatch.setattr(experiment, "run_experiment", lambda cfg, **_: seen.append(cfg))
    monkeypatch.setenv(experiment_workers.WORKER_DB, SECRET_URL)
    assert experiment._worker([started[0][0][-1]]) == 0
    assert seen[0].db == SECRET_URL and seen[0].units == json.loads(started[0][0][-1])["units"]
