"""Shared fixtures.  `catalog`: an initialised Catalog on a real SQLite file in tmp_path."""

from __future__ import annotations

import os

# The suite runs as two pytest-xdist workers on two cores: one torch thread each (also for the
# CLI subprocesses the tests start).  Oversubscribed small convolutions are ~30x slower.
os.environ.setdefault("OMP_NUM_THREADS", "1")

import pytest  # noqa: E402

from catalog.db import Catalog, init_catalog  # noqa: E402


@pytest.fixture(autouse=True, scope="session")
def one_torch_thread():
    """Also for a torch already imported before OMP_NUM_THREADS was set."""
    import torch

    torch.set_num_threads(1)


@pytest.fixture
def catalog(tmp_path) -> Catalog:
    """A fresh catalog at tmp_path/catalog.db with its store at tmp_path/catalog.store."""
    cat = init_catalog(str(tmp_path / "catalog.db"), tmp_path / "catalog.store")
    yield cat
    cat.close()
