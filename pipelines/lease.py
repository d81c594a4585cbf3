"""Who is driving a campaign right now: a lease in the Campaign row, with an expiry.

`acquire` takes the lease with one conditional UPDATE in its own transaction: it succeeds only
if nobody holds the lease, the holder's lease has expired, or the holder is this process
(or a process proven gone, e.g. one killed by SIGKILL: see below).  Otherwise it
raises CampaignBusy at once, with the holder and the times, and the CLI exits with
`EXIT_BUSY` (75, EX_TEMPFAIL: "try again later", which cron wrappers understand).

A holder is `host:pid/BOOT/PIDNS/START`: the kernel's boot id, the inode of its PID namespace and
its start time (clock ticks after boot), which no container or `unshare --pid` can fake.  It
counts as gone before its lease expires only when that is proven from here: the same boot and
the same PID namespace as this process, and no process with its pid, or one that started at
another time (the pid was reused), or a zombie.  A PID that is merely invisible from here (another
namespace with the same hostname) proves nothing: such a holder, one on another host, and one
that recorded no identity (written by an older version, or without Linux's /proc) block the
campaign until the lease expires.  Messages show the `host:pid` part (`holder_name`).

While work goes on, a daemon thread renews the lease every third of its duration; a holder
that crashed blocks others only until its lease expires.  Every transaction of work starts with
`lease.fence(session)`, which renews the lease inside that transaction: if another process took
the lease over (ours had expired), it raises LeaseLost, the transaction rolls back, and
nothing more is written by this process.
"""

from __future__ import annotations

import os
import socket
import threading
from collections.abc import Callable
from dataclasses import dataclass
from datetime import datetime, timedelta, timezone
from pathlib import Path
from typing import Any

from sqlalchemy import or_, select, update
from sqlalchemy.orm import Session

from catalog.db import Catalog
from catalog.models import Campaign
from umat_al.errors import UmatError

EXIT_BUSY = 75
#: How long a lease lasts without renewal; UMAT_AL_LEASE_SECONDS overrides it, up to MAX_SECONDS
#: (a week: the holder renews it every third of it, so a longer one only delays a takeover).
DEFAULT_SECONDS = 300.0
MAX_SECONDS = 7 * 24 * 3600.0


class CampaignBusy(UmatError):
    """Another process holds the campaign's lease (and it has not expired)."""

    exit_code = EXIT_BUSY


class LeaseLost(UmatError):
    """This process's lease expired and another process took the campaign over."""

    exit_code = EXIT_BUSY


@dataclass(frozen=True)
class Identity:
    """A process as no PID namespace can fake: kernel boot, PID namespace, start time."""

    boot: str
    pidns: int
    start: int

    def __str__(self) -> str:
        return f"{self.boot}/{self.pidns}/{self.start}"


def _stat(pid: str) -> tuple[str, int]:
    """(state, start time) from /proc/PID/stat; the command name in it may hold spaces and ')'."""
    fields = Path(f"/proc/{pid}/stat").read_text().rpartition(")")[2].split()
    return fields[0], int(fields[19])


def process_identity() -> Identity | None:
    """This process's Identity, or None where it cannot be read (no Linux /proc, or a /proc that
    belongs to another PID namespace: it would describe other processes)."""
    try:
        if os.readlink("/proc/self") != str(os.getpid()):
            return None
        boot = Path("/proc/sys/kernel/random/boot_id").read_text().strip()
        return Identity(boot, os.stat("/proc/self/ns/pid").st_ino, _stat("self")[1])
    except (OSError, ValueError, IndexError):
        return None


def this_holder() -> str:
    """`host:pid/BOOT/PIDNS/START` of this process (`host:pid` where it has no Identity)."""
    ident = process_identity()
    return f"{socket.gethostname()}:{os.getpid()}" + (f"/{ident}" if ident else "")


def holder_name(holder: str | None) -> str | None:
    """How messages name a holder: its `host:pid`, without the identity that follows it."""
    return holder.split("/", 1)[0] if holder else holder


def lease_seconds() -> float:
    """The lease's duration: $UMAT_AL_LEASE_SECONDS, a number of seconds in (0, MAX_SECONDS], or
    DEFAULT_SECONDS; UmatError naming the variable for anything else (inf, nan, 1e20, "5m")."""
    value = os.environ.get("UMAT_AL_LEASE_SECONDS")
    if not value:
        return DEFAULT_SECONDS
    try:
        seconds = float(value)
    except ValueError:
        raise UmatError(f"UMAT_AL_LEASE_SECONDS={value!r} is not a number of seconds") from None
    if not 0 < seconds <= MAX_SECONDS:  # also refuses nan and inf
        raise UmatError(f"UMAT_AL_LEASE_SECONDS={value!r}: expected seconds > 0 and at most {MAX_SECONDS:g} "
                        f"(a week; default {DEFAULT_SECONDS:g})")
    return seconds


def _now() -> datetime:
    return datetime.now(timezone.utc)


