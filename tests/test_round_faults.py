"""`umat-al round run` under SIGKILL, corrupt or missing models, and concurrent invocations.

Every test starts from a copy of one prepared catalog: a cold start whose 12 requests are
measured, so the next `round run` trains round 1 (10 steps, a checkpoint every 5), evaluates,
scores the 12 unlabelled pool scans (commits of 5) and selects.  `UMAT_AL_PAUSE` makes the
subprocess stop at a known point (after the first training segment, after the first scoring
batch) so the kill lands there.  Each test runs on SQLite and on PostgreSQL (conftest.py).
"""

from __future__ import annotations

import shutil
import signal
import socket
import time
from datetime import datetime, timedelta, timezone

import pytest
from sqlalchemy import func, select

from catalog.models import Campaign, Checkpoint, Event, Round, Score, Selection
from pipelines.lease import holder_name
from test_checkpoint_files import payload_bytes, swap_state
from test_rounds import cli, clone, counts, make_lab, round_folder, umat_al

pytestmark = [pytest.mark.both_backends, pytest.mark.slow]


@pytest.fixture(scope="module")
def prepared(tmp_path_factory, library, backend):
    """A folder holding lab.db (or lab.url)/.store/.runs: round 0 (cold start, 50%) done collecting labels."""
    folder = tmp_path_factory.mktemp("prepared")
    cat = make_lab(folder, library, backend, budgets=(50, 100), steps=10,
                   settings={"train": {"batch": 2, "patch": 32, "ckpt_every": 5, "log_every": 5,
                                       "baseline": True}, "samples": 2})
    assert cli(cat, "round", "run").exit_code == 0
    assert cli(cat, "simulate-lab", "--library", str(library)).exit_code == 0
    cat.close()
    return folder


@pytest.fixture
def lab(prepared, tmp_path, backend):
    cat = clone(prepared, tmp_path, backend)
    yield cat
    cat.close()


def wait_for(what, check, proc, timeout: float = 240.0) -> None:
    t0 = time.monotonic()
    while not check():
        if proc.poll() is not None:
            out, err = proc.communicate()
            raise AssertionError(f"round run ended (rc {proc.returncode}) before {what}:\n{out}\n{err}")
        if time.monotonic() - t0 > timeout:
            proc.kill()
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.1)


def kill(proc) -> None:
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL


def n_scores(cat) -> int:
    with cat.session() as s:
        return s.scalar(select(func.count()).select_from(Score))


def finished_round1(cat) -> Round:
    with cat.session() as s:
        r = s.scalar(select(Round).where(Round.index == 1))
        assert r.state == "awaiting_labels", (r.state, r.error)
        assert len(r.selections) == 12 and len(r.scores) == 12  # 100% of 24 means the 12 left
        assert r.metrics and r.checkpoint_id
        assert s.scalar(select(func.count()).select_from(Checkpoint)) >= 1
        return r


@pytest.mark.sqlite_only  # the resume is from the run folder; a kill's rows are checked on both (scoring)
def test_sigkill_during_training_resumes_from_the_last_checkpoint(lab):
    proc = umat_al(lab, "round", "run", env={"UMAT_AL_PAUSE": "train:120"})
    wait_for("the first checkpoint", (round_folder(lab, 1) / "model/checkpoints/LATEST").is_file, proc)
    kill(proc)
    with lab.session() as s:
        assert s.scalar(select(Round.state).where(Round.index == 1)) == "training"
        assert s.scalar(select(func.count()).select_from(Checkpoint)) == 0
        assert holder_name(s.scalar(select(Campaign.lease_holder))).endswith(f":{proc.pid}")  # the dead holder's
    r = cli(lab, "round", "run")
    assert r.exit_code == 0, r.output
    assert "resuming training from step 5 of 10" in r.output
    assert "took over the lease" in r.output
    finished_round1(lab)
    with lab.session() as s:
        (ck,) = s.scalars(select(Checkpoint))
        assert ck.step == 10
    before = counts(lab)
    assert cli(lab, "round", "run").exit_code == 0
    assert counts(lab) == before


def test_sigkill_during_scoring_leaves_no_duplicate_rows(lab):
    proc = umat_al(lab, "round", "run", env={"UMAT_AL_PAUSE": "score:120"})
    wait_for("the first batch of scores", lambda: n_scores(lab) >= 5, proc)
    kill(proc)
    assert n_scores(lab) == 5
    with lab.session() as s:
        assert s.scalar(select(Round.state).where(Round.index == 1)) == "scoring"
        assert s.scalar(select(func.count()).select_from(Selection).where(Selection.round_id != 1)) == 0
    r = cli(lab, "round", "run")
    assert r.exit_code == 0, r.output
    assert "scored 7 scans" in r.output  # only the ones not yet scored
    rnd = finished_round1(lab)
    with lab.session() as s:
        scan_ids = list(s.scalars(select(Score.scan_id).where(Score.round_id == rnd.id)))
        assert len(scan_ids) == len(set(scan_ids)) == 12
        assert s.scalar(select(func.count()).select_from(Checkpoint)) == 1  # not retrained


