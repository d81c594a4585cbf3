"""The lease is taken before it expires only from a holder proven gone (issue 23, security 3).

A `round run` in another PID namespace with the same hostname (`unshare --pid`, a container on the
host's network) has pids that mean nothing here: that its pid is not a process here proves nothing.
The holder records its kernel boot, PID namespace and start time; only a holder of this boot and
this namespace whose process is gone (or whose pid now names a process that started at another
time) is taken over at once.  The other namespace is simulated by monkeypatching the identity.
"""

from __future__ import annotations

import dataclasses
import socket
import subprocess
import sys

import pytest
from sqlalchemy import select

from catalog.models import Campaign
from pipelines import lease as leases
from pipelines.campaigns import create_campaign

pytestmark = pytest.mark.both_backends


def dead_pid() -> int:
    """A pid with no process behind it here (a child that has exited and been reaped)."""
    return int(subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                              capture_output=True, text=True, check=True).stdout)


@pytest.fixture
def lab(catalog):
    create_campaign(catalog, "lab", preset="tiny", steps=5)
    return catalog


@pytest.fixture
def here() -> leases.Identity:
    ident = leases.process_identity()
    if ident is None:
        pytest.skip("no Linux /proc of this PID namespace here")
    return ident


def holder_as(monkeypatch, pid: int, ident: leases.Identity | None) -> str:
    """What `this_holder()` records in a process with that pid and identity."""
    with monkeypatch.context() as m:
        m.setattr(leases.os, "getpid", lambda: pid)
        m.setattr(leases, "process_identity", lambda: ident)
        return leases.this_holder()


def test_a_holder_names_its_boot_namespace_and_start(here):
    holder = leases.this_holder()
    assert holder == f"{socket.gethostname()}:{leases.os.getpid()}/{here.boot}/{here.pidns}/{here.start}"
    assert leases.holder_name(holder) == f"{socket.gethostname()}:{leases.os.getpid()}"


def test_a_live_holder_in_another_pid_namespace_keeps_its_lease(lab, here, monkeypatch):
    # The other namespace's `round run`: same hostname, same kernel, its own PID namespace, and a
    # pid that is no process here.
    other = holder_as(monkeypatch, dead_pid(), dataclasses.replace(here, pidns=here.pidns + 1))
    held = leases.acquire(lab, "lab", holder=other, seconds=3600)
    with pytest.raises(leases.CampaignBusy, match=f"held by {leases.holder_name(other)} since "):
        leases.acquire(lab, "lab", seconds=60)
    with lab.session() as s:
        assert s.scalar(select(Campaign.lease_holder)) == other
    held.renew()  # still its lease: it would not stop with "lost its lease"
    held.release()


@pytest.mark.parametrize("who", ["older version", "other boot", "other host"])
def test_a_holder_that_cannot_be_proven_gone_waits_for_expiry(lab, here, monkeypatch, who):
    pid = dead_pid()
    holder = {"older version": f"{socket.gethostname()}:{pid}",  # no identity recorded
              "other boot": holder_as(monkeypatch, pid, dataclasses.replace(here, boot="0" * 36)),
              "other host": f"elsewhere:{pid}/{here}"}[who]
    leases.acquire(lab, "lab", holder=holder, seconds=3600)
    with pytest.raises(leases.CampaignBusy):
        leases.acquire(lab, "lab", seconds=60)


def test_a_crashed_holder_of_this_namespace_is_taken_over_at_once(lab, here, monkeypatch):
    crashed = holder_as(monkeypatch, dead_pid(), here)
    leases.acquire(lab, "lab", holder=crashed, seconds=3600)
    new = leases.acquire(lab, "lab", seconds=60)
    assert new.previous == leases.holder_name(crashed)
    new.release()


def test_a_reused_pid_does_not_keep_a_crashed_holder_alive(lab, here, monkeypatch):
    # The holder's pid now names a live process (this one), which started at another time.
    reused = holder_as(monkeypatch, leases.os.getpid(), dataclasses.replace(here, start=here.start + 1))
    leases.acquire(lab, "lab", holder=reused, seconds=3600)
    new = leases.acquire(lab, "lab", holder="me:1", seconds=60)
    assert new.previous == leases.holder_name(reused)
    new.release()


def test_a_live_holder_of_this_namespace_keeps_its_lease(lab, here, monkeypatch):
    child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        live = holder_as(monkeypatch, child.pid, dataclasses.replace(here, start=leases._stat(str(child.pid))[1]))
        leases.acquire(lab, "lab", holder=live, seconds=3600)
        with pytest.raises(leases.CampaignBusy):
            leases.acquire(lab, "lab", seconds=60)
    finally:
        child.kill()
        child.wait()
    after = leases.acquire(lab, "lab", seconds=60)
    assert after.previous == leases.holder_name(live)  # gone now
    after.release()
