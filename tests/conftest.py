"""Shared fixtures.  `catalog`: a fresh, initialised Catalog; `db_url`: a fresh, empty database.

Both backends: a module (or test) marked `both_backends` runs each test that uses `backend`,
`db_url` or `catalog` twice, on SQLite (a file in tmp_path) and on PostgreSQL (a new database
on a throwaway server, see pg_server.py), each test with a database of its own.  Elsewhere
they are SQLite.  `-m "not postgresql"` leaves the PostgreSQL variants out.

UMAT_AL_TEST_POSTGRES: `required` (what .ci/run sets): a server that cannot be started fails
the PostgreSQL variants; `auto` (the default): they are skipped, saying why, where PostgreSQL's
server binaries or psycopg are not installed; `off`: always skipped.
"""

from __future__ import annotations

import os

# The suite runs as two pytest-xdist workers on two cores: one torch thread each (also for the
# CLI subprocesses the tests start).  Oversubscribed small convolutions are ~30x slower.
os.environ.setdefault("OMP_NUM_THREADS", "1")

from dataclasses import dataclass  # noqa: E402
from pathlib import Path  # noqa: E402

import pytest  # noqa: E402

from catalog.db import Catalog, init_catalog  # noqa: E402
from pg_server import PostgresServer, PostgresUnavailable, find_bindir  # noqa: E402

BACKENDS = ("sqlite", "postgresql")


def pytest_configure(config):
    config.addinivalue_line("markers", "both_backends: run on SQLite and on PostgreSQL (tests/conftest.py)")
    config.addinivalue_line("markers", "sqlite_only: in a both_backends module, SQLite only")
    config.addinivalue_line("markers", "postgresql: the PostgreSQL variant of a both_backends test")
    config.addinivalue_line("markers", "figures: a module whose reports are drawn with their figures (tests/conftest.py)")


def pytest_generate_tests(metafunc):
    marked = metafunc.definition.get_closest_marker("both_backends")
    if "backend" in metafunc.fixturenames and marked and not metafunc.definition.get_closest_marker("sqlite_only"):
        metafunc.parametrize("backend", [pytest.param(BACKENDS[0]),
                                         pytest.param(BACKENDS[1], marks=pytest.mark.postgresql)], indirect=True)


@pytest.fixture(autouse=True, scope="module")
def report_figures(request):
    """Reports written in this process build their matplotlib figures but do not draw them
    (drawing took 4.6 s a round report in session 11's slow spell, a third of a round test's time),
    unless the module is marked `figures`: the modules that look at the figures are
    (test_report*, test_experiment).  Module-scoped, so that the module's own fixtures' rounds
    are drawn or not alike; the reports of CLI subprocesses are always drawn whole."""
    if request.node.get_closest_marker("figures") is not None:
        yield
        return
    import pipelines.plots

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(pipelines.plots, "_uri", lambda fig: None)
        yield


@pytest.fixture(autouse=True, scope="session")
def one_torch_thread():
    """One intra-op thread, also for a torch imported before OMP_NUM_THREADS was set: on a shared
    2-core machine (and under xdist) more threads only spin."""
    import torch

    torch.set_num_threads(1)


@pytest.fixture(scope="session")
def synth_library(tmp_path_factory):
    """make(n, size, seed) -> the folder of a synthetic library (umat_al.synth.write_library),
    written once per session (per xdist worker) for each (n, size, seed)."""
    from umat_al.synth import write_library

    def make(n: int = 28, size: int = 64, seed: int = 5) -> Path:
        out = tmp_path_factory.getbasetemp() / f"synth-{n}-{size}-{seed}"
        if not (out / "manifest.csv").is_file():
            write_library(out, n=n, size=size, seed=seed)
        return out

    return make


@pytest.fixture(scope="session")
def library(synth_library) -> Path:
    """The 28-material (2 per family) 64² library the round tests share; a module may override
    it with another `synth_library(...)`."""
    return synth_library()


@pytest.fixture(scope="session")
def postgres_server():
    """The session's PostgreSQL server (started here, or UMAT_AL_TEST_POSTGRES_URL's)."""
    mode = os.environ.get("UMAT_AL_TEST_POSTGRES", "auto")
    if mode == "off":
        pytest.skip("PostgreSQL variants off (UMAT_AL_TEST_POSTGRES=off)")

    def unavailable(why: str):
        if mode == "required":
            pytest.fail(f"PostgreSQL is required (UMAT_AL_TEST_POSTGRES=required) but {why}", pytrace=False)
        pytest.skip(f"{why} (UMAT_AL_TEST_POSTGRES=required makes this a failure)")

    try:
        import psycopg  # noqa: F401
    except ImportError:
        unavailable("psycopg is not installed (pip install -e '.[postgres]'; ./run test does it)")
    if os.environ.get("UMAT_AL_TEST_POSTGRES_URL"):
        server = PostgresServer(os.environ["UMAT_AL_TEST_POSTGRES_URL"])
    else:
        bindir = find_bindir()
        if bindir is None:
            unavailable("PostgreSQL's server (initdb, pg_ctl) is not installed (Debian: apt-get install postgresql)")
        try:
            server = PostgresServer.start(bindir)
        except PostgresUnavailable as e:  # installed but broken: never a silent skip
            pytest.fail(f"could not start PostgreSQL: {e}", pytrace=False)
    yield server
    server.stop()


@dataclass
class Backend:
    """Where a test's databases go: `new(folder, name)` gives the URL of a fresh, empty one
    (SQLite: folder/name.db; PostgreSQL: a new database on `server`)."""

    name: str
    server: PostgresServer | None = None

    def new(self, folder: Path, name: str = "catalog") -> str:
        if self.server is None:
            return f"sqlite:///{folder / f'{name}.db'}"
        return self.server.database()

    def drop(self, url: str) -> None:
        if self.server is not None:
            self.server.drop(url)


@pytest.fixture(scope="session")
def backend(request) -> Backend:
    """SQLite, or PostgreSQL in a `both_backends` test's second variant."""
    name = getattr(request, "param", BACKENDS[0])
    return Backend(name, request.getfixturevalue("postgres_server") if name == "postgresql" else None)


@pytest.fixture
def db_url(backend, tmp_path) -> str:
    """The URL of a fresh, empty database of this test's backend (dropped afterwards)."""
    url = backend.new(tmp_path)
    yield url
    backend.drop(url)


@pytest.fixture
def catalog(db_url, tmp_path) -> Catalog:
    """A fresh catalog at `db_url` (tmp_path/catalog.db on SQLite), its store and runs in tmp_path."""
    cat = init_catalog(db_url, tmp_path / "catalog.store", tmp_path / "catalog.runs")
    yield cat
    cat.close()
