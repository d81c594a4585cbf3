"""Operational faults every command meets the same way: one line naming the catalog, file or
setting, the README's exit code, and nothing changed.

The corpus: a round status with a recorded error; a disk that refuses a checkpoint or a report
(the file-size limit, `ulimit -f`, as a real refusal); a read-only catalog file, folder or mount
and a read-only PostgreSQL session; SQLite's write lock held past the wait; rich markup and
terminal escapes in reasons and paths; a NUL byte in a manifest, a lease duration that overflows,
a PostgreSQL URL with a port that is not a number; campaign settings that cannot work, and
`campaign set` for a stuck campaign; `--db` naming a directory; a campaign before its first
round.  Tests that take `backend` run on SQLite and on PostgreSQL (conftest.py).
"""

from __future__ import annotations

import os
import resource
import shutil
import sqlite3
import subprocess
import sys
from contextlib import contextmanager
from pathlib import Path

import pytest
from sqlalchemy import func, select, update
from sqlalchemy.engine import make_url
from typer.testing import CliRunner

from catalog.models import Campaign, Checkpoint, Event, Material, Round, Selection
from test_rounds import TEST_FAMILIES, cli, clone, counts, db_args, make_lab, manifest_rows, round_folder, umat_al
from umat_al.cli import app

runner = CliRunner()
pytestmark = pytest.mark.both_backends
#: Over every file a round run writes but the checkpoint's weights (~500 KB for the tiny
#: preset) and the report's page (~500 KB); the catalog (~200 KB) stays under it.
FILE_SIZE_LIMIT = 300_000
EXE = Path(sys.executable).with_name("umat-al")


def one_error_line(output: str) -> str:
    """The only `error:` line of a command's output, which holds no traceback."""
    assert "Traceback" not in output, output
    (line,) = [text for text in output.splitlines() if text.startswith("error:")] or [output]
    return line


@contextmanager
def unwritable(*paths: Path):
    """`paths` unwritable for this process: their write bits off, or, as root (whom modes do not
    stop), the immutable attribute (chattr +i)."""
    if os.geteuid() != 0:
        modes = {p: p.stat().st_mode for p in paths}
        try:
            for p in paths:
                p.chmod(modes[p] & ~0o222)
            yield
        finally:
            for p, mode in modes.items():
                p.chmod(mode)
        return
    if shutil.which("chattr") is None:
        pytest.skip("as root, a read-only file needs chattr +i, which is not installed")
    done: list[Path] = []
    try:
        for p in paths:
            r = subprocess.run(["chattr", "+i", str(p)], capture_output=True, text=True)
            if r.returncode != 0:
                pytest.skip(f"chattr +i {p}: {r.stderr.strip()}")
            done.append(p)
        yield
    finally:
        for p in done:
            subprocess.run(["chattr", "-i", str(p)], check=True)


@pytest.fixture(scope="module")
def cold(tmp_path_factory, library, backend):
    """A lab after its cold start: round 0 asks for 6 measurements."""
    folder = tmp_path_factory.mktemp("cold")
    cat = make_lab(folder, library, backend)
    assert cli(cat, "round", "run").exit_code == 0
    cat.close()
    return folder


@pytest.fixture
def lab(cold, tmp_path, backend):
    cat = clone(cold, tmp_path, backend)
    yield cat
    cat.close()


@pytest.fixture(scope="module")
def measured(tmp_path_factory, library, backend):
    """A lab whose cold start is measured: the next `round run` trains round 1 (10 steps, a
    checkpoint every 5), evaluates, scores and picks."""
    folder = tmp_path_factory.mktemp("measured")
    cat = make_lab(folder, library, backend, budgets=(50, 100), steps=10,
                   settings={"train": {"batch": 2, "patch": 32, "ckpt_every": 5, "log_every": 5,
                                       "baseline": True}, "samples": 2})
    assert cli(cat, "round", "run").exit_code == 0
    assert cli(cat, "simulate-lab", "--library", str(library)).exit_code == 0
    cat.close()
    return folder


@pytest.fixture(scope="module")
def trained(measured, tmp_path_factory, backend):
    """`measured` after that round run: round 1 evaluated, scored, awaiting its picks."""
    folder = tmp_path_factory.mktemp("trained")
    cat = clone(measured, folder, backend)
    (folder / "lab.url").write_text(cat.url)
    r = cli(cat, "round", "run")
    assert r.exit_code == 0, r.output
    cat.close()
    return folder


