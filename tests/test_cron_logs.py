"""A cron log of `umat-al round run` worth reading: stamped lines, -q/-v/--log-file, training
progress off a terminal and in progress.json (which `round status` reads), the idle exit code, and
`--version`.

One training run (round 1 of a 10-step, 32 px campaign) runs as a real process with its stderr a
pipe, as under cron; the other tests need only a cold start, which trains nothing.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from datetime import datetime, timezone
from importlib.metadata import version
from pathlib import Path

import pytest
from sqlalchemy import update
from typer.testing import CliRunner

from catalog.models import Round
from pipelines.progress import progress_line
from test_rounds import clone, counts, db_args, make_lab, round_folder
from umat_al.cli import app

pytestmark = pytest.mark.slow  # trains a model: `./run test -m "not slow"` leaves it out
runner = CliRunner()
EXE = Path(sys.executable).with_name("umat-al")
SETTINGS = {"train": {"batch": 2, "patch": 32, "ckpt_every": 5, "log_every": 5, "baseline": True}, "samples": 2}
STAMPED = re.compile(r"^\d{4}-\d\d-\d\dT\d\d:\d\d:\d\dZ (DEBUG|INFO|WARNING|ERROR) (\S+: )?")


def invoke(cat, *args: str):
    """`umat-al ARGS --db … --store …` in this process (stderr apart from stdout, neither a terminal)."""
    return runner.invoke(app, [*args, *db_args(cat)], catch_exceptions=False)


@pytest.fixture(scope="module")
def cold(tmp_path_factory, library):
    """A lab after its cold start (round 0 asks for 12 measurements), and that run's result."""
    folder = tmp_path_factory.mktemp("cold")
    cat = make_lab(folder, library, budgets=(50, 100), steps=10, settings=SETTINGS)
    first = invoke(cat, "round", "run")
    assert first.exit_code == 0, first.output
    cat.close()
    return folder, first


@pytest.fixture
def lab(cold, tmp_path):
    cat = clone(cold[0], tmp_path)
    yield cat
    cat.close()