@pytest.mark.sqlite_only  # the fault and its repair are in the run folder, not the catalog
def test_a_corrupt_checkpoint_is_moved_aside_and_the_model_retrained(lab):
    checkpoints = round_folder(lab, 1) / "model/checkpoints"
    proc = umat_al(lab, "round", "run", env={"UMAT_AL_PAUSE": "train:120"})
    wait_for("the first checkpoint", (checkpoints / "LATEST").is_file, proc)
    kill(proc)
    latest = checkpoints / (checkpoints / "LATEST").read_text().strip()
    weights = latest / "generator.safetensors"
    weights.chmod(0o644)
    weights.write_bytes(b"not a safetensors file")
    r = cli(lab, "round", "run")
    assert r.exit_code == 0, r.output
    assert "corrupt" in r.output and "training again from scratch" in r.output
    finished_round1(lab)
    moved = list(round_folder(lab, 1).glob("model.bad-*"))
    assert len(moved) == 1 and (moved[0] / "checkpoints").is_dir()  # kept, not deleted


@pytest.mark.sqlite_only  # the fault and its repair are in the run folder, not the catalog
def test_a_pickle_in_place_of_the_training_state_never_runs_and_the_model_is_retrained(lab, tmp_path):
    checkpoints = round_folder(lab, 1) / "model/checkpoints"
    proc = umat_al(lab, "round", "run", env={"UMAT_AL_PAUSE": "train:120"})
    wait_for("the first checkpoint", (checkpoints / "LATEST").is_file, proc)
    kill(proc)
    marker = tmp_path / "PAYLOAD-RAN"
    latest = checkpoints / (checkpoints / "LATEST").read_text().strip()
    swapped = swap_state(latest, "state.pt", payload_bytes(marker))  # the payload, its hash in meta.json
    r = cli(lab, "round", "run")
    assert not marker.exists(), "the pickle's payload ran"
    assert r.exit_code == 0, r.output
    out = " ".join(r.output.split())
    assert swapped.name in out and "old pickle format, which is not read" in out
    assert "training again from scratch" in out
    finished_round1(lab)


@pytest.mark.sqlite_only  # the fault and its repair are in the run folder, not the catalog
def test_a_model_missing_after_training_is_retrained_cleanly(lab):
    proc = umat_al(lab, "round", "run", env={"UMAT_AL_PAUSE": "score:120"})
    wait_for("the first batch of scores", lambda: n_scores(lab) >= 5, proc)
    kill(proc)
    shutil.rmtree(round_folder(lab, 1) / "model")
    r = cli(lab, "round", "run")
    assert r.exit_code == 0, r.output
    assert "model unusable" in r.output and "retraining" in r.output
    rnd = finished_round1(lab)
    with lab.session() as s:
        assert s.scalar(select(func.count()).select_from(Checkpoint)) == 2  # the lost one stays on record
        assert s.get(Checkpoint, rnd.checkpoint_id).step == 10
        assert s.scalar(select(Event).where(Event.kind == "round.retrain")).details["scores_dropped"] == 5


def test_two_concurrent_runs_one_works_the_other_exits_busy(lab):
    proc = umat_al(lab, "round", "run", env={"UMAT_AL_PAUSE": "train:2"})

    def held() -> bool:
        with lab.session() as s:
            return s.scalar(select(Campaign.lease_holder)) is not None

    wait_for("the lease", held, proc)
    busy = cli(lab, "round", "run")
    assert busy.exit_code == 75
    assert f"campaign lab busy, held by {socket.gethostname()}:{proc.pid} since " in busy.output
    assert "(expires " in busy.output
    out, err = proc.communicate(timeout=600)
    assert proc.returncode == 0, err
    assert "waiting for 12 measurement(s)" in out
    assert counts(lab)["Round"] == 2  # round 0 and one round 1, made by the process that held the lease
    finished_round1(lab)


def test_a_live_foreign_lease_blocks_and_an_expired_one_is_taken_over(lab):
    now = datetime.now(timezone.utc)
    with lab.session() as s:
        camp = s.scalar(select(Campaign))
        camp.lease_holder, camp.lease_acquired_at = "cron-host:4242", now - timedelta(minutes=1)
        camp.lease_expires_at = now + timedelta(minutes=4)
    before = counts(lab)
    r = cli(lab, "round", "run")
    assert r.exit_code == 75 and "held by cron-host:4242" in r.output
    assert counts(lab) == before
    with lab.session() as s:
        s.scalar(select(Campaign)).lease_expires_at = now - timedelta(seconds=1)
    r = cli(lab, "round", "run")
    assert r.exit_code == 0, r.output
    assert "took over the lease of cron-host:4242" in r.output
    finished_round1(lab)
    with lab.session() as s:
        ev = s.scalar(select(Event).where(Event.kind == "lease.takeover"))
        assert ev.details == {"previous": "cron-host:4242"}
        assert s.scalar(select(Campaign.lease_holder)) is None
