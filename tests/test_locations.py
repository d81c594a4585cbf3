"""Where the store and the runs folder are: recorded by `init`, used by every command of every user.

Two users of one catalog in different directories see the same store and runs (before, each
got `./umat-al.store` of its own directory: `fsck` from another directory found 87 files
missing).  SQLite and PostgreSQL.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
from sqlalchemy import select, text
from typer.testing import CliRunner

from catalog.db import init_catalog, open_catalog
from catalog.models import Setting
from umat_al.cli import app

runner = CliRunner()
pytestmark = pytest.mark.both_backends


@pytest.fixture(autouse=True)
def no_folder_variables(monkeypatch):
    monkeypatch.delenv("UMAT_AL_STORE", raising=False)
    monkeypatch.delenv("UMAT_AL_RUNS", raising=False)


@pytest.fixture(scope="module")
def library(synth_library) -> Path:
    """This module's library: its manifest's path."""
    return synth_library(14, 32, 7) / "manifest.csv"


def cli(*args: str):
    return runner.invoke(app, list(args), catch_exceptions=False)


def recorded(url: str) -> dict[str, str]:
    with open_catalog(url) as cat, cat.session() as s:
        return dict(s.execute(select(Setting.name, Setting.value)).all())


def test_users_in_other_directories_use_the_recorded_store_and_runs(db_url, tmp_path, library, monkeypatch):
    shared = tmp_path / "srv"
    alice, bob = tmp_path / "alice", tmp_path / "bob"
    alice.mkdir()
    bob.mkdir()
    monkeypatch.chdir(alice)
    r = cli("init", "--db", db_url, "--store", "../srv/store", "--runs", str(shared / "runs"))
    assert r.exit_code == 0, r.output
    assert f"(store: {alice / '../srv/store'}, runs: {shared / 'runs'})" in r.output
    assert cli("import", "scans", "--manifest", str(library), "--db", db_url).exit_code == 0

    monkeypatch.chdir(bob)
    r = cli("fsck", "--db", db_url)
    assert r.exit_code == 0 and "checked 14 files: 0 missing" in r.output, r.output
    with open_catalog(db_url) as cat:
        assert cat.store.root.resolve() == (shared / "store").resolve() and cat.runs == shared / "runs"
    assert sorted(p.name for p in bob.iterdir()) == [] and (shared / "store").is_dir()
    # absolute; on SQLite, folders inside the file's own folder relative to it (moves with it)
    inside = db_url.startswith("sqlite")
    assert recorded(db_url) == {"store": "srv/store" if inside else str(shared / "store"),
                                "runs": "srv/runs" if inside else str(shared / "runs")}


def test_init_again_keeps_the_record_unless_told_and_a_command_may_override_it(db_url, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert cli("init", "--db", db_url, "--store", str(tmp_path / "a.store"), "--runs", str(tmp_path / "a.runs")).exit_code == 0
    assert cli("init", "--db", db_url).exit_code == 0  # an upgrade, say: the folders stay
    with open_catalog(db_url) as cat:
        assert (cat.store.root, cat.runs) == (tmp_path / "a.store", tmp_path / "a.runs")
    with open_catalog(db_url, tmp_path / "elsewhere") as cat:  # --store on one command
        assert cat.store.root == tmp_path / "elsewhere" and cat.runs == tmp_path / "a.runs"
    monkeypatch.setenv("UMAT_AL_RUNS", str(tmp_path / "env.runs"))
    with open_catalog(db_url) as cat:
        assert cat.runs == tmp_path / "env.runs"
    monkeypatch.delenv("UMAT_AL_RUNS")
    assert cli("init", "--db", db_url, "--store", str(tmp_path / "b.store")).exit_code == 0  # moved by hand
    with open_catalog(db_url) as cat:
        assert (cat.store.root, cat.runs) == (tmp_path / "b.store", tmp_path / "a.runs")
    assert (tmp_path / "b.store").is_dir()


def test_a_sqlite_catalog_folder_copied_elsewhere_uses_its_own_files(tmp_path, library):
    lab = tmp_path / "lab"
    assert cli("init", "--db", str(lab / "lab.db")).exit_code == 0
    assert recorded(str(lab / "lab.db")) == {"store": "lab.store", "runs": "lab.runs"}
    assert cli("import", "scans", "--manifest", str(library), "--db", str(lab / "lab.db")).exit_code == 0
    copy = tmp_path / "copy"
    shutil.copytree(lab, copy)
    shutil.rmtree(lab)
    r = cli("fsck", "--db", str(copy / "lab.db"))
    assert r.exit_code == 0 and "checked 14 files: 0 missing" in r.output, r.output


def test_the_runs_of_a_round_go_to_the_recorded_folder(db_url, tmp_path, monkeypatch):
    from pipelines.campaigns import create_campaign
    from pipelines.workspace import round_dir

    monkeypatch.chdir(tmp_path)
    init_catalog(db_url, tmp_path / "s", tmp_path / "shared-runs").close()
    with open_catalog(db_url) as cat:
        create_campaign(cat, "lab")
        assert round_dir(cat, "lab", 0) == tmp_path / "shared-runs" / "lab" / "round-0"
        with cat.engine.begin() as conn:  # a catalog from before the record: the defaults
            conn.execute(text("DELETE FROM settings"))
    with open_catalog(db_url) as cat:
        default = tmp_path / ("catalog.runs" if db_url.startswith("sqlite") else "umat-al.runs")
        assert round_dir(cat, "lab", 0).absolute() == default / "lab" / "round-0"
    assert json.loads(cli("campaign", "list", "--json", "--db", db_url).output)[0]["name"] == "lab"