@pytest.fixture(scope="module")
def trained(cold, library, tmp_path_factory):
    """The cold start measured, then `umat-al --log-file LOG round run -v` as cron runs it (stderr
    a pipe): round 1 trains 10 steps, is evaluated, scores and picks.  (folder, stderr, LOG)."""
    folder = tmp_path_factory.mktemp("trained")
    cat = clone(cold[0], folder)
    (folder / "lab.url").write_text(cat.url)
    assert invoke(cat, "simulate-lab", "--library", str(library)).exit_code == 0
    log = folder / "logs" / "round-run.log"
    proc = subprocess.run([str(EXE), "--log-file", str(log), "round", "run", "-v", *db_args(cat)],
                          capture_output=True, text=True, timeout=600, env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert proc.returncode == 0, proc.stderr
    assert "waiting for" in proc.stdout and not STAMPED.match(proc.stdout), proc.stdout  # stdout: as it was
    cat.close()
    return folder, proc.stderr, log


def test_off_a_terminal_every_line_has_its_time_level_campaign_and_round(trained):
    _, stderr, _ = trained
    lines = stderr.splitlines()
    assert lines and all(STAMPED.match(line) for line in lines), stderr
    assert any(re.search(r"Z INFO lab/round-1: round 1: trained on \d+ measured materials .* for 10 of 10 steps",
                         line) for line in lines), stderr
    assert any(" INFO lab/round-0: round 0 done; round 1 starts" in line for line in lines), stderr
    assert any(" INFO lab/round-1: round 1: scored " in line for line in lines), stderr


def test_training_progress_is_logged_off_a_terminal(trained):
    _, stderr, _ = trained
    assert re.search(r"Z INFO lab/round-1: training: step 10 of 10, loss \d", stderr), stderr


def test_verbose_after_the_command_logs_debug_lines(trained):
    _, stderr, _ = trained
    assert re.search(r"Z DEBUG lab/round-0: catalog .*lab\.db, store ", stderr), stderr
    assert "DEBUG lab/round-1: training steps 0 to 5 of 10" in stderr, stderr


def test_a_global_log_file_gets_the_same_stamped_lines(trained):
    _, stderr, log = trained
    assert log.read_text().splitlines() == stderr.splitlines()


def test_the_trainer_writes_progress_json_and_round_status_reads_it(trained, tmp_path):
    cat = clone(trained[0], tmp_path)
    record = json.loads((round_folder(cat, 1) / "model" / "progress.json").read_text())
    assert set(record) == {"step", "steps", "loss", "val_l_brdf", "best_val_l_brdf", "eta_s", "updated_at"}
    assert (record["step"], record["steps"], record["eta_s"]) == (10, 10, 0.0) and record["loss"] > 0
    with cat.session() as s:  # round 1 back in training, as status sees it while a run trains it
        s.execute(update(Round).where(Round.index == 1).values(state="training"))
    done = invoke(cat, "round", "status")
    assert "training: step 10 of 10 (all steps done; the model is evaluated next)" in done.stdout, done.output
    record.update(step=5, eta_s=120.0, best_val_l_brdf=0.25)
    (round_folder(cat, 1) / "model" / "progress.json").write_text(json.dumps(record))
    r = invoke(cat, "round", "status")
    assert r.exit_code == 0, r.output
    flat = " ".join(r.stdout.split())
    assert "training: step 5 of 10, best validation L_BRDF 0.25" in flat and "next `round run` goes on" in flat
    st = json.loads(invoke(cat, "round", "status", "--json").stdout)
    assert st["training_progress"]["step"] == 5 and st["training_progress"]["steps"] == 10


def test_a_running_rounds_status_counts_its_eta_from_the_files_time():
    record = {"step": 120, "steps": 2000, "eta_s": 230.0, "best_val_l_brdf": 0.2511,
              "updated_at": "2026-12-22T13:05:00Z"}
    now = datetime(2026, 12, 22, 13, 5, 30, tzinfo=timezone.utc)
    assert progress_line(record, running=True, now=now) == (
        "training: step 120 of 2000, ETA 3 min 20 s, best validation L_BRDF 0.2511 (as of 2026-12-22T13:05:00Z)")


def test_the_cold_start_logs_stamped_info_lines(cold):
    _, first = cold
    assert re.search(r"^\S+Z INFO lab/round-0: round 0: cold start", first.stderr, re.MULTILINE), first.stderr


def test_quiet_keeps_info_lines_off_stderr_but_in_the_log_file(tmp_path, library):
    cat = make_lab(tmp_path, library, budgets=(50, 100), steps=10, settings=SETTINGS)
    log = tmp_path / "run.log"
    r = invoke(cat, "round", "run", "-q", "--log-file", str(log), "--exit-code-when-idle", "10")
    assert r.exit_code == 0 and r.stderr == "", r.output  # the cold start did work: 0, idle code or not
    assert "waiting for 12 measurement(s)" in r.stdout
    assert re.search(r"^\S+Z INFO lab/round-0: round 0: cold start", log.read_text(), re.MULTILINE)
    cat.close()


def test_quiet_and_verbose_together_are_refused(lab):
    r = invoke(lab, "-q", "round", "run", "-v")
    assert r.exit_code == 2 and r.stderr.startswith("error: -q/--quiet and -v/--verbose"), r.output


def test_a_log_file_that_cannot_be_written_stops_the_command_before_any_work(lab, tmp_path):
    (tmp_path / "a-file").write_text("")
    before = counts(lab)
    r = invoke(lab, "round", "run", "--log-file", str(tmp_path / "a-file" / "run.log"))
    assert r.exit_code == 74, r.output
    (line,) = r.stderr.splitlines()
    assert line.startswith(f"error: {tmp_path / 'a-file' / 'run.log'}: cannot append to this log file"), line
    assert counts(lab) == before


def test_idle_runs_exit_with_the_code_asked_for(lab):
    idle = invoke(lab, "round", "run", "--exit-code-when-idle", "10")
    assert idle.exit_code == 10 and "waiting for 12 measurement(s)" in idle.stdout, idle.output
    assert invoke(lab, "round", "run").exit_code == 0  # the default is unchanged


def test_an_idle_exit_code_that_means_something_else_is_refused(lab):
    r = invoke(lab, "round", "run", "--exit-code-when-idle", "75")
    assert r.exit_code == 2 and "75 already means another run holds the campaign" in r.stderr, r.output


def test_version_is_the_installed_packages():
    r = runner.invoke(app, ["--version"])
    assert r.exit_code == 0 and r.stdout.strip() == f"umat-al {version('umat-al')}"


def test_training_reports_to_a_callback_without_changing_what_is_trained(tmp_path, library, monkeypatch):
    from umat_al import train as training
    from umat_al.data import read_library

    monkeypatch.setattr(training, "REPORT_EVERY_STEPS", 1)
    monkeypatch.setattr(training, "REPORT_EVERY_S", 0.0)
    pairs = read_library(library)[:6]
    config = training.TrainConfig(preset="tiny", steps=4, batch=2, patch=32, log_every=2, ckpt_every=4,
                                  baseline=True)
    records: list[dict] = []
    reported = training.train(pairs, tmp_path / "a", config, progress=records.append)
    quiet = training.train(pairs, tmp_path / "b", config, progress=False)
    assert [r["step"] for r in records] == [1, 2, 3, 4] and records[-1]["eta_s"] == 0.0
    assert json.loads((tmp_path / "a" / "progress.json").read_text())["step"] == 4
    assert reported.history == quiet.history


def test_every_command_lists_the_log_options_and_nothing_else_added():
    """-q, -v and --log-file after a command's name; no shell-completion options (the root's are off)."""
    shown = runner.invoke(app, ["campaign", "create", "--help"], env={"COLUMNS": "200"}).output
    assert "--log-file" in shown and "--quiet" in shown and "completion" not in shown