# --- round status ----------------------------------------------------------------------------------

def test_round_status_prints_the_last_error_as_text(lab):
    error = "ValueError: [/red] [bold]x\x1b]0;owned\x07 in lab[old]/round-0"
    with lab.session() as s:
        s.execute(update(Round).values(error=error))
    r = cli(lab, "round", "status")
    assert r.exit_code == 0, r.output
    assert "last error: ValueError: [/red] [bold]x\\x1b]0;owned\\x07 in lab[old]/round-0" in r.output
    assert "\x1b" not in r.output


def test_round_status_before_the_first_run_says_there_is_no_round_yet(tmp_path, library, backend):
    cat = make_lab(tmp_path, library, backend)
    r = cli(cat, "round", "status")
    assert r.exit_code == 0, r.output
    assert "round None" not in r.output and "new" not in r.output
    assert "campaign lab: no round yet (the first `umat-al round run` starts round 0)" in " ".join(r.output.split())
    cat.close()


# --- user text and paths are text ----------------------------------------------------------------

@pytest.mark.parametrize("reason, shown", [
    ("[/red] holder broke", "[/red] holder broke"),
    ("[bold]too thick[/bold] :warning:", "[bold]too thick[/bold] :warning:"),
    ("frayed \x1b]0;owned\x07 \x1b[2J edge", "frayed \\x1b]0;owned\\x07 \\x1b[2J edge"),
    ("holder \u202eflipped", "holder \\u202eflipped"),
])
def test_a_skip_reason_is_printed_as_it_was_given(lab, reason, shown):
    code = requested(lab)[0]
    r = cli(lab, "skip", code, "--reason", reason)
    assert r.exit_code == 0, r.output
    assert f"{code} skipped ({shown}); the next round picks a replacement" in r.output
    assert "\x1b" not in r.output and "\u202e" not in r.output
    with lab.session() as s:
        assert s.scalar(select(Selection.status_reason).where(Selection.status == "skipped")) == reason


@pytest.mark.slow  # trains round 1 in a folder whose name is markup
def test_paths_with_markup_are_printed_whole(tmp_path, library):
    folder = tmp_path / "lab[old]" / "a[/x]b"
    cat = make_lab(folder, library, budgets=(50, 100), steps=4,
                   settings={"train": {"batch": 2, "patch": 32, "ckpt_every": 4, "baseline": True}, "samples": 2})
    init = cli(cat, "init")
    assert init.exit_code == 0 and str(folder / "lab.store") in init.output, init.output
    assert cli(cat, "round", "run").exit_code == 0
    table = cli(cat, "next")
    assert table.exit_code == 0, table.output
    flat = table.output.replace("\n", "").replace(" ", "")
    assert str(folder / "lab.runs" / "lab" / "round-0" / "thumbs" / "CODE.png").replace(" ", "") in flat
    assert cli(cat, "simulate-lab", "--library", str(library)).exit_code == 0
    run = cli(cat, "round", "run")
    page = round_folder(cat, 1) / "report.html"
    assert run.exit_code == 0 and f"report: {page}" in run.output, run.output
    report = cli(cat, "report")
    assert report.exit_code == 0 and str(page) in report.output, report.output
    cat.close()


# --- a disk that refuses a write ---------------------------------------------------------------

def _file_size_limit() -> None:
    resource.setrlimit(resource.RLIMIT_FSIZE, (FILE_SIZE_LIMIT, FILE_SIZE_LIMIT))


def test_a_checkpoint_over_the_file_size_limit_exits_74(measured, tmp_path, backend):
    cat = clone(measured, tmp_path, backend)
    proc = umat_al(cat, "round", "run", preexec_fn=_file_size_limit)
    out, err = proc.communicate(timeout=600)
    assert proc.returncode == 74, err
    line = one_error_line(err)
    assert f"a file in {cat.runs}: file too large" in line and "`ulimit -f`" in line, line
    checkpoints = round_folder(cat, 1) / "model" / "checkpoints"
    assert not checkpoints.is_dir() or not [p.name for p in checkpoints.iterdir() if p.name != "LATEST"]
    with cat.session() as s:
        assert s.scalar(select(func.count()).select_from(Checkpoint)) == 0
        assert s.scalar(select(Round.state).where(Round.index == 1)) == "training"
    again = cli(cat, "round", "run")
    assert again.exit_code == 0 and "waiting for" in again.output, again.output
    cat.close()