def _when(t: datetime | None) -> str:
    return t.astimezone(timezone.utc).strftime("%Y-%m-%d %H:%M:%S UTC") if t else "?"


def _gone(holder: str | None) -> bool:
    """True only if `holder` is provably a process of this kernel and PID namespace that no longer
    exists (see the module's docstring); anything this process cannot prove is alive."""
    name, _, recorded = (holder or "").partition("/")
    host, _, pid = name.rpartition(":")
    boot, _, rest = recorded.partition("/")
    pidns, _, start = rest.partition("/")
    if host != socket.gethostname() or not (pid.isdigit() and pidns.isdigit() and start.isdigit()):
        return False
    mine = process_identity()
    if mine is None or (mine.boot, mine.pidns) != (boot, int(pidns)):
        return False
    try:
        state, started = _stat(pid)
    except FileNotFoundError:  # no such process in this namespace, which is the holder's
        return True
    except (OSError, ValueError, IndexError):
        return False
    return started != int(start) or state in ("Z", "X")  # the pid was reused, or the holder is a zombie


class Lease:
    """A held lease; renew it while working, release it when done (a context manager)."""

    def __init__(self, cat: Catalog, campaign_id: int, name: str, holder: str, seconds: float,
                 expires: datetime, *, previous: str | None = None) -> None:
        self.cat, self.campaign_id, self.name = cat, campaign_id, name
        self.holder, self.seconds, self.expires = holder, seconds, expires
        #: The holder whose expired (or dead) lease this one took over, if any (`holder_name`).
        self.previous = holder_name(previous)
        self._stop = threading.Event()
        self._lost: str | None = None
        self._thread: threading.Thread | None = None

    def __enter__(self) -> Lease:
        self._thread = threading.Thread(target=self._renew_loop, name=f"lease-{self.name}", daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()

    def _renew_loop(self) -> None:
        while not self._stop.wait(self.seconds / 3):
            try:
                self.renew()
            except LeaseLost:
                return
            except Exception:  # database briefly unavailable: try again next period
                continue

    def _extend(self, execute: Callable[[Any], Any]) -> None:
        if self._lost:
            raise LeaseLost(self._lost)
        expires = _now() + timedelta(seconds=self.seconds)
        done = execute(update(Campaign).where(Campaign.id == self.campaign_id, Campaign.lease_holder == self.holder)
                       .values(lease_expires_at=expires).execution_options(synchronize_session=False)).rowcount
        if done != 1:
            self._lost = f"campaign {self.name}: this process ({holder_name(self.holder)}) lost its lease"
            raise LeaseLost(self._lost + " (it expired and another process took over); stopping")
        self.expires = expires

    def renew(self) -> None:
        """Push the expiry forward, in a transaction of its own; LeaseLost if another process holds it."""
        with self.cat.engine.begin() as conn:
            self._extend(conn.execute)

    def fence(self, session: Session) -> None:
        """Renew the lease as the first statement of `session`'s transaction; LeaseLost if it is gone.

        The work that transaction commits is then fenced by the lease: it commits only while this
        process holds the campaign.  On SQLite the transaction also holds the write lock from here
        on, so what it reads next cannot change under it.
        """
        self._extend(session.execute)

    def release(self) -> None:
        """Stop renewing and clear the lease (only if this process still holds it)."""
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=5)
        with self.cat.engine.begin() as conn:
            conn.execute(update(Campaign).where(Campaign.id == self.campaign_id,
                                                Campaign.lease_holder == self.holder)
                         .values(lease_holder=None, lease_acquired_at=None, lease_expires_at=None))


def acquire(cat: Catalog, name: str, *, holder: str | None = None,
            seconds: float | None = None) -> Lease:
    """Take campaign `name`'s lease, or raise CampaignBusy naming who holds it until when."""
    holder = holder or this_holder()
    seconds = lease_seconds() if seconds is None else seconds
    with cat.session() as s:
        row = s.execute(select(Campaign.id, Campaign.lease_holder).where(Campaign.name == name)).first()
    if row is None:
        raise UmatError(f"unknown campaign {name!r}")
    campaign_id, current = row
    stale = [holder] + ([current] if current and current != holder and _gone(current) else [])
    now = _now()
    expires = now + timedelta(seconds=seconds)
    with cat.engine.begin() as conn:
        taken = conn.execute(
            update(Campaign)
            .where(Campaign.id == campaign_id,
                   or_(Campaign.lease_holder.is_(None), Campaign.lease_expires_at.is_(None),
                       Campaign.lease_expires_at < now, Campaign.lease_holder.in_(stale)))
            .values(lease_holder=holder, lease_acquired_at=now, lease_expires_at=expires)).rowcount
    if taken != 1:
        with cat.session() as s:
            c = s.get(Campaign, campaign_id)
            raise CampaignBusy(f"campaign {name} busy, held by {holder_name(c.lease_holder)} since "
                               f"{_when(c.lease_acquired_at)} (expires {_when(c.lease_expires_at)}); "
                               f"try again later")
    return Lease(cat, campaign_id, name, holder, seconds, expires,
                 previous=current if current and current != holder else None)
