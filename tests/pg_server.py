"""A throwaway PostgreSQL server for the test suite: `initdb` + `pg_ctl` in a temp dir.

It listens on a unix socket in its own temp dir only (no TCP), trusts local connections, runs
with fsync off (in /dev/shm where there is room), and is stopped and deleted when the session
ends.  PostgreSQL refuses to run
as root: as root it runs as the `postgres` system user (Debian's package creates it), else as
a `umat` system user made for it.  The binaries: `pg_ctl` on PATH, else Debian's
`/usr/lib/postgresql/VERSION/bin`.  `UMAT_AL_TEST_POSTGRES_URL` (an admin URL, e.g.
`postgresql://me@localhost/postgres`; PostgreSQL 13 or later) uses a running server instead.
"""

from __future__ import annotations

import os
import pwd
import shutil
import subprocess
import tempfile
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

SUPERUSER = "umat"
SETTINGS = {"listen_addresses": "''", "fsync": "off", "synchronous_commit": "off",
            "full_page_writes": "off", "max_connections": "300", "shared_buffers": "32MB"}


class PostgresUnavailable(RuntimeError):
    """The server binaries are missing, or the server would not start."""


def find_bindir() -> Path | None:
    """The folder holding initdb and pg_ctl; None if PostgreSQL's server is not installed."""
    on_path = shutil.which("pg_ctl")
    if on_path and shutil.which("initdb"):
        return Path(on_path).resolve().parent
    debian = sorted(Path("/usr/lib/postgresql").glob("*/bin/pg_ctl"),
                    key=lambda p: int(p.parent.parent.name) if p.parent.parent.name.isdigit() else 0)
    return debian[-1].parent if debian else None


def _scratch() -> str | None:
    """Where the server's temp dir goes: memory (/dev/shm) where it has room, else /tmp (short
    paths: a unix socket's must stay under 108 bytes; and readable by the server's user)."""
    for folder in ("/dev/shm", "/tmp"):
        if os.path.isdir(folder) and os.access(folder, os.W_OK) and \
                (folder != "/dev/shm" or shutil.disk_usage(folder).free > 4 << 30):
            return folder
    return None


def _server_user() -> str | None:
    """Whom the server runs as: None (this user) unless this is root."""
    if os.geteuid() != 0:
        return None
    for name in ("postgres", SUPERUSER):
        try:
            pwd.getpwnam(name)
            return name
        except KeyError:
            pass
    done = subprocess.run(["useradd", "--system", "--no-create-home", "--shell", "/usr/sbin/nologin", SUPERUSER],
                          capture_output=True, text=True)
    if done.returncode != 0:
        raise PostgresUnavailable(f"running as root, and no `postgres` user to run PostgreSQL as; "
                                  f"`useradd {SUPERUSER}` failed: {done.stderr.strip()}")
    return SUPERUSER


@dataclass
class PostgresServer:
    """A server to make test databases on: `database()` gives the URL of a new, empty one."""

    admin_url: str
    root: Path | None = None  # the temp dir of a server this process started
    bindir: Path | None = None
    user: str | None = None
    _engine: Any = field(default=None, repr=False)

    @classmethod
    def start(cls, bindir: Path) -> PostgresServer:
        user = _server_user()
        root = Path(tempfile.mkdtemp(prefix="umat-pg-", dir=_scratch()))
        if user is not None:
            entry = pwd.getpwnam(user)
            os.chown(root, entry.pw_uid, entry.pw_gid)
        server = cls(f"postgresql+psycopg://{SUPERUSER}@/postgres?host={root}", root, bindir, user)
        try:
            server._run("initdb", "-D", str(root / "data"), "-U", SUPERUSER, "--auth=trust", "--no-sync",
                        "-E", "UTF8", "--locale=C")
            with open(root / "data" / "postgresql.auto.conf", "a") as conf:
                conf.writelines(f"{k} = {v}\n" for k, v in {**SETTINGS, "unix_socket_directories": f"'{root}'"}.items())
            server._run("pg_ctl", "-D", str(root / "data"), "-l", str(root / "server.log"), "-w", "-t", "60", "start")
        except BaseException:
            server.stop()
            raise
        return server

    def _run(self, program: str, *args: str) -> None:
        assert self.bindir is not None and self.root is not None
        kwargs = {}
        if self.user is not None:
            entry = pwd.getpwnam(self.user)
            kwargs = {"user": entry.pw_uid, "group": entry.pw_gid, "extra_groups": []}
        env = {"PATH": os.environ.get("PATH", "/usr/bin:/bin"), "LC_ALL": "C", "HOME": str(self.root)}
        done = subprocess.run([str(self.bindir / program), *args], cwd=self.root, env=env, capture_output=True,
                              text=True, timeout=120, **kwargs)
        if done.returncode != 0:
            log = self.root / "server.log"
            tail = log.read_text(errors="replace")[-2000:] if log.is_file() else ""
            raise PostgresUnavailable(f"{program} {' '.join(args)} failed ({done.returncode}): "
                                      f"{(done.stderr or done.stdout).strip()[-2000:]}\n{tail}")

    def stop(self) -> None:
        """Stop the server this process started and delete its files (a server given by URL stays)."""
        if self._engine is not None:
            self._engine.dispose()
        if self.root is None:
            return
        if (self.root / "data" / "postmaster.pid").exists():
            try:
                self._run("pg_ctl", "-D", str(self.root / "data"), "-m", "immediate", "-w", "stop")
            except PostgresUnavailable:
                pass
        shutil.rmtree(self.root, ignore_errors=True)

    def _admin(self, sql: str) -> None:
        from sqlalchemy import create_engine, text
        from sqlalchemy.engine import make_url
        from sqlalchemy.pool import NullPool

        if self._engine is None:
            url = make_url(self.admin_url)
            url = url.set(drivername="postgresql+psycopg") if url.drivername == "postgresql" else url
            self._engine = create_engine(url, isolation_level="AUTOCOMMIT", poolclass=NullPool)
        with self._engine.connect() as conn:
            conn.execute(text(sql))

    def url(self, database: str) -> str:
        from sqlalchemy.engine import make_url

        return make_url(self.admin_url).set(database=database).render_as_string(hide_password=False)

    def database(self, *, template: str | None = None) -> str:
        """A new database (empty, or a copy of the database at `template`'s URL); its URL."""
        from sqlalchemy.engine import make_url

        name = f"umat_test_{uuid.uuid4().hex[:12]}"
        if template is None:
            self._admin(f'CREATE DATABASE "{name}"')
        else:
            source = make_url(template).database
            self._admin(f"SELECT pg_terminate_backend(pid) FROM pg_stat_activity "  # a copy needs it idle
                        f"WHERE datname = '{source}' AND pid <> pg_backend_pid()")
            self._admin(f'CREATE DATABASE "{name}" TEMPLATE "{source}"')
        return self.url(name)

    def drop(self, url: str) -> None:
        """Drop the database at `url`, closing whatever connections are still open on it."""
        from sqlalchemy.engine import make_url

        self._admin(f'DROP DATABASE IF EXISTS "{make_url(url).database}" WITH (FORCE)')