@pytest.mark.slow
def test_a_report_over_the_file_size_limit_exits_74_and_keeps_the_old_one(trained, tmp_path, backend):
    cat = clone(trained, tmp_path, backend)
    folder = round_folder(cat, 1)
    before = {p.name: p.read_bytes() for p in folder.glob("report.*")}
    proc = umat_al(cat, "report", preexec_fn=_file_size_limit)
    out, err = proc.communicate(timeout=600)
    assert proc.returncode == 74, err
    line = one_error_line(err)
    assert "file too large" in line and "`ulimit -f`" in line, line
    assert {p.name: p.read_bytes() for p in folder.glob("report.*")} == before
    cat.close()


def test_a_catalog_whose_disk_refuses_a_write_exits_74(tmp_path):
    from catalog.db import init_catalog

    init_catalog(str(tmp_path / "lab.db")).close()
    done = subprocess.run([str(EXE), "family", "add", "denim", "--group", "woven", "--db", str(tmp_path / "lab.db")],
                          capture_output=True, text=True, preexec_fn=lambda: resource.setrlimit(
                              resource.RLIMIT_FSIZE, (8192, 8192)))  # below a write-ahead log's first frames
    assert done.returncode == 74, done.stderr
    assert f"{tmp_path / 'lab.db'}: disk I/O error (the disk is full, over a limit, or failing); nothing was " \
           f"changed" in one_error_line(done.stderr)
    assert "denim" not in runner.invoke(app, ["family", "list", "--db", str(tmp_path / "lab.db")]).output


def test_a_runs_folder_this_user_cannot_write_exits_74(measured, tmp_path, backend):
    cat = clone(measured, tmp_path, backend)
    before = counts(cat)
    with unwritable(cat.runs / "lab"):
        r = runner.invoke(app, ["round", "run", *db_args(cat)])
    assert r.exit_code == 74, r.output
    line = one_error_line(r.output)
    assert f"{cat.runs / 'lab' / 'round-1'}" in line and "get write access to that folder" in line, line
    with cat.session() as s:
        assert s.scalar(select(func.count()).select_from(Checkpoint)) == 0
    assert counts(cat)["Score"] == before["Score"]
    cat.close()


# --- a catalog that cannot be written --------------------------------------------------------------

def store_files(cat) -> list[str]:
    return sorted(str(p.relative_to(cat.store.root)) for p in cat.store.root.rglob("*") if p.is_file())


@pytest.fixture
def sqlite_lab(tmp_path, library):
    """A SQLite lab after its cold start, closed (no -wal, no -shm left beside lab.db)."""
    cat = make_lab(tmp_path, library)
    assert cli(cat, "round", "run").exit_code == 0
    cat.close()
    assert not (tmp_path / "lab.db-shm").exists()
    return cat


def test_a_read_only_catalog_file_is_read_and_refuses_writes_in_one_line(sqlite_lab, library):
    cat, rows = sqlite_lab, manifest_rows(library)
    pool = next(c for c in sorted(rows) if rows[c]["family"] not in TEST_FAMILIES)
    before = store_files(cat)
    with unwritable(Path(cat.url.removeprefix("sqlite:///"))):
        for args in (["family", "add", "denim", "--group", "woven"],
                     ["import", "measurements", str(library / rows[pool]["maps"]), "--manifest",
                      str(library / "manifest.csv")],
                     ["round", "run"], ["init"], ["campaign", "set", "thumb_side=64"]):
            r = cli(cat, *args)
            assert r.exit_code == 3, (args, r.output)
            assert "the catalog is read-only here (the file is read-only for this user); nothing was changed" \
                in one_error_line(r.output), (args, r.output)
        for args in (["status"], ["round", "status"], ["next"], ["materials"]):
            assert cli(cat, *args).exit_code == 0, args
    assert store_files(cat) == before


def test_a_catalog_folder_this_user_cannot_write_says_why_it_cannot_be_read(sqlite_lab):
    folder = Path(sqlite_lab.url.removeprefix("sqlite:///")).parent
    with unwritable(folder):
        for args in (["status"], ["round", "status"], ["family", "add", "denim", "--group", "woven"]):
            r = cli(sqlite_lab, *args)
            assert r.exit_code == 3, (args, r.output)
            line = one_error_line(r.output)
            assert f"SQLite must create lab.db-shm beside it to read it, but its folder {folder} is read-only" in line


def _read_only_mount(folder: Path, *args: str) -> subprocess.CompletedProcess:
    """`umat-al ARGS` where `folder` is bind-mounted read-only over itself (a mount namespace of
    its own: as root `unshare -m`, else a user namespace, `unshare -rm`); skip where neither works."""
    script = 'mount --bind "$0" "$0" && mount -o remount,bind,ro "$0" "$0" && exec "$@"'
    unshare = ["unshare", "-m"] if os.geteuid() == 0 else ["unshare", "-rm"]
    if shutil.which("unshare") is None:
        pytest.skip("cannot mount read-only here: no unshare")
    probe = subprocess.run([*unshare, "sh", "-c", script, str(folder), "true"], capture_output=True, text=True)
    if probe.returncode != 0:
        pytest.skip(f"cannot mount read-only here: {probe.stderr.strip()}")
    return subprocess.run([*unshare, "sh", "-c", script, str(folder), str(EXE), *args], capture_output=True,
                          text=True, env={**os.environ, "OMP_NUM_THREADS": "1"})


def test_a_catalog_on_a_read_only_mount_is_read_and_refuses_writes(sqlite_lab):
    folder = Path(sqlite_lab.url.removeprefix("sqlite:///")).parent
    for args in (["status"], ["round", "status"], ["next"]):
        r = _read_only_mount(folder, *args, *db_args(sqlite_lab))
        assert r.returncode == 0, (args, r.stderr)
    for args in (["family", "add", "denim", "--group", "woven"], ["round", "run"]):
        r = _read_only_mount(folder, *args, *db_args(sqlite_lab))
        assert r.returncode == 3, (args, r.stdout, r.stderr)
        assert f"the catalog is read-only here ({folder} is on a read-only mount)" in one_error_line(r.stderr)


@pytest.mark.postgresql
def test_a_read_only_postgresql_session_is_one_line(postgres_server, tmp_path):
    from catalog.db import init_catalog

    ready = postgres_server.database()
    init_catalog(ready, tmp_path / "a.store", tmp_path / "a.runs").close()
    fresh = postgres_server.database()
    for url in (ready, fresh):
        postgres_server._admin(f'ALTER DATABASE "{make_url(url).database}" SET default_transaction_read_only = on')
    for url, args in ((fresh, ["init"]), (ready, ["init"]), (ready, ["family", "add", "denim", "--group", "woven"])):
        r = runner.invoke(app, [*args, "--db", url, "--store", str(tmp_path / "a.store")])
        assert r.exit_code == 3, (args, r.output)
        assert "the database session is read-only" in one_error_line(r.output), r.output
    assert runner.invoke(app, ["status", "--db", ready]).exit_code == 0
    postgres_server.drop(ready)
    postgres_server.drop(fresh)


# --- SQLite's write lock held past the wait --------------------------------------------------------

@pytest.mark.parametrize("args", [
    ["family", "add", "denim", "--group", "woven"],
    ["import", "measurements", "--manifest", "LIBRARY/manifest.csv"],
    ["round", "run"],
    ["skip", "FIRST", "--reason", "holder broke"],
    ["campaign", "set", "thumb_side=64"],
    ["init"],
], ids=lambda a: " ".join(a[:2]))
def test_a_write_lock_held_past_the_wait_is_one_line_and_exit_3(sqlite_lab, library, monkeypatch, args):
    import catalog.db

    monkeypatch.setattr(catalog.db, "SQLITE_BUSY_TIMEOUT_MS", 200)
    first = requested(sqlite_lab)[0]
    args = [a.replace("LIBRARY", str(library)).replace("FIRST", first) for a in args]
    before = counts(sqlite_lab)
    holder = sqlite3.connect(sqlite_lab.url.removeprefix("sqlite:///"), isolation_level=None)
    holder.execute("BEGIN IMMEDIATE")
    try:
        r = cli(sqlite_lab, *args)
    finally:
        holder.rollback()
        holder.close()
    assert r.exit_code == 3, r.output
    assert "another process held the catalog's write lock (waited up to 0.2 s); nothing was changed" \
        in one_error_line(r.output), r.output
    assert counts(sqlite_lab) == before


def requested(cat) -> list[str]:
    """The codes the campaign asks to measure, best first."""
    with cat.session() as s:
        return list(s.scalars(select(Material.code).join(Selection).where(Selection.status == "requested")
                              .order_by(Selection.rank)))


# --- odd input ---------------------------------------------------------------------------------------

@pytest.mark.parametrize("column", ["scan", "maps"])
def test_a_nul_byte_in_a_manifest_path_rejects_its_row(catalog, library, tmp_path, column):
    rows = manifest_rows(library)
    code = sorted(rows)[0]
    cells = {**rows[code], column: rows[code][column] + "\x00.tif"}
    manifest = tmp_path / "lib" / "nul.csv"
    shutil.copytree(library, manifest.parent)
    manifest.write_text("code,family,scan,maps\n" + ",".join(cells[k] for k in ("code", "family", "scan", "maps"))
                        + "\n")
    kind = "scans" if column == "scan" else "measurements"
    r = runner.invoke(app, ["import", kind, "--manifest", str(manifest), "--db",
                            catalog.url.removeprefix("sqlite:///"), "--store", str(catalog.store.root)])
    assert r.exit_code == 4, r.output
    assert "Traceback" not in r.output and f"{manifest.name}:2: the '{column}' path holds a NUL byte" in r.output
    with catalog.session() as s:
        assert s.scalar(select(func.count()).select_from(Event).where(Event.kind.like("import%"))) == 0


@pytest.mark.parametrize("value", ["inf", "1e20", "nan", "-5", "0"])
def test_a_lease_duration_that_cannot_work_is_one_line(lab, monkeypatch, value):
    monkeypatch.setenv("UMAT_AL_LEASE_SECONDS", value)
    before = counts(lab)
    r = cli(lab, "round", "run")
    assert r.exit_code == 2, r.output
    assert f"UMAT_AL_LEASE_SECONDS={value!r}: expected seconds > 0 and at most 604800" in one_error_line(r.output)
    assert counts(lab) == before
    with lab.session() as s:
        assert s.scalar(select(Campaign.lease_holder)) is None


@pytest.mark.parametrize("url", ["postgresql://lab:S3cret@db.example:abc/umat",
                                 "postgresql://lab:S3cret@db.example/umat?port=abc"])
@pytest.mark.parametrize("command", ["init", "status"])
def test_a_postgresql_url_with_a_port_that_is_not_a_number_is_one_line(url, command):
    r = runner.invoke(app, [command, "--db", url])
    assert r.exit_code == 3, r.output
    line = one_error_line(r.output)
    assert "lab:***@db.example" in line and "S3cret" not in r.output, line


@pytest.mark.parametrize("command", [["status"], ["init"], ["round", "status"], ["family", "list"]])
def test_a_db_that_is_a_directory_says_so(tmp_path, monkeypatch, command):
    monkeypatch.setenv("UMAT_AL_DB", str(tmp_path))
    r = runner.invoke(app, command)
    assert r.exit_code == 3, r.output
    assert f"{tmp_path}: is a directory, not a catalog file" in one_error_line(r.output)
    assert list(tmp_path.iterdir()) == []


# --- campaign settings ---------------------------------------------------------------------------

@pytest.mark.parametrize("item, message", [
    ("samples=0", "setting samples=0: MC-Dropout samples per σ (σ is their spread), expected a whole number >= 2"),
    ("samples=1", "setting samples=1:"),
    ("samples=2.5", "setting samples=2.5:"),
    ("samples=true", "setting samples=True:"),
    ("tile=0", "setting tile=0: the side of the tiles σ is predicted in, px, expected a whole number >= 8"),
    ("tile=abc", "setting tile='abc':"),
    ("overlap=-1", "setting overlap=-1:"),
    ("maps_tile=4", "setting maps_tile=4: the side of the tiles the maps are predicted in, px (0: σ's), expected a "
                    "whole number 0 or >= 8"),
    ("maps_overlap=-8", "setting maps_overlap=-8:"),
    ("score_pixels=0", "setting score_pixels=0:"),
    ("score_batch=0", "setting score_batch=0:"),
    ("thumb_side=0", "setting thumb_side=0: the side of the worklist's thumbnails, px, expected a whole number >= 1"),
    ("map_side=0", "setting map_side=0:"),
])
def test_campaign_create_refuses_a_setting_that_cannot_work(catalog, item, message):
    r = runner.invoke(app, ["campaign", "create", "other", "--set", item, "--db",
                            catalog.url.removeprefix("sqlite:///")])
    assert r.exit_code == 2, r.output
    assert message in one_error_line(r.output)
    with catalog.session() as s:
        assert s.scalar(select(func.count()).select_from(Campaign)) == 0


@pytest.mark.slow
def test_campaign_set_unsticks_a_campaign_whose_setting_cannot_work(measured, tmp_path, backend):
    cat = clone(measured, tmp_path, backend)
    with cat.session() as s:  # as a campaign created before settings were checked
        camp = s.scalar(select(Campaign))
        camp.settings = {**camp.settings, "samples": 0}
    stuck = runner.invoke(app, ["round", "run", *db_args(cat)])
    assert stuck.exit_code != 0
    with cat.session() as s:
        assert s.scalar(select(Round.error).where(Round.index == 1))
    r = cli(cat, "campaign", "set", "samples=3")
    assert r.exit_code == 0, r.output
    assert "campaign lab: samples 0 -> 3; the next `umat-al round run` uses it" in r.output
    done = cli(cat, "round", "run")
    assert done.exit_code == 0 and "waiting for" in done.output, done.output
    with cat.session() as s:
        assert s.scalar(select(Campaign)).settings["samples"] == 3
        event = s.scalar(select(Event).where(Event.kind == "campaign.settings"))
        assert event.details == {"changed": {"samples": 3}, "previous": {"samples": 0}}
    cat.close()


@pytest.mark.slow
@pytest.mark.parametrize("items, message", [
    (["maps_tile=32"], "the maps are predicted in 64² tiles overlapping by 8 px, which would become 32² by 8: "
                       "round 1's test metrics were measured in them"),
    (["tile=32"], "(to change σ's tiles only, set maps_tile=64 maps_overlap=8 too)"),
    (["samples=3"], "round 1 has measured σ_BRDF with samples=2 (its calibration, test ρ or scores)"),
    (["tile=32", "maps_tile=64", "maps_overlap=8"], "round 1 has measured σ_BRDF with tile=64"),
    (["samples=0"], "setting samples=0:"),
    (["bogus=1"], "setting bogus: unknown setting"),
    (["samples"], "setting 'samples': expected KEY=VALUE"),
])
def test_campaign_set_refuses_what_would_change_a_round(trained, tmp_path, backend, items, message):
    cat = clone(trained, tmp_path, backend)
    before = counts(cat)
    with cat.session() as s:
        settings = s.scalar(select(Campaign)).settings
    r = cli(cat, "campaign", "set", *items)
    assert r.exit_code == 2, r.output
    assert message in one_error_line(r.output)
    assert counts(cat) == before
    with cat.session() as s:
        assert s.scalar(select(Campaign)).settings == settings
    cat.close()


@pytest.mark.slow
def test_campaign_set_changes_what_the_next_steps_read(trained, tmp_path, backend):
    cat = clone(trained, tmp_path, backend)
    r = cli(cat, "campaign", "set", "thumb_side=32", "train.batch=4", "min_improvement=0")
    assert r.exit_code == 0, r.output
    assert "thumb_side 128 -> 32, min_improvement 0.02 -> 0, train.batch 2 -> 4" in r.output
    with cat.session() as s:
        settings = s.scalar(select(Campaign)).settings
    assert settings["thumb_side"] == 32 and settings["train"]["batch"] == 4 and settings["train"]["patch"] == 32
    assert cli(cat, "campaign", "set", "thumb_side=32").output.strip() == "campaign lab: settings unchanged"
    cat.close()



def test_campaign_set_leaves_an_experiments_campaign_alone(lab):
    with lab.session() as s:
        camp = s.scalar(select(Campaign))
        camp.settings = {**camp.settings, "experiment": {"name": "paper", "seeds": [0]}}
    r = cli(lab, "campaign", "set", "thumb_side=32")
    assert r.exit_code == 2, r.output
    assert "campaign lab belongs to experiment 'paper', whose campaigns share their settings" in one_error_line(r.output)
